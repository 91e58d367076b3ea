// Tasks: named simulator configurations (sim_config.proto), loaded from a
// text-format TaskSet file and resolved into the structs the simulator uses.
//
// The shipped file is client/sim/tasks.textproto (6 train tasks, visually
// related variants of the classic look, and 4 visually distinct test tasks
// with observation noise). DefaultTasksPath() finds it: the
// METAADAPT_SIM_TASKS environment variable if set, else the installed copy
// (<prefix>/share/metaadapt/sim/tasks.textproto), else the source tree's.
//
// Thread safety: the functions are pure (they read files); TaskSpec is a
// value type.
#ifndef METAADAPT_CLIENT_SIM_TASKS_H_
#define METAADAPT_CLIENT_SIM_TASKS_H_

#include <cstdint>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "client/sim/car.h"
#include "client/sim/render.h"
#include "client/sim/track.h"
#include "sim_config.pb.h"

namespace metaadapt::sim {

// A task with every default applied and every field checked.
struct TaskSpec {
  std::string name;
  Split split = SPLIT_TRAIN;
  std::string description;
  Theme theme;
  CarParams car;
  TrackParams track;
  // Gaussian noise sigma on observations, fraction of full scale.
  double observation_noise_sigma = 0.0;
  uint64_t seed_salt = 0;
  std::vector<uint64_t> demonstration_seeds;
  std::vector<uint64_t> trial_seeds;
  // The message it was resolved from.
  TaskConfig config;
};

// "#rrggbb" (or "rrggbb") to a colour; INVALID_ARGUMENT otherwise.
absl::StatusOr<Rgb> ParseColour(absl::string_view text);
// "train" / "test".
const char* SplitName(Split split);

// Applies defaults and checks ranges. Errors are INVALID_ARGUMENT and name the
// task and the field, e.g. `task "snow": physics.grip must be in [0.2, 3]`.
absl::StatusOr<TaskSpec> ResolveTask(const TaskConfig& config);

// Parses a text-format TaskSet and resolves every task; names must be
// unique. Errors name the line (parse errors) or the task and field.
absl::StatusOr<std::vector<TaskSpec>> ParseTaskSet(absl::string_view text);

// Reads and parses a TaskSet file. NOT_FOUND if it cannot be read.
absl::StatusOr<std::vector<TaskSpec>> LoadTaskFile(const std::string& path);

// Where the default task file is (see above); the source tree's path if no
// other exists.
std::string DefaultTasksPath();

// The task named `name`, or NOT_FOUND listing the names there are.
absl::StatusOr<TaskSpec> FindTask(const std::vector<TaskSpec>& tasks,
                                  absl::string_view name);

}  // namespace metaadapt::sim

#endif  // METAADAPT_CLIENT_SIM_TASKS_H_
