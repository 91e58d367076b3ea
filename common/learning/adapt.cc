#include "common/learning/adapt.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <numeric>
#include <optional>
#include <random>
#include <vector>

#include "absl/strings/str_cat.h"
#include "common/learning/manifold.h"
#include "common/learning/optim.h"

namespace metaadapt::learning {
namespace {

using Clock = std::chrono::steady_clock;

double SecondsSince(Clock::time_point start) {
  return std::chrono::duration<double>(Clock::now() - start).count();
}

bool Cancelled(const RunContext& context) {
  return context.cancel != nullptr && context.cancel->load(std::memory_order_relaxed);
}

// 1 / sum P_n^2 at P = softmax_n(t p[index n] + offset n) over n rows
// (index, offset null: row n uses p[n], no offset), in double.
double EssAtTemperature(const VectorF& p, int64_t n, const int32_t* index, const float* offset, double t) {
  double l_max = -INFINITY;
  auto logit = [&](int64_t r) {
    return t * double{p[index != nullptr ? index[r] : r]} + (offset != nullptr ? double{offset[r]} : 0.0);
  };
  for (int64_t r = 0; r < n; ++r) l_max = std::max(l_max, logit(r));
  double z = 0.0, z2 = 0.0;
  for (int64_t r = 0; r < n; ++r) {
    const double e = std::exp(logit(r) - l_max);
    z += e;
    z2 += e * e;
  }
  return z * z / z2;
}

// The largest t in [0, 1] (to 1e-4) with ESS(t p) >= floor; ESS(0) is the
// rows' count (or the groups' spread) and falls with t, so bisection finds
// it. A floor above ESS(0) gives t = 0: P back at its spread without logits.
float TemperForEss(const VectorF& p, int64_t n, const int32_t* index, const float* offset, double floor) {
  double lo = 0.0, hi = 1.0;
  if (EssAtTemperature(p, n, index, offset, hi) >= floor) return 1.0f;
  for (int i = 0; i < 14; ++i) {
    const double mid = 0.5 * (lo + hi);
    (EssAtTemperature(p, n, index, offset, mid) >= floor ? lo : hi) = mid;
  }
  return static_cast<float>(lo);
}

absl::Status DivergedError(int64_t iteration, double J, const AdaptOptions& options) {
  return absl::InvalidArgumentError(absl::StrCat(
      "parameters: the weighted adaptation diverged at iteration ", iteration, " (J = ", J,
      ", or a non-finite policy step): lower gamma (", options.gamma,
      options.scale_free_gamma ? ", scale-free: times the rows in play" : "", ") or beta (",
      options.beta, ")"));
}

absl::Status CancelledError(int64_t iteration) {
  return absl::CancelledError(absl::StrCat("cancelled at iteration ", iteration));
}

// False if the callback asked to stop.
bool Report(const RunContext& context, const Progress& progress) {
  return !context.progress || context.progress(progress);
}

// Rows [0, N) drawn `batch` at a time without replacement (a partial
// Fisher-Yates shuffle over a permutation kept between draws): O(batch).
class BatchSampler {
 public:
  BatchSampler(int64_t num_rows, int64_t batch, uint64_t seed)
      : rows_(num_rows), batch_(std::min(batch, num_rows)), rng_(seed) {
    std::iota(rows_.begin(), rows_.end(), 0);
  }
  // The batch's rows, valid until the next call.
  const int64_t* Next() {
    const int64_t N = static_cast<int64_t>(rows_.size());
    for (int64_t i = 0; i < batch_; ++i) {
      std::uniform_int_distribution<int64_t> pick(i, N - 1);
      std::swap(rows_[i], rows_[pick(rng_)]);
    }
    return rows_.data();
  }
  int64_t batch() const { return batch_; }

