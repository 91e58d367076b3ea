#include "common/learning/importance_weights.h"

#include <algorithm>
#include <cmath>
#include <numeric>

#include "absl/strings/str_cat.h"
#include "common/learning/kernels.h"

namespace metaadapt::learning {

using internal::ForEachBlock;
using internal::NumBlocks;

absl::string_view WeightSharingName(WeightSharing sharing) {
  switch (sharing) {
    case WeightSharing::kPerSample: return "per_sample";
    case WeightSharing::kPerEpisode: return "per_episode";
    case WeightSharing::kPerTask: return "per_task";
  }
  return "unknown";
}

absl::StatusOr<WeightLayout> WeightLayout::Make(WeightSharing sharing, const int32_t* group_ids,
                                                int64_t num_rows) {
  WeightLayout layout;
  layout.sharing_ = sharing;
  layout.num_rows_ = num_rows;
  if (sharing == WeightSharing::kPerSample) {
    layout.num_logits_ = num_rows;
    return layout;
  }
  if (group_ids == nullptr) {
    return absl::InvalidArgumentError(
        absl::StrCat("sharing: ", WeightSharingName(sharing), " needs the training rows' ",
                     sharing == WeightSharing::kPerEpisode ? "episode" : "task", " ids"));
  }
  int32_t max_id = -1;
  for (int64_t n = 0; n < num_rows; ++n) {
    if (group_ids[n] < 0) {
      return absl::InvalidArgumentError(
          absl::StrCat("group ids: must be >= 0, row ", n, " has ", group_ids[n]));
    }
    max_id = std::max(max_id, group_ids[n]);
  }
  layout.num_logits_ = int64_t{max_id} + 1;
  layout.group_size_.assign(layout.num_logits_, 0);
  layout.group_of_ = Eigen::Map<const VectorI>(group_ids, num_rows);
  for (int64_t n = 0; n < num_rows; ++n) ++layout.group_size_[group_ids[n]];
  layout.offset_.resize(num_rows);
  for (int64_t n = 0; n < num_rows; ++n) {
    // l_n = p_g - log|g|, so that softmax_n(l) = q_g / |g|.
    layout.offset_[n] = -std::log(static_cast<float>(layout.group_size_[group_ids[n]]));
  }
  return layout;
}

VectorF SampleWeights(const WeightLayout& layout, const ConstVectorRef& p) {
  const int64_t N = layout.num_rows();
  VectorF P(N);
  if (N == 0) return P;
  float l_max = -INFINITY;
  for (int64_t n = 0; n < N; ++n) {
    P[n] = p[layout.index(n)] + layout.offset(n);
    l_max = std::max(l_max, P[n]);
  }
  double Z = 0.0;
  for (int64_t n = 0; n < N; ++n) Z += (P[n] = std::exp(P[n] - l_max));
  const float inv_Z = static_cast<float>(1.0 / Z);
  P *= inv_Z;
  return P;
}

double EffectiveSampleSize(const ConstVectorRef& P) {
  double sum_sq = 0.0;
  for (int64_t n = 0; n < P.size(); ++n) sum_sq += double{P[n]} * P[n];
  return sum_sq > 0.0 ? 1.0 / sum_sq : 0.0;
}

void GradientMatcher::Evaluate(const ConstMatrixRef& S, const ConstMatrixRef& R,
                               const ConstVectorRef& g_test, const int32_t* index,
                               const float* offset, const ConstVectorRef& p, float kl_weight,
                               bool gradient) {
  const int64_t N = S.rows();
  const int d = static_cast<int>(S.cols());
  const int A = static_cast<int>(R.cols());
  const int M = A - 1;
  rows_ = N;
  P_ = workspace_->Buffer(Workspace::kMatchLogits, N);
  v_ = workspace_->Buffer(Workspace::kMatchV, N);
  const int64_t blocks = NumBlocks(N);
  // Per-block partial sums (up to 2 per block), added in block order.
  if (static_cast<int64_t>(partials_.size()) < 2 * blocks) partials_.resize(2 * blocks);
  double* partials = partials_.data();
  auto logit = [&](int64_t n) {
    return p[index != nullptr ? index[n] : n] + (offset != nullptr ? offset[n] : 0.0f);
  };

  // P = softmax(l): shifted by max_n l_n; e_n = exp(l_n - l_max) kept in P_.
  float l_max = -INFINITY;
  for (int64_t n = 0; n < N; ++n) l_max = std::max(l_max, logit(n));
  ForEachBlock(pool_, N, [&](int64_t block, int64_t begin, int64_t end) {
    double z = 0.0;
    for (int64_t n = begin; n < end; ++n) z += (P_[n] = std::exp(logit(n) - l_max));
    partials[block] = z;
  });
  double Z = 0.0;
  for (int64_t b = 0; b < blocks; ++b) Z += partials[b];
  const double log_Z = std::log(Z);

  // G^T P = [R^T diag(e) S ; R^T e] / Z: pass 1 over S.
  WeightedGradient(S, R, P_, 0.0f, &GtP_, workspace_, pool_);
  GtP_ *= static_cast<float>(1.0 / Z);
  u_ = GtP_ - g_test;  // u = G^T P - g_test
  J_ = 0.5 * u_.cast<double>().squaredNorm();

  // P_n = e_n / Z; sum P_n^2 and KL = sum P_n log(N P_n), log P_n = l_n - l_max - log Z.
  const double log_N = std::log(static_cast<double>(N));
  ForEachBlock(pool_, N, [&](int64_t block, int64_t begin, int64_t end) {
    double sum_sq = 0.0, kl = 0.0;
    for (int64_t n = begin; n < end; ++n) {
      const double P_n = P_[n] / Z;
      P_[n] = static_cast<float>(P_n);
      sum_sq += P_n * P_n;
      if (P_n > 0.0) kl += P_n * (double{logit(n)} - l_max - log_Z + log_N);
    }
    partials[2 * block] = sum_sq;
    partials[2 * block + 1] = kl;
  });
  double sum_sq = 0.0;
  kl_ = 0.0;
  for (int64_t b = 0; b < blocks; ++b) {
    sum_sq += partials[2 * b];
    kl_ += partials[2 * b + 1];
  }
  ess_ = sum_sq > 0.0 ? 1.0 / sum_sq : 0.0;
  objective_ = J_ + double{kl_weight} * kl_;
  if (!gradient) return;

  // grad_P J = G u, (G u)_n = r_n^T U_W s_n + r_n^T u_b
  //          = sum_{a < A-1} R[n, a] (U'_a . s_n) + r_n^T u_b: pass 2 over S.
  Uprime_.resize(int64_t{std::max(M, 0)} * d);
  for (int a = 0; a < M; ++a) {
    Uprime_.segment(int64_t{a} * d, d) =
        u_.segment(int64_t{a} * d, d) - u_.segment(int64_t{M} * d, d);
  }
  const float* u_b = u_.data() + int64_t{A} * d;
  float* T = workspace_->Buffer(Workspace::kMatchT, N * std::max(M, 1));
  const float log_N_f = static_cast<float>(log_N);
  const float log_Z_f = static_cast<float>(log_Z);
  ForEachBlock(pool_, N, [&](int64_t block, int64_t begin, int64_t end) {
    if (M > 0) {
      internal::RowDots(S.data() + begin * S.outerStride(), S.outerStride(), end - begin, d,
                        Uprime_.data(), M, T + begin * M, M);
    }
    double Pv = 0.0;
    for (int64_t n = begin; n < end; ++n) {
      const float* r = R.data() + n * R.outerStride();
      float v = 0.0f;
      for (int a = 0; a < M; ++a) v += r[a] * T[n * M + a];
      for (int a = 0; a < A; ++a) v += r[a] * u_b[a];
      if (kl_weight != 0.0f) {
        // grad_P KL = log(N P_n) + 1
        v += kl_weight * (logit(n) - l_max - log_Z_f + log_N_f + 1.0f);
      }
      v_[n] = v;
      Pv += double{P_[n]} * v;
    }
    partials[block] = Pv;
  });
  double Pv = 0.0;
  for (int64_t b = 0; b < blocks; ++b) Pv += partials[b];

  // grad_p = E^T (P .* (v - <P, v>))   (Eqs. 7, 8; E = I per sample)
  const float c = static_cast<float>(Pv);
  grad_p_.setZero(p.size());
  if (index == nullptr) {
    for (int64_t n = 0; n < N; ++n) grad_p_[n] = P_[n] * (v_[n] - c);
  } else {
    for (int64_t n = 0; n < N; ++n) grad_p_[index[n]] += P_[n] * (v_[n] - c);
  }
}

WeightsSummary SummarizeWeights(const ConstVectorRef& P, const int32_t* task_ids,
                                const int32_t* episode_ids, int k) {
  WeightsSummary summary;
  const int64_t N = P.size();
  summary.num_samples = N;
  summary.effective_sample_size = EffectiveSampleSize(P);
  auto mass = [&](const int32_t* ids, std::vector<double>* out) {
    if (ids == nullptr || N == 0) return;
    const int32_t max_id = *std::max_element(ids, ids + N);
    out->assign(std::max(max_id + 1, 0), 0.0);
    for (int64_t n = 0; n < N; ++n) {
      if (ids[n] >= 0) (*out)[ids[n]] += P[n];
    }
  };
  mass(task_ids, &summary.mass_per_task);
  mass(episode_ids, &summary.mass_per_episode);
  const int64_t count = std::min<int64_t>(std::max(k, 0), N);
  std::vector<int64_t> order(N);
  std::iota(order.begin(), order.end(), 0);
  auto lower = [&](int64_t x, int64_t y) { return P[x] < P[y] || (P[x] == P[y] && x < y); };
  auto higher = [&](int64_t x, int64_t y) { return P[x] > P[y] || (P[x] == P[y] && x < y); };
  std::partial_sort(order.begin(), order.begin() + count, order.end(), lower);
  summary.lowest.assign(order.begin(), order.begin() + count);
  std::partial_sort(order.begin(), order.begin() + count, order.end(), higher);
  summary.highest.assign(order.begin(), order.begin() + count);
  return summary;
}

}  // namespace metaadapt::learning
