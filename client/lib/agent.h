// Agent: the world-model agent of PAPER.md section 1 on the client side.
// Frame in, action out: V encodes the frame to mu_t, the state is
// s_t = [mu_t, h_{t-1}] (or mu_t for a model-free world model), the
// controller C picks argmax_a softmax(W s_t + b), and once the action that
// was actually executed is known (the agent's own, or the expert's during
// an override) M advances h with [mu_t, onehot(a_t)]. This is exactly how
// the server computes the states it trains on (WorldModel::EpisodeStates),
// so a policy sees the same states on the robot as in training.
//
// Usage, per episode:
//   agent.Reset();
//   for each frame: ASSIGN_OR_RETURN(int a, agent.Act(frame));
//                   ... execute a, or the expert's action b ...
//                   agent.Observe(executed);   // optional if a was executed
//
// Buffers are allocated at Create; Act allocates nothing. Links the model
// code alone (no gRPC: the Python extension wraps it; models.h fetches the
// messages it is made from). Not thread safe:
// one Agent per control loop. The pool (optional, not owned) parallelises V.
#ifndef METAADAPT_CLIENT_LIB_AGENT_H_
#define METAADAPT_CLIENT_LIB_AGENT_H_

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "absl/status/statusor.h"
#include "common/learning/policy.h"
#include "common/learning/standardize.h"
#include "common/thread_pool.h"
#include "common/world_model/world_model.h"
#include "metaadapt/v1/model.pb.h"
#include "metaadapt/v1/world_model.pb.h"

namespace metaadapt::client {

class Agent {
 public:
  // FAILED_PRECONDITION if the policy was trained on other states (state_dim
  // differs, or its provenance names another world-model version).
  static absl::StatusOr<std::unique_ptr<Agent>> Create(const v1::WorldModel& world_model,
                                                       const v1::Policy& policy,
                                                       ThreadPool* pool = nullptr);

  // A new episode: h = c = 0.
  void Reset();
  // rgb: CV_8UC3 (R, G, B) of the world model's frame size. INVALID_ARGUMENT
  // if the size differs. Returns the policy's action for s_t.
  absl::StatusOr<int> Act(const cv::Mat& rgb);
  // The action executed after the last Act (in [0, A)); advances M.
  // Without it, the next Act advances M with the agent's own action.
  void Observe(int executed_action);

  // s_t of the last Act (state_dim values, as the server computes it, before
  // any standardisation the policy applies) and the policy's probabilities.
  const learning::VectorF& state() const { return state_; }
  const learning::MatrixRM& probabilities() const { return probs_; }
  int state_dim() const { return model_.state_dim(); }
  int64_t world_model_version() const { return world_model_version_; }
  int64_t policy_version() const { return policy_version_; }

 private:
  Agent(world_model::WorldModel model, learning::SoftmaxPolicy policy,
        learning::StateStandardization standardization, int64_t wm_version,
        int64_t policy_version);
  void Advance(int action);

  world_model::WorldModel model_;
  learning::SoftmaxPolicy policy_;
  // The policy's state statistics (empty: it takes raw states); applied to
  // a copy of s_t, since M's next input and state() are the raw state.
  learning::StateStandardization standardization_;
  learning::VectorF policy_input_;  // s_t, standardised
  int64_t world_model_version_;
  int64_t policy_version_;
  std::vector<uint8_t> chw_;     // the preprocessed frame
  learning::MatrixRM x_;         // 1 x C H W in [0, 1]
  learning::MatrixRM h_, c_;     // 1 x hidden: M's state
  learning::MatrixRM input_;     // 1 x (Z + A)
  learning::VectorF state_;      // s_t
  learning::MatrixRM probs_;     // 1 x A
  int pending_action_ = -1;      // the last Act's action until M advanced
};

}  // namespace metaadapt::client

#endif  // METAADAPT_CLIENT_LIB_AGENT_H_
