#include "client/sim/policy_driver.h"

#include <utility>

#include "absl/strings/str_cat.h"
#include "client/sim/car.h"
#include "common/status.h"

namespace metaadapt::sim {

absl::StatusOr<std::unique_ptr<PolicyDriver>> PolicyDriver::Create(
    const v1::WorldModel& world_model, const v1::Policy& policy,
    const PolicyDriverOptions& options) {
  if (policy.action_count() != kNumActions) {
    return absl::FailedPreconditionError(absl::StrCat(
        "policy version ", policy.version(), " chooses among ", policy.action_count(),
        " actions; the simulator has ", kNumActions));
  }
  ASSIGN_OR_RETURN(std::unique_ptr<client::Agent> agent,
                   client::Agent::Create(world_model, policy));
  return std::unique_ptr<PolicyDriver>(new PolicyDriver(
      std::move(agent), world_model.preprocessing().frame_width(),
      world_model.preprocessing().frame_height(), options));
}

absl::Status PolicyDriver::BeginEpisode(const EpisodeInfo& info) {
  agent_->Reset();
  error_ = absl::OkStatus();
  steps_ = 0;
  states_.clear();
  if (info.env != nullptr) {
    const cv::Mat& rgb = info.env->observation().rgb;
    if (rgb.cols != frame_width_ || rgb.rows != frame_height_) {
      return absl::FailedPreconditionError(absl::StrCat(
          "world model version ", agent_->world_model_version(), " takes ", frame_width_, "x",
          frame_height_, " frames; the simulator's observations are ", rgb.cols, "x", rgb.rows));
    }
  }
  return absl::OkStatus();
}

int PolicyDriver::Act(const Observation64& obs, const TrueState& state) {
  if (!error_.ok()) return -1;  // refused once: the episode cannot go on
  absl::StatusOr<int> action = agent_->Act(obs.rgb);
  if (!action.ok()) {
    error_ = std::move(action).status();
    return -1;
  }
  if (options_.keep_states) {
    const learning::VectorF& s = agent_->state();
    states_.insert(states_.end(), s.data(), s.data() + s.size());
  }
  ++steps_;
  return *action;
}

void PolicyDriver::OnApplied(int action) { agent_->Observe(action); }

}  // namespace metaadapt::sim
