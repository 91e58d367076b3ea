// The controller C of PAPER.md section 1: a linear softmax policy over A
// discrete actions, f(s) = softmax(W s + b), and the per-sample quantities
// the paper's importance weights are built from (PAPER.md section 2):
//
//   L_n(phi) = -log f(s_n)[a_n]                      (negative log-likelihood)
//   r_n      = pi_n - y_n,  pi_n = f(s_n), y_n = onehot(a_n)
//   g_n      = dL_n/dtheta = [ r_n s_n^T , r_n ]      (an outer product)
//
// Parameter layout (theta, and every D-vector: g_n, G^T P, g_test):
//   theta = [ vec_rowmajor(W) ; b ],  D = A * (d + 1),
//   theta[a * d + j] = W(a, j),  theta[A * d + a] = b(a).
// so that a D-vector reshaped as the first A*d entries in row-major order
// is an A x d matrix aligned with W.
//
// G (N x D, row n is g_n) is never formed: sum_n w_n g_n = [R^T diag(w) S,
// R^T w] is one pass over S (WeightedGradient).
#ifndef METAADAPT_COMMON_LEARNING_POLICY_H_
#define METAADAPT_COMMON_LEARNING_POLICY_H_

#include <cstdint>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "common/learning/eigen.h"
#include "common/thread_pool.h"

namespace metaadapt::learning {

// Threads: every function taking `ThreadPool* pool` runs its passes over S
// on the pool's workers plus the calling thread (pool->size() + 1 ways), or
// on the calling thread alone if pool is null. Results do not depend on the
// number of threads (fixed row blocks, reduced in order: kernels.h).

class SoftmaxPolicy {
 public:
  SoftmaxPolicy() = default;
  // W = 0, b = 0: the uniform policy.
  SoftmaxPolicy(int num_actions, int state_dim);
  // W(a, j) ~ N(0, stddev^2), b = 0; deterministic given seed.
  static SoftmaxPolicy Random(int num_actions, int state_dim, float stddev, uint64_t seed);
  // theta in the layout above; size must be A * (d + 1).
  static absl::StatusOr<SoftmaxPolicy> FromParameters(int num_actions, int state_dim,
                                                      VectorF theta);

  int num_actions() const { return num_actions_; }
  int state_dim() const { return state_dim_; }
  int64_t num_parameters() const { return theta_.size(); }

  const VectorF& parameters() const { return theta_; }
  VectorF& mutable_parameters() { return theta_; }
  // W: A x d and b: A, views into parameters().
  ConstMatrixRMMap W() const { return {theta_.data(), num_actions_, state_dim_}; }
  MatrixRMMap W() { return {theta_.data(), num_actions_, state_dim_}; }
  ConstVectorFMap b() const {
    return {theta_.data() + int64_t{num_actions_} * state_dim_, num_actions_};
  }
  VectorFMap b() { return {theta_.data() + int64_t{num_actions_} * state_dim_, num_actions_}; }

  // probs: N x A, row n is f(s_n); S: N x d. Stable softmax (max shifted).
  void Probabilities(const ConstMatrixRef& S, MatrixRM* probs, ThreadPool* pool = nullptr) const;
  // argmax_a f(s)[a] for one state s (d); ties go to the lowest action.
  int Act(const ConstVectorRef& s) const;

 private:
  int num_actions_ = 0;
  int state_dim_ = 0;
  VectorF theta_;  // theta = [vec_rowmajor(W); b], D = A (d + 1)
};

// Scratch buffers the passes over S reuse, so that nothing N-sized is
// allocated in a training loop (first-touch page faults cost ~12 us per
// 4 KiB page on the project's machines). Buffers only grow. Not thread
// safe: one per job.
class Workspace {
 public:
  // Which function owns a buffer: one slot per use, so that nested calls
  // (the importance-weight step calls WeightedGradient) never share one.
  enum Slot : int {
    kGradientCoefficients = 0,  // WeightedGradient: C = diag(w) R, N x
    kGradientPartials,          // WeightedGradient: per-block partial sums
    kMatchLogits,               // importance weights: l_n, then P_n
    kMatchV,                    // importance weights: v_n = (grad_P J)_n
    kMatchT,                    // importance weights: T = S U'^T, N x
    kSinglePassLogits,          // SinglePassWeights: l_n
    kSinglePassCoefficients,    // SinglePassWeights: w_n r_n, N x
    kSinglePassT,               // SinglePassWeights: U' s_n, N x
    kSinglePassPartials,        // SinglePassWeights: per-block accumulators
    kNumSlots
  };
  // A float buffer of at least n entries for `slot`. Buffers only grow
  // (contents survive growth); the pointer is valid until the next call
  // with the same slot.
  float* Buffer(Slot slot, int64_t n);

 private:
  std::vector<std::vector<float>> buffers_;
};

// Mean loss and accuracy over a batch.
struct Evaluation {
  double mean_loss = 0.0;  // (1/N) sum_n L_n
  double accuracy = 0.0;   // fraction of n with argmax_a pi_n[a] == a_n
};

// At the policy's parameters, for the batch S: N x d, actions a: N:
//   R: N x A, row n is r_n = pi_n - y_n. The last column is written as
//      minus the sum of the others, so each row sums to exactly 0 as the
//      fast passes (WeightedGradient, importance_weights.cc) assume.
//   loss (optional): N, loss[n] = L_n.
// Returns the mean loss and the accuracy. Requires 0 <= a_n < A.
Evaluation ComputeResiduals(const SoftmaxPolicy& policy, const ConstMatrixRef& S,
                            const ConstVectorIRef& actions, MatrixRM* R, VectorF* loss,
                            ThreadPool* pool = nullptr);

// grad (D) = sum_n w_n g_n = [vec_rowmajor(R^T diag(w) S) ; R^T w], Eq. 4.
// S: N x d; R: N x A, rows summing to 0 (as ComputeResiduals writes them);
// w: N. If w is null every w_n = uniform_weight (e.g. 1/N: the mean
// gradient). One pass over S: A - 1 multiply-adds per element (the row of
// action A - 1 is minus the sum of the others, since rows of R sum to 0).
void WeightedGradient(const ConstMatrixRef& S, const ConstMatrixRef& R, const float* w,
                      float uniform_weight, VectorF* grad, Workspace* workspace,
                      ThreadPool* pool = nullptr);

namespace internal {

// ComputeResiduals on n consecutive rows, for passes that fuse it with more
// work on the same rows while they are in cache (importance_weights.cc).
// S: n x d with row stride lds; actions: n; R: n x A (contiguous); loss: n
// or null. Returns the rows' summed loss and correct count.
struct ResidualSums {
  double loss = 0.0;
  int64_t correct = 0;
};
ResidualSums ResidualRows(const SoftmaxPolicy& policy, const float* S, int64_t lds, int64_t n,
                          const int32_t* actions, float* R, float* loss);
// The same over S stored as bfloat16 (kernels.h).
ResidualSums ResidualRows(const SoftmaxPolicy& policy, const uint16_t* S, int64_t lds, int64_t n,
                          const int32_t* actions, float* R, float* loss);

}  // namespace internal
}  // namespace metaadapt::learning

#endif  // METAADAPT_COMMON_LEARNING_POLICY_H_
