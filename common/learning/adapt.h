// The training engine of PAPER.md sections 4 and 5 over in-memory buffers:
// TrainPolicy (theta*) and Adapt with the three methods the paper compares:
//
//   DAGGER    one policy trained on D_train and D_test together: from
//             theta*, SGD on the aggregate (mean loss over all its rows);
//   FINETUNE  from theta*, SGD on D_test only;
//   WEIGHTED  the paper's Algorithm 1 adaptation: per outer iteration,
//             g_test at phi, K updates p <- p - gamma * grad_p J
//             (importance_weights.h), then phi <- phi - beta sum_n P_n g_n.
//
// Pure functions: no gRPC, no storage. The caller (a server job) owns the
// data, the thread pool and the importance-weight state, receives progress
// through a callback and cancels through a flag or the callback's return.
// Given the same inputs, options and seed, results are bitwise identical,
// whatever the number of threads (kernels.h), on one machine.
#ifndef METAADAPT_COMMON_LEARNING_ADAPT_H_
#define METAADAPT_COMMON_LEARNING_ADAPT_H_

#include <atomic>
#include <cstdint>
#include <functional>
#include <string>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "common/learning/eigen.h"
#include "common/learning/importance_weights.h"
#include "common/learning/policy.h"
#include "common/thread_pool.h"

namespace metaadapt::learning {

// A non-owning view of demonstrations (s_n, a^_n): D_train or D_test.
// Rows are in a stable order: importance weights refer to rows by index.
struct Demonstrations {
  const float* states = nullptr;         // N x d, row-major: row n is s_n
  const int32_t* actions = nullptr;      // N: a^_n in [0, A), the expert's action
  const int32_t* episode_ids = nullptr;  // N (>= 0) or null: the row's episode
  const int32_t* task_ids = nullptr;     // N (>= 0) or null: the row's task
  int64_t size = 0;                      // N
  int state_dim = 0;                     // d

  ConstMatrixRMMap S() const { return {states, size, state_dim}; }
  ConstVectorIMap a() const { return {actions, size}; }

