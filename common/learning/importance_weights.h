// Importance weights over the training demonstrations: PAPER.md section 3,
// the paper's Eqs. 3 to 8 (Lekkala, Abu-El-Haija, Itti, arXiv 1911.10322).
//
// The weights are a distribution P over the rows of D_train, P = softmax(p).
// They are fitted so that the P-weighted training gradient matches the test
// gradient at the current policy phi:
//
//   J(P, phi) = 1/2 || G^T P - g_test ||^2                       (Eq. 5)
//   grad_P J  = G (G^T P - g_test)                               (Eq. 6)
//   grad_p J  = (diag(P) - P P^T) grad_P J = P .* (v - <P, v>)   (Eqs. 7, 8)
//
// G (N x D, row n is g_n = [r_n s_n^T, r_n]) is never formed. With
// u = G^T P - g_test reshaped as [U_W (A x d); u_b (A)]:
//   G^T P     = [R^T diag(P) S ; R^T P]                      (one pass over S)
//   (G u)_n   = r_n^T U_W s_n + r_n^T u_b                    (one pass over S)
// and the N x N Jacobian is applied in O(N). Because every r_n sums to 0,
// both passes run over A - 1 actions (the last row of U_W enters as
// U_W[a] - U_W[A-1]).
//
// Beyond the paper (defaults off):
//  - Weight sharing. One logit per group (training episode or task) instead
//    of per sample: q = softmax_g(p_g) over the non-empty groups, and
//    P_n = q_{g(n)} / |g(n)|: a group's mass is spread evenly over its
//    samples. Equivalently P = softmax_n(l_n) with l_n = p_{g(n)} - log|g(n)|,
//    which is how it is computed; per-sample weights are the case g(n) = n.
//    grad_p = E^T (P .* (v - <P, v>)), E the N x G membership matrix: the
//    per-row gradient summed over each group's rows.
//  - A KL-to-uniform penalty kl_weight * KL(P || uniform), KL(P || U) =
//    sum_n P_n log(N P_n) = log N - H(P): the same as an entropy bonus, up
//    to a constant. grad_P KL = log(N P_n) + 1 (the +1 cancels through the
//    softmax). It pulls P towards uniform and so raises the effective sample
//    size 1 / sum_n P_n^2.
//  - Minibatches of D_train: the rows B of a minibatch get the conditional
//    distribution P^B = softmax_{n in B}(l_n); J, the penalty (with N = |B|)
//    and the gradients are those of the minibatch, and only the logits of
//    its rows move.
#ifndef METAADAPT_COMMON_LEARNING_IMPORTANCE_WEIGHTS_H_
#define METAADAPT_COMMON_LEARNING_IMPORTANCE_WEIGHTS_H_

#include <cmath>
#include <cstdint>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "common/learning/eigen.h"
#include "common/learning/kernels.h"
#include "common/learning/policy.h"
#include "common/thread_pool.h"

