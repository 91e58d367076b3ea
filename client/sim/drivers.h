// Scripted drivers: baselines and deliberately bad agents for testing the
// override supervisor and for `metaadapt-sim rollout --driver=...`.
//
// Thread safety: drivers are not thread-safe; one per rollout.
#ifndef METAADAPT_CLIENT_SIM_DRIVERS_H_
#define METAADAPT_CLIENT_SIM_DRIVERS_H_

#include <cstdint>
#include <memory>
#include <random>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "client/sim/expert.h"
#include "client/sim/rollout.h"

namespace metaadapt::sim {

// Always the same action (e.g. always-left: the car never drives off by
// itself, it stalls; once the expert has it moving it turns off the road).
class ConstantDriver : public Driver {
 public:
  explicit ConstantDriver(int action) : action_(action) {}
  int Act(const Observation64& obs, const TrueState& state) override { return action_; }

 private:
  int action_;
};

// Uniformly random actions, each held for hold_steps steps. Seeded per
// episode from seed and the episode seed, so runs repeat.
class RandomDriver : public Driver {
 public:
  RandomDriver(uint64_t seed, int hold_steps = 5) : seed_(seed), hold_steps_(hold_steps) {}
  absl::Status BeginEpisode(const EpisodeInfo& info) override;
  int Act(const Observation64& obs, const TrueState& state) override;

 private:
  uint64_t seed_;
  int hold_steps_;
  std::mt19937_64 rng_;
  int held_ = 0;
  int action_ = 0;
};

// The expert, except that every `period` steps it swerves for `swerve`
// steps (alternating gas and a hard turn, the side alternating per swerve):
// a driver that is mostly right and regularly leaves the road, so the
// supervisor takes over and hands back many times per episode.
class ScriptedBadDriver : public Driver {
 public:
  explicit ScriptedBadDriver(int period = 120, int swerve = 30)
      : period_(period), swerve_(swerve) {}
  absl::Status BeginEpisode(const EpisodeInfo& info) override;
  int Act(const Observation64& obs, const TrueState& state) override;

 private:
  int period_;
  int swerve_;
  std::unique_ptr<Expert> expert_;
  int64_t step_ = 0;
};

// The expert with probability 1 - epsilon, else a uniformly random action.
class NoisyExpertDriver : public Driver {
 public:
  NoisyExpertDriver(double epsilon, uint64_t seed) : epsilon_(epsilon), seed_(seed) {}
  absl::Status BeginEpisode(const EpisodeInfo& info) override;
  int Act(const Observation64& obs, const TrueState& state) override;

 private:
  double epsilon_;
  uint64_t seed_;
  std::mt19937_64 rng_;
  std::unique_ptr<Expert> expert_;
};

// Names MakeDriver accepts: expert, scripted-bad, noisy-expert, random,
// always-left, always-right, always-gas, noop.
std::vector<std::string> DriverNames();
// INVALID_ARGUMENT for an unknown name (listing the known ones).
absl::StatusOr<std::unique_ptr<Driver>> MakeDriver(absl::string_view name, uint64_t seed);

}  // namespace metaadapt::sim

#endif  // METAADAPT_CLIENT_SIM_DRIVERS_H_