 private:
  std::vector<int64_t> rows_;
  int64_t batch_;
  std::mt19937_64 rng_;
};

// Sb.row(i) = S.row(rows[i]), ab[i] = a[rows[i]] for i < batch.
// Sb may be null: the actions only (the rows' states are gathered in
// another precision).
void Gather(const ConstMatrixRef& S, const int32_t* a, const int64_t* rows, int64_t batch,
            MatrixRM* Sb, VectorI* ab) {
  for (int64_t i = 0; i < batch; ++i) {
    if (Sb != nullptr) Sb->row(i) = S.row(rows[i]);
    (*ab)[i] = a[rows[i]];
  }
}

// The rows of D_train or D_test an outer iteration of WEIGHTED works on:
// all of them, or a minibatch of `batch` drawn each iteration and gathered
// into buffers made once (nothing is allocated per iteration). The views
// stay valid across Next() (they point at the dataset or at the buffers).
// For D_train, `layout` gives each row's logit index and offset; with S16
// (a bfloat16 copy of all rows) minibatches are gathered in bfloat16 only.
class RowsInPlay {
 public:
  RowsInPlay(const Demonstrations& data, int64_t batch, const WeightLayout* layout, const Bf16States* S16,
             uint64_t seed)
      : data_(data),
        layout_(layout),
        S16_(S16),
        full_(batch == 0 || batch >= data.size),
        B_(full_ ? data.size : batch),
        sampler_(full_ ? 0 : data.size, B_, seed),
        S_batch_(full_ || S16 != nullptr ? 0 : B_, data.state_dim),
        a_batch_(full_ ? 0 : B_),
        index_batch_(full_ || layout == nullptr ? 0 : B_),
        offset_batch_(full_ || layout == nullptr || !layout->shared() ? 0 : B_) {}

  // A minibatch: draws and gathers the next rows. All rows: nothing.
  void Next() {
    if (full_) return;
    const int64_t* rows = sampler_.Next();
    Gather(data_.S(), data_.actions, rows, B_, S16_ != nullptr ? nullptr : &S_batch_, &a_batch_);
    if (S16_ != nullptr) S16_batch_.Gather(*S16_, rows, B_);
    if (layout_ == nullptr) return;
    for (int64_t i = 0; i < B_; ++i) {
      index_batch_[i] = layout_->index(rows[i]);
      if (layout_->shared()) offset_batch_[i] = layout_->offset(rows[i]);
    }
  }

  bool full() const { return full_; }
  int64_t size() const { return B_; }
  // float32 states (empty for bfloat16 minibatches: see S16()).
  ConstMatrixRef S() const { return full_ ? ConstMatrixRef(data_.S()) : ConstMatrixRef(S_batch_); }
  const Bf16States& S16() const { return full_ ? *S16_ : S16_batch_; }
  ConstVectorIMap a() const { return ConstVectorIMap(full_ ? data_.actions : a_batch_.data(), B_); }
  // Each row's logit index (null: per sample, row i uses logit i) and
  // offset (null: none), as the matchers take them.
  const int32_t* index() const {
    if (!full_) return index_batch_.data();
    return layout_->shared() ? layout_->group_of().data() : nullptr;
  }
  const float* offset() const {
    if (!layout_->shared()) return nullptr;
    return full_ ? layout_->offsets().data() : offset_batch_.data();
  }

