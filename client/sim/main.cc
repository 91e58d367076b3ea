// metaadapt-sim: the car-racing simulator client. Flags are copied into
// CliOptions and the subcommand (the first positional argument) runs from
// cli.h.
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <optional>
#include <functional>
#include <iostream>
#include <map>
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "client/lib/channel_flags.h"
#include "client/lib/channel.h"
#include "absl/flags/flag.h"
#include "common/flags.h"
#include "absl/flags/parse.h"
#include "client/sim/cli.h"
#include "client/sim/experiment.h"
#include "client/sim/record.h"
#include "common/status.h"

ABSL_FLAG(std::string, tasks, "", "Task file (text-format TaskSet); default: the shipped tasks");
ABSL_FLAG(std::string, task, "", "rollout, record, trial: task name (see `list`)");
ABSL_FLAG(int, episodes, 1, "rollout, record (per task), trial: number of episodes");
ABSL_FLAG(std::optional<uint64_t>, seed, std::nullopt,
          "Episode e uses seed + e (render: the seed of the sample frames). record-expert and trial "
          "without --seed take the task's demonstration / trial seeds");
ABSL_FLAG(std::string, driver, "expert",
          "rollout: expert, scripted-bad, noisy-expert, random, always-left, always-right, "
          "always-gas, noop");
ABSL_FLAG(bool, supervise, true, "rollout: let the expert take over in vulnerable states");
ABSL_FLAG(std::string, out, "contact_sheet.png", "render: output PNG");
ABSL_FLAG(int, frames, 4, "render: sample frames per task");
ABSL_FLAG(std::string, server, "", "record, record-expert, trial: metaadapt-server host:port");
ABSL_FLAG(std::string, split, "", "record-expert: record every task of this split (train, test)");
ABSL_FLAG(int, trial, 0, "record, trial: trial index of agent-driven episodes");
// "(auto)" cannot be a task name (tasks are [A-Za-z0-9._-]); an empty value
// must stay expressible, it names the global policy.
constexpr char kAutoPolicyTask[] = "(auto)";
ABSL_FLAG(std::string, policy_task, kAutoPolicyTask,
          "trial: whose policy drives: a task's, or \"\" (--policy_task=) the global one; (auto): "
          "--task's own if it has one, else the global one");
ABSL_FLAG(int64_t, policy_version, 0, "trial: policy version (0: the latest)");
ABSL_FLAG(int, max_steps, 0, "Episode length limit in steps (0: the environment's, 1000)");
ABSL_FLAG(std::string, episode_prefix, "", "record-expert: prefix for episode ids (e.g. a run name)");
ABSL_FLAG(std::string, config, "", "experiment: the ExperimentConfig file (text format)");
ABSL_FLAG(std::string, results, "", "experiment: output folder (default results/<config name>)");
ABSL_FLAG(std::string, run_id, "",
          "experiment: appended to the config's name in server task names ([A-Za-z0-9-]), so that a "
          "second run on the same server keeps its data apart; seeds do not depend on it");
ABSL_FLAG(std::string, only_seeds, "",
          "experiment: run only these of the config's seeds (comma-separated), for a partial run");
ABSL_FLAG(std::string, only_test_tasks, "",
          "experiment: run only these of the config's test tasks (comma-separated)");
ABSL_FLAG(bool, resume, false,
          "experiment: continue the run in --results (after an interruption, or grown by seeds, test tasks or arms)");
ABSL_FLAG(std::string, simulator, "",
          "experiment: run the protocol on this simulator instead of the config's: car-racing (this "
          "program's) or gymnasium-car-racing (Gymnasium's CarRacing-v3 through metaadapt-gym)");
ABSL_FLAG(std::string, gym_command, "",
          "experiment on gymnasium-car-racing: the metaadapt-gym executable (default $METAADAPT_GYM, "
          "else metaadapt-gym on PATH)");
ABSL_FLAG(std::string, python, "/usr/bin/python3", "experiment: the interpreter that draws the plots (matplotlib)");
ABSL_FLAG(double, progress_seconds, 2.0, "Print progress every N seconds in long runs (0: never)");

namespace {

constexpr char kUsage[] =
    "metaadapt-sim <subcommand> [flags]\n"
    "  list                      tasks with split and key parameters\n"
    "  render --out=sheet.png    contact sheet of sample frames of every task\n"
    "  rollout --task=X [--episodes=N --seed=S --driver=expert|scripted-bad|...]\n"
    "                            local episodes under the override supervisor\n"
    "  record --server=HOST:PORT (--task=X | --split=train) [--episodes=N --driver=D --trial=T]\n"
    "                            rollouts recorded to the server, expert-labelled, with overrides\n"
    "  record-expert ...         record with the expert driving\n"
    "  trial --server=HOST:PORT --task=X [--policy_task=P --policy_version=V --episodes=N\n"
    "        --trial=T --seed=S]  episodes driven by the server's policy of task P (--policy_task=\n"
    "                            for the global one; default X's own if any, else the global\n"
    "                            one), version V (0: the latest), through the world model it\n"
    "                            was trained on; recorded as agent trial T with expert labels\n"
    "                            and overrides\n"
    "  experiment --server=HOST:PORT --config=FILE [--results=DIR --run_id=ID --python=...\n"
    "             --only_seeds=1,2 --only_test_tasks=night --resume\n"
    "             --simulator=gymnasium-car-racing --gym_command=PATH]\n"
    "                            the paper's evaluation protocol end to end (experiment.h);\n"
    "                            configs: client/sim/experiments/{tiny,quick,paper}.textproto\n"
    "  common: --max_steps=N (episode length limit), --tasks=FILE, --progress_seconds=S\n";

}  // namespace

