// The rollout loop: a Driver drives an episode, the expert labels every
// step and takes over in vulnerable states (DAgger with overrides, PAPER.md
// section 4), and an EpisodeSink receives the record.
//
// Per step k (k = 0, 1, ...), with observation o_k and true state s_k:
//   1. label_k   = expert.Label(s_k)               (every step, for DAgger)
//   2. agent_k   = driver.Act(o_k, s_k)            (every step, even while
//                  the expert drives, so a recurrent policy sees every
//                  frame and the agreement can be measured on all states)
//   3. the supervisor decides who controls step k; a change of hands is
//      sent first as sink.OnOverride(START(k) or END(k))
//   4. applied_k = expert_in_control ? label_k : agent_k;
//      driver.OnApplied(applied_k); env.Step(applied_k) -> reward_k
//   5. sink.OnStep({k, o_k, label_k, agent_k, applied_k, expert_in_control,
//      reward_k, s_k})
// After the last step: sink.OnOverride(END(n)) if a takeover was still
// running, then sink.EndEpisode(summary).
//
// Callbacks run on the caller's thread, synchronously; anything a sink
// wants to keep beyond the call (the observation's pixels) it must copy.
// The first non-OK status from a driver's BeginEpisode, a driver's Act
// (reported through Driver::error(), see there) or a sink ends the rollout
// with that status.
#ifndef METAADAPT_CLIENT_SIM_ROLLOUT_H_
#define METAADAPT_CLIENT_SIM_ROLLOUT_H_

#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include <opencv2/core.hpp>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/types/span.h"
#include "client/sim/env.h"
#include "client/sim/expert.h"
#include "client/sim/overrides.h"

namespace metaadapt::sim {

// What is known when an episode starts.
struct EpisodeInfo {
  std::string task;
  Split split = SPLIT_TRAIN;
  uint64_t seed = 0;
  // Index of the episode within this run (0, 1, ...).
  int episode_index = 0;
  int tile_count = 0;
  double track_length_m = 0.0;
  // The environment, for drivers that need more than observations (the
  // expert reads its track). Valid until the episode ends.
  const CarRacingEnv* env = nullptr;
};

// Chooses actions. Learned policies implement it on observations only;
// privileged and scripted drivers may read the true state. Not required to
// be thread-safe: a rollout calls one driver from one thread.
class Driver {
 public:
  virtual ~Driver() = default;
  // Called after the env is reset, before the first Act. Default: nothing.
  virtual absl::Status BeginEpisode(const EpisodeInfo& info) { return absl::OkStatus(); }
  // The agent's action for observation `obs` (64 x 64 RGB8, valid during the
  // call) in true state `state`; must be in [0, 5). A driver that cannot act
  // (e.g. a learned policy refusing its input) returns a negative action
  // and keeps the reason in error(): the rollout then fails with error()
  // (the step and episode added to its message). Any other action outside
  // [0, 5), or a negative one with error() OK, fails it with
  // INVALID_ARGUMENT.
  virtual int Act(const Observation64& obs, const TrueState& state) = 0;
  // The action actually applied at this step: the agent's own, or the
  // expert's during an override. A recurrent policy (MDN-RNN) feeds it to
  // its model. Default: nothing.
  virtual void OnApplied(int action) {}
  // Why the last Act returned a negative action; OK if it did not (the
  // default: drivers that always act).
  virtual absl::Status error() const { return absl::OkStatus(); }
};

// One step as recorded.
struct StepRecord {
  int64_t index = 0;
  // o_k, the observation the driver saw (64 x 64 RGB8), and the 96 x 96
  // frame it was made from. Borrowed: valid only during OnStep.
  const Observation64* observation = nullptr;
  const cv::Mat* frame = nullptr;
  // The expert's label, the agent's proposal and the action applied, in
  // [0, 5).
  int expert_action = 0;
  int agent_action = 0;
  int applied_action = 0;
  bool expert_in_control = false;
  // Reward of applying the action, and the state s_k it was applied in.
  double reward = 0.0;
  const TrueState* state = nullptr;

  // The observation's 12,288 bytes, row-major RGB interleaved.
  absl::Span<const uint8_t> observation_bytes() const {
    return {observation->rgb.data, observation->rgb.total() * observation->rgb.elemSize()};
  }
};

struct EpisodeSummary {
  std::string task;
  uint64_t seed = 0;
  int episode_index = 0;
  int64_t steps = 0;
  int tiles_visited = 0;
  int tile_count = 0;
  double tile_fraction = 0.0;
  double reward = 0.0;
  Termination termination = Termination::kNone;
  // Takeovers (START events) and the steps the expert drove.
  int overrides = 0;
  int64_t expert_steps = 0;
  // Steps where the agent's action equals the expert's label: over all
  // steps, and over the steps the agent drove.
  int64_t agreements = 0;
  int64_t agent_steps = 0;
  int64_t agent_step_agreements = 0;