 private:
  const Demonstrations& data_;
  const WeightLayout* const layout_;
  const Bf16States* const S16_;
  const bool full_;
  const int64_t B_;
  BatchSampler sampler_;
  MatrixRM S_batch_;
  VectorI a_batch_;
  VectorI index_batch_;
  VectorF offset_batch_;
  Bf16States S16_batch_;
};

absl::Status NotPositive(absl::string_view field, double value) {
  return absl::InvalidArgumentError(absl::StrCat(field, ": must be > 0, got ", value));
}
absl::Status Negative(absl::string_view field, double value) {
  return absl::InvalidArgumentError(absl::StrCat(field, ": must be >= 0, got ", value));
}

// What else a descent run can do, beyond the paper's plain SGD (TrainPolicy
// only; DAGGER and FINETUNE take the defaults).
struct DescentOptions {
  PolicyOptimizer optimizer = PolicyOptimizer::kSgd;
  float gradient_tolerance = 0.0f;  // stop once ||grad|| < this (0: never)
  int64_t* steps_taken = nullptr;
  double* final_gradient_norm = nullptr;
};

// Plain SGD (or Adam) on the rows of (S, a): phi <- phi - lr * mean_n g_n,
// `steps` times (fewer if descent.gradient_tolerance stops it), on all rows
// or on minibatches. report(step, batch evaluation) is called before the
// step when it is a reporting step; it returns false to cancel.
template <typename ReportFn>
absl::Status RunSgd(SoftmaxPolicy* phi, const ConstMatrixRef& S, const int32_t* a, int64_t steps,
                    float lr, int64_t batch_size, uint64_t seed, int64_t progress_every,
                    const RunContext& context, ReportFn report, const DescentOptions& descent = {}) {
  const int64_t N = S.rows();
  const bool full = batch_size == 0 || batch_size >= N;
  const int64_t B = full ? N : batch_size;
  BatchSampler sampler(full ? 0 : N, B, seed);
  MatrixRM Sb(full ? 0 : B, S.cols());
  VectorI ab(full ? 0 : B);
  MatrixRM R(B, phi->num_actions());
  VectorF grad;
  Workspace workspace;
  std::optional<Adam> adam;
  if (descent.optimizer == PolicyOptimizer::kAdam) {
    AdamOptions adam_options;
    adam_options.learning_rate = lr;
    adam.emplace(phi->num_parameters(), adam_options);
  }
  int64_t step = 0;
  double grad_norm = 0.0;
  for (; step < steps; ++step) {
    if (Cancelled(context)) return CancelledError(step);
    if (!full) Gather(S, a, sampler.Next(), B, &Sb, &ab);
    const ConstMatrixRef S_in = full ? S : ConstMatrixRef(Sb);
    const ConstVectorIMap a_in(full ? a : ab.data(), B);
    const Evaluation evaluation = ComputeResiduals(*phi, S_in, a_in, &R, nullptr, context.pool);
    if (step % progress_every == 0 && !report(step, evaluation)) return CancelledError(step);
    WeightedGradient(S_in, R, nullptr, 1.0f / static_cast<float>(B), &grad, &workspace,
                     context.pool);
    grad_norm = grad.cast<double>().norm();
    if (descent.gradient_tolerance > 0.0f && grad_norm < descent.gradient_tolerance) break;
    if (adam.has_value()) {
      adam->Step(phi->mutable_parameters(), grad);
    } else {
      phi->mutable_parameters() -= lr * grad;  // phi <- phi - lr grad L(phi)
    }
  }
  if (descent.steps_taken != nullptr) *descent.steps_taken = step;
  if (descent.final_gradient_norm != nullptr) *descent.final_gradient_norm = grad_norm;
  return absl::OkStatus();
}

absl::Status CheckNonEmpty(const Demonstrations& demos, absl::string_view what) {
  if (demos.size == 0) {
    return absl::FailedPreconditionError(absl::StrCat(what, " is empty: record ",
                                                      what == "D_test"
                                                          ? "at least one trial on the test task"
                                                          : "demonstrations on training tasks",
                                                      " first"));
  }
  return absl::OkStatus();
}

}  // namespace

absl::Status ValidateDemonstrations(const Demonstrations& demos, int num_actions, int state_dim,
                                    absl::string_view name) {
  if (demos.size < 0) return Negative(absl::StrCat(name, ".size"), double(demos.size));
  if (demos.size == 0) return absl::OkStatus();
  if (demos.states == nullptr || demos.actions == nullptr) {
    return absl::InvalidArgumentError(absl::StrCat(name, ": states and actions must be set"));
  }
  if (demos.state_dim != state_dim) {
    return absl::InvalidArgumentError(absl::StrCat(
        name, ": states have dimension ", demos.state_dim, ", the policy expects ", state_dim));
  }
  const ConstMatrixRMMap S = demos.S();
  for (int64_t n = 0; n < demos.size; ++n) {
    if (demos.actions[n] < 0 || demos.actions[n] >= num_actions) {
      return absl::InvalidArgumentError(absl::StrCat(name, ": action of row ", n, " is ",
                                                     demos.actions[n], ", not in [0, ", num_actions,
                                                     ")"));
    }
    if (!S.row(n).allFinite()) {
      return absl::InvalidArgumentError(absl::StrCat(name, ": state of row ", n, " is not finite"));
    }
    if ((demos.episode_ids != nullptr && demos.episode_ids[n] < 0) ||
        (demos.task_ids != nullptr && demos.task_ids[n] < 0)) {
      return absl::InvalidArgumentError(absl::StrCat(name, ": ids of row ", n, " must be >= 0"));
    }
  }
  return absl::OkStatus();
}

absl::Status TrainPolicyOptions::Validate() const {
  if (steps < 0) return Negative("steps", double(steps));
  if (!(alpha > 0.0f) || !std::isfinite(alpha)) return NotPositive("alpha", alpha);
  if (batch_size < 0) return Negative("batch_size", double(batch_size));
  if (!(init_stddev >= 0.0f) || !std::isfinite(init_stddev)) {
    return Negative("init_stddev", init_stddev);
  }
  if (progress_every < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("progress_every: must be >= 1, got ", progress_every));
  }
  if (optimizer != PolicyOptimizer::kSgd && optimizer != PolicyOptimizer::kAdam) {
    return absl::InvalidArgumentError(
        absl::StrCat("optimizer: unknown value ", static_cast<int>(optimizer)));
  }
  if (!(gradient_tolerance >= 0.0f) || !std::isfinite(gradient_tolerance)) {
    return Negative("gradient_tolerance", gradient_tolerance);
  }
  return absl::OkStatus();
}

