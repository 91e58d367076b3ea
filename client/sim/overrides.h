// The override supervisor: when the agent has driven the car into a
// vulnerable state, the expert takes control until the car has been safe
// for a while (PAPER.md section 5: the number of overrides is the primary
// measure).
//
// Vulnerable (checked in this order; the first that holds is the reason):
//   "heading_error"   |heading error| > max_heading_error_rad
//   "off_centreline"  |lateral offset| > max_lateral_fraction * half width
//   "on_grass"        >= grass_wheels wheels on grass for grass_steps
//                     consecutive steps
//   "stalled"         speed < stall_speed_mps for stall_steps consecutive
//                     steps (an agent that will not drive)
// Safe: |heading error| <= safe_heading_error_rad, |lateral offset| <=
// safe_lateral_fraction * half width, no wheel on grass, and speed >=
// safe_min_speed_mps. The bands between vulnerable and safe are hysteresis,
// so control does not flicker at a threshold.
//
// Protocol per step k, with the state s_k the agent is about to act in:
//   Update(k, s_k) -> who controls step k. A takeover that starts at k
//   emits START(k) (step k is the expert's); one that ends at k emits END(k)
//   (step k is the agent's again) after the car has been safe at
//   safe_steps consecutive expert steps. Finish(n) at the end of an n-step
//   episode emits END(n) if the expert still has control. So events
//   alternate START, END, ..., each START's index is below its END's, and
//   expert_in_control holds exactly on the steps of [START, END).
//
// Thread safety: not thread-safe; one per episode stream.
#ifndef METAADAPT_CLIENT_SIM_OVERRIDES_H_
#define METAADAPT_CLIENT_SIM_OVERRIDES_H_

#include <cstdint>
#include <optional>
#include <string>

#include "client/sim/env.h"

namespace metaadapt::sim {

struct SupervisorOptions {
  double max_heading_error_rad = 0.8;
  double max_lateral_fraction = 0.9;
  int grass_wheels = 2;
  int grass_steps = 5;
  double stall_speed_mps = 1.0;
  int stall_steps = 150;
  double safe_heading_error_rad = 0.3;
  double safe_lateral_fraction = 0.5;
  double safe_min_speed_mps = 5.0;
  // Consecutive safe steps under the expert before the agent gets control
  // back (0.4 s).
  int safe_steps = 20;
};

struct OverrideEvent {
  enum class Kind { kStart, kEnd };
  Kind kind = Kind::kStart;
  // The step at which control changed hands (see the protocol above).
  int64_t step_index = 0;
  // START: why ("heading_error", "off_centreline", "on_grass", "stalled").
  // END: "recovered", or "episode_end" if the episode ended first.
  std::string reason;
};
const char* OverrideKindName(OverrideEvent::Kind kind);

class Supervisor {
 public:
  Supervisor(const SupervisorOptions& options, double road_half_width_m);

  // Starts a new episode (no takeover, counters cleared).
  void Reset();

  struct Decision {
    bool expert_in_control = false;
    // Set when control changes hands at this step.
    std::optional<OverrideEvent> event;
  };
  // Decides who controls step `step` from the state the car is in before
  // it. Steps must be 0, 1, 2, ... in order.
  Decision Update(int64_t step, const TrueState& state);

  // Ends the episode after `step_count` steps: END(step_count) with reason
  // "episode_end" if a takeover is still running.
  std::optional<OverrideEvent> Finish(int64_t step_count);

  // Whether `state` counts as safe (see above).
  bool IsSafe(const TrueState& state) const;

  bool expert_in_control() const { return in_control_; }
  // Takeovers started this episode.
  int override_count() const { return override_count_; }

 private:
  // Why `state` is vulnerable given the current run counters, or "".
  std::string VulnerableReason(const TrueState& state) const;

  SupervisorOptions options_;
  double half_width_m_;
  bool in_control_ = false;
  int override_count_ = 0;
  // Consecutive steps on grass, stalled, and safe under the expert,
  // counting the current state.
  int grass_run_ = 0;
  int stall_run_ = 0;
  int safe_run_ = 0;
};

}  // namespace metaadapt::sim

#endif  // METAADAPT_CLIENT_SIM_OVERRIDES_H_
