// The subcommands of metaadapt-sim that run locally (no server):
//   list     tasks with their split and key parameters
//   render   a contact sheet PNG of sample frames of every task
//   rollout  episodes of a driver on a task under the override supervisor,
//            with a per-episode summary
// (record.h has those that talk to the server: record, record-expert,
// trial.)
// main.cc parses flags into CliOptions and calls one of these. Output goes
// to `out`, progress of long runs to `progress` (stderr in the binary).
//
// Thread safety: the functions share no state; each builds its own envs.
#ifndef METAADAPT_CLIENT_SIM_CLI_H_
#define METAADAPT_CLIENT_SIM_CLI_H_

#include <cstdint>
#include <optional>
#include <ostream>
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "client/lib/channel.h"
#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "client/sim/rollout.h"
#include "client/sim/tasks.h"

namespace metaadapt::sim {

struct CliOptions {
  // Task file; empty: DefaultTasksPath().
  std::string tasks_path;
  // rollout: the task to run.
  std::string task;
  int episodes = 1;
  // Episode e runs seed + e. For record-expert and trial, only when
  // seed_given (--seed on the command line): otherwise they take the task's
  // own seed lists (demonstration_seeds, trial_seeds: the seeds the
  // experiment protocol fixes), then seed + index past their end.
  uint64_t seed = 0;
  bool seed_given = false;
  // rollout: a name from DriverNames().
  std::string driver = "expert";
  // rollout: whether the expert may take over.
  bool supervise = true;
  // render: output PNG path, frames per task.
  std::string out = "contact_sheet.png";
  int frames_per_task = 4;
  // Print progress every this many seconds during long runs (0: never).
  double progress_seconds = 2.0;
  // record-expert: metaadapt-server address; the split to record when no
  // --task is given ("train" or "test"); a prefix for episode ids.
  std::string server;
  client::ChannelOptions channel;  // TLS credentials (default plaintext)
  std::string split;
  std::string episode_prefix;
  // record, trial: the trial index of agent-driven episodes.
  int trial = 0;
  // Episode length limit in steps (0: the environment's, 1000).
  int max_steps = 0;
  // trial: whose policy drives, "" for the global theta*; unset: --task's
  // own if it has one, else the global one. Version 0: the latest.
  std::optional<std::string> policy_task;
  int64_t policy_version = 0;
};

// The environment options the flags ask for (max_steps).
EnvOptions MakeEnvOptions(const CliOptions& options);

// Loads options.tasks_path, or the default task file.
absl::StatusOr<std::vector<TaskSpec>> LoadTasks(const CliOptions& options);

absl::Status RunList(const CliOptions& options, std::ostream& out);
absl::Status RunRender(const CliOptions& options, std::ostream& out);
absl::Status RunRollout(const CliOptions& options, std::ostream& out, std::ostream& progress);

// The contact sheet: one row per task (its name, split and noise, then
// frames_per_task 96 x 96 frames of the expert driving, shown at 2x, and the
// 64 x 64 observation of the last one, at 3x, noise included). RGB8.
absl::StatusOr<cv::Mat> RenderContactSheet(const std::vector<TaskSpec>& tasks,
                                           int frames_per_task, uint64_t seed);

// One line: steps, tiles %, reward, overrides, agreement, termination.
std::string FormatSummary(const EpisodeSummary& summary);

}  // namespace metaadapt::sim

#endif  // METAADAPT_CLIENT_SIM_CLI_H_