absl::StatusOr<TrainPolicyResult> TrainPolicy(const Demonstrations& train, int num_actions,
                                              const SoftmaxPolicy* initial,
                                              const TrainPolicyOptions& options,
                                              const RunContext& context) {
  const Clock::time_point start = Clock::now();
  if (absl::Status status = options.Validate(); !status.ok()) return status;
  if (num_actions < 1) {
    return absl::InvalidArgumentError(absl::StrCat("num_actions: must be >= 1, got ", num_actions));
  }
  if (initial != nullptr && initial->num_actions() != num_actions) {
    return absl::InvalidArgumentError(absl::StrCat("initial policy: has ", initial->num_actions(),
                                                   " actions, expected ", num_actions));
  }
  if (absl::Status status = CheckNonEmpty(train, "D_train"); !status.ok()) return status;
  const int d = initial != nullptr ? initial->state_dim() : train.state_dim;
  if (d < 1) return absl::InvalidArgumentError("D_train: state_dim must be >= 1");
  if (absl::Status status = ValidateDemonstrations(train, num_actions, d, "D_train");
      !status.ok()) {
    return status;
  }

  TrainPolicyResult result;
  result.policy =
      initial != nullptr
          ? *initial
          : (options.init_stddev > 0.0f
                 ? SoftmaxPolicy::Random(num_actions, d, options.init_stddev, options.seed)
                 : SoftmaxPolicy(num_actions, d));
  const ConstMatrixRMMap S = train.S();
  const double N = static_cast<double>(train.size);
  absl::Status status = RunSgd(&result.policy, S, train.actions, options.steps, options.alpha,
                               options.batch_size, options.seed + 1, options.progress_every,
                               context, [&](int64_t step, const Evaluation& batch) {
                                 Progress progress;
                                 progress.iteration = step;
                                 progress.iterations = options.steps;
                                 progress.weighted_train_loss = batch.mean_loss;
                                 progress.effective_sample_size = N;
                                 progress.elapsed_seconds = SecondsSince(start);
                                 return Report(context, progress);
                               },
                               DescentOptions{options.optimizer, options.gradient_tolerance,
                                              &result.steps_taken, &result.final_gradient_norm});
  if (!status.ok()) return status;
  MatrixRM R;
  result.train = ComputeResiduals(result.policy, S, train.a(), &R, nullptr, context.pool);
  Progress& final_progress = result.final_progress;
  final_progress.iteration = final_progress.iterations = options.steps;
  final_progress.weighted_train_loss = result.train.mean_loss;
  final_progress.effective_sample_size = N;
  final_progress.elapsed_seconds = SecondsSince(start);
  if (!Report(context, final_progress)) return CancelledError(options.steps);
  return result;
}

absl::string_view MethodName(Method method) {
  switch (method) {
    case Method::kDagger: return "DAGGER";
    case Method::kFinetune: return "FINETUNE";
    case Method::kWeighted: return "WEIGHTED";
  }
  return "UNKNOWN";
}

