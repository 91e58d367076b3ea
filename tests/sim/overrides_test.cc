#include "client/sim/overrides.h"

#include <set>
#include <string>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "client/sim/drivers.h"
#include "client/sim/env.h"
#include "client/sim/expert.h"
#include "client/sim/rollout.h"
#include "client/sim/tasks.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::sim {
namespace {

using ::metaadapt::testing::StatusIs;
using ::testing::HasSubstr;

std::unique_ptr<CarRacingEnv> Env(const std::string& name) {
  absl::StatusOr<std::vector<TaskSpec>> tasks = LoadTaskFile(DefaultTasksPath());
  EXPECT_TRUE(tasks.ok()) << tasks.status();
  absl::StatusOr<TaskSpec> task = FindTask(*tasks, name);
  EXPECT_TRUE(task.ok()) << task.status();
  absl::StatusOr<std::unique_ptr<CarRacingEnv>> env = CarRacingEnv::Create(*task);
  EXPECT_TRUE(env.ok()) << env.status();
  return *std::move(env);
}

// The structural contract of an episode's record (overrides.h protocol).
void CheckRecord(const CollectingSink& sink, const CarRacingEnv& env, const SupervisorOptions& opt) {
  const std::vector<CollectingSink::Step>& steps = sink.steps();
  const std::vector<OverrideEvent>& events = sink.overrides();
  const std::set<std::string> start_reasons = {"heading_error", "off_centreline", "on_grass",
                                               "stalled"};
  ASSERT_EQ(events.size() % 2, 0u) << "every START has its END";
  std::vector<bool> in_control(steps.size(), false);
  for (size_t e = 0; e < events.size(); e += 2) {
    const OverrideEvent& start = events[e];
    const OverrideEvent& end = events[e + 1];
    ASSERT_EQ(start.kind, OverrideEvent::Kind::kStart);
    ASSERT_EQ(end.kind, OverrideEvent::Kind::kEnd);
    EXPECT_LT(start.step_index, end.step_index);
    if (e > 0) {
      EXPECT_LE(events[e - 1].step_index, start.step_index);
    }
    EXPECT_TRUE(start_reasons.count(start.reason)) << start.reason;
    for (int64_t k = start.step_index; k < end.step_index; ++k) in_control[k] = true;
    if (end.reason == "recovered") {
      // Handed back only in a safe state: the expert's takeover recovered.
      const TrueState& s = steps[end.step_index].state;
      EXPECT_LE(std::abs(s.lateral_offset_m), opt.safe_lateral_fraction * env.track().half_width_m());
      EXPECT_LE(std::abs(s.heading_error_rad), opt.safe_heading_error_rad);
      EXPECT_EQ(s.wheels_on_grass, 0);
    } else {
      EXPECT_EQ(end.reason, "episode_end");
      EXPECT_EQ(end.step_index, static_cast<int64_t>(steps.size()));
    }
  }
  for (size_t k = 0; k < steps.size(); ++k) {
    ASSERT_EQ(steps[k].index, static_cast<int64_t>(k));
    EXPECT_EQ(steps[k].expert_in_control, in_control[k]) << "step " << k;
    EXPECT_EQ(steps[k].applied_action,
              steps[k].expert_in_control ? steps[k].expert_action : steps[k].agent_action);
    EXPECT_GE(steps[k].expert_action, 0);
    EXPECT_LT(steps[k].expert_action, kNumActions);
  }
}

TEST(OverridesTest, AlwaysLeftDriverIsOverriddenAndTheExpertRecovers) {
  auto env = Env("classic");
  ConstantDriver driver(kLeft);
  CollectingSink sink;
  const RolloutOptions options;
  ASSERT_OK_AND_ASSIGN(EpisodeSummary s, RunEpisode(*env, 0, driver, &sink, options));
  CheckRecord(sink, *env, options.supervisor);
  // It never presses gas: first it stalls; handed back at speed it turns
  // off the road, again and again.
  ASSERT_GE(sink.overrides().size(), 4u);
  EXPECT_EQ(sink.overrides()[0].reason, "stalled");
  EXPECT_NE(sink.overrides()[2].reason, "stalled");
  EXPECT_EQ(s.overrides, static_cast<int>(sink.overrides().size() / 2));
  // With the expert's help the car still makes progress round the lap.
  EXPECT_GT(s.tile_fraction, 0.2);
  EXPECT_GT(s.expert_steps, 0);
  EXPECT_LT(s.agreement(), 0.5);
}

TEST(OverridesTest, ScriptedBadDriverLeavesTheRoadAndIsBroughtBack) {
  auto env = Env("classic");
  ScriptedBadDriver driver;
  CollectingSink sink;
  const RolloutOptions options;
  int overrides = 0;
  for (uint64_t seed = 0; seed < 3; ++seed) {
    ASSERT_OK_AND_ASSIGN(EpisodeSummary s, RunEpisode(*env, seed, driver, &sink, options));
    CheckRecord(sink, *env, options.supervisor);
    overrides += s.overrides;
    for (const OverrideEvent& e : sink.overrides()) {
      if (e.kind == OverrideEvent::Kind::kStart) {
        EXPECT_NE(e.reason, "stalled");
      }
    }
    EXPECT_GT(s.tile_fraction, 0.5) << "seed " << seed;
  }
  EXPECT_GE(overrides, 3);
}

TEST(OverridesTest, ExpertDriverIsNeverOverriddenAndAgreesWithItsLabels) {
  auto env = Env("snow");
  ExpertDriver driver;
  CollectingSink sink;
  ASSERT_OK_AND_ASSIGN(EpisodeSummary s, RunEpisode(*env, 1, driver, &sink));
  EXPECT_EQ(s.overrides, 0);
  EXPECT_TRUE(sink.overrides().empty());
  EXPECT_EQ(s.agreements, s.steps);
  EXPECT_EQ(s.agent_steps, s.steps);
}

TEST(OverridesTest, WithoutSupervisionTheAgentDrivesAlone) {
  auto env = Env("classic");
  ConstantDriver driver(kGas);
  CollectingSink sink;
  RolloutOptions options;
  options.supervise = false;
  ASSERT_OK_AND_ASSIGN(EpisodeSummary s, RunEpisode(*env, 0, driver, &sink, options));
  EXPECT_EQ(s.overrides, 0);
  EXPECT_TRUE(sink.overrides().empty());
  for (const CollectingSink::Step& step : sink.steps()) ASSERT_EQ(step.applied_action, kGas);
}

TEST(OverridesTest, LabelsAreTheExpertsOnEveryStepAndObservationsMatchTheEnv) {
  auto env = Env("night");
  RandomDriver driver(9);
  CollectingSink sink(/*keep_observations=*/true);
  ASSERT_OK_AND_ASSIGN(EpisodeSummary s, RunEpisode(*env, 2, driver, &sink));
  const Expert expert(&env->track(), env->car_params());
  ASSERT_EQ(sink.steps().size(), static_cast<size_t>(s.steps));
  for (const CollectingSink::Step& step : sink.steps()) {
    ASSERT_EQ(step.expert_action, expert.Label(step.state)) << step.index;
    ASSERT_EQ(step.observation.rows, 64);
  }
  // Step k's observation is o_k: replaying the applied actions on a fresh
  // episode reproduces them.
  ASSERT_OK(env->Reset(2));
  for (const CollectingSink::Step& step : sink.steps()) {
    ASSERT_EQ(cv::norm(step.observation, env->observation().rgb, cv::NORM_INF), 0.0) << step.index;
    ASSERT_OK(env->Step(step.applied_action).status());
  }
}

class FailingSink : public EpisodeSink {
 public:
  absl::Status OnStep(const StepRecord& step) override {
    if (step.index == 10) return absl::UnavailableError("server went away");
    return absl::OkStatus();
  }
};

class BadDriver : public Driver {
 public:
  int Act(const Observation64&, const TrueState&) override { return 7; }
};

TEST(OverridesTest, SinkErrorsAndInvalidActionsEndTheRollout) {
  auto env = Env("classic");
  ExpertDriver expert;
  FailingSink failing;
  EXPECT_THAT(RunEpisode(*env, 0, expert, &failing),
              StatusIs(absl::StatusCode::kUnavailable, HasSubstr("went away")));
  BadDriver bad;
  EXPECT_THAT(RunEpisode(*env, 0, bad, nullptr),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("action 7")));
}