namespace metaadapt::learning {

enum class WeightSharing {
  kPerSample,   // one logit per training sample: the paper's
  kPerEpisode,  // one logit per training episode
  kPerTask,     // one logit per training task
};
absl::string_view WeightSharingName(WeightSharing sharing);

// What P is fitted to match.
//  - kMagnitude: J = 1/2 || G^T P - g_test ||^2, the paper's (Eq. 5).
//  - kDirection (beyond the paper): J = ||g_test||^2 (1 - cos(G^T P,
//    g_test)), the minimum over a free scale c >= 0 of 1/2 || c G^T P -
//    g_test ||^2 made smooth where c would hit 0. A convex combination of
//    training gradients is bounded by the largest ||g_n|| while g_test is
//    typically far larger (PAPER.md section 7), so matching the magnitude
//    collapses P onto a few samples; matching the direction does not ask
//    for it. With m = G^T P, dJ/dm = (||g_test|| / ||m||) (proj_m g_test -
//    g_test), which takes the place of u = m - g_test in Eqs. 6 to 8 (and
//    makes <P, v> = u . m = 0). The policy step then uses c* G^T P, c* =
//    max(0, <m, g_test> / ||m||^2), the least-squares multiple of the
//    weighted training gradient closest to g_test (MatchScale).
//    |m| is smoothed to sqrt(|m|^2 + e^2), e = kDirectionEpsilon |g_test|,
//    since P on samples the policy already fits (r_n ~ 0) drives m to 0,
//    where the exact criterion's gradient grows as 1 / |m|.
enum class MatchObjective { kMagnitude, kDirection };
inline constexpr double kDirectionEpsilon = 1e-3;
absl::string_view MatchObjectiveName(MatchObjective objective);

// u = dJ/dm at m = G^T P (m - g_test for kMagnitude, above for kDirection);
// returns J. m, g: D entries; u is resized. m = 0 with kDirection: u =
// -g / e (the direction to grow m in), J = ||g||^2; g = 0: u = 0, J = 0.
double MatchResidual(MatchObjective objective, const VectorF& m, const ConstVectorRef& g, VectorF* u);
// The phi step's multiple of G^T P: 1 for kMagnitude, c* for kDirection.
double MatchScale(MatchObjective objective, const VectorF& m, const ConstVectorRef& g);

// Normalised per-sample gradients (beyond the paper): each
// g_n = [r_n s_n^T, r_n] is replaced by g_n / ||g_n||, so that P weighs
// the directions of the training gradients and not their sizes (a sample
// the policy fits badly no longer outweighs the rest by its residual).
// ||g_n|| = ||r_n|| sqrt(||s_n||^2 + 1), so the rescaling is of r_n alone
// and the factored passes are unchanged; rows keep summing to 0. ||r_n||
// is floored at kGradientNormFloor: a sample the policy fits to float
// precision (r_n's entries underflow as the logits grow) has no direction
// worth a unit vector, and 1 / ||g_n|| would overflow float there (an
// Adapt then diverged to NaN); such a g_n is shrunk, not blown up, and
// g_n = 0 stays 0. S: rows x d (leading dimension lds, float32 or
// bfloat16); R: rows x A, row-major, rescaled in place.
inline constexpr double kGradientNormFloor = 1e-6;
void NormalizeGradientRows(const float* S, int64_t lds, int64_t rows, int d, int A, float* R);
void NormalizeGradientRows(const uint16_t* S, int64_t lds, int64_t rows, int d, int A, float* R);

// How the rows of D_train map to logits.
class WeightLayout {
 public:
  // Per sample: num_logits = N. Shared: group_ids (N entries, each in
  // [0, G)) says which logit row n uses, num_logits = G = max id + 1; ids
  // without rows are allowed (their logits are never used or moved).
  static absl::StatusOr<WeightLayout> Make(WeightSharing sharing, const int32_t* group_ids,
                                           int64_t num_rows);

  WeightSharing sharing() const { return sharing_; }
  bool shared() const { return sharing_ != WeightSharing::kPerSample; }
  int64_t num_rows() const { return num_rows_; }
  int64_t num_logits() const { return num_logits_; }
  // Row n uses logit index(n) with offset(n): l_n = p[index(n)] + offset(n).
  int32_t index(int64_t n) const { return shared() ? group_of_[n] : static_cast<int32_t>(n); }
  float offset(int64_t n) const { return shared() ? offset_[n] : 0.0f; }
  // Shared only (empty otherwise): N entries each.
  const VectorI& group_of() const { return group_of_; }
  const VectorF& offsets() const { return offset_; }  // offset_n = -log |g(n)|
  // Shared only: G entries, the number of rows per group.
  const std::vector<int64_t>& group_sizes() const { return group_size_; }