absl::Status AdaptOptions::Validate() const {
  if (method != Method::kDagger && method != Method::kFinetune && method != Method::kWeighted) {
    return absl::InvalidArgumentError(
        absl::StrCat("method: unknown value ", static_cast<int>(method)));
  }
  if (iterations < 0) return Negative("iterations", double(iterations));
  if (!(beta > 0.0f) || !std::isfinite(beta)) return NotPositive("beta", beta);
  if (!(gamma > 0.0f) || !std::isfinite(gamma)) return NotPositive("gamma", gamma);
  if (inner_steps < 0) return Negative("inner_steps", inner_steps);
  if (train_batch_size < 0) return Negative("train_batch_size", double(train_batch_size));
  if (test_batch_size < 0) return Negative("test_batch_size", double(test_batch_size));
  if (!(lambda >= 0.0f) || !std::isfinite(lambda)) return Negative("lambda", lambda);
  if (!(kl_weight >= 0.0f) || !std::isfinite(kl_weight)) return Negative("kl_weight", kl_weight);
  if (!(min_effective_sample_size >= 0.0) || !std::isfinite(min_effective_sample_size)) {
    return Negative("min_effective_sample_size", min_effective_sample_size);
  }
  if (min_effective_sample_size > 0.0 && state_precision == StatePrecision::kBfloat16) {
    return absl::InvalidArgumentError(
        "min_effective_sample_size: needs float32 states (state_precision BFLOAT16 is set)");
  }
  if (sharing != WeightSharing::kPerSample && sharing != WeightSharing::kPerEpisode &&
      sharing != WeightSharing::kPerTask) {
    return absl::InvalidArgumentError(
        absl::StrCat("sharing: unknown value ", static_cast<int>(sharing)));
  }
  if (progress_every < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("progress_every: must be >= 1, got ", progress_every));
  }
  if (state_precision != StatePrecision::kFloat32 && state_precision != StatePrecision::kBfloat16) {
    return absl::InvalidArgumentError(
        absl::StrCat("state_precision: unknown value ", static_cast<int>(state_precision)));
  }
  if (state_precision == StatePrecision::kBfloat16 && method == Method::kWeighted &&
      (sharing != WeightSharing::kPerSample || !single_pass)) {
    return absl::InvalidArgumentError(
        "state_precision: BFLOAT16 needs per-sample weights (sharing PER_SAMPLE) and the "
        "single-pass p-steps");
  }
  return absl::OkStatus();
}