  // A view of S (N x d) and actions (N); S and actions must outlive it.
  static Demonstrations Of(const MatrixRM& S, const VectorI& actions) {
    Demonstrations demos;
    demos.states = S.data();
    demos.actions = actions.data();
    demos.size = S.rows();
    demos.state_dim = static_cast<int>(S.cols());
    return demos;
  }
};

// INVALID_ARGUMENT naming `name` if the view is inconsistent (null buffers,
// d != state_dim, an action outside [0, num_actions), a negative id or a
// non-finite state). Empty is valid here; callers decide if it may be.
absl::Status ValidateDemonstrations(const Demonstrations& demos, int num_actions, int state_dim,
                                    absl::string_view name);

// One progress report. Losses are at the policy at the start of the
// reported iteration, except the final report (iteration == iterations),
// which is at the returned policy.
struct Progress {
  int64_t iteration = 0;   // completed steps / outer iterations
  int64_t iterations = 0;  // total planned
  double J = 0.0;          // WEIGHTED: J(P, phi) = 1/2 ||G^T P - g_test||^2 (Eq. 5); else 0
  double kl = 0.0;         // WEIGHTED: KL(P || uniform) over the rows in play; else 0
  // WEIGHTED: sum_n P_n L_n; DAGGER / TrainPolicy: mean loss on the training
  // rows of the step; FINETUNE: the D_test mean loss.
  double weighted_train_loss = 0.0;
  double test_loss = 0.0;              // mean L_n over D_test (TrainPolicy: 0)
  double test_accuracy = 0.0;          // agreement with the expert on D_test (TrainPolicy: 0)
  double effective_sample_size = 0.0;  // 1 / sum_n P_n^2 (uniform: the rows' count)
  // WEIGHTED: cos(G^T P, g_test) (0 if either is 0) and ||g_test||; else 0.
  double gradient_cosine = 0.0;
  double test_gradient_norm = 0.0;
  // Adapt: the median distance of D_test's states to the nearest D_train
  // state, and of D_train's to the nearest of another episode, in D_train's z-units
  // (manifold.h; 0 without D_train). A test median many times the training
  // one says no reweighting of D_train can reach the test task's states.
  double test_manifold_distance = 0.0;
  double train_manifold_distance = 0.0;
  double elapsed_seconds = 0.0;
};

// Return false to cancel the run (it then returns CANCELLED).
using ProgressCallback = std::function<bool(const Progress&)>;

struct RunContext {
  ThreadPool* pool = nullptr;  // null: the calling thread only
  ProgressCallback progress;   // optional
  // Optional; polled once per step / outer iteration: true cancels.
  const std::atomic<bool>* cancel = nullptr;
};

// How TrainPolicy moves theta.
enum class PolicyOptimizer {
  kSgd,   // theta <- theta - alpha grad L: the paper's
  kAdam,  // Adam (optim.h) with learning rate alpha, betas 0.9 and 0.999
};

// theta* by SGD on D_train: PAPER.md section 4, training step 3.
struct TrainPolicyOptions {
  int64_t steps = 3000;    // tau: SGD steps theta <- theta - alpha grad L(theta)
  float alpha = 0.01f;     // SGD step size (Adam's learning rate)
  PolicyOptimizer optimizer = PolicyOptimizer::kSgd;
  // Stop before `steps` once ||grad L|| of a step's rows is below this: a
  // stopping rule for training to convergence. 0: run all steps.
  float gradient_tolerance = 0.0f;
  int64_t batch_size = 0;  // rows per step, sampled without replacement; 0 = all of D_train
  // Initial W(a, j) ~ N(0, init_stddev^2) (b = 0) when no initial policy
  // is given; 0 = zeros.
  float init_stddev = 0.0f;
  uint64_t seed = 1;             // initialisation and minibatches
  int64_t progress_every = 100;  // report every this many steps (and the last)

