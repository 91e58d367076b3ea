// A task's demonstrations as a portable folder, and back (docs/datasets.md
// "Export and import"). The format, version 1:
//
//   DIR/manifest.json              written last: a folder without it is an
//                                  unfinished export
//     {"format": "metaadapt.demonstrations", "format_version": 1,
//      "task": {"name", "split": "train"|"test", "action_count", "labels"},
//      "episodes": [{"folder", "episode_id", "trial", "steps",
//                    "overrides", "ended"}, ...],
//      "steps": total}
//   DIR/episode_000000/episode.json
//     {"episode_id", "task", "trial", "source": "expert"|"agent"|"human",
//      "policy_version", "labels", "ended", "step_count",
//      "observation": {"kind": "image", "width", "height", "channels"}
//                   | {"kind": "features", "dim"} | {"kind": "none"},
//      "overrides": [{"step_index", "kind": "start"|"end", "reason"}, ...]}
//   DIR/episode_000000/steps.csv   one row per step, in index order:
//     index,timestamp_ns,expert_action,agent_action,expert_in_control,observation
//     (an empty action cell: no label / no agent action; expert_in_control
//     0 or 1; observation: the frame's path in the episode folder,
//     frames/000000.png, .jpg or .rgb for raw RGB8 of width x height), or
//     for feature vectors feature_0, ..., feature_{dim-1} in place of
//     observation, each a float printed with 9 significant digits (exact).
//   DIR/episode_000000/frames/...  the frames' bytes exactly as stored.
//
// Episodes are in (trial, episode_id) order and JSON keys sorted, so one
// task's data always gives the same bytes: export, import into another
// server, export again gives an identical folder.
//
// Import validates the whole folder (all but the frames' contents, which
// the server checks as they arrive) before it writes anything, creates the
// task if it is missing (and refuses one whose split or action count
// differ), then records each episode through a Recorder: an interrupted
// import run again resumes, and episodes already stored whole are skipped.
//
// Thread safety: the functions keep no state; each makes its own channel.
#ifndef METAADAPT_CLIENT_LIB_DATASET_FOLDER_H_
#define METAADAPT_CLIENT_LIB_DATASET_FOLDER_H_

#include <cstdint>
#include <functional>
#include <string>

#include "absl/status/statusor.h"
#include "client/lib/channel.h"

namespace metaadapt::client {

inline constexpr char kDatasetFormat[] = "metaadapt.demonstrations";
inline constexpr int kDatasetFormatVersion = 1;

struct DatasetSummary {
  int64_t episodes = 0;
  int64_t steps = 0;
  int64_t overrides = 0;
  // Frame bytes written (export) or read (import).
  int64_t frame_bytes = 0;
  // Import only: episodes the server already had whole, left as they were.
  int64_t episodes_present = 0;
};

struct ExportOptions {
  // host:port and the channel's credentials and token.
  std::string target;
  ChannelOptions channel;
  std::string task;
  // Created if missing; must be empty otherwise (INVALID_ARGUMENT naming
  // --out, so no file of an earlier export is mixed in or overwritten).
  std::string out_dir;
  // One line per episode, e.g. to print progress; may be empty.
  std::function<void(const std::string& line)> progress;
};

// Writes options.task's episodes to options.out_dir. Episodes still being
// recorded are exported up to the steps committed when they are listed,
// with "ended": false.
absl::StatusOr<DatasetSummary> ExportTask(const ExportOptions& options);

struct ImportOptions {
  std::string target;
  ChannelOptions channel;
  std::string in_dir;
  // Non-empty: import under this task name instead of the manifest's (the
  // episodes' "task" fields follow it).
  std::string as_task;
  // Prepended to every episode id (ids are unique across a server, so a
  // second copy of a dataset needs one). The result must be a valid id.
  std::string episode_prefix;
  std::function<void(const std::string& line)> progress;
};

// Reads the folder (INVALID_ARGUMENT naming the file, line and field of the
// first problem, before anything is written), then records it.
absl::StatusOr<DatasetSummary> ImportFolder(const ImportOptions& options);

}  // namespace metaadapt::client

#endif  // METAADAPT_CLIENT_LIB_DATASET_FOLDER_H_
