// PolicyDriver: a learned policy from metaadapt-server driving the
// simulator, through the client library's world-model agent (client::Agent,
// PAPER.md section 1): each step's 64 x 64 observation goes through V (and
// M) to the state s_t, the controller picks the action, and the action
// actually applied (the agent's own, or the expert's during an override) is
// fed back to M. So the states are exactly those the server computes for
// the recorded episode (ModelService.ReadStates).
//
// Errors: BeginEpisode refuses an environment whose observations are not
// the frame size the world model takes (FAILED_PRECONDITION, before any
// step is taken or recorded). Should Act still fail (a frame the agent
// refuses), it returns -1 and keeps the agent's status in error(), which
// RunEpisode turns into the rollout's error (rollout.h).
//
// Thread safety: not thread-safe; one per rollout thread.
#ifndef METAADAPT_CLIENT_SIM_POLICY_DRIVER_H_
#define METAADAPT_CLIENT_SIM_POLICY_DRIVER_H_

#include <cstdint>
#include <memory>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/types/span.h"
#include "client/lib/agent.h"
#include "client/sim/rollout.h"
#include "metaadapt/v1/model.pb.h"
#include "metaadapt/v1/world_model.pb.h"

namespace metaadapt::sim {

struct PolicyDriverOptions {
  // Keep s_t of every step of the current episode (states()), e.g. to
  // compare with the server's. Off: nothing is allocated per step.
  bool keep_states = false;
};

class PolicyDriver : public Driver {
 public:
  // The agent of `world_model` and `policy` (client::Agent::Create's
  // errors: FAILED_PRECONDITION if the policy takes other states);
  // FAILED_PRECONDITION also if the policy does not choose among the
  // simulator's 5 actions.
  static absl::StatusOr<std::unique_ptr<PolicyDriver>> Create(const v1::WorldModel& world_model,
                                                              const v1::Policy& policy,
                                                              const PolicyDriverOptions& options = {});

  // agent.Reset(); FAILED_PRECONDITION if info.env's observations are not
  // the world model's frame size.
  absl::Status BeginEpisode(const EpisodeInfo& info) override;
  // agent.Act(obs.rgb), or -1 with error() set if the agent refuses it.
  int Act(const Observation64& obs, const TrueState& state) override;
  // agent.Observe(action).
  void OnApplied(int action) override;
  absl::Status error() const override { return error_; }

  const client::Agent& agent() const { return *agent_; }
  int state_dim() const { return agent_->state_dim(); }
  // Steps acted on in the current episode.
  int64_t steps() const { return steps_; }
  // With keep_states: s_k of step k of the current episode (state_dim
  // values), k < steps().
  absl::Span<const float> state(int64_t k) const {
    return absl::MakeConstSpan(states_).subspan(static_cast<size_t>(k * state_dim()), state_dim());
  }
  // With keep_states: steps() x state_dim values, row-major.
  const std::vector<float>& states() const { return states_; }

 private:
  PolicyDriver(std::unique_ptr<client::Agent> agent, int frame_width, int frame_height,
               const PolicyDriverOptions& options)
      : agent_(std::move(agent)),
        frame_width_(frame_width),
        frame_height_(frame_height),
        options_(options) {}

  std::unique_ptr<client::Agent> agent_;
  int frame_width_;
  int frame_height_;
  PolicyDriverOptions options_;
  absl::Status error_;
  int64_t steps_ = 0;
  std::vector<float> states_;
};

}  // namespace metaadapt::sim

#endif  // METAADAPT_CLIENT_SIM_POLICY_DRIVER_H_