 private:
  WeightSharing sharing_ = WeightSharing::kPerSample;
  int64_t num_rows_ = 0;
  int64_t num_logits_ = 0;
  VectorI group_of_;
  VectorF offset_;
  std::vector<int64_t> group_size_;
};

// The importance weights of one test task: the caller owns them and keeps
// them across outer iterations and trials ([choice] in PAPER.md section 3).
//
// p is indexed by training row (per sample) or group id (shared). D_train
// may only grow between calls, by appending rows (rows keep their index):
// logits of new rows or groups start at 0, the paper's initial value, i.e.
// a new sample enters with the weight a sample had before any adaptation,
// relative to the current normaliser. Shrinking D_train, or changing the
// sharing, needs fresh weights (an empty p).
struct ImportanceWeights {
  WeightSharing sharing = WeightSharing::kPerSample;
  VectorF p;  // logits: N (per sample) or G (shared); empty = all 0
};

// 1 / sum_n P_n^2: N for uniform P, 1 when P is on one sample.
double EffectiveSampleSize(const ConstVectorRef& P);

// J, the penalty and their gradients, Eqs. 5 to 8 in factored form over
// the rows of S. One object per job: it owns the output buffers and uses
// `workspace` for scratch; not thread safe.
class GradientMatcher {
 public:
  // pool may be null (calling thread only); workspace must outlive this.
  GradientMatcher(ThreadPool* pool, Workspace* workspace) : pool_(pool), workspace_(workspace) {}
  // What J is (default: the paper's); applies from the next Evaluate.
  void set_objective(MatchObjective objective) { objective_kind_ = objective; }

  // At P = softmax_n(l_n), l_n = p[index[n]] + offset[n] over the n rows:
  //   S: n x d, row n is s_n;  R: n x A, row n is r_n (rows sum to 0, as
  //   ComputeResiduals writes them);  g_test: D = A (d + 1);
  //   index: n logit indices into p (null: row n uses p[n]);
  //   offset: n (null: 0);  p: logits.
  // Computes J, the penalty, the ESS and G^T P; with `gradient`, also
  // grad_P (the gradient of J + kl_weight * KL w.r.t. P, n entries) and
  // grad_p (w.r.t. the logits, p.size() entries; 0 for logits no row uses).
  // Cost: 1 pass over S without gradient, 2 with.
  void Evaluate(const ConstMatrixRef& S, const ConstMatrixRef& R, const ConstVectorRef& g_test,
                const int32_t* index, const float* offset, const ConstVectorRef& p, float kl_weight,
                bool gradient);

  double J() const { return J_; }                         // 1/2 ||G^T P - g_test||^2
  double kl() const { return kl_; }                       // KL(P || uniform) = sum P_n log(n P_n)
  double objective() const { return objective_; }         // J + kl_weight * KL
  double effective_sample_size() const { return ess_; }   // 1 / sum P_n^2
  const VectorF& GtP() const { return GtP_; }             // G^T P (D)
  ConstVectorFMap P() const { return {P_, rows_}; }       // n
  ConstVectorFMap grad_P() const { return {v_, rows_}; }  // n, with `gradient`
  const VectorF& grad_p() const { return grad_p_; }       // p.size(), with `gradient`

