// The experiment runner (client/sim/experiment.h).
//
// Config validation against the real car-racing simulator's tasks: every
// field it refuses is named. Then the `tiny` scale end to end: the real
// metaadapt-sim binary's `experiment` subcommand against a real server on
// loopback with a temporary SQLite file; every artifact is checked to be
// produced and well-formed (this does not judge the science).
#include "client/sim/experiment.h"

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
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::sim {
namespace {

using ::metaadapt::testing::StatusIs;
using ::testing::HasSubstr;
using ::testing::Not;

std::string ReadFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream s;
  s << in.rdbuf();
  return s.str();
}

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

// A CSV file as rows of fields (header first); quoted fields are not used
// by the columns checked here.
std::vector<std::vector<std::string>> ReadCsv(const std::string& path) {
  std::vector<std::vector<std::string>> rows;
  std::istringstream in(ReadFile(path));
  std::string line;
  while (std::getline(in, line)) rows.push_back(absl::StrSplit(line, ','));
  return rows;
}

std::map<std::string, int> Columns(const std::vector<std::string>& header) {
  std::map<std::string, int> c;
  for (size_t i = 0; i < header.size(); ++i) c[header[i]] = static_cast<int>(i);
  return c;
}

TEST(ExperimentTest, TinyRunProducesEveryArtifactWellFormed) {
  const std::string dir = testing::MakeTempDir("metaadapt-experiment");
  testing::ServerProcess server(METAADAPT_SERVER_BINARY, dir + "/db.sqlite",
                                std::vector<std::string>{"--job_threads=1"});
  ASSERT_OK(server.Start());
  const std::string out = dir + "/results";
  // The shipped tiny config plus an arm that diverges at once: the runner
  // reports it and goes on with the others.
  const std::string config_path = dir + "/tiny.textproto";
  std::ofstream(config_path) << ReadFile(METAADAPT_TINY_CONFIG)
                             << "arms { name: \"diverging\" method: ADAPT_METHOD_WEIGHTED "
                                "parameters { gamma: 3e38 beta: 3e38 } }\n";
  const std::string command = absl::StrCat(METAADAPT_SIM_BINARY, " experiment --server=", server.address(),
                                           " --config=", config_path, " --results=", out, " 2>&1");
  FILE* pipe = ::popen(command.c_str(), "r");
  ASSERT_NE(pipe, nullptr);
  std::string printed;
  char buffer[4096];
  while (size_t n = std::fread(buffer, 1, sizeof(buffer), pipe)) printed.append(buffer, n);
  const int rc = ::pclose(pipe);
  ASSERT_EQ(rc, 0) << printed << "\nserver log:\n" << server.ReadLog();
  EXPECT_THAT(printed, HasSubstr("done in"));

  ASSERT_OK_AND_ASSIGN(const ExperimentConfig config, LoadExperimentConfig(config_path));
  const std::vector<std::string> arms = {"dagger", "finetune", "weighted-paper"};

  // results.csv: every evaluation cell, per seed, arm and trial count, an
  // accuracy in [0, 1]; every value finite.
  const auto results = ReadCsv(out + "/results.csv");
  ASSERT_GT(results.size(), 1u);
  EXPECT_EQ(absl::StrJoin(results[0], ","), "table,seed,task,arm,trials,metric,value");
  std::set<std::string> cells;
  int shares = 0;
  for (size_t i = 1; i < results.size(); ++i) {
    ASSERT_EQ(results[i].size(), 7u) << absl::StrJoin(results[i], ",");
    const double v = std::stod(results[i][6]);
    EXPECT_TRUE(std::isfinite(v)) << absl::StrJoin(results[i], ",");
    if (results[i][5] == "dominant_action_share") {
      EXPECT_GE(v, 0.2 - 1e-9);  // of 5 actions, the most frequent has at least a fifth
      EXPECT_LE(v, 1.0);
      ++shares;
    }
    if (results[i][0] == "evaluation" && results[i][5] == "accuracy") {
      EXPECT_GE(v, 0.0);
      EXPECT_LE(v, 1.0);
      cells.insert(absl::StrCat(results[i][1], "/", results[i][2], "/", results[i][3], "/", results[i][4]));
    }
  }
  EXPECT_GT(shares, 0);
  for (uint64_t seed : config.seeds()) {
    for (const std::string& arm : arms) {
      for (int trials : {0, 1, 2}) {
        EXPECT_EQ(cells.count(absl::StrCat(seed, "/night/", arm, "/", trials)), 1u)
            << "seed " << seed << " " << arm << " after " << trials;
      }
    }
  }

  // episodes.csv: each phase's episodes, as many as the config asks for.
  const auto episodes = ReadCsv(out + "/episodes.csv");
  ASSERT_FALSE(episodes.empty());
  const auto ec = Columns(episodes[0]);
  std::map<std::string, int> per_phase;
  for (size_t i = 1; i < episodes.size(); ++i) {
    ++per_phase[episodes[i][ec.at("phase")]];
    EXPECT_GT(std::stoi(episodes[i][ec.at("steps")]), 0);
    EXPECT_LE(std::stoi(episodes[i][ec.at("steps")]), config.max_steps());
  }
  const int seeds = config.seeds_size();
  EXPECT_EQ(per_phase["expert"], seeds * 2 * config.expert_episodes_per_task());
  EXPECT_EQ(per_phase["dagger"], seeds * 2 * config.dagger_rounds());
  EXPECT_EQ(per_phase["test_frames"], seeds * config.test_frame_episodes());
  EXPECT_EQ(per_phase["self_trial"], seeds * 2);       // claim 2: each train task once
  EXPECT_EQ(per_phase["self_evaluation"], seeds * 2 * config.evaluation_episodes());
  // (The diverging arm drives its first trial, then its Adapt fails.)
  EXPECT_EQ(per_phase["trial"], seeds * (3 * config.trials() + 1));
  // theta* and each arm after 1 and 2 trials, on every evaluation seed.
  EXPECT_EQ(per_phase["evaluation"], seeds * (1 + 3 * 2) * config.evaluation_episodes());

  // weights.csv: the weighted arm's P after each trial, first seed only; P
  // sums to 1 over the training samples, each of which has a position.
  const auto weights = ReadCsv(out + "/weights.csv");
  const auto positions = ReadCsv(out + "/positions.csv");
  ASSERT_GT(weights.size(), 1u);
  ASSERT_GT(positions.size(), 1u);
  std::set<std::string> where;
  for (size_t i = 1; i < positions.size(); ++i) where.insert(positions[i][2] + "/" + positions[i][3]);
  const auto wc = Columns(weights[0]);
  std::map<std::string, double> mass;
  std::map<std::string, int> rows;
  for (size_t i = 1; i < weights.size(); ++i) {
    EXPECT_EQ(weights[i][wc.at("seed")], "1");
    EXPECT_EQ(weights[i][wc.at("arm")], "weighted-paper");
    mass[weights[i][wc.at("trial")]] += std::stod(weights[i][wc.at("P")]);
    ++rows[weights[i][wc.at("trial")]];
    EXPECT_EQ(where.count(weights[i][wc.at("episode_id")] + "/" + weights[i][wc.at("step")]), 1u)
        << "no position for " << weights[i][wc.at("episode_id")] << " step " << weights[i][wc.at("step")];
  }
  ASSERT_EQ(mass.size(), 2u);
  for (const auto& [trial, m] : mass) EXPECT_NEAR(m, 1.0, 1e-3) << "trial " << trial;
  EXPECT_EQ(rows["1"], rows["2"]);  // D_train is the same for both trials

  // Claim 1: one demonstration per seed recorded with corrupted labels, and
  // the weighted arm's P on them measured after every trial.
  int corrupted = 0;
  for (size_t i = 1; i < episodes.size(); ++i) corrupted += episodes[i][ec.at("labels")] == "corrupted";
  EXPECT_EQ(corrupted, seeds);
  int noise_rows = 0;
  for (size_t i = 1; i < results.size(); ++i) {
    if (results[i][0] != "label_noise") continue;
    ++noise_rows;
    EXPECT_EQ(results[i][3], "weighted-paper");
    if (results[i][5] == "auroc_clean_above_corrupted" || results[i][5] == "sample_share_corrupted") {
      EXPECT_GE(std::stod(results[i][6]), 0.0);
      EXPECT_LE(std::stod(results[i][6]), 1.0);
    }
  }
  EXPECT_EQ(noise_rows, seeds * config.trials() * 5);

  // The Adapt loss curves and the overrides' steps.
  EXPECT_GT(ReadCsv(out + "/adapt_progress.csv").size(), 1u);
  EXPECT_FALSE(ReadCsv(out + "/overrides.csv").empty());

  // results.md: Table I with every arm and no empty cell; the verdicts.
  const std::string md = ReadFile(out + "/results.md");
  EXPECT_THAT(md, HasSubstr("## Table I: accuracy after n trials"));
  for (const std::string& arm : arms) EXPECT_THAT(md, HasSubstr("| " + arm + " |"));
  const std::string table = md.substr(md.find("## Table I"), md.find("## Overrides") - md.find("## Table I"));
  for (absl::string_view line : absl::StrSplit(table, '\n')) {
    if (absl::StrContains(line, "| diverging |")) {
      EXPECT_THAT(std::string(line), HasSubstr("n/a"));  // after its failure
    } else {
      EXPECT_THAT(std::string(line), Not(HasSubstr("n/a")));
    }
  }
  EXPECT_THAT(table, HasSubstr("21.5 ± 5.1"));  // the paper's numbers beside ours
  EXPECT_THAT(md, HasSubstr("The paper's ordering (weighted-paper > fine-tune > DAgger) holds in"));
  EXPECT_THAT(md, HasSubstr("| total |"));
  EXPECT_THAT(md, HasSubstr("and on 1 episode(s) of frames of each test task"));
  EXPECT_THAT(md, HasSubstr("train tasks.\n"));  // "Improved on k of 2 train tasks."
  EXPECT_THAT(md, HasSubstr("Improved on "));
  EXPECT_THAT(md, HasSubstr("## Arms that failed"));
  EXPECT_THAT(md, HasSubstr("seed 1, night, diverging: INVALID_ARGUMENT"));
  EXPECT_THAT(printed, HasSubstr("arm failed, the run goes on without it"));
  EXPECT_THAT(md, HasSubstr("| night | weighted-paper | 0."));  // the label-noise row

  // The config as run parses back to what was given.
  ASSERT_OK_AND_ASSIGN(ExperimentConfig as_run, ParseExperimentConfig(ReadFile(out + "/config.textproto")));
  EXPECT_TRUE(google::protobuf::util::MessageDifferencer::Equals(as_run, config));

  // The plots: PNGs, referenced from results.md.
  for (const std::string png : {"accuracy_vs_trials.png", "cumulative_overrides.png", "loss_curves.png",
                                "p_on_track_night_weighted-paper.png", "p_across_trials_night_weighted-paper.png",
                                "p_mass_per_task.png"}) {
    const std::string bytes = ReadFile(out + "/" + png);
    ASSERT_GT(bytes.size(), 1000u) << png << "\n" << ReadFile(out + "/plots.log");
    EXPECT_EQ(bytes.substr(1, 3), "PNG") << png;
    EXPECT_THAT(md, HasSubstr("](" + png + ")"));
  }

  // The same config again on the same server: with a run id its data stays
  // apart (without one, the agent-driven episodes would clash with the
  // first run's).
  const std::string again = dir + "/again";
  FILE* second = ::popen(absl::StrCat(METAADAPT_SIM_BINARY, " experiment --server=", server.address(),
                                      " --config=", METAADAPT_TINY_CONFIG, " --run_id=again --results=", again,
                                      " 2>&1").c_str(), "r");
  ASSERT_NE(second, nullptr);
  printed.clear();
  while (size_t n = std::fread(buffer, 1, sizeof(buffer), second)) printed.append(buffer, n);
  ASSERT_EQ(::pclose(second), 0) << printed;
  EXPECT_THAT(ReadFile(again + "/results.md"), HasSubstr("Run `tiny-again` (server tasks `tiny-again.s<seed>"));
  std::filesystem::remove_all(dir);
}

}  // namespace
}  // namespace metaadapt::sim