TEST(SupervisorTest, HysteresisAndSafeStepsDecideTheHandBack) {
  SupervisorOptions opt;
  opt.safe_steps = 3;
  Supervisor sup(opt, 6.0);
  TrueState safe;
  safe.speed_mps = 10.0;
  TrueState wide = safe;
  wide.lateral_offset_m = 5.8;  // > 0.9 * 6
  TrueState between = safe;
  between.lateral_offset_m = 4.0;  // neither vulnerable nor safe

  EXPECT_FALSE(sup.Update(0, between).expert_in_control);
  Supervisor::Decision d = sup.Update(1, wide);
  ASSERT_TRUE(d.event.has_value());
  EXPECT_EQ(d.event->kind, OverrideEvent::Kind::kStart);
  EXPECT_EQ(d.event->step_index, 1);
  EXPECT_EQ(d.event->reason, "off_centreline");
  EXPECT_TRUE(sup.Update(2, between).expert_in_control);  // not yet safe
  EXPECT_TRUE(sup.Update(3, safe).expert_in_control);
  EXPECT_TRUE(sup.Update(4, safe).expert_in_control);
  EXPECT_TRUE(sup.Update(5, between).expert_in_control);   // resets the count
  EXPECT_TRUE(sup.Update(6, safe).expert_in_control);
  EXPECT_TRUE(sup.Update(7, safe).expert_in_control);
  EXPECT_TRUE(sup.Update(8, safe).expert_in_control);
  d = sup.Update(9, safe);
  EXPECT_FALSE(d.expert_in_control);
  ASSERT_TRUE(d.event.has_value());
  EXPECT_EQ(d.event->kind, OverrideEvent::Kind::kEnd);
  EXPECT_EQ(d.event->step_index, 9);
  EXPECT_EQ(sup.override_count(), 1);

  TrueState turned = safe;
  turned.heading_error_rad = 1.0;
  EXPECT_EQ(sup.Update(10, turned).event->reason, "heading_error");
  std::optional<OverrideEvent> end = sup.Finish(11);
  ASSERT_TRUE(end.has_value());
  EXPECT_EQ(end->step_index, 11);
  EXPECT_EQ(end->reason, "episode_end");
  EXPECT_EQ(sup.override_count(), 2);
}

TEST(SupervisorTest, GrassAndStallNeedConsecutiveSteps) {
  SupervisorOptions opt;
  opt.grass_steps = 3;
  opt.stall_steps = 4;
  Supervisor sup(opt, 6.0);
  TrueState grass;
  grass.speed_mps = 10.0;
  grass.wheels_on_grass = 2;
  TrueState road = grass;
  road.wheels_on_grass = 0;
  EXPECT_FALSE(sup.Update(0, grass).expert_in_control);
  EXPECT_FALSE(sup.Update(1, grass).expert_in_control);
  EXPECT_FALSE(sup.Update(2, road).expert_in_control);  // the run restarts
  EXPECT_FALSE(sup.Update(3, grass).expert_in_control);
  EXPECT_FALSE(sup.Update(4, grass).expert_in_control);
  EXPECT_EQ(sup.Update(5, grass).event->reason, "on_grass");

  Supervisor stall_sup(opt, 6.0);
  TrueState stopped;
  for (int k = 0; k < 3; ++k) EXPECT_FALSE(stall_sup.Update(k, stopped).expert_in_control);
  EXPECT_EQ(stall_sup.Update(3, stopped).event->reason, "stalled");
}

}  // namespace
}  // namespace metaadapt::sim
