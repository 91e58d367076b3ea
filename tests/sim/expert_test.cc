#include "client/sim/expert.h"

#include <cstdio>

#include <gtest/gtest.h>

#include "client/sim/env.h"
#include "client/sim/rollout.h"
#include "client/sim/tasks.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::sim {
namespace {

constexpr int kSeedsPerTask = 8;

// The bar: the expert completes >= 95 % of the tiles within 1000
// steps on every shipped task, over many seeds, with the full simulator
// (rendering, observation noise) running as in a real rollout.
TEST(ExpertTest, CompletesNinetyFivePercentOfTilesOnEveryShippedTask) {
  ASSERT_OK_AND_ASSIGN(std::vector<TaskSpec> tasks, LoadTaskFile(DefaultTasksPath()));
  for (const TaskSpec& task : tasks) {
    ASSERT_OK_AND_ASSIGN(auto env, CarRacingEnv::Create(task));
    ExpertDriver driver;
    double worst = 1.0, sum = 0.0;
    int64_t steps = 0;
    for (uint64_t seed = 0; seed < kSeedsPerTask; ++seed) {
      ASSERT_OK_AND_ASSIGN(EpisodeSummary s, RunEpisode(*env, seed, driver, nullptr));
      EXPECT_GE(s.tile_fraction, 0.95) << task.name << " seed " << seed << ": " << s.tiles_visited
                                       << "/" << s.tile_count << " in " << s.steps << " steps";
      EXPECT_EQ(s.overrides, 0) << task.name << " seed " << seed;
      worst = std::min(worst, s.tile_fraction);
      sum += s.tile_fraction;
      steps += s.steps;
    }
    std::printf("[ expert   ] %-16s tiles: mean %5.1f %%, worst %5.1f %%, mean steps %.0f\n",
                task.name.c_str(), 100.0 * sum / kSeedsPerTask, 100.0 * worst,
                static_cast<double>(steps) / kSeedsPerTask);
  }
}

TEST(ExpertTest, LabelDependsOnlyOnTheState) {
  ASSERT_OK_AND_ASSIGN(std::vector<TaskSpec> tasks, LoadTaskFile(DefaultTasksPath()));
  ASSERT_OK_AND_ASSIGN(auto env, CarRacingEnv::Create(tasks[0]));
  ASSERT_OK(env->Reset(3));
  const Expert a(&env->track(), env->car_params());
  const Expert b(&env->track(), env->car_params());
  for (int k = 0; k < 200; ++k) {
    const int label = a.Label(env->state());
    ASSERT_EQ(label, b.Label(env->state()));
    ASSERT_GE(label, 0);
    ASSERT_LT(label, kNumActions);
    ASSERT_OK(env->Step(label).status());
  }
}

TEST(ExpertTest, SpeedProfileSlowsForBendsAndRespectsBraking) {
  ASSERT_OK_AND_ASSIGN(std::vector<TaskSpec> tasks, LoadTaskFile(DefaultTasksPath()));
  ASSERT_OK_AND_ASSIGN(Track track, Track::Generate(tasks[0].track, 11));
  const CarParams car = tasks[0].car;
  const ExpertOptions options;
  const Expert expert(&track, car, options);
  const std::vector<double>& v = expert.speed_profile();
  const int n = track.tile_count();
  double vmin = 1e9, vmax = 0.0;
  const double a_brake = options.brake_accel_fraction * car.grip * kGravity;
  for (int i = 0; i < n; ++i) {
    vmin = std::min(vmin, v[i]);
    vmax = std::max(vmax, v[i]);
    const int next = (i + 1) % n;
    const double ds = next == 0 ? track.length_m() - track.arc_length()[i]
                                : track.arc_length()[next] - track.arc_length()[i];
    // Braking from v_i to v_{i+1} over one tile never needs more than a_brake.
    EXPECT_LE(v[i] * v[i] - v[next] * v[next], 2.0 * a_brake * ds + 1e-6) << i;
  }
  EXPECT_LT(vmin, 0.7 * vmax);
  EXPECT_LE(vmax, 0.9 * car.top_speed_mps + 1e-9);
}

}  // namespace
}  // namespace metaadapt::sim
