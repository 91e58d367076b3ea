// The experiment runner's config (client/sim/experiment.h), without a
// server: validation against the real car-racing simulator's tasks (every
// field it refuses is named), restriction and resume's merge, and the AUROC.
// The `tiny` scale end to end against a real server: experiment_run_test.cc.
#include "client/sim/experiment.h"

#include <arpa/inet.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <signal.h>
#include <spawn.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <random>
#include <set>
#include <sstream>
#include <string>
#include <vector>

#include <gmock/gmock.h>
#include <google/protobuf/util/message_differencer.h>
#include <gtest/gtest.h>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_split.h"
#include "client/lib/channel.h"
#include "metaadapt/v1/demonstration.grpc.pb.h"
#include "tests/testing/files.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::sim {
namespace {

using ::metaadapt::testing::ReadFile;
using ::metaadapt::testing::StatusIs;
using ::testing::HasSubstr;
using ::testing::Not;

std::unique_ptr<Simulator> CarRacing() {
  absl::StatusOr<std::unique_ptr<Simulator>> sim = MakeSimulator({});
  EXPECT_TRUE(sim.ok()) << sim.status();
  return sim.ok() ? *std::move(sim) : nullptr;
}

ExperimentConfig Tiny() {
  absl::StatusOr<ExperimentConfig> config = LoadExperimentConfig(METAADAPT_TINY_CONFIG);
  EXPECT_TRUE(config.ok()) << config.status();
  return config.ok() ? *config : ExperimentConfig();
}

TEST(ExperimentConfigTest, TheShippedConfigsAreValid) {
  const std::unique_ptr<Simulator> sim = CarRacing();
  ASSERT_NE(sim, nullptr);
  for (const char* name : {"tiny", "quick", "quick-variants", "quick-noise", "quick-wm", "quick-raw", "paper"}) {
    SCOPED_TRACE(name);
    ASSERT_OK_AND_ASSIGN(ExperimentConfig config,
                         LoadExperimentConfig(absl::StrCat(METAADAPT_EXPERIMENTS_DIR, "/", name, ".textproto")));
    EXPECT_OK(ValidateExperimentConfig(config, *sim));
    EXPECT_EQ(config.name(), name);  // results/<name> by default
  }
}

TEST(ExperimentConfigTest, RefusesBadFieldsNamingThem) {
  const std::unique_ptr<Simulator> sim = CarRacing();
  ASSERT_NE(sim, nullptr);
  struct Case {
    std::function<void(ExperimentConfig&)> edit;
    std::string message;
  };
  const std::vector<Case> cases = {
      {[](ExperimentConfig& c) { c.set_name("a b"); }, "name:"},
      {[](ExperimentConfig& c) { c.set_simulator("pong"); }, "simulator:"},
      {[](ExperimentConfig& c) { c.set_train_tasks(0, "night"); }, "train_tasks[0]: 'night' is a SPLIT_TEST task"},
      {[](ExperimentConfig& c) { c.add_test_tasks("atlantis"); }, "test_tasks[1]: no task 'atlantis'"},
      {[](ExperimentConfig& c) { c.add_seeds(1); }, "seeds[2]: repeated"},
      {[](ExperimentConfig& c) { c.set_expert_episodes_per_task(0); }, "expert_episodes_per_task:"},
      {[](ExperimentConfig& c) { c.set_trials(0); }, "trials:"},
      {[](ExperimentConfig& c) { c.set_adapt_iterations(0); }, "adapt_iterations:"},
      {[](ExperimentConfig& c) { c.add_evaluate_after(3); }, "evaluate_after[2]: must be in [1, trials = 2]"},
      {[](ExperimentConfig& c) { c.set_evaluate_after(1, 1); }, "evaluate_after[1]: must be increasing"},
      {[](ExperimentConfig& c) { c.clear_arms(); }, "arms: empty"},
      {[](ExperimentConfig& c) { c.mutable_arms(1)->set_name("dagger"); }, "arms[1].name: 'dagger' repeated"},
      {[](ExperimentConfig& c) { c.mutable_arms(0)->set_name("Upper"); }, "arms[0].name:"},
      {[](ExperimentConfig& c) { c.mutable_arms(2)->clear_method(); }, "arms[2].method: unset"},
      {[](ExperimentConfig& c) { c.mutable_arms(2)->mutable_parameters()->set_iterations(5); },
       "arms[2].parameters.iterations: must be 0"},
  };
  for (const Case& c : cases) {
    ExperimentConfig config = Tiny();
    ASSERT_OK(ValidateExperimentConfig(config, *sim));
    c.edit(config);
    EXPECT_THAT(ValidateExperimentConfig(config, *sim),
                StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr(c.message)));
  }
  EXPECT_THAT(ParseExperimentConfig("name: \"x\"\ntrials: \"two\"\n").status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("line 2")));
  EXPECT_THAT(LoadExperimentConfig("/nonexistent/config.textproto").status(),
              StatusIs(absl::StatusCode::kNotFound, HasSubstr("/nonexistent/config.textproto")));
}