 private:
  ThreadPool* pool_;
  Workspace* workspace_;
  int64_t rows_ = 0;
  float* P_ = nullptr;  // in workspace_: P_n
  float* v_ = nullptr;  // in workspace_: v_n = (grad_P objective)_n
  MatchObjective objective_kind_ = MatchObjective::kMagnitude;
  double J_ = 0.0;
  double kl_ = 0.0;
  double objective_ = 0.0;
  double ess_ = 0.0;
  VectorF GtP_;                   // G^T P
  VectorF u_;                     // u = G^T P - g_test
  VectorF Uprime_;                // U'_a = U_W[a] - U_W[A-1], a < A-1: x d
  VectorF grad_p_;                // grad_p objective
  std::vector<double> partials_;  // per-block partial sums
};

// Per-sample weights with one pass over S per p-step: the
// updates of GradientMatcher followed by p <- p - gamma grad_p, rearranged
// (not approximated) by three identities, so that the pass that moves p
// also yields the next step's G^T P:
//   <P, v>         = u . G^T P          (v = G u, u = G^T P - g_test; Eq. 8's <P, v>)
//   <P, grad_P KL> = KL + 1
//   G^T P'         = (sum_n w_n g_n) / sum_n w_n,   w_n = exp(l'_n - m)
// Row n's step needs only s_n, r_n and scalars of the previous pass; while
// s_n is in cache its share of the next G^T P is added. The softmax is
// accumulated online per block of rows (a running max m; accumulators
// rescaled when it rises), and blocks combine in block order, so results do
// not depend on the number of threads.
//
// One outer iteration: Begin (r_n at phi and G^T P at the current logits,
// one pass), then Step() K times (one pass each); GtP() is then
// sum_n P_n g_n for the phi step. K + 1 passes over S instead of the
// 2K + 2 of ComputeResiduals + K x Evaluate(gradient) + Evaluate.
//
// Only per-sample weights (each row its own logit): with shared logits a
// group's step needs all its rows first, so AdaptWeighted keeps
// GradientMatcher for them. One object per job; not thread safe; S, the
// actions, `index` and *p must stay valid from Begin to the last Step.
// States stored as bfloat16 for SinglePassWeights' passes (an Adapt
// option, off by default): half the bytes per pass over S, products and
// sums still in float32; each s_n[j] is rounded to 8 significant bits.
struct Bf16States {
  std::vector<uint16_t> values;  // rows x cols, row-major
  int64_t rows = 0;
  int cols = 0;
  // Rounds every entry of S (n x d) to the nearest bfloat16.
  static Bf16States From(const ConstMatrixRef& S);
  // Rows `rows` of `from`, in that order (a minibatch), into this (resized).
  void Gather(const Bf16States& from, const int64_t* rows, int64_t count);
};

class SinglePassWeights {
 public:
  // pool may be null (calling thread only); workspace must outlive this.
  SinglePassWeights(ThreadPool* pool, Workspace* workspace) : pool_(pool), workspace_(workspace) {}
  // What J is (default: the paper's); set before Begin.
  void set_objective(MatchObjective objective) { objective_kind_ = objective; }
  // Normalised per-sample gradients (NormalizeGradientRows) from the next
  // Begin: R is written rescaled, and every step uses the unit g_n.
  void set_normalize_gradients(bool normalize) { normalize_ = normalize; }

  // S: n x d; actions: n; g_test: D = A (d + 1); index: n distinct logit
  // indices into *p (null: row n uses (*p)[n]). Writes R (n x A) and loss
  // (n; may be null) exactly as ComputeResiduals does, and computes G^T P,
  // J, KL and the ESS at P = softmax_n(p[index[n]]). Returns the rows' mean
  // loss and accuracy at phi.
  Evaluation Begin(const SoftmaxPolicy& phi, const ConstMatrixRef& S, const ConstVectorIRef& actions,
                   const int32_t* index, const ConstVectorRef& g_test, float kl_weight, VectorF* p,
                   MatrixRM* R, VectorF* loss);
  // The same with S stored as bfloat16 (it must stay valid, like S).
  Evaluation Begin(const SoftmaxPolicy& phi, const Bf16States& S, const ConstVectorIRef& actions,
                   const int32_t* index, const ConstVectorRef& g_test, float kl_weight, VectorF* p,
                   MatrixRM* R, VectorF* loss);
  // p <- p - gamma grad_p (J + kl_weight KL) at the current P (Eqs. 5 to 8),
  // then G^T P, J, KL and the ESS at the new P. One pass over S.
  void Step(float gamma);

  double J() const { return J_; }                        // 1/2 ||G^T P - g_test||^2
  double kl() const { return kl_; }                      // KL(P || uniform)
  double objective() const { return J_ + double{kl_weight_} * kl_; }
  double effective_sample_size() const { return ess_; }  // 1 / sum P_n^2
  const VectorF& GtP() const { return GtP_; }            // G^T P (D)
  // P_n at the current logits, written into *P (resized to n; a buffer
  // of that size is reused).
  void P(VectorF* P) const;