namespace {

// DAGGER and FINETUNE: plain SGD on D_train + D_test, or on D_test.
absl::StatusOr<AdaptResult> AdaptBySgd(const SoftmaxPolicy& base, const Demonstrations& train,
                                       const Demonstrations& test, const AdaptOptions& options,
                                       const RunContext& context, Clock::time_point start) {
  AdaptResult result;
  result.policy = base;
  const ConstMatrixRMMap S_test = test.S();
  MatrixRM R_test;
  auto evaluate_test = [&] {
    return ComputeResiduals(result.policy, S_test, test.a(), &R_test, nullptr, context.pool);
  };
  // DAGGER aggregates everything: one copy of D_train and D_test, made once.
  MatrixRM S_all;
  VectorI a_all;
  const bool dagger = options.method == Method::kDagger;
  if (dagger) {
    S_all.resize(train.size + test.size, base.state_dim());
    a_all.resize(train.size + test.size);
    S_all.topRows(train.size) = train.S();
    S_all.bottomRows(test.size) = S_test;
    a_all.head(train.size) = train.a();
    a_all.tail(test.size) = test.a();
  }
  const ConstMatrixRef S = dagger ? ConstMatrixRef(S_all) : ConstMatrixRef(S_test);
  const int32_t* a = dagger ? a_all.data() : test.actions;
  const int64_t batch = dagger ? options.train_batch_size : options.test_batch_size;
  const double rows = static_cast<double>(S.rows());
  auto progress_at = [&](int64_t iteration, double train_loss) {
    const Evaluation test_eval = evaluate_test();
    Progress progress;
    progress.iteration = iteration;
    progress.iterations = options.iterations;
    progress.weighted_train_loss = dagger ? train_loss : test_eval.mean_loss;
    progress.test_loss = test_eval.mean_loss;
    progress.test_accuracy = test_eval.accuracy;
    progress.effective_sample_size = rows;
    progress.elapsed_seconds = SecondsSince(start);
    return progress;
  };
  absl::Status status =
      RunSgd(&result.policy, S, a, options.iterations, options.beta, batch, options.seed,
             options.progress_every, context, [&](int64_t step, const Evaluation& batch_eval) {
               return Report(context, progress_at(step, batch_eval.mean_loss));
             });
  if (!status.ok()) return status;
  if (!result.policy.parameters().allFinite()) {
    return absl::InvalidArgumentError(absl::StrCat("parameters.beta: ", options.beta,
                                                   " made the policy diverge (non-finite parameters); lower it"));
  }
  MatrixRM R;
  const Evaluation train_eval =
      ComputeResiduals(result.policy, S, ConstVectorIMap(a, S.rows()), &R, nullptr, context.pool);
  result.final_progress = progress_at(options.iterations, train_eval.mean_loss);
  if (!Report(context, result.final_progress)) return CancelledError(options.iterations);
  return result;
}

// WEIGHTED: PAPER.md section 4, adaptation steps 1 to 3.
// cos(G^T P, g_test) and ||g_test||: whether the weighted
// training gradient can point where the test gradient does at all.
void SetGradientAgreement(const VectorF& GtP, const VectorF& g_test, Progress* progress) {
  const double a = GtP.cast<double>().norm(), b = g_test.cast<double>().norm();
  progress->test_gradient_norm = b;
  progress->gradient_cosine = a > 0 && b > 0 ? GtP.cast<double>().dot(g_test.cast<double>()) / (a * b) : 0.0;
}

absl::StatusOr<AdaptResult> AdaptWeighted(const SoftmaxPolicy& base, const Demonstrations& train,
                                          const Demonstrations& test, const AdaptOptions& options,
                                          ImportanceWeights* weights, const RunContext& context,
                                          Clock::time_point start) {
  const int64_t N = train.size;
  const int A = base.num_actions();
  const int d = base.state_dim();
  const int32_t* group_ids = options.sharing == WeightSharing::kPerEpisode ? train.episode_ids
                             : options.sharing == WeightSharing::kPerTask  ? train.task_ids
                                                                           : nullptr;
  absl::StatusOr<WeightLayout> layout_or = WeightLayout::Make(options.sharing, group_ids, N);
  if (!layout_or.ok()) return layout_or.status();
  const WeightLayout& layout = *layout_or;

  // p: the caller's logits, extended with 0 for rows (groups) added since.
  if (weights->p.size() > 0 && weights->sharing != options.sharing) {
    return absl::InvalidArgumentError(
        absl::StrCat("sharing: the task's weights are ", WeightSharingName(weights->sharing),
                     ", the request asks for ", WeightSharingName(options.sharing),
                     "; start from fresh weights to change it"));
  }
  if (weights->p.size() > layout.num_logits()) {
    return absl::FailedPreconditionError(absl::StrCat(
        "weights: hold ", weights->p.size(), " logits but D_train has only ", layout.num_logits(),
        (layout.shared() ? " groups" : " rows"), "; D_train may only grow by appending rows"));
  }
  VectorF p = VectorF::Zero(layout.num_logits());
  p.head(weights->p.size()) = weights->p;

  int64_t nonempty_groups = 0;
  for (int64_t size : layout.group_sizes()) nonempty_groups += size > 0;

  const ConstMatrixRMMap S_train = train.S();
  const ConstMatrixRMMap S_test = test.S();
  // bfloat16: the rows of D_train rounded once, and a minibatch's gathered
  // in that precision only.
  const bool bf16 = options.state_precision == StatePrecision::kBfloat16;
  const Bf16States S16 = bf16 ? Bf16States::From(S_train) : Bf16States();
  // Buffers for the whole run (nothing N-sized is allocated in the loop).
  std::mt19937_64 seeds(options.seed);
  RowsInPlay train_rows(train, options.train_batch_size, &layout, bf16 ? &S16 : nullptr, seeds());
  RowsInPlay test_rows(test, options.test_batch_size, nullptr, nullptr, seeds());
  const int64_t B = train_rows.size();
  const int64_t B_test = test_rows.size();
  const float gamma_step =
      options.scale_free_gamma
          ? options.gamma * static_cast<float>(layout.shared() ? nonempty_groups : B)
          : options.gamma;
  MatrixRM R_train(B, A), R_test(B_test, A), R_test_full;
  VectorF loss_train(B), g_test, phi_step;
  Workspace workspace;
  GradientMatcher matcher(context.pool, &workspace);
  matcher.set_objective(options.objective);
  // Per-sample weights take the single-pass p-steps (K + 1 passes over S
  // per outer iteration); shared ones the two-pass matcher (2K + 2).
  const bool single_pass = options.single_pass && !layout.shared();
  SinglePassWeights fused(context.pool, &workspace);
  fused.set_objective(options.objective);
  fused.set_normalize_gradients(options.normalize_sample_gradients);
  // Two-pass path and final report: R's rows rescaled to unit g_n.
  auto normalize = [&](const ConstMatrixRef& S, MatrixRM* R) {
    if (options.normalize_sample_gradients) {
      NormalizeGradientRows(S.data(), S.outerStride(), S.rows(), d, A, R->data());
    }
  };
  VectorF P_now;  // single pass: P at a progress report (one buffer, reused)
  const int32_t* const index = train_rows.index();
  const float* const offset = train_rows.offset();
  const ConstMatrixRef S_in = train_rows.S();
  const ConstVectorIMap a_in = train_rows.a();
  const ConstMatrixRef S_test_in = test_rows.S();
  const ConstVectorIMap a_test_in = test_rows.a();

  AdaptResult result;
  result.policy = base;
  result.gamma_used = gamma_step;
  SoftmaxPolicy& phi = result.policy;
  auto weighted_loss = [](const ConstVectorRef& P, const float* loss) {
    double sum = 0.0;
    for (int64_t n = 0; n < P.size(); ++n) sum += double{P[n]} * loss[n];
    return sum;
  };

  for (int64_t it = 0; it < options.iterations; ++it) {
    if (Cancelled(context)) return CancelledError(it);
    // Single pass: whether fused's G^T P and J are those of the current p
    // (not after the ESS floor tempered it).
    bool fused_is_current = true;
    // g_test = mean_n g_n(phi) over D_test (or its minibatch).
    test_rows.Next();
    Evaluation test_eval =
        ComputeResiduals(phi, S_test_in, a_test_in, &R_test, nullptr, context.pool);
    WeightedGradient(S_test_in, R_test, nullptr, 1.0f / static_cast<float>(B_test), &g_test,
                     &workspace, context.pool);
    // r_n at phi for the D_train rows in play: once per outer iteration,
    // shared by the K p-steps.
    train_rows.Next();
    // K updates p <- p - gamma grad_p (J + kl_weight KL)   (Eqs. 5 to 8),
    // then sum_n P_n g_n at the final P (and J there).
    if (single_pass) {
      if (bf16) {
        fused.Begin(phi, train_rows.S16(), a_in, index, g_test, options.kl_weight, &p,
                    &R_train, &loss_train);
      } else {
        fused.Begin(phi, S_in, a_in, index, g_test, options.kl_weight, &p, &R_train, &loss_train);
      }
      for (int k = 0; k < options.inner_steps; ++k) fused.Step(gamma_step);
    } else {
      ComputeResiduals(phi, S_in, a_in, &R_train, &loss_train, context.pool);
      normalize(S_in, &R_train);
      for (int k = 0; k < options.inner_steps; ++k) {
        matcher.Evaluate(S_in, R_train, g_test, index, offset, p, options.kl_weight, true);
        p -= gamma_step * matcher.grad_p();
      }
      matcher.Evaluate(S_in, R_train, g_test, index, offset, p, options.kl_weight, false);
    }
    // The ESS floor: temper the logits until the rows in play reach it, and
    // take G^T P (and J) at the tempered P.
    if (options.min_effective_sample_size > 0.0 &&
        (single_pass ? fused.effective_sample_size() : matcher.effective_sample_size()) <
            options.min_effective_sample_size) {
      const float t = TemperForEss(p, B, index, offset, options.min_effective_sample_size);
      p *= t;
      matcher.Evaluate(S_in, R_train, g_test, index, offset, p, options.kl_weight, false);
      fused_is_current = false;
    }
    if (it % options.progress_every == 0) {
      if (!test_rows.full()) {
        test_eval = ComputeResiduals(phi, S_test, test.a(), &R_test_full, nullptr, context.pool);
      }
      Progress progress;
      progress.iteration = it;
      progress.iterations = options.iterations;
      const bool use_fused = single_pass && fused_is_current;
      if (use_fused) fused.P(&P_now);
      progress.J = use_fused ? fused.J() : matcher.J();
      progress.kl = use_fused ? fused.kl() : matcher.kl();
      progress.weighted_train_loss =
          weighted_loss(use_fused ? ConstVectorRef(P_now) : ConstVectorRef(matcher.P()),
                        loss_train.data());
      progress.test_loss = test_eval.mean_loss;
      progress.test_accuracy = test_eval.accuracy;
      progress.effective_sample_size =
          use_fused ? fused.effective_sample_size() : matcher.effective_sample_size();
      SetGradientAgreement(use_fused ? fused.GtP() : matcher.GtP(), g_test, &progress);
      progress.elapsed_seconds = SecondsSince(start);
      if (!Report(context, progress)) return CancelledError(it);
    }
    // phi <- phi - beta (c sum_n P_n g_n(phi) + lambda g_test)   (Algorithm 1, line 24;
    // c = 1 as in the paper, c* with MatchObjective::kDirection; g_n / ||g_n||
    // with normalize_sample_gradients)
    phi_step = single_pass && fused_is_current ? fused.GtP() : matcher.GtP();
    if (options.objective != MatchObjective::kMagnitude) {
      phi_step *= static_cast<float>(MatchScale(options.objective, phi_step, g_test));
    }
    if (options.lambda != 0.0f) phi_step += options.lambda * g_test;
    phi.mutable_parameters() -= options.beta * phi_step;
    // A step too large for the problem overflows p or phi; the job must
    // fail then, not publish a policy of NaNs.
    const double J_now = single_pass && fused_is_current ? fused.J() : matcher.J();
    if (!std::isfinite(J_now) || !phi_step.allFinite()) return DivergedError(it, J_now, options);
  }

  // Final report at the returned phi, over all of D_train and D_test.
  const Evaluation test_eval =
      ComputeResiduals(phi, S_test, test.a(), &R_test_full, nullptr, context.pool);
  WeightedGradient(S_test, R_test_full, nullptr, 1.0f / static_cast<float>(test.size), &g_test,
                   &workspace, context.pool);
  MatrixRM R_full(N, A);
  VectorF loss_full(N);
  ComputeResiduals(phi, S_train, train.a(), &R_full, &loss_full, context.pool);
  normalize(S_train, &R_full);
  matcher.Evaluate(S_train, R_full, g_test, layout.shared() ? layout.group_of().data() : nullptr,
                   layout.shared() ? layout.offsets().data() : nullptr, p, options.kl_weight,
                   false);
  Progress& final_progress = result.final_progress;
  final_progress.iteration = final_progress.iterations = options.iterations;
  final_progress.J = matcher.J();
  final_progress.kl = matcher.kl();
  final_progress.weighted_train_loss = weighted_loss(matcher.P(), loss_full.data());
  final_progress.test_loss = test_eval.mean_loss;
  final_progress.test_accuracy = test_eval.accuracy;
  final_progress.effective_sample_size = matcher.effective_sample_size();
  SetGradientAgreement(matcher.GtP(), g_test, &final_progress);
  final_progress.elapsed_seconds = SecondsSince(start);
  if (!Report(context, final_progress)) return CancelledError(options.iterations);
  result.P = matcher.P();
  weights->sharing = options.sharing;
  weights->p = std::move(p);
  return result;
}

}  // namespace