int main(int argc, char** argv) {
  metaadapt::InitFlagsUsage(kUsage);
  std::vector<char*> positional = absl::ParseCommandLine(argc, argv);
  if (positional.size() != 2) {
    std::fprintf(stderr, "%s", kUsage);
    return 2;
  }
  // One environment per core is how this scales; OpenCV's own thread pool
  // would only add contention on 64 x 64 images.
  cv::setNumThreads(1);

  metaadapt::sim::CliOptions options;
  options.tasks_path = absl::GetFlag(FLAGS_tasks);
  options.task = absl::GetFlag(FLAGS_task);
  options.episodes = absl::GetFlag(FLAGS_episodes);
  const std::optional<uint64_t> seed = absl::GetFlag(FLAGS_seed);
  options.seed = seed.value_or(0);
  options.seed_given = seed.has_value();
  options.driver = absl::GetFlag(FLAGS_driver);
  options.supervise = absl::GetFlag(FLAGS_supervise);
  options.out = absl::GetFlag(FLAGS_out);
  options.frames_per_task = absl::GetFlag(FLAGS_frames);
  options.progress_seconds = absl::GetFlag(FLAGS_progress_seconds);
  options.server = absl::GetFlag(FLAGS_server);
  absl::StatusOr<metaadapt::client::ChannelOptions> channel = metaadapt::client::ChannelOptionsFromFlags();
  if (!channel.ok()) {
    std::cerr << "metaadapt-sim: " << channel.status().message() << "\n";
    return 2;
  }
  options.channel = *std::move(channel);
  options.split = absl::GetFlag(FLAGS_split);
  options.episode_prefix = absl::GetFlag(FLAGS_episode_prefix);
  options.trial = absl::GetFlag(FLAGS_trial);
  if (const std::string p = absl::GetFlag(FLAGS_policy_task); p != kAutoPolicyTask) {
    options.policy_task = p;
  }
  options.policy_version = absl::GetFlag(FLAGS_policy_version);
  options.max_steps = absl::GetFlag(FLAGS_max_steps);

  const std::map<std::string, std::function<absl::Status()>> commands = {
      {"list", [&] { return metaadapt::sim::RunList(options, std::cout); }},
      {"render", [&] { return metaadapt::sim::RunRender(options, std::cout); }},
      {"rollout", [&] { return metaadapt::sim::RunRollout(options, std::cout, std::cerr); }},
      {"record", [&] { return metaadapt::sim::RunRecord(options, std::cout, std::cerr); }},
      {"record-expert", [&] {
         options.driver = "expert";
         return metaadapt::sim::RunRecord(options, std::cout, std::cerr);
       }},
      {"trial", [&] { return metaadapt::sim::RunTrial(options, std::cout, std::cerr); }},
      {"experiment", [&]() -> absl::Status {
         const std::string path = absl::GetFlag(FLAGS_config);
         if (path.empty()) return absl::InvalidArgumentError("--config is required");
         absl::StatusOr<metaadapt::sim::ExperimentConfig> config =
             metaadapt::sim::LoadExperimentConfig(path);
         if (!config.ok()) return config.status();
         RETURN_IF_ERROR(metaadapt::sim::RestrictExperiment(absl::GetFlag(FLAGS_only_seeds),
                                                            absl::GetFlag(FLAGS_only_test_tasks), &*config));
         if (!absl::GetFlag(FLAGS_simulator).empty()) config->set_simulator(absl::GetFlag(FLAGS_simulator));
         metaadapt::sim::SimulatorOptions sim;
         sim.name = config->simulator();
         sim.gym_command = absl::GetFlag(FLAGS_gym_command);
         sim.tasks_file = config->tasks_file().empty() ? options.tasks_path : config->tasks_file();
         sim.server = options.server;
         sim.channel = options.channel;
         sim.max_steps = config->max_steps();
         absl::StatusOr<std::unique_ptr<metaadapt::sim::Simulator>> simulator =
             metaadapt::sim::MakeSimulator(sim);
         if (!simulator.ok()) return simulator.status();
         metaadapt::sim::ExperimentOptions run;
         run.server = options.server;
         run.channel = options.channel;
         run.out_dir = absl::GetFlag(FLAGS_results);
         if (run.out_dir.empty()) run.out_dir = "results/" + config->name();
         run.python = absl::GetFlag(FLAGS_python);
         run.config_path = path;
         run.run_id = absl::GetFlag(FLAGS_run_id);
         run.resume = absl::GetFlag(FLAGS_resume);
         std::filesystem::create_directories(run.out_dir);
         std::ofstream detail(run.out_dir + "/run.log", run.resume ? std::ios::app : std::ios::trunc);
         return metaadapt::sim::RunExperiment(*config, **simulator, run, std::cout, detail);
       }},
  };
  const auto it = commands.find(positional[1]);
  if (it == commands.end()) {
    std::fprintf(stderr, "unknown subcommand \"%s\"\n%s", positional[1], kUsage);
    return 2;
  }
  const absl::Status status = it->second();
  if (!status.ok()) {
    std::fprintf(stderr, "metaadapt-sim %s: %s\n", positional[1], status.ToString().c_str());
    return 1;
  }
  return 0;
}
