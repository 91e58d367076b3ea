#include "client/sim/drivers.h"

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "client/sim/random.h"

namespace metaadapt::sim {

absl::Status RandomDriver::BeginEpisode(const EpisodeInfo& info) {
  rng_.seed(MixSeed(seed_, info.seed));
  held_ = 0;
  return absl::OkStatus();
}

int RandomDriver::Act(const Observation64& obs, const TrueState& state) {
  if (held_ == 0) {
    action_ = static_cast<int>(rng_() % kNumActions);
    held_ = hold_steps_;
  }
  --held_;
  return action_;
}

absl::Status ScriptedBadDriver::BeginEpisode(const EpisodeInfo& info) {
  if (info.env == nullptr) return absl::InvalidArgumentError("ScriptedBadDriver needs info.env");
  expert_ = std::make_unique<Expert>(&info.env->track(), info.env->car_params());
  step_ = 0;
  return absl::OkStatus();
}

int ScriptedBadDriver::Act(const Observation64& obs, const TrueState& state) {
  const int64_t k = step_++;
  const int64_t phase = k % period_;
  // The first swerve comes after a full period, once the car is moving.
  if (k >= period_ && phase < swerve_) {
    if (phase % 2 == 1) return kGas;
    return (k / period_) % 2 == 0 ? kLeft : kRight;
  }
  return expert_->Label(state);
}

absl::Status NoisyExpertDriver::BeginEpisode(const EpisodeInfo& info) {
  if (info.env == nullptr) return absl::InvalidArgumentError("NoisyExpertDriver needs info.env");
  expert_ = std::make_unique<Expert>(&info.env->track(), info.env->car_params());
  rng_.seed(MixSeed(seed_, info.seed));
  return absl::OkStatus();
}

int NoisyExpertDriver::Act(const Observation64& obs, const TrueState& state) {
  if (Uniform01(rng_) < epsilon_) return static_cast<int>(rng_() % kNumActions);
  return expert_->Label(state);
}

std::vector<std::string> DriverNames() {
  return {"expert",      "scripted-bad", "noisy-expert", "random",
          "always-left", "always-right", "always-gas",   "noop"};
}

absl::StatusOr<std::unique_ptr<Driver>> MakeDriver(absl::string_view name, uint64_t seed) {
  if (name == "expert") return std::make_unique<ExpertDriver>();
  if (name == "scripted-bad") return std::make_unique<ScriptedBadDriver>();
  if (name == "noisy-expert") return std::make_unique<NoisyExpertDriver>(0.3, seed);
  if (name == "random") return std::make_unique<RandomDriver>(seed);
  if (name == "always-left") return std::make_unique<ConstantDriver>(kLeft);
  if (name == "always-right") return std::make_unique<ConstantDriver>(kRight);
  if (name == "always-gas") return std::make_unique<ConstantDriver>(kGas);
  if (name == "noop") return std::make_unique<ConstantDriver>(kNoop);
  return absl::InvalidArgumentError(absl::StrCat("unknown driver \"", name,
                                                 "\"; drivers are: ",
                                                 absl::StrJoin(DriverNames(), ", ")));
}

}  // namespace metaadapt::sim
