#include "client/sim/env.h"

#include <cmath>
#include <memory>

#include <opencv2/core.hpp>
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "client/sim/expert.h"
#include "client/sim/tasks.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::sim {
namespace {

using ::metaadapt::testing::StatusIs;
using ::testing::HasSubstr;

TaskSpec Task(const std::string& name) {
  absl::StatusOr<std::vector<TaskSpec>> tasks = LoadTaskFile(DefaultTasksPath());
  absl::StatusOr<TaskSpec> task = tasks.ok() ? FindTask(*tasks, name) : tasks.status();
  // A helper that returns a value cannot ASSERT: fail the test, do not
  // dereference.
  if (!task.ok()) {
    ADD_FAILURE() << task.status();
    return TaskSpec();
  }
  return *task;
}

bool SameBytes(const cv::Mat& a, const cv::Mat& b) {
  return a.size() == b.size() && a.type() == b.type() && cv::norm(a, b, cv::NORM_INF) == 0.0;
}

// Steps the expert for `steps` steps, returning copies of every frame and
// observation.
void Drive(CarRacingEnv& env, int steps, std::vector<cv::Mat>* frames, std::vector<cv::Mat>* obs) {
  const Expert expert(&env.track(), env.car_params());
  for (int k = 0; k < steps && !env.done(); ++k) {
    frames->push_back(env.frame().clone());
    obs->push_back(env.observation().rgb.clone());
    ASSERT_OK(env.Step(expert.Label(env.state())).status());
  }
}

TEST(EnvTest, SameSeedGivesTheSameFramesBitForBit) {
  // A test task, so that the observation noise stream is covered too.
  for (const char* name : {"classic", "night"}) {
    ASSERT_OK_AND_ASSIGN(auto a, CarRacingEnv::Create(Task(name)));
    ASSERT_OK_AND_ASSIGN(auto b, CarRacingEnv::Create(Task(name)));
    ASSERT_OK(a->Reset(5));
    // b first runs another episode: nothing may carry over.
    ASSERT_OK(b->Reset(6));
    std::vector<cv::Mat> ignore_f, ignore_o;
    Drive(*b, 50, &ignore_f, &ignore_o);
    ASSERT_OK(b->Reset(5));
    std::vector<cv::Mat> fa, oa, fb, ob;
    Drive(*a, 300, &fa, &oa);
    Drive(*b, 300, &fb, &ob);
    ASSERT_EQ(fa.size(), fb.size());
    for (size_t k = 0; k < fa.size(); ++k) {
      ASSERT_TRUE(SameBytes(fa[k], fb[k])) << name << " frame " << k;
      ASSERT_TRUE(SameBytes(oa[k], ob[k])) << name << " observation " << k;
    }
    EXPECT_EQ(a->state().x_m, b->state().x_m);
    EXPECT_EQ(a->episode_reward(), b->episode_reward());
    // A different seed is a different track.
    ASSERT_OK(b->Reset(7));
    EXPECT_FALSE(SameBytes(b->frame(), fa[0]) && b->track().tile_count() == a->track().tile_count());
  }
}

TEST(EnvTest, TestTasksAddNoiseToObservationsOnly) {
  TaskSpec noisy = Task("night");
  TaskSpec clean = noisy;
  clean.observation_noise_sigma = 0.0;
  ASSERT_OK_AND_ASSIGN(auto a, CarRacingEnv::Create(noisy));
  ASSERT_OK_AND_ASSIGN(auto b, CarRacingEnv::Create(clean));
  ASSERT_OK(a->Reset(3));
  ASSERT_OK(b->Reset(3));
  EXPECT_TRUE(SameBytes(a->frame(), b->frame()));
  cv::Mat da, db;
  a->observation().rgb.convertTo(da, CV_64FC3);
  b->observation().rgb.convertTo(db, CV_64FC3);
  cv::Scalar mean, stddev;
  cv::Mat diff = da - db;
  diff = diff.reshape(1);
  cv::meanStdDev(diff, mean, stddev);
  // Dark night pixels clip at 0, which lowers the measured spread a little.
  EXPECT_GT(stddev[0], 0.6 * noisy.observation_noise_sigma * 255.0);
  EXPECT_LT(stddev[0], 1.1 * noisy.observation_noise_sigma * 255.0);
}

TEST(EnvTest, RewardIsTilesMinusTimeAndEpisodeEndsAtTheTimeLimit) {
  ASSERT_OK_AND_ASSIGN(auto env, CarRacingEnv::Create(Task("classic")));
  ASSERT_OK(env->Reset(1));
  EXPECT_EQ(env->state().step, 0);
  EXPECT_EQ(env->state().tiles_visited, 0);
  double total = 0.0;
  int steps = 0;
  // Creep forward then stop: a few tiles, then the clock runs out.
  while (!env->done()) {
    ASSERT_OK_AND_ASSIGN(StepResult r, env->Step(steps < 30 ? kGas : kBrake));
    total += r.reward;
    ++steps;
    if (r.done) {
      EXPECT_EQ(r.termination, Termination::kTimeLimit);
    }
  }
  EXPECT_EQ(steps, 1000);
  EXPECT_EQ(env->termination(), Termination::kTimeLimit);
  const TrueState& s = env->state();
  EXPECT_GT(s.tiles_visited, 0);
  EXPECT_NEAR(total, 1000.0 * s.tiles_visited / s.tile_count - 0.1 * steps, 1e-6);
  EXPECT_NEAR(env->episode_reward(), total, 1e-9);
  EXPECT_THAT(env->Step(kGas), StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("over")));
}

