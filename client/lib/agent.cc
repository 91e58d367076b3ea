#include "client/lib/agent.h"

#include <utility>

#include "absl/strings/str_cat.h"
#include "common/status.h"

namespace metaadapt::client {

absl::StatusOr<std::unique_ptr<Agent>> Agent::Create(const v1::WorldModel& world_model,
                                                     const v1::Policy& policy, ThreadPool* pool) {
  ASSIGN_OR_RETURN(world_model::WorldModel model,
                   world_model::WorldModel::FromProto(world_model, pool));
  if (policy.state_dim() != model.state_dim()) {
    return absl::FailedPreconditionError(absl::StrCat(
        "policy version ", policy.version(), " takes states of ", policy.state_dim(),
        " values; world model version ", world_model.version(), " makes ", model.state_dim()));
  }
  const int64_t trained_on = policy.provenance().world_model_version();
  if (trained_on != 0 && world_model.version() != 0 && trained_on != world_model.version()) {
    return absl::FailedPreconditionError(absl::StrCat(
        "policy version ", policy.version(), " was trained on world model version ", trained_on,
        ", not ", world_model.version()));
  }
  if (model.rnn() != nullptr && model.rnn()->architecture().actions != policy.action_count()) {
    return absl::FailedPreconditionError(absl::StrCat(
        "policy has ", policy.action_count(), " actions; the world model's M takes ",
        model.rnn()->architecture().actions));
  }
  learning::VectorF theta(policy.parameters_size());
  for (int i = 0; i < policy.parameters_size(); ++i) theta[i] = policy.parameters(i);
  ASSIGN_OR_RETURN(learning::SoftmaxPolicy c,
                   learning::SoftmaxPolicy::FromParameters(policy.action_count(), policy.state_dim(),
                                                           std::move(theta)));
  const v1::StateStandardization& stored = policy.state_standardization();
  ASSIGN_OR_RETURN(learning::StateStandardization z,
                   learning::StandardizationFromValues(stored.mean().data(), stored.mean_size(),
                                                       stored.scale().data(), stored.scale_size(),
                                                       policy.state_dim()));
  return std::unique_ptr<Agent>(new Agent(std::move(model), std::move(c), std::move(z),
                                          world_model.version(), policy.version()));
}

Agent::Agent(world_model::WorldModel model, learning::SoftmaxPolicy policy,
             learning::StateStandardization standardization, int64_t wm_version,
             int64_t policy_version)
    : model_(std::move(model)),
      policy_(std::move(policy)),
      standardization_(std::move(standardization)),
      world_model_version_(wm_version),
      policy_version_(policy_version) {
  chw_.resize(static_cast<size_t>(model_.input().size()));
  x_.resize(1, model_.input().size());
  if (world_model::MdnRnn* rnn = model_.rnn()) {
    h_.resize(1, rnn->architecture().hidden);
    c_.resize(1, rnn->architecture().hidden);
    input_.resize(1, rnn->input_size());
  }
  state_.resize(model_.state_dim());
  policy_input_.resize(model_.state_dim());
  probs_.resize(1, policy_.num_actions());
  Reset();
}

void Agent::Reset() {
  h_.setZero();
  c_.setZero();
  pending_action_ = -1;
}

void Agent::Advance(int action) {
  world_model::MdnRnn* rnn = model_.rnn();
  if (rnn == nullptr) return;
  // h_t from [mu_t, onehot(a_t)]: mu_t is the head of the last state.
  rnn->MakeInput(state_.data(), action, input_.data());
  rnn->Step(input_, h_, c_);
}

absl::StatusOr<int> Agent::Act(const cv::Mat& rgb) {
  if (pending_action_ >= 0) Advance(pending_action_);
  pending_action_ = -1;
  RETURN_IF_ERROR(model_.Preprocess(rgb, chw_.data()));
  world_model::ToUnitRange(chw_.data(), static_cast<int64_t>(chw_.size()), x_.data());
  world_model::Vae& vae = model_.vae();
  vae.Encode(x_);
  const int z = vae.latent();
  state_.head(z) = vae.mu().row(0).transpose();
  if (model_.rnn() != nullptr) state_.tail(h_.cols()) = h_.row(0).transpose();
  policy_input_ = state_;
  learning::StandardizeState(standardization_, policy_input_.data());
  policy_.Probabilities(learning::ConstMatrixRMMap(policy_input_.data(), 1, policy_input_.size()),
                        &probs_);
  const int action = policy_.Act(policy_input_);
  pending_action_ = action;
  return action;
}

void Agent::Observe(int executed_action) {
  if (pending_action_ < 0) return;  // no Act since the last Observe
  pending_action_ = -1;
  Advance(executed_action);
}

}  // namespace metaadapt::client