  absl::Status Validate() const;
};

struct TrainPolicyResult {
  SoftmaxPolicy policy;
  Evaluation train;  // on all of D_train at the returned policy
  Progress final_progress;
  int64_t steps_taken = 0;            // <= steps; fewer if gradient_tolerance stopped it
  double final_gradient_norm = 0.0;  // ||grad L|| at the last step's rows
};

// D_train must be non-empty (FAILED_PRECONDITION). `initial`: continue
// from this policy (DAgger aggregation: tau more steps after each new batch
// of D_train), or null to initialise per options.
absl::StatusOr<TrainPolicyResult> TrainPolicy(const Demonstrations& train, int num_actions,
                                              const SoftmaxPolicy* initial,
                                              const TrainPolicyOptions& options,
                                              const RunContext& context);

enum class Method { kDagger, kFinetune, kWeighted };

// How WEIGHTED's passes over D_train's states read them.
enum class StatePrecision {
  kFloat32,   // as given
  kBfloat16,  // a bfloat16 copy, made once per run: half the bytes per pass,
              // each s_n[j] rounded to 8 significant bits, sums in float32
};
absl::string_view MethodName(Method method);

// Adaptation to one test task, PAPER.md sections 4 and 5. Defaults are the
// paper's; everything beyond it is off by default.
struct AdaptOptions {
  Method method = Method::kWeighted;
  // tau^: outer iterations (WEIGHTED) or SGD steps (DAGGER, FINETUNE).
  int64_t iterations = 4000;
  float beta = 0.01f;    // policy step size (all methods)
  float gamma = 0.05f;   // WEIGHTED: step of p <- p - gamma grad_p J
  int inner_steps = 10;  // WEIGHTED: K p-updates per outer iteration (0: P stays)
  // WEIGHTED: step gamma * n instead of gamma, n the number of weights in
  // play (training rows per sample, rows of the minibatch with one, non-empty
  // groups when shared): grad_p scales as 1/n since P_n ~ 1/n.
  bool scale_free_gamma = false;
  // Rows per outer iteration / step, sampled without replacement; 0 = all.
  // train_batch_size: WEIGHTED's D_train rows, DAGGER's D_train + D_test rows.
  // test_batch_size: WEIGHTED's D_test rows for g_test, FINETUNE's rows.
  int64_t train_batch_size = 0;
  int64_t test_batch_size = 0;
  // WEIGHTED: the phi step is beta (sum_n P_n g_n + lambda g_test); 0 = the paper's.
  float lambda = 0.0f;
  // WEIGHTED: minimise J + kl_weight KL(P || uniform) over p (importance_weights.h).
  float kl_weight = 0.0f;
  // WEIGHTED: what J matches, g_test's magnitude (the paper's) or only its
  // direction; with kDirection the phi step is c* sum_n P_n g_n
  // (importance_weights.h, MatchObjective).
  MatchObjective objective = MatchObjective::kMagnitude;
  // WEIGHTED: normalised per-sample gradients: every g_n is replaced by
  // g_n / ||g_n|| in the p-steps and in the phi step, which is then
  // beta sum_n P_n g_n / ||g_n|| (importance_weights.h,
  // NormalizeGradientRows). J, the cosine and the ESS reported are those
  // of the unit g_n.
  bool normalize_sample_gradients = false;
  // WEIGHTED: a floor on the effective sample size 1 / sum P_n^2 of the
  // rows in play (0: none). After the K p-steps, if ESS is below it, the
  // logits are tempered, p <- t p with t in (0, 1) found by bisection, until
  // it is met; the phi step then uses the tempered P. Needs float32 states.
  double min_effective_sample_size = 0.0;
  // WEIGHTED: one logit per sample (the paper's), per episode or per task
  // (the training rows' episode_ids / task_ids).
  WeightSharing sharing = WeightSharing::kPerSample;
  // WEIGHTED, per-sample weights: the single-pass p-steps (SinglePassWeights,
  // K + 1 passes over S per outer iteration); false takes the two-pass
  // GradientMatcher (2K + 2), the same math in another order: kept as the
  // baseline that tests and benchmarks compare against. Shared weights
  // always take the two-pass path.
  bool single_pass = true;
  // WEIGHTED: the precision of D_train's states in the p-steps, the r_n
  // and the phi step (bfloat16 needs per-sample weights and single_pass).
  // D_test, g_test and the final report stay float32.
  StatePrecision state_precision = StatePrecision::kFloat32;
  uint64_t seed = 1;            // minibatches
  int64_t progress_every = 10;  // report every this many iterations (and the last)

  absl::Status Validate() const;
};

struct AdaptResult {
  SoftmaxPolicy policy;     // phi^i*
  Progress final_progress;  // at `policy`, on all of D_test (and D_train for WEIGHTED)
  // WEIGHTED only: P over all of D_train at the end (its audit:
  // SummarizeWeights, which GetImportanceWeights applies to the stored P).
  VectorF P;
  float gamma_used = 0.0f;  // WEIGHTED: the p step taken (gamma, or gamma * n)
};

// From `base` (theta*), adapts to D_test (non-empty: FAILED_PRECONDITION
// otherwise; D_train too, except for FINETUNE). States must have the
// policy's dimension (INVALID_ARGUMENT).
//
// `weights` (WEIGHTED; may be null for the other methods): the task's
// importance weights, read and, on success only, written back; a failed or
// cancelled run leaves them untouched. See ImportanceWeights for how a
// grown D_train is handled.
absl::StatusOr<AdaptResult> Adapt(const SoftmaxPolicy& base, const Demonstrations& train,
                                  const Demonstrations& test, const AdaptOptions& options,
                                  ImportanceWeights* weights, const RunContext& context);

}  // namespace metaadapt::learning

#endif  // METAADAPT_COMMON_LEARNING_ADAPT_H_
