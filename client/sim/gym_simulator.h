// The Gymnasium CarRacing simulator ("gymnasium-car-racing") behind the
// Simulator interface (simulator.h), so that the experiment runner runs the
// paper's protocol on the paper's own environment. The environment, its
// expert, supervisor and recording live in Python (client/python,
// metaadapt.gym); this class runs `metaadapt-gym serve` as a child process
// and talks to it over its stdin and stdout, one JSON object per line:
//
//   child  -> parent, once:  {"type": "hello", "simulator": NAME,
//                             "tasks": [{"name", "split": "train"|"test",
//                                        "description"}]}
//   parent -> child, per Run: {"type": "run", "plan": {task, server_task,
//                             server_split, seeds, policy: {task, version}
//                             | null, world_model_version, trial,
//                             episode_prefix, keep_positions,
//                             corrupt_labels, corruption_seed}}
//   child  -> parent:        {"type": "log", "line": ...} per episode, then
//                             {"type": "outcomes", "outcomes": [...]} (the
//                             fields of EpisodeOutcome) or {"type": "error",
//                             "code": absl/gRPC code, "message": ...}
//
// The child fetches the policy and the world model from the server by
// version (the plan's messages stay here), records through the Python
// Recorder, and drives through the Python Agent (the same C++ model code).
// The child's stderr is the parent's. Closing its stdin ends it.
//
// Thread safety: as Simulator (one caller at a time).
#ifndef METAADAPT_CLIENT_SIM_GYM_SIMULATOR_H_
#define METAADAPT_CLIENT_SIM_GYM_SIMULATOR_H_

#include <memory>
#include <string>

#include "absl/status/statusor.h"
#include "client/sim/simulator.h"

namespace metaadapt::sim {

// The simulator's name in configs and --simulator.
inline constexpr char kGymSimulatorName[] = "gymnasium-car-racing";

// The command that starts the bridge: $METAADAPT_GYM if set, else
// "metaadapt-gym" (looked up on PATH).
std::string DefaultGymCommand();

// Starts the child and reads its hello. UNAVAILABLE if it cannot be started
// or exits first (its stderr says why); INVALID_ARGUMENT for TLS channel
// credentials (the bridge connects in plaintext, with the token if any).
absl::StatusOr<std::unique_ptr<Simulator>> MakeGymSimulator(const SimulatorOptions& options);

}  // namespace metaadapt::sim

#endif  // METAADAPT_CLIENT_SIM_GYM_SIMULATOR_H_
