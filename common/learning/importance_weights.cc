#include "common/learning/importance_weights.h"

#include <algorithm>
#include <cmath>
#include <numeric>
#include <type_traits>

#include "absl/strings/str_cat.h"
#include "common/learning/kernels.h"

namespace metaadapt::learning {

using internal::ForEachBlock;
using internal::NumBlocks;

absl::string_view MatchObjectiveName(MatchObjective objective) {
  return objective == MatchObjective::kDirection ? "direction" : "magnitude";
}

double MatchResidual(MatchObjective objective, const VectorF& m, const ConstVectorRef& g, VectorF* u) {
  if (objective == MatchObjective::kMagnitude) {
    *u = m - g;
    return 0.5 * u->cast<double>().squaredNorm();
  }
  // J = |g|^2 - |g| m.g / |m|_e with |m|_e = sqrt(|m|^2 + e^2), e = 1e-3 |g|:
  // the cosine criterion, smoothed where m -> 0 (P on samples the policy
  // already fits, r_n ~ 0), where 1 / |m| would make the step blow up.
  //   dJ/dm = (|g| / |m|_e) ((m.g / |m|_e^2) m - g), in double.
  const double gg = g.cast<double>().squaredNorm();
  if (gg == 0.0) {
    u->setZero(m.size());
    return 0.0;
  }
  const double mm_e = m.cast<double>().squaredNorm() + kDirectionEpsilon * kDirectionEpsilon * gg;
  const double mg = m.cast<double>().dot(g.cast<double>());
  const double norm_m = std::sqrt(mm_e), norm_g = std::sqrt(gg);
  const double k = norm_g / norm_m;
  *u = (static_cast<float>(k * mg / mm_e) * m - static_cast<float>(k) * g).eval();
  return gg - norm_g * mg / norm_m;
}

double MatchScale(MatchObjective objective, const VectorF& m, const ConstVectorRef& g) {
  if (objective == MatchObjective::kMagnitude) return 1.0;
  const double mm = m.cast<double>().squaredNorm();
  if (mm == 0.0) return 0.0;
  return std::max(0.0, m.cast<double>().dot(g.cast<double>()) / mm);
}

namespace {
// NormalizeGradientRows for either precision of S.
template <typename Row>
void NormalizeRows(const Row* S, int64_t lds, int64_t rows, int d, int A, float* R) {
  for (int64_t n = 0; n < rows; ++n) {
    const Row* s = S + n * lds;
    double ss = 1.0;  // ||[s_n, 1]||^2: the bias's input is 1
    for (int j = 0; j < d; ++j) {
      double x;
      if constexpr (std::is_same_v<Row, uint16_t>) {
        x = internal::Bf16ToFloat(s[j]);
      } else {
        x = s[j];
      }
      ss += x * x;
    }
    float* r = R + n * A;
    double rr = 0.0;
    for (int a = 0; a < A; ++a) rr += double{r[a]} * r[a];
    // ||g_n|| = ||r_n|| ||[s_n, 1]||, with ||r_n|| floored (kGradientNormFloor).
    const double scale = 1.0 / (std::max(std::sqrt(rr), kGradientNormFloor) * std::sqrt(ss));
    double sum = 0.0;
    for (int a = 0; a + 1 < A; ++a) {
      r[a] = static_cast<float>(r[a] * scale);
      sum += r[a];
    }
    if (A > 0) r[A - 1] = static_cast<float>(-sum);  // rows of R keep summing to exactly 0
  }
}
}  // namespace

void NormalizeGradientRows(const float* S, int64_t lds, int64_t rows, int d, int A, float* R) {
  NormalizeRows(S, lds, rows, d, A, R);
}
void NormalizeGradientRows(const uint16_t* S, int64_t lds, int64_t rows, int d, int A, float* R) {
  NormalizeRows(S, lds, rows, d, A, R);
}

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
  J_ = MatchResidual(objective_kind_, GtP_, g_test, &u_);  // u = G^T P - g_test (kMagnitude)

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

namespace {

// Rows per sub-block of a fused pass: a sub-block's rows of S (at d = 288,
// 295 KB) stay in L2 between the two kernels that read them.
constexpr int64_t kSubBlockRows = 256;

}  // namespace

Bf16States Bf16States::From(const ConstMatrixRef& S) {
  Bf16States out;
  out.rows = S.rows();
  out.cols = static_cast<int>(S.cols());
  out.values.resize(out.rows * out.cols);
  for (int64_t n = 0; n < out.rows; ++n) {
    for (int j = 0; j < out.cols; ++j) out.values[n * out.cols + j] = internal::ToBf16(S(n, j));
  }
  return out;
}

void Bf16States::Gather(const Bf16States& from, const int64_t* rows_in, int64_t count) {
  rows = count;
  cols = from.cols;
  values.resize(count * cols);
  for (int64_t i = 0; i < count; ++i) {
    std::copy_n(from.values.data() + rows_in[i] * cols, cols, values.data() + i * cols);
  }
}

Evaluation SinglePassWeights::Begin(const SoftmaxPolicy& phi, const ConstMatrixRef& S,
                                    const ConstVectorIRef& actions, const int32_t* index,
                                    const ConstVectorRef& g_test, float kl_weight, VectorF* p,
                                    MatrixRM* R, VectorF* loss) {
  S_ = S.data();
  S16_ = nullptr;
  lds_ = S.outerStride();
  rows_ = S.rows();
  d_ = static_cast<int>(S.cols());
  return BeginRows(phi, actions, index, g_test, kl_weight, p, R, loss);
}

Evaluation SinglePassWeights::Begin(const SoftmaxPolicy& phi, const Bf16States& S,
                                    const ConstVectorIRef& actions, const int32_t* index,
                                    const ConstVectorRef& g_test, float kl_weight, VectorF* p,
                                    MatrixRM* R, VectorF* loss) {
  S_ = nullptr;
  S16_ = S.values.data();
  lds_ = S.cols;
  rows_ = S.rows;
  d_ = S.cols;
  return BeginRows(phi, actions, index, g_test, kl_weight, p, R, loss);
}

Evaluation SinglePassWeights::BeginRows(const SoftmaxPolicy& phi, const ConstVectorIRef& actions,
                                        const int32_t* index, const ConstVectorRef& g_test,
                                        float kl_weight, VectorF* p, MatrixRM* R, VectorF* loss) {
  A_ = phi.num_actions();
  index_ = index;
  p_ = p->data();
  g_test_ = g_test;
  kl_weight_ = kl_weight;
  R->resize(rows_, A_);
  if (loss != nullptr) loss->resize(rows_);
  R_ = R->data();
  const int M = std::max(A_ - 1, 0);
  const int64_t blocks = NumBlocks(rows_);
  L_ = workspace_->Buffer(Workspace::kSinglePassLogits, rows_);
  C_ = workspace_->Buffer(Workspace::kSinglePassCoefficients, rows_ * std::max(M, 1));
  T_ = workspace_->Buffer(Workspace::kSinglePassT, rows_ * std::max(M, 1));
  acc_ = workspace_->Buffer(Workspace::kSinglePassPartials, blocks * (int64_t{M} * d_ + A_));
  blocks_.assign(blocks, BlockSums());
  residual_sums_.assign(blocks, internal::ResidualSums());
  float* R_rows = R->data();
  float* loss_rows = loss != nullptr ? loss->data() : nullptr;
  ForEachBlock(pool_, rows_, [&](int64_t block, int64_t begin, int64_t end) {
    for (int64_t s = begin; s < end; s += kSubBlockRows) {
      const int64_t e = std::min(end, s + kSubBlockRows);
      // r_n at phi (ComputeResiduals' rows), then, with s_n still in cache,
      // their share of G^T P at the current logits.
      float* loss_out = loss_rows != nullptr ? loss_rows + s : nullptr;
      const internal::ResidualSums sums =
          S16_ != nullptr ? internal::ResidualRows(phi, S16_ + s * lds_, lds_, e - s,
                                                   actions.data() + s, R_rows + s * A_, loss_out)
                          : internal::ResidualRows(phi, S_ + s * lds_, lds_, e - s,
                                                   actions.data() + s, R_rows + s * A_, loss_out);
      residual_sums_[block].loss += sums.loss;
      residual_sums_[block].correct += sums.correct;
      if (normalize_) {
        if (S16_ != nullptr) {
          NormalizeGradientRows(S16_ + s * lds_, lds_, e - s, d_, A_, R_rows + s * A_);
        } else {
          NormalizeGradientRows(S_ + s * lds_, lds_, e - s, d_, A_, R_rows + s * A_);
        }
      }
      for (int64_t n = s; n < e; ++n) {
        if (n + kSubBlockRows < end) PrefetchNextRow(n + kSubBlockRows);
        L_[n] = p_[index_ != nullptr ? index_[n] : n];
      }
      AccumulateRows(block, s, e);
    }
  });
  Finish();
  Evaluation evaluation;
  double loss_sum = 0.0;
  int64_t correct = 0;
  for (const internal::ResidualSums& sums : residual_sums_) {
    loss_sum += sums.loss;
    correct += sums.correct;
  }
  if (rows_ > 0) {
    evaluation.mean_loss = loss_sum / static_cast<double>(rows_);
    evaluation.accuracy = static_cast<double>(correct) / static_cast<double>(rows_);
  }
  return evaluation;
}

void SinglePassWeights::Step(float gamma) {
  const int A = A_;
  const int M = std::max(A - 1, 0);
  const int d = d_;
  const float* u_b = u_.data() + int64_t{A} * d;
  const float m = m_;
  const float log_Z = static_cast<float>(std::log(Z_));
  const float log_N = static_cast<float>(std::log(static_cast<double>(rows_)));
  const float c = static_cast<float>(Pv_);
  blocks_.assign(blocks_.size(), BlockSums());
  ForEachBlock(pool_, rows_, [&](int64_t block, int64_t begin, int64_t end) {
    for (int64_t s = begin; s < end; s += kSubBlockRows) {
      const int64_t e = std::min(end, s + kSubBlockRows);
      // (G u)_n = sum_{a < A-1} R[n, a] (U'_a . s_n) + r_n^T u_b
      if (M > 0 && S16_ != nullptr) {
        internal::RowDots(S16_ + s * lds_, lds_, e - s, d, Uprime_.data(), M, T_ + s * M, M);
      } else if (M > 0) {
        internal::RowDots(S_ + s * lds_, lds_, e - s, d, Uprime_.data(), M, T_ + s * M, M);
      }
      // log P_n at the previous logits, then P_n, exponentiated together
      // (Eigen's vectorised exp).
      const int64_t count = e - s;
      float log_P[kSubBlockRows];
      float P[kSubBlockRows];
      for (int64_t i = 0; i < count; ++i) log_P[i] = L_[s + i] - m - log_Z;
      Eigen::Map<Eigen::ArrayXf>(P, count) = Eigen::Map<const Eigen::ArrayXf>(log_P, count).exp();
      for (int64_t i = 0; i < count; ++i) {
        const int64_t n = s + i;
        // The next sub-block's rows, one per row of this one, so that they
        // arrive while this one is worked on.
        if (n + kSubBlockRows < end) PrefetchNextRow(n + kSubBlockRows);
        const float* r = R_ + n * A;
        float v = 0.0f;
        for (int a = 0; a < M; ++a) v += r[a] * T_[n * M + a];
        for (int a = 0; a < A; ++a) v += r[a] * u_b[a];
        if (kl_weight_ != 0.0f) v += kl_weight_ * (log_P[i] + log_N + 1.0f);  // grad_P KL = log(N P_n) + 1
        // grad_p = P .* (v - <P, v>)   (Eqs. 7, 8); row n owns its logit.
        const float grad_p = P[i] * (v - c);
        const int64_t k = index_ != nullptr ? index_[n] : n;
        p_[k] -= gamma * grad_p;
        L_[n] = p_[k];
      }
      AccumulateRows(block, s, e);
    }
  });
  Finish();
}

void SinglePassWeights::AccumulateRows(int64_t block, int64_t begin, int64_t end) {
  const int A = A_;
  const int M = std::max(A - 1, 0);
  const int64_t partial_size = int64_t{M} * d_ + A;
  float* acc = acc_ + block * partial_size;
  BlockSums& sums = blocks_[block];
  if (begin == block * internal::kBlockRows) std::fill(acc, acc + partial_size, 0.0f);
  float sub_max = -INFINITY;
  for (int64_t n = begin; n < end; ++n) sub_max = std::max(sub_max, L_[n]);
  if (sub_max > sums.m) {
    // The running max rises: rescale what the block has so far to it
    // (nothing yet if this is the block's first sub-block).
    if (sums.Z > 0.0) {
      const float f = std::exp(sums.m - sub_max);
      for (int64_t k = 0; k < partial_size; ++k) acc[k] *= f;
      sums.W1 = f * (sums.W1 + double{sums.m - sub_max} * sums.Z);
      sums.Z *= f;
      sums.W2 *= double{f} * f;
    }
    sums.m = sub_max;
  }
  float* acc_b = acc + int64_t{M} * d_;
  const int64_t count = end - begin;
  float weights[kSubBlockRows];  // w_n = exp(l_n - m), vectorised
  Eigen::Map<Eigen::ArrayXf>(weights, count) =
      (Eigen::Map<const Eigen::ArrayXf>(L_ + begin, count) - sums.m).exp();
  for (int64_t n = begin; n < end; ++n) {
    const float w = weights[n - begin];
    const float* r = R_ + n * A;
    for (int a = 0; a < M; ++a) C_[n * M + a] = w * r[a];
    for (int a = 0; a < A; ++a) acc_b[a] += w * r[a];
    sums.Z += w;
    sums.W1 += double{w} * (L_[n] - sums.m);
    sums.W2 += double{w} * w;
  }
  if (M > 0 && S16_ != nullptr) {
    internal::AccumulateWeightedRows(S16_ + begin * lds_, lds_, end - begin, d_, C_ + begin * M, M,
                                     M, acc);
  } else if (M > 0) {
    internal::AccumulateWeightedRows(S_ + begin * lds_, lds_, end - begin, d_, C_ + begin * M, M, M,
                                     acc);
  }
}

void SinglePassWeights::Finish() {
  const int A = A_;
  const int M = std::max(A - 1, 0);
  const int d = d_;
  const int64_t partial_size = int64_t{M} * d + A;
  float m = -INFINITY;
  for (const BlockSums& b : blocks_) m = std::max(m, b.m);
  // Blocks in order, each scaled from its own max to the common one.
  double Z = 0.0, W1 = 0.0, W2 = 0.0;
  GtP_.setZero(int64_t{A} * (d + 1));
  float* g = GtP_.data();
  for (size_t b = 0; b < blocks_.size(); ++b) {
    const BlockSums& sums = blocks_[b];
    if (sums.Z == 0.0) continue;
    const float f = std::exp(sums.m - m);
    Z += f * sums.Z;
    W1 += f * (sums.W1 + double{sums.m - m} * sums.Z);
    W2 += double{f} * f * sums.W2;
    const float* acc = acc_ + b * partial_size;
    for (int64_t k = 0; k < int64_t{M} * d; ++k) g[k] += f * acc[k];
    for (int a = 0; a < A; ++a) g[int64_t{A} * d + a] += f * acc[int64_t{M} * d + a];
  }
  m_ = m;
  Z_ = Z;
  // G^T P = [R^T diag(w) S ; R^T w] / Z; row A-1 of the W part is minus the
  // sum of the others (rows of R sum to 0).
  GtP_ *= static_cast<float>(1.0 / Z);
  float* last = g + int64_t{M} * d;
  for (int a = 0; a < M; ++a) {
    for (int j = 0; j < d; ++j) last[j] -= g[int64_t{a} * d + j];
  }
  J_ = MatchResidual(objective_kind_, GtP_, g_test_, &u_);
  // KL = sum P_n log(N P_n) = W1 / Z - log Z + log N; ESS = Z^2 / W2.
  kl_ = W1 / Z - std::log(Z) + std::log(static_cast<double>(rows_));
  ess_ = W2 > 0.0 ? Z * Z / W2 : 0.0;
  // For the next Step: U'_a = U_W[a] - U_W[A-1] and <P, v>.
  Uprime_.resize(int64_t{M} * d);
  for (int a = 0; a < M; ++a) {
    Uprime_.segment(int64_t{a} * d, d) = u_.segment(int64_t{a} * d, d) - u_.segment(int64_t{M} * d, d);
  }
  Pv_ = u_.cast<double>().dot(GtP_.cast<double>()) + double{kl_weight_} * (kl_ + 1.0);
}

void SinglePassWeights::P(VectorF* P) const {
  P->resize(rows_);
  const double inv_Z = 1.0 / Z_;
  for (int64_t n = 0; n < rows_; ++n) (*P)[n] = static_cast<float>(std::exp(double{L_[n]} - m_) * inv_Z);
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