TEST(EnvTest, LeavingThePlayfieldEndsTheEpisodeWithAPenalty) {
  ASSERT_OK_AND_ASSIGN(auto env, CarRacingEnv::Create(Task("classic")));
  ASSERT_OK(env->Reset(2));
  CarState car;
  car.x_m = env->track().playfield_half_m() - 1.0;
  car.vx_mps = 20.0;  // heading +x: straight out
  ASSERT_OK(env->ResetWithCarState(2, car));
  EXPECT_TRUE(env->state().on_grass);
  StepResult last;
  int steps = 0;
  while (!env->done()) {
    ASSERT_OK_AND_ASSIGN(last, env->Step(kGas));
    ++steps;
  }
  EXPECT_LT(steps, 10);
  EXPECT_EQ(last.termination, Termination::kOffPlayfield);
  EXPECT_NEAR(last.reward, -100.1, 1e-9);
}

TEST(EnvTest, StateDescribesTheCarOnTheTrack) {
  ASSERT_OK_AND_ASSIGN(auto env, CarRacingEnv::Create(Task("classic")));
  ASSERT_OK(env->Reset(4));
  const TrueState& s = env->state();
  EXPECT_NEAR(s.lateral_offset_m, 0.0, 0.05);
  EXPECT_NEAR(s.heading_error_rad, 0.0, 0.05);
  EXPECT_EQ(s.segment, 0);
  EXPECT_FALSE(s.on_grass);
  EXPECT_EQ(s.tile_count, env->track().tile_count());
  // Moved 5 m to the left of the centreline, still on the road; 9 m: grass.
  CarState car;
  const double h = env->track().HeadingAt(1.0);
  const Vec2 p = env->track().PointAt(1.0);
  car.heading_rad = h;
  car.x_m = p.x() - 5.0 * std::sin(h);
  car.y_m = p.y() + 5.0 * std::cos(h);
  ASSERT_OK(env->ResetWithCarState(4, car));
  EXPECT_NEAR(env->state().lateral_offset_m, 5.0, 0.1);
  car.x_m = p.x() - 9.0 * std::sin(h);
  car.y_m = p.y() + 9.0 * std::cos(h);
  ASSERT_OK(env->ResetWithCarState(4, car));
  EXPECT_EQ(env->state().wheels_on_grass, 4);
}

TEST(EnvTest, RejectsInvalidActionsAndSteppingBeforeReset) {
  ASSERT_OK_AND_ASSIGN(auto env, CarRacingEnv::Create(Task("classic")));
  EXPECT_THAT(env->Step(kGas), StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("Reset")));
  ASSERT_OK(env->Reset(0));
  EXPECT_THAT(env->Step(5), StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("action 5")));
  EXPECT_THAT(env->Step(-1), StatusIs(absl::StatusCode::kInvalidArgument, ::testing::_));
}

}  // namespace
}  // namespace metaadapt::sim
