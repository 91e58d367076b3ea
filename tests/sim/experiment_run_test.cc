// The experiment runner at the `tiny` scale end to end: the real
// metaadapt-sim binary's `experiment` subcommand against a real server on
// loopback with a temporary SQLite file; every artifact is checked to be
// produced and well-formed (this does not judge the science), and a resume
// grows a run without redoing what it has.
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
  EXPECT_TRUE(absl::StartsWith(ReadFile(again + "/config.textproto"), "# run_id: again\n"));

  // --resume. The first run, as if stopped during weighted-paper's second
  // trial on seed 2 (its last evaluation removed from results.csv), grown by
  // an arm: the finished arms and seeds' setups are reused, weighted-paper
  // on seed 2 runs again from trial 1 on a cleared server task, the new arm
  // runs on both seeds, and every cell is there once.
  {
    std::string kept;
    for (absl::string_view line : absl::StrSplit(ReadFile(out + "/results.csv"), '\n')) {
      if (line.empty() || absl::StartsWith(line, "evaluation,2,night,weighted-paper,2,")) continue;
      absl::StrAppend(&kept, line, "\r\n");  // as another tool may rewrite it
    }
    std::ofstream(out + "/results.csv") << kept;
  }
  const std::string grown = dir + "/grown.textproto";
  std::ofstream(grown) << ReadFile(config_path)
                       << "arms { name: \"weighted-normalized\" method: ADAPT_METHOD_WEIGHTED "
                          "parameters { normalize_sample_gradients: true } }\n";
  auto run = [&](const std::string& args) {
    FILE* p = ::popen(absl::StrCat(METAADAPT_SIM_BINARY, " experiment --server=", server.address(), " ", args,
                                   " 2>&1").c_str(), "r");
    std::string text;
    if (p == nullptr) return std::make_pair(-1, text);
    while (size_t n = std::fread(buffer, 1, sizeof(buffer), p)) text.append(buffer, n);
    return std::make_pair(::pclose(p), text);
  };
  const auto [resume_rc, resumed] = run(absl::StrCat("--config=", grown, " --results=", out, " --resume"));
  ASSERT_EQ(resume_rc, 0) << resumed;
  EXPECT_THAT(resumed, HasSubstr("seed 1: resumed: theta* version"));
  EXPECT_THAT(resumed, HasSubstr("seed 1 night dagger: finished in the run being resumed"));
  EXPECT_THAT(resumed, HasSubstr("seed 2 night weighted-paper trial 1"));
  EXPECT_THAT(resumed, Not(HasSubstr("seed 1 night weighted-paper trial 1")));
  EXPECT_THAT(resumed, HasSubstr("resume: 2 episode(s) of the interrupted tiny.s2.night.weighted-paper deleted"));
  EXPECT_THAT(resumed, HasSubstr("seed 2 night weighted-normalized after 2 trial(s)"));
  const auto after = ReadCsv(out + "/results.csv");
  std::set<std::string> keys;
  for (size_t i = 1; i < after.size(); ++i) {
    ASSERT_EQ(after[i].size(), 7u);
    const std::string key = absl::StrJoin(std::vector<std::string>(after[i].begin(), after[i].end() - 1), ",");
    EXPECT_TRUE(keys.insert(key).second) << "twice: " << key;
  }
  for (uint64_t seed : config.seeds()) {
    for (const char* arm : {"dagger", "finetune", "weighted-paper", "weighted-normalized"}) {
      for (int trials : {0, 1, 2}) {
        EXPECT_EQ(keys.count(absl::StrCat("evaluation,", seed, ",night,", arm, ",", trials, ",accuracy")), 1u)
            << "seed " << seed << " " << arm << " after " << trials;
      }
    }
  }
  const auto resumed_episodes = ReadCsv(out + "/episodes.csv");
  std::map<std::string, int> phases, unit_trials;
  for (size_t i = 1; i < resumed_episodes.size(); ++i) {
    const std::vector<std::string>& e = resumed_episodes[i];
    ++phases[e[ec.at("phase")]];
    if (e[ec.at("phase")] == "trial") ++unit_trials[absl::StrCat(e[ec.at("seed")], "/", e[ec.at("arm")])];
  }
  EXPECT_EQ(phases["expert"], per_phase["expert"]);  // the setups were not run again
  EXPECT_EQ(phases["dagger"], per_phase["dagger"]);
  EXPECT_EQ(unit_trials["2/weighted-paper"], config.trials());
  EXPECT_EQ(unit_trials["1/weighted-normalized"], config.trials());
  EXPECT_EQ(phases["trial"], seeds * (4 * config.trials() + 1));
  {  // The server holds the rerun arm's trials once.
    ASSERT_OK_AND_ASSIGN(std::shared_ptr<grpc::Channel> channel, client::ConnectToServer(server.address()));
    auto demos = v1::DemonstrationService::NewStub(channel);
    grpc::ClientContext context;
    v1::ListEpisodesRequest request;
    request.set_task("tiny.s2.night.weighted-paper");
    v1::ListEpisodesResponse response;
    ASSERT_TRUE(demos->ListEpisodes(&context, request, &response).ok());
    EXPECT_EQ(response.episodes_size(), config.trials());
  }
  ASSERT_OK_AND_ASSIGN(const ExperimentConfig grown_config,
                       ParseExperimentConfig(ReadFile(out + "/config.textproto")));
  EXPECT_EQ(grown_config.arms_size(), config.arms_size() + 1);

  // A resumed run killed at once (here while it waits for a server that
  // never answers) leaves every CSV whole: it rewrites them, and a CSV the
  // rest of the run never writes again (positions.csv) once lost its tail.
  {
    const int listener = ::socket(AF_INET, SOCK_STREAM, 0);
    ASSERT_GE(listener, 0);
    sockaddr_in addr{};
    addr.sin_family = AF_INET;
    addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    socklen_t len = sizeof(addr);
    ASSERT_EQ(::bind(listener, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)), 0);
    ASSERT_EQ(::listen(listener, 4), 0);  // accepts nothing: the client waits
    ASSERT_EQ(::getsockname(listener, reinterpret_cast<sockaddr*>(&addr), &len), 0);
    const std::string positions = ReadFile(out + "/positions.csv");
    const std::string episode_lines = ReadFile(out + "/episodes.csv");
    ASSERT_GT(positions.size(), 16384u);  // more than a stream's buffer
    const auto written = std::filesystem::last_write_time(out + "/config.textproto");
    const std::string server_flag = absl::StrCat("--server=127.0.0.1:", ntohs(addr.sin_port));
    const std::string config_flag = "--config=" + grown;
    const std::string results_flag = "--results=" + out;
    std::vector<std::string> args = {METAADAPT_SIM_BINARY, "experiment", server_flag, config_flag,
                                     results_flag, "--resume"};
    std::vector<char*> argv;
    for (std::string& a : args) argv.push_back(a.data());
    argv.push_back(nullptr);
    posix_spawn_file_actions_t actions;
    posix_spawn_file_actions_init(&actions);
    posix_spawn_file_actions_addopen(&actions, 1, "/dev/null", O_WRONLY, 0);
    posix_spawn_file_actions_addopen(&actions, 2, "/dev/null", O_WRONLY, 0);
    pid_t pid = 0;
    ASSERT_EQ(::posix_spawn(&pid, argv[0], &actions, nullptr, argv.data(), environ), 0);
    posix_spawn_file_actions_destroy(&actions);
    // config.textproto is written once the CSVs are open; then kill.
    for (int i = 0; i < 500 && std::filesystem::last_write_time(out + "/config.textproto") == written; ++i) {
      ::usleep(10000);
    }
    ::kill(pid, SIGKILL);
    int status = 0;
    ::waitpid(pid, &status, 0);
    ::close(listener);
    EXPECT_EQ(ReadFile(out + "/positions.csv"), positions);  // resume drops none of its lines
    // episodes.csv lost the lines of what runs again (theta*'s evaluations,
    // the diverging arm) and nothing else: every other line is whole.
    const std::string kept = ReadFile(out + "/episodes.csv");
    ASSERT_FALSE(kept.empty());
    EXPECT_EQ(kept.back(), '\n');
    size_t lines = 0;
    for (absl::string_view line : absl::StrSplit(kept, '\n', absl::SkipEmpty())) {
      ++lines;
      EXPECT_EQ(std::count(line.begin(), line.end(), ','), 14) << line;
      EXPECT_THAT(episode_lines, HasSubstr(std::string(line)));
    }
    EXPECT_GT(lines, 60u);
  }

  // Refused: a changed protocol, another run id, and a seed whose setup
  // started but did not finish (its theta* check removed from results.csv).
  const auto [changed_rc, changed] =
      run(absl::StrCat("--config=", METAADAPT_EXPERIMENTS_DIR, "/quick.textproto --results=", out, " --resume"));
  EXPECT_NE(changed_rc, 0);
  EXPECT_THAT(changed, HasSubstr("differs from the run being resumed"));
  const auto [id_rc, id] = run(absl::StrCat("--config=", grown, " --results=", again, " --run_id=other --resume"));
  EXPECT_NE(id_rc, 0);
  EXPECT_THAT(id, HasSubstr("--run_id: the run in"));
  {
    std::string kept;
    for (absl::string_view line : absl::StrSplit(ReadFile(again + "/results.csv"), '\n')) {
      if (line.empty() || absl::StartsWith(line, "theta_train,2,")) continue;
      absl::StrAppend(&kept, line, "\n");
    }
    std::ofstream(again + "/results.csv") << kept;
  }
  const auto [setup_rc, setup] =
      run(absl::StrCat("--config=", METAADAPT_TINY_CONFIG, " --results=", again, " --resume"));
  EXPECT_NE(setup_rc, 0);
  EXPECT_THAT(setup, HasSubstr("seed 2: its demonstrations, world model and theta* did not finish"));
  std::filesystem::remove_all(dir);
}

}  // namespace
}  // namespace metaadapt::sim