absl::StatusOr<AdaptResult> Adapt(const SoftmaxPolicy& base, const Demonstrations& train,
                                  const Demonstrations& test, const AdaptOptions& options,
                                  ImportanceWeights* weights, const RunContext& context) {
  const Clock::time_point start = Clock::now();
  if (absl::Status status = options.Validate(); !status.ok()) return status;
  if (base.num_parameters() == 0) {
    return absl::InvalidArgumentError("base policy: is empty (0 actions or 0 state dimensions)");
  }
  const int A = base.num_actions();
  const int d = base.state_dim();
  if (absl::Status status = ValidateDemonstrations(test, A, d, "D_test"); !status.ok()) {
    return status;
  }
  if (absl::Status status = CheckNonEmpty(test, "D_test"); !status.ok()) return status;
  if (options.method != Method::kFinetune) {
    if (absl::Status status = ValidateDemonstrations(train, A, d, "D_train"); !status.ok()) {
      return status;
    }
    if (absl::Status status = CheckNonEmpty(train, "D_train"); !status.ok()) return status;
  }
  if (options.method == Method::kWeighted && weights == nullptr) {
    return absl::InvalidArgumentError("weights: WEIGHTED needs the task's importance weights");
  }
  // How far D_test's states lie from D_train's (manifold.h): constant for
  // the run, added to every report, whatever the method.
  ManifoldDistance manifold;
  if (train.size > 0 && train.state_dim == test.state_dim) {
    manifold = DistanceToTraining(train.S(), test.S(), train.episode_ids);
  }
  auto with_manifold = [manifold](Progress* p) {
    p->test_manifold_distance = manifold.test_median;
    p->train_manifold_distance = manifold.train_median;
  };
  RunContext reporting = context;
  if (context.progress) {
    reporting.progress = [&context, &with_manifold](const Progress& p) {
      Progress reported = p;
      with_manifold(&reported);
      return context.progress(reported);
    };
  }
  absl::StatusOr<AdaptResult> result =
      options.method == Method::kWeighted
          ? AdaptWeighted(base, train, test, options, weights, reporting, start)
          : AdaptBySgd(base, train, test, options, reporting, start);
  if (result.ok()) with_manifold(&result->final_progress);
  return result;
}

}  // namespace metaadapt::learning
