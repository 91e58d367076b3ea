// The simulator as the experiment runner sees it: a set of named tasks
// (train or test) on which supervised episodes run, driven by the privileged
// expert or by a policy from the server, optionally recorded to the server
// under a given task name. The runner knows nothing else about a simulator,
// so a second one (another environment, a Gymnasium bridge) plugs in by
// implementing this interface.
//
// Every episode runs under the simulator's supervisor: the expert labels
// every step and takes over in vulnerable states (overrides), so accuracy
// (agreement of the driver's action with the expert's label, over every
// step), overrides and the task's progress are measured the same way for
// every driver.
//
// Thread safety: a Simulator is used from one thread at a time; Run may use
// more threads internally (episodes that are not recorded run side by
// side).
#ifndef METAADAPT_CLIENT_SIM_SIMULATOR_H_
#define METAADAPT_CLIENT_SIM_SIMULATOR_H_

#include <cstdint>
#include <memory>
#include <optional>
#include <ostream>
#include <string>
#include <vector>

#include "client/lib/channel.h"
#include "absl/status/statusor.h"
#include "metaadapt/v1/demonstration.pb.h"
#include "metaadapt/v1/model.pb.h"
#include "metaadapt/v1/world_model.pb.h"

namespace metaadapt::sim {

struct SimulatorTask {
  std::string name;
  v1::Split split = v1::SPLIT_TRAIN;
  std::string description;
};

// What Run drives.
struct EpisodePlan {
  // The simulator's task.
  std::string task;
  // Record the episodes to the server as this task (created with the
  // simulator task's split if missing); empty: run them without recording.
  std::string server_task;
  // With server_task: the split to create it with (unset: the simulator
  // task's), e.g. a train task recorded as a TEST task to adapt to it.
  std::optional<v1::Split> server_split;
  // One episode per seed, in order.
  std::vector<uint64_t> seeds;
  // Null: the expert drives (SOURCE_EXPERT). Otherwise this policy drives
  // through the world model it was trained on (SOURCE_AGENT); both must
  // outlive the call.
  const v1::Policy* policy = nullptr;
  const v1::WorldModel* world_model = nullptr;
  // Recorded episodes: their trial index and an id prefix.
  int32_t trial = 0;
  std::string episode_prefix;
  // Keep each step's 2-D position (EpisodeOutcome::xy).
  bool keep_positions = false;
  // Recorded episodes: record every label as a uniformly drawn other action
  // (corrupted demonstrations; the driving and the measured accuracy still
  // follow the true labels), drawn from this seed and the episode's.
  bool corrupt_labels = false;
  uint64_t corruption_seed = 0;
};

// One supervised episode, measured.
struct EpisodeOutcome {
  // The server's episode id when recorded, else empty.
  std::string episode_id;
  uint64_t seed = 0;
  int64_t steps = 0;
  // Steps where the driver's action equals the expert's label.
  int64_t agreements = 0;
  // Steps the driver (not the expert) was in control, and its agreements
  // there.
  int64_t agent_steps = 0;
  int64_t agent_step_agreements = 0;
  // Takeovers by the expert, and the step index at which each began.
  int64_t overrides = 0;
  std::vector<int64_t> override_steps;
  // How often the driver proposed each action (every step, also while the
  // expert drove): a policy that has collapsed to one action shows here.
  std::vector<int64_t> action_counts;
  // Whether its recorded labels were corrupted (EpisodePlan::corrupt_labels).
  bool corrupted = false;
  // The task's completion in [0, 1] (car racing: tiles visited) and reward.
  double progress = 0.0;
  double reward = 0.0;
  // keep_positions: x, y of every step (2 * steps values).
  std::vector<float> xy;

  double accuracy() const { return steps > 0 ? static_cast<double>(agreements) / steps : 0.0; }
};

class Simulator {
 public:
  virtual ~Simulator() = default;
  // Names the simulator in results ("car-racing").
  virtual std::string name() const = 0;
  virtual const std::vector<SimulatorTask>& tasks() const = 0;
  // Runs plan.seeds.size() supervised episodes of plan.task. Errors:
  // NOT_FOUND for an unknown task, the server's errors when recording, the
  // policy's when it cannot drive (e.g. FAILED_PRECONDITION for a policy
  // without a world model). One summary line per episode goes to `log`.
  virtual absl::StatusOr<std::vector<EpisodeOutcome>> Run(const EpisodePlan& plan,
                                                          std::ostream& log) = 0;
};

struct SimulatorOptions {
  // "car-racing" (this library's), or "gymnasium-car-racing" (Gymnasium's
  // CarRacing-v3 through metaadapt-gym: gym_simulator.h).
  std::string name = "car-racing";
  // gymnasium-car-racing: the bridge's executable (empty:
  // DefaultGymCommand(), $METAADAPT_GYM or metaadapt-gym on PATH).
  std::string gym_command;
  // The simulator's task file (empty: its default).
  std::string tasks_file;
  // metaadapt-server host:port, for recording, and the channel's
  // credentials (default plaintext).
  std::string server;
  client::ChannelOptions channel;
  // Episode length limit (0: the simulator's).
  int max_steps = 0;
  // Episodes that are not recorded run on up to this many threads.
  int threads = 2;
};

// INVALID_ARGUMENT for an unknown name; the task file's errors.
absl::StatusOr<std::unique_ptr<Simulator>> MakeSimulator(const SimulatorOptions& options);

}  // namespace metaadapt::sim

#endif  // METAADAPT_CLIENT_SIM_SIMULATOR_H_