  double agreement() const { return steps > 0 ? static_cast<double>(agreements) / steps : 0.0; }
};

// Receives an episode as it is produced (see the order above). A sink that
// records to the server implements this; so do the collectors below.
class EpisodeSink {
 public:
  virtual ~EpisodeSink() = default;
  virtual absl::Status BeginEpisode(const EpisodeInfo& info) { return absl::OkStatus(); }
  virtual absl::Status OnOverride(const OverrideEvent& event) { return absl::OkStatus(); }
  virtual absl::Status OnStep(const StepRecord& step) = 0;
  virtual absl::Status EndEpisode(const EpisodeSummary& summary) { return absl::OkStatus(); }
};

// Keeps everything in memory (tests, small tools): per step the labels,
// flags, reward and state, and optionally the observation's pixels.
class CollectingSink : public EpisodeSink {
 public:
  struct Step {
    int64_t index;
    int expert_action;
    int agent_action;
    int applied_action;
    bool expert_in_control;
    double reward;
    TrueState state;
    // 64 x 64 RGB8 copy if keep_observations, else empty.
    cv::Mat observation;
  };
  explicit CollectingSink(bool keep_observations = false)
      : keep_observations_(keep_observations) {}

  absl::Status BeginEpisode(const EpisodeInfo& info) override;
  absl::Status OnOverride(const OverrideEvent& event) override;
  absl::Status OnStep(const StepRecord& step) override;
  absl::Status EndEpisode(const EpisodeSummary& summary) override;

  // Of the last episode begun.
  const std::vector<Step>& steps() const { return steps_; }
  const std::vector<OverrideEvent>& overrides() const { return overrides_; }
  // Of every episode ended, in order.
  const std::vector<EpisodeSummary>& summaries() const { return summaries_; }

 private:
  bool keep_observations_;
  std::vector<Step> steps_;
  std::vector<OverrideEvent> overrides_;
  std::vector<EpisodeSummary> summaries_;
};

// Forwards every callback to several sinks in order (not owned).
class TeeSink : public EpisodeSink {
 public:
  explicit TeeSink(std::vector<EpisodeSink*> sinks) : sinks_(std::move(sinks)) {}
  absl::Status BeginEpisode(const EpisodeInfo& info) override;
  absl::Status OnOverride(const OverrideEvent& event) override;
  absl::Status OnStep(const StepRecord& step) override;
  absl::Status EndEpisode(const EpisodeSummary& summary) override;

 private:
  std::vector<EpisodeSink*> sinks_;
};

// The expert as a driver (expert demonstrations: with it driving, the
// supervisor never needs to take over).
class ExpertDriver : public Driver {
 public:
  explicit ExpertDriver(const ExpertOptions& options = {}) : options_(options) {}
  absl::Status BeginEpisode(const EpisodeInfo& info) override;
  int Act(const Observation64& obs, const TrueState& state) override;

 private:
  ExpertOptions options_;
  std::unique_ptr<Expert> expert_;
};

struct RolloutOptions {
  // Off: the driver drives throughout, the expert only labels (e.g. to
  // measure a policy's unassisted driving). No override events then.
  bool supervise = true;
  SupervisorOptions supervisor;
  ExpertOptions expert;
  // Called every progress_every_steps steps with the step index (long runs
  // print progress from it); 0 or no callback: never.
  int progress_every_steps = 0;
  std::function<void(int64_t step)> progress;
};

// Runs one episode of `env` from Reset(seed) to done. `sink` may be null.
// `episode_index` is passed through to EpisodeInfo. Errors: the env's Reset
// error, INVALID_ARGUMENT for a driver action outside [0, 5), or the first
// error of the driver's BeginEpisode, of its Act (Driver::error()) or of
// the sink.
absl::StatusOr<EpisodeSummary> RunEpisode(CarRacingEnv& env, uint64_t seed, Driver& driver,
                                          EpisodeSink* sink, const RolloutOptions& options = {},
                                          int episode_index = 0);

}  // namespace metaadapt::sim

#endif  // METAADAPT_CLIENT_SIM_ROLLOUT_H_