TEST(AurocTest, EqualsThePairwiseCountWithTies) {
  std::mt19937_64 rng(3);
  std::uniform_int_distribution<int> value(0, 9);  // few values: many ties
  for (int round = 0; round < 20; ++round) {
    std::vector<double> high(1 + round * 3), low(2 + round * 2);
    for (double& x : high) x = value(rng) + 1;
    for (double& y : low) y = value(rng);
    double wins = 0.0;
    for (double x : high) {
      for (double y : low) wins += x > y ? 1.0 : x == y ? 0.5 : 0.0;
    }
    EXPECT_NEAR(Auroc(high, low), wins / (high.size() * low.size()), 1e-12);
  }
  EXPECT_EQ(Auroc({2, 3}, {0, 1}), 1.0);
  EXPECT_EQ(Auroc({0, 1}, {2, 3}), 0.0);
  EXPECT_EQ(Auroc({1, 1}, {1}), 0.5);
}

TEST(ExperimentConfigTest, RestrictKeepsTheNamedSeedsAndTestTasks) {
  ExperimentConfig config = Tiny();
  config.add_seeds(7);
  ASSERT_OK(RestrictExperiment("7,1", "night", &config));
  EXPECT_THAT(config.seeds(), ::testing::ElementsAre(7, 1));
  EXPECT_THAT(config.test_tasks(), ::testing::ElementsAre("night"));
  EXPECT_THAT(RestrictExperiment("3", "", &config),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("--only_seeds: '3' is not one of")));
  EXPECT_THAT(RestrictExperiment("", "snow", &config),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("--only_test_tasks: 'snow'")));
  // A config over every test task may be narrowed to any of them.
  config.clear_test_tasks();
  ASSERT_OK(RestrictExperiment("", "snow", &config));
  EXPECT_THAT(config.test_tasks(), ::testing::ElementsAre("snow"));
  ASSERT_OK(RestrictExperiment("", "", &config));  // empty: unchanged
  EXPECT_THAT(config.seeds(), ::testing::ElementsAre(7, 1));
}

TEST(ExperimentConfigTest, ResumeGrowsSeedsTestTasksAndArmsAndRefusesOtherChanges) {
  const ExperimentConfig previous = Tiny();
  ExperimentConfig more = previous;
  more.clear_seeds();
  more.add_seeds(2);
  more.add_seeds(9);
  more.add_test_tasks("snow");
  ExperimentArm* arm = more.add_arms();
  arm->set_name("weighted-normalized");
  arm->set_method(v1::ADAPT_METHOD_WEIGHTED);
  arm->mutable_parameters()->set_normalize_sample_gradients(true);
  more.set_description("grown");
  ASSERT_OK_AND_ASSIGN(const ExperimentConfig merged, MergeForResume(previous, more));
  EXPECT_THAT(merged.seeds(), ::testing::ElementsAre(1, 2, 9));  // the run's order, then the new ones
  EXPECT_THAT(merged.test_tasks(), ::testing::ElementsAre("night", "snow"));
  ASSERT_EQ(merged.arms_size(), previous.arms_size() + 1);
  EXPECT_EQ(merged.arms(merged.arms_size() - 1).name(), "weighted-normalized");
  EXPECT_EQ(merged.description(), "grown");

  ExperimentConfig other = previous;
  other.set_trials(previous.trials() + 1);
  EXPECT_THAT(MergeForResume(previous, other).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("trials")));
  other = previous;
  other.mutable_arms(0)->mutable_parameters()->set_beta(0.5f);
  EXPECT_THAT(MergeForResume(previous, other).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("arm 'dagger' is defined otherwise")));
}

}  // namespace
}  // namespace metaadapt::sim
