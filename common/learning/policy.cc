#include "common/learning/policy.h"

#include <algorithm>
#include <cmath>
#include <random>

#include "absl/strings/str_cat.h"
#include "common/learning/kernels.h"

namespace metaadapt::learning {

using internal::ForEachBlock;
using internal::NumBlocks;

SoftmaxPolicy::SoftmaxPolicy(int num_actions, int state_dim)
    : num_actions_(num_actions),
      state_dim_(state_dim),
      theta_(VectorF::Zero(int64_t{num_actions} * (state_dim + 1))) {}

SoftmaxPolicy SoftmaxPolicy::Random(int num_actions, int state_dim, float stddev, uint64_t seed) {
  SoftmaxPolicy policy(num_actions, state_dim);
  std::mt19937_64 rng(seed);
  std::normal_distribution<float> normal(0.0f, stddev);
  MatrixRMMap W = policy.W();
  for (int a = 0; a < num_actions; ++a) {
    for (int j = 0; j < state_dim; ++j) W(a, j) = normal(rng);
  }
  return policy;
}

absl::StatusOr<SoftmaxPolicy> SoftmaxPolicy::FromParameters(int num_actions, int state_dim,
                                                            VectorF theta) {
  if (num_actions < 1) {
    return absl::InvalidArgumentError(absl::StrCat("num_actions: must be >= 1, got ", num_actions));
  }
  if (state_dim < 1) {
    return absl::InvalidArgumentError(absl::StrCat("state_dim: must be >= 1, got ", state_dim));
  }
  const int64_t D = int64_t{num_actions} * (state_dim + 1);
  if (theta.size() != D) {
    return absl::InvalidArgumentError(
        absl::StrCat("parameters: size must be A * (d + 1) = ", D, ", got ", theta.size()));
  }
  SoftmaxPolicy policy;
  policy.num_actions_ = num_actions;
  policy.state_dim_ = state_dim;
  policy.theta_ = std::move(theta);
  return policy;
}

void SoftmaxPolicy::Probabilities(const ConstMatrixRef& S, MatrixRM* probs,
                                  ThreadPool* pool) const {
  const int A = num_actions_;
  probs->resize(S.rows(), A);
  ConstVectorFMap bias = b();
  ForEachBlock(pool, S.rows(), [&](int64_t, int64_t begin, int64_t end) {
    internal::RowDots(S.data() + begin * S.outerStride(), S.outerStride(), end - begin, state_dim_,
                      theta_.data(), A, probs->data() + begin * A, A);
    for (int64_t n = begin; n < end; ++n) {
      float* z = probs->data() + n * A;
      float z_max = -INFINITY;
      for (int a = 0; a < A; ++a) z_max = std::max(z_max, z[a] += bias[a]);
      float sum = 0.0f;
      for (int a = 0; a < A; ++a) sum += (z[a] = std::exp(z[a] - z_max));
      for (int a = 0; a < A; ++a) z[a] /= sum;
    }
  });
}

int SoftmaxPolicy::Act(const ConstVectorRef& s) const {
  const VectorF z = W() * s + b();
  int best = 0;
  for (int a = 1; a < num_actions_; ++a) {
    if (z[a] > z[best]) best = a;
  }
  return best;
}

float* Workspace::Buffer(Slot slot, int64_t n) {
  if (buffers_.size() < static_cast<size_t>(kNumSlots)) buffers_.resize(kNumSlots);
  std::vector<float>& buffer = buffers_[slot];
  if (static_cast<int64_t>(buffer.size()) < n) buffer.resize(n);
  return buffer.data();
}

namespace internal {

namespace {

template <typename E>
ResidualSums ResidualRowsOf(const SoftmaxPolicy& policy, const E* S, int64_t lds, int64_t n,
                            const int32_t* actions, float* R, float* loss) {
  const int A = policy.num_actions();
  const int d = policy.state_dim();
  const ConstVectorFMap bias = policy.b();
  // Logits z_n = W s_n + b, written into R's rows, then replaced by r_n.
  RowDots(S, lds, n, d, policy.parameters().data(), A, R, A);
  ResidualSums sums;
  for (int64_t i = 0; i < n; ++i) {
    float* z = R + i * A;
    const int label = actions[i];
    int argmax = 0;
    for (int a = 0; a < A; ++a) {
      z[a] += bias[a];
      if (z[a] > z[argmax]) argmax = a;
    }
    const float z_max = z[argmax];
    float sum = 0.0f;
    for (int a = 0; a < A; ++a) sum += std::exp(z[a] - z_max);
    // L_n = logsumexp(z) - z[label], without forming log(pi).
    const float loss_n = z_max + std::log(sum) - z[label];
    float last = 0.0f;
    for (int a = 0; a < A; ++a) {
      z[a] = std::exp(z[a] - z_max) / sum - (a == label ? 1.0f : 0.0f);  // r_n = pi_n - y_n
      if (a < A - 1) last += z[a];
    }
    z[A - 1] = -last;  // rows of R sum to exactly 0
    if (loss != nullptr) loss[i] = loss_n;
    sums.loss += loss_n;
    sums.correct += argmax == label;
  }
  return sums;
}

}  // namespace

ResidualSums ResidualRows(const SoftmaxPolicy& policy, const float* S, int64_t lds, int64_t n,
                          const int32_t* actions, float* R, float* loss) {
  return ResidualRowsOf(policy, S, lds, n, actions, R, loss);
}
ResidualSums ResidualRows(const SoftmaxPolicy& policy, const uint16_t* S, int64_t lds, int64_t n,
                          const int32_t* actions, float* R, float* loss) {
  return ResidualRowsOf(policy, S, lds, n, actions, R, loss);
}

}  // namespace internal

Evaluation ComputeResiduals(const SoftmaxPolicy& policy, const ConstMatrixRef& S,
                            const ConstVectorIRef& actions, MatrixRM* R, VectorF* loss,
                            ThreadPool* pool) {
  const int64_t N = S.rows();
  const int A = policy.num_actions();
  R->resize(N, A);
  if (loss != nullptr) loss->resize(N);
  Evaluation evaluation;
  if (N == 0) return evaluation;
  // Per-block partial sums, added in block order (thread-count independent).
  std::vector<internal::ResidualSums> block_sums(NumBlocks(N));
  ForEachBlock(pool, N, [&](int64_t block, int64_t begin, int64_t end) {
    block_sums[block] = internal::ResidualRows(
        policy, S.data() + begin * S.outerStride(), S.outerStride(), end - begin,
        actions.data() + begin, R->data() + begin * A, loss != nullptr ? loss->data() + begin : nullptr);
  });
  double loss_sum = 0.0;
  int64_t correct = 0;
  for (const internal::ResidualSums& sums : block_sums) {
    loss_sum += sums.loss;
    correct += sums.correct;
  }
  evaluation.mean_loss = loss_sum / static_cast<double>(N);
  evaluation.accuracy = static_cast<double>(correct) / static_cast<double>(N);
  return evaluation;
}

void WeightedGradient(const ConstMatrixRef& S, const ConstMatrixRef& R, const float* w,
                      float uniform_weight, VectorF* grad, Workspace* workspace, ThreadPool* pool) {
  const int64_t N = S.rows();
  const int d = static_cast<int>(S.cols());
  const int A = static_cast<int>(R.cols());
  const int M = A - 1;  // rows 0..A-2 of the W part are accumulated; row A-1 follows
  grad->setZero(int64_t{A} * (d + 1));
  if (N == 0) return;
  const int64_t blocks = NumBlocks(N);
  // Partial of block b: [M x d accumulator of the W rows ; A entries of R^T w].
  const int64_t partial_size = int64_t{M} * d + A;
  float* C = workspace->Buffer(Workspace::kGradientCoefficients, N * std::max(M, 1));
  float* partials = workspace->Buffer(Workspace::kGradientPartials, blocks * partial_size);
  ForEachBlock(pool, N, [&](int64_t block, int64_t begin, int64_t end) {
    float* acc = partials + block * partial_size;
    float* acc_b = acc + int64_t{M} * d;
    std::fill(acc, acc + partial_size, 0.0f);
    for (int64_t n = begin; n < end; ++n) {
      const float w_n = w != nullptr ? w[n] : uniform_weight;
      const float* r = R.data() + n * R.outerStride();
      for (int a = 0; a < M; ++a) C[n * M + a] = w_n * r[a];
      for (int a = 0; a < A; ++a) acc_b[a] += w_n * r[a];
    }
    if (M > 0) {
      internal::AccumulateWeightedRows(S.data() + begin * S.outerStride(), S.outerStride(),
                                       end - begin, d, C + begin * M, M, M, acc);
    }
  });
  float* g = grad->data();
  for (int64_t b = 0; b < blocks; ++b) {
    const float* acc = partials + b * partial_size;
    for (int64_t k = 0; k < int64_t{M} * d; ++k) g[k] += acc[k];
    for (int a = 0; a < A; ++a) g[int64_t{A} * d + a] += acc[int64_t{M} * d + a];
  }
  // Row A-1 of R^T diag(w) S is minus the sum of the others.
  float* last = g + int64_t{M} * d;
  for (int a = 0; a < M; ++a) {
    for (int j = 0; j < d; ++j) last[j] -= g[int64_t{a} * d + j];
  }
}

}  // namespace metaadapt::learning