 private:
  // Per block: the online softmax's running max and sums, relative to it.
  struct BlockSums {
    float m = -INFINITY;  // max of the block's logits so far
    double Z = 0.0;       // sum_n w_n,              w_n = exp(l_n - m)
    double W1 = 0.0;      // sum_n w_n (l_n - m)     (for KL)
    double W2 = 0.0;      // sum_n w_n^2             (for the ESS)
  };
  // Adds rows [begin, end) of block `block` at logits L_: w_n r_n s_n^T and
  // w_n r_n into the block's accumulators, rescaling them if the max rises.
  void AccumulateRows(int64_t block, int64_t begin, int64_t end);
  // Begin's work once the rows' source (S_ or S16_) is set.
  Evaluation BeginRows(const SoftmaxPolicy& phi, const ConstVectorIRef& actions, const int32_t* index,
                       const ConstVectorRef& g_test, float kl_weight, VectorF* p, MatrixRM* R,
                       VectorF* loss);
  // Prefetches row n of S (whichever precision) into L2.
  void PrefetchNextRow(int64_t n) const {
    if (S16_ != nullptr) {
      internal::PrefetchRowToL2(S16_ + n * lds_, d_);
    } else {
      internal::PrefetchRowToL2(S_ + n * lds_, d_);
    }
  }
  // Combines the blocks into G^T P, J, KL, ESS and prepares the next Step.
  void Finish();

  ThreadPool* pool_;
  Workspace* workspace_;
  // The rows of this outer iteration (Begin's arguments).
  const float* S_ = nullptr;       // float32 rows, or
  const uint16_t* S16_ = nullptr;  // bfloat16 rows
  int64_t lds_ = 0;
  int64_t rows_ = 0;
  int d_ = 0;
  int A_ = 0;
  const float* R_ = nullptr;
  const int32_t* index_ = nullptr;
  float* p_ = nullptr;
  VectorF g_test_;
  float kl_weight_ = 0.0f;
  // Buffers in workspace_: L_ (n): current logits; C_ (n x ): w_n r_n;
  // T_ (n x ): U' s_n; acc_ (blocks x ((A-1) d + A)): the blocks'
  // sums of w_n r_n s_n^T (A-1 rows) and w_n r_n.
  float* L_ = nullptr;
  float* C_ = nullptr;
  float* T_ = nullptr;
  float* acc_ = nullptr;
  std::vector<BlockSums> blocks_;
  std::vector<internal::ResidualSums> residual_sums_;
  // At the current P = exp(l - m_) / Z_:
  float m_ = 0.0f;
  double Z_ = 1.0;
  MatchObjective objective_kind_ = MatchObjective::kMagnitude;
  bool normalize_ = false;
  double J_ = 0.0, kl_ = 0.0, ess_ = 0.0;
  VectorF GtP_;     // G^T P
  VectorF u_;       // u = G^T P - g_test
  VectorF Uprime_;  // U'_a = U_W[a] - U_W[A-1], (A-1) x d
  double Pv_ = 0.0;  // <P, v> = u . G^T P + kl_weight (KL + 1)
};

// Audit of the weights over D_train (GetImportanceWeights' summary).
struct WeightsSummary {
  double effective_sample_size = 0.0;  // 1 / sum_n P_n^2 over all of D_train
  int64_t num_samples = 0;
  // P mass per training task id (tasks given) and per episode id (episodes
  // given): mass[t] = sum of P_n over rows with that id; empty otherwise.
  std::vector<double> mass_per_task;
  std::vector<double> mass_per_episode;
  // Row indices of the lowest- and highest-weighted samples, lowest (resp.
  // highest) first; ties broken by the lower index.
  std::vector<int64_t> lowest;
  std::vector<int64_t> highest;
};

// P: N; task_ids, episode_ids: N entries (>= 0) or null; k: list lengths.
WeightsSummary SummarizeWeights(const ConstVectorRef& P, const int32_t* task_ids,
                                const int32_t* episode_ids, int k);

}  // namespace metaadapt::learning

#endif  // METAADAPT_COMMON_LEARNING_IMPORTANCE_WEIGHTS_H_
