// The engine (adapt.h): options and input validation, the WEIGHTED loop
// against the reference's Algorithm 1, determinism, cancellation, the
// caller-owned weights, and behaviour on synthetic data: task shift, label
// noise, and the options that keep P spread.
#include "common/learning/adapt.h"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdio>
#include <numeric>
#include <random>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "common/learning/manifold.h"
#include "common/learning/reference.h"
#include "tests/learning/synthetic.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::learning {
namespace {

using ::metaadapt::testing::StatusIs;
using ::testing::HasSubstr;
using testing::Label;
using testing::RandomActions;
using testing::RandomStates;

// Owning storage behind a Demonstrations view.
struct Data {
  MatrixRM S;
  VectorI a;
  VectorI episode;
  VectorI task;
  Demonstrations View() const {
    Demonstrations demos = Demonstrations::Of(S, a);
    if (episode.size() == a.size()) demos.episode_ids = episode.data();
    if (task.size() == a.size()) demos.task_ids = task.data();
    return demos;
  }
};

Data RandomData(int64_t n, int d, int A, uint64_t seed, int episode_length = 10) {
  std::mt19937_64 rng(seed);
  Data data{RandomStates(n, d, rng), RandomActions(n, A, rng), VectorI(n), VectorI(n)};
  for (int64_t i = 0; i < n; ++i) {
    data.episode[i] = static_cast<int32_t>(i / episode_length);
    data.task[i] = static_cast<int32_t>(i / (4 * episode_length));
  }
  return data;
}

// ---------------------------------------------------------------------------
// Validation.

TEST(AdaptOptionsTest, DefaultsAreThePapers) {
  const AdaptOptions options;
  EXPECT_EQ(options.method, Method::kWeighted);
  EXPECT_EQ(options.beta, 0.01f);
  EXPECT_EQ(options.gamma, 0.05f);
  EXPECT_EQ(options.inner_steps, 10);
  EXPECT_EQ(options.iterations, 4000);
  EXPECT_FALSE(options.scale_free_gamma);
  EXPECT_EQ(options.lambda, 0.0f);
  EXPECT_EQ(options.kl_weight, 0.0f);
  EXPECT_EQ(options.sharing, WeightSharing::kPerSample);
  const TrainPolicyOptions train;
  EXPECT_EQ(train.alpha, 0.01f);
  EXPECT_EQ(train.steps, 3000);
  EXPECT_OK(options.Validate());
  EXPECT_OK(train.Validate());
}

TEST(AdaptOptionsTest, ValidateNamesTheField) {
  AdaptOptions options;
  options.gamma = -1.0f;
  EXPECT_THAT(options.Validate(), StatusIs(absl::StatusCode::kInvalidArgument,
                                           HasSubstr("gamma: must be > 0, got -1")));
  options = AdaptOptions();
  options.beta = 0.0f;
  EXPECT_THAT(options.Validate(), StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("beta")));
  options = AdaptOptions();
  options.inner_steps = -2;
  EXPECT_THAT(options.Validate(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("inner_steps")));
  options = AdaptOptions();
  options.kl_weight = NAN;
  EXPECT_THAT(options.Validate(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("kl_weight")));
  options = AdaptOptions();
  options.test_batch_size = -1;
  EXPECT_THAT(options.Validate(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("test_batch_size")));
  TrainPolicyOptions train;
  train.alpha = INFINITY;
  EXPECT_THAT(train.Validate(), StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("alpha")));
}

TEST(AdaptTest, RejectsBadInput) {
  const Data train = RandomData(40, 4, 3, 1), test = RandomData(10, 4, 3, 2);
  const SoftmaxPolicy base(3, 4);
  ImportanceWeights weights;
  AdaptOptions options;
  options.iterations = 2;
  const RunContext context;
  EXPECT_THAT(Adapt(base, train.View(), Demonstrations(), options, &weights, context).status(),
              StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("D_test is empty")));
  EXPECT_THAT(Adapt(base, Demonstrations(), test.View(), options, &weights, context).status(),
              StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("D_train is empty")));
  EXPECT_THAT(
      Adapt(SoftmaxPolicy(3, 5), train.View(), test.View(), options, &weights, context).status(),
      StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("dimension 4")));
  Data bad = test;
  bad.a[3] = 7;
  EXPECT_THAT(Adapt(base, train.View(), bad.View(), options, &weights, context).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("row 3")));
  bad = test;
  bad.S(2, 1) = NAN;
  EXPECT_THAT(Adapt(base, train.View(), bad.View(), options, &weights, context).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("not finite")));
  EXPECT_THAT(Adapt(base, train.View(), test.View(), options, nullptr, context).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("weights")));
  options.sharing = WeightSharing::kPerEpisode;
  Data no_ids = train;
  no_ids.episode.resize(0);
  EXPECT_THAT(Adapt(base, no_ids.View(), test.View(), options, &weights, context).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("episode ids")));
  // FINETUNE needs no D_train.
  options.method = Method::kFinetune;
  EXPECT_OK(Adapt(base, Demonstrations(), test.View(), options, nullptr, context));
}

// ---------------------------------------------------------------------------
// The WEIGHTED loop equals the reference's Algorithm 1 (explicit G and
// Jacobian, double), with every option that changes the math turned on.

// 4 outer iterations of K = 3 with scale-free gamma = 0.5 (so 0.5 N),
// beta = 0.2, lambda = 0.5 and kl_weight = 0.05: the settings the
// reference comparisons below replay.
AdaptOptions EveryMathOption() {
  AdaptOptions options;
  options.iterations = 4;
  options.inner_steps = 3;
  options.gamma = 0.5f;
  options.scale_free_gamma = true;
  options.beta = 0.2f;
  options.lambda = 0.5f;
  options.kl_weight = 0.05f;
  return options;
}

class WeightedLoopTest : public ::testing::TestWithParam<WeightSharing> {};

TEST_P(WeightedLoopTest, EqualsTheReferenceIterations) {
  const WeightSharing sharing = GetParam();
  const int A = 4, d = 6;
  const Data train = RandomData(90, d, A, 3, 7), test = RandomData(15, d, A, 4);
  const SoftmaxPolicy base = SoftmaxPolicy::Random(A, d, 0.4f, 5);
  AdaptOptions options = EveryMathOption();
  options.sharing = sharing;
  ThreadPool pool(1);
  RunContext context;
  context.pool = &pool;
  ImportanceWeights weights;
  ASSERT_OK_AND_ASSIGN(AdaptResult result,
                       Adapt(base, train.View(), test.View(), options, &weights, context));

  const int32_t* ids = sharing == WeightSharing::kPerEpisode ? train.episode.data()
                       : sharing == WeightSharing::kPerTask  ? train.task.data()
                                                             : nullptr;
  ASSERT_OK_AND_ASSIGN(WeightLayout layout, WeightLayout::Make(sharing, ids, 90));
  std::vector<double> offset(90);
  for (int n = 0; n < 90; ++n) offset[n] = layout.offset(n);
  int64_t groups = 0;
  for (int64_t size : layout.group_sizes()) groups += size > 0;
  const double gamma = 0.5 * (layout.shared() ? groups : 90);
  EXPECT_FLOAT_EQ(result.gamma_used, gamma);
  VectorD theta = base.parameters().cast<double>();
  VectorD p = VectorD::Zero(layout.num_logits());
  for (int it = 0; it < 4; ++it) {
    reference::WeightedIteration(train.S, train.a, test.S, test.a, ids,
                                 layout.shared() ? offset.data() : nullptr, A, d, gamma, 3, 0.2,
                                 0.5, 0.05, &theta, &p);
  }
  EXPECT_LT((result.policy.parameters().cast<double>() - theta).cwiseAbs().maxCoeff(),
            1e-4 * (1 + theta.cwiseAbs().maxCoeff()));
  ASSERT_EQ(weights.p.size(), p.size());
  EXPECT_GT(p.cwiseAbs().maxCoeff(), 1e-3);  // the weights did move
  EXPECT_LT((weights.p.cast<double>() - p).cwiseAbs().maxCoeff(), 1e-3 * p.cwiseAbs().maxCoeff());
  const VectorD P = reference::RowWeights(p, 90, ids, layout.shared() ? offset.data() : nullptr);
  EXPECT_LT((result.P.cast<double>() - P).cwiseAbs().maxCoeff(), 1e-3 * P.maxCoeff());
  EXPECT_NEAR(result.final_progress.effective_sample_size, 1.0 / P.squaredNorm(),
              1e-3 / P.squaredNorm());
}

INSTANTIATE_TEST_SUITE_P(Sharing, WeightedLoopTest,
                         ::testing::Values(WeightSharing::kPerSample, WeightSharing::kPerEpisode,
                                           WeightSharing::kPerTask));

TEST(AdaptTest, FullBatchRunsAreBitwiseDeterministicAcrossThreadCounts) {
  const Data train = RandomData(3000, 12, 5, 6), test = RandomData(300, 12, 5, 7);
  const SoftmaxPolicy base = SoftmaxPolicy::Random(5, 12, 0.2f, 8);
  AdaptOptions options;
  options.iterations = 5;
  options.scale_free_gamma = true;
  options.kl_weight = 0.01f;
  ThreadPool pool(1);
  auto run = [&](ThreadPool* threads) {
    RunContext context;
    context.pool = threads;
    ImportanceWeights weights;
    absl::StatusOr<AdaptResult> result =
        Adapt(base, train.View(), test.View(), options, &weights, context);
    EXPECT_OK(result);
    return std::make_pair(result->policy.parameters(), weights.p);
  };
  const auto first = run(&pool);
  EXPECT_EQ(first, run(&pool));
  EXPECT_EQ(first, run(nullptr));
}

// Adapt from fresh weights; the result and the weights it leaves (an
// EXPECT failure, and an empty result, if it fails).
std::pair<AdaptResult, VectorF> AdaptFresh(const SoftmaxPolicy& base, const Data& train,
                                           const Data& test, const AdaptOptions& options,
                                           const RunContext& context) {
  ImportanceWeights weights;
  absl::StatusOr<AdaptResult> result = Adapt(base, train.View(), test.View(), options, &weights, context);
  EXPECT_TRUE(result.ok()) << result.status();
  return {result.ok() ? *std::move(result) : AdaptResult(), weights.p};
}

// The single-pass p-steps are the two-pass ones in another order: equal up
// to float rounding, with every option that changes the math, full batch
// and minibatches.
TEST(AdaptTest, SinglePassEqualsTwoPassWithMinibatchesAndThePenalty) {
  const Data train = RandomData(2500, 12, 5, 6), test = RandomData(300, 12, 5, 7);
  const SoftmaxPolicy base = SoftmaxPolicy::Random(5, 12, 0.2f, 8);
  for (int64_t batch : {int64_t{0}, int64_t{700}}) {
    SCOPED_TRACE(::testing::Message() << "train_batch_size " << batch);
    AdaptOptions options;
    options.iterations = 6;
    options.inner_steps = 4;
    options.scale_free_gamma = true;
    options.kl_weight = 0.02f;
    options.lambda = 0.5f;
    options.train_batch_size = batch;
    options.test_batch_size = batch > 0 ? 100 : 0;
    ThreadPool pool(1);
    RunContext context;
    context.pool = &pool;
    auto run = [&](bool single_pass) {
      options.single_pass = single_pass;
      return AdaptFresh(base, train, test, options, context);
    };
    const auto [one, one_p] = run(true);
    const auto [two, two_p] = run(false);
    const float phi_scale = two.policy.parameters().cwiseAbs().maxCoeff();
    EXPECT_LT((one.policy.parameters() - two.policy.parameters()).cwiseAbs().maxCoeff(),
              1e-5f * phi_scale);
    EXPECT_LT((one_p - two_p).cwiseAbs().maxCoeff(), 1e-4f * (1 + two_p.cwiseAbs().maxCoeff()));
    EXPECT_GT(two_p.cwiseAbs().maxCoeff(), 1e-3f);  // the weights did move
    EXPECT_LT((one.P - two.P).cwiseAbs().maxCoeff(), 1e-4f * two.P.maxCoeff());
    EXPECT_NEAR(one.final_progress.J, two.final_progress.J, 1e-4 * two.final_progress.J);
  }
}

// The direction objective runs the same in both orders, and its phi step
// is c* G^T P: with no p-steps (P uniform) one outer iteration moves phi by
// exactly beta c* G^T P, checked against the reference's explicit G.
TEST(AdaptTest, DirectionObjectiveSinglePassEqualsTwoPassAndStepsByTheLeastSquaresScale) {
  const Data train = RandomData(2500, 12, 5, 36);
  Data test = RandomData(300, 12, 5, 37);
  test.S *= 3.0f;  // a test gradient larger than the training ones, as on image states
  const SoftmaxPolicy base = SoftmaxPolicy::Random(5, 12, 0.2f, 38);
  AdaptOptions options;
  options.objective = MatchObjective::kDirection;
  options.iterations = 6;
  options.inner_steps = 4;
  options.scale_free_gamma = true;
  RunContext context;
  auto run = [&](bool single_pass) {
    options.single_pass = single_pass;
    return AdaptFresh(base, train, test, options, context);
  };
  const auto [one, one_p] = run(true);
  const auto [two, two_p] = run(false);
  EXPECT_LT((one.policy.parameters() - two.policy.parameters()).cwiseAbs().maxCoeff(),
            1e-5f * two.policy.parameters().cwiseAbs().maxCoeff());
  EXPECT_LT((one_p - two_p).cwiseAbs().maxCoeff(), 1e-4f * (1 + two_p.cwiseAbs().maxCoeff()));
  EXPECT_GT(two_p.cwiseAbs().maxCoeff(), 1e-3f);

  options.iterations = 1;
  options.inner_steps = 0;
  const AdaptResult step = AdaptFresh(base, train, test, options, context).first;
  const int A = 5, d = 12;
  const VectorD theta = base.parameters().cast<double>();
  const VectorD m = reference::PerSampleGradients(theta, A, d, train.S, train.a).colwise().mean().transpose();
  const VectorD g = reference::PerSampleGradients(theta, A, d, test.S, test.a).colwise().mean().transpose();
  const double c = std::max(0.0, m.dot(g) / m.squaredNorm());
  ASSERT_GT(c, 0.0);
  EXPECT_GT(std::abs(c - 1.0), 0.05) << "c* " << c;  // another step than the paper's 1 x G^T P
  const VectorD expected = theta - double{options.beta} * c * m;
  EXPECT_LT((step.policy.parameters().cast<double>() - expected).cwiseAbs().maxCoeff(),
            1e-5 * expected.cwiseAbs().maxCoeff());
}

// Normalised per-sample gradients: both p-step orders equal the
// reference's Algorithm 1 on G with unit rows (explicit G, double), with the
// penalty and lambda on; and the option changes the result.
TEST(AdaptTest, NormalizedSampleGradientsEqualTheReferenceInBothPassOrders) {
  const int A = 4, d = 6;
  const Data train = RandomData(90, d, A, 51, 7);
  Data test = RandomData(15, d, A, 52);
  test.S *= 3.0f;
  const SoftmaxPolicy base = SoftmaxPolicy::Random(A, d, 0.4f, 53);
  AdaptOptions options = EveryMathOption();
  options.normalize_sample_gradients = true;
  RunContext context;
  VectorD theta = base.parameters().cast<double>();
  VectorD p = VectorD::Zero(90);
  for (int it = 0; it < 4; ++it) {
    reference::WeightedIteration(train.S, train.a, test.S, test.a, nullptr, nullptr, A, d, 0.5 * 90, 3,
                                 0.2, 0.5, 0.05, &theta, &p, /*normalize=*/true);
  }
  ASSERT_GT(p.cwiseAbs().maxCoeff(), 1e-3);  // the weights did move
  for (bool single_pass : {true, false}) {
    SCOPED_TRACE(single_pass ? "single pass" : "two pass");
    options.single_pass = single_pass;
    const auto [result, weights] = AdaptFresh(base, train, test, options, context);
    EXPECT_LT((result.policy.parameters().cast<double>() - theta).cwiseAbs().maxCoeff(),
              1e-4 * (1 + theta.cwiseAbs().maxCoeff()));
    ASSERT_EQ(weights.size(), p.size());
    EXPECT_LT((weights.cast<double>() - p).cwiseAbs().maxCoeff(), 1e-3 * p.cwiseAbs().maxCoeff());
  }
  options.normalize_sample_gradients = false;
  const AdaptResult plain = AdaptFresh(base, train, test, options, context).first;
  EXPECT_GT((plain.policy.parameters().cast<double>() - theta).cwiseAbs().maxCoeff(),
            1e-2 * (1 + theta.cwiseAbs().maxCoeff()));
}

// A step too large overflows: the run fails naming the parameters and
// leaves the caller's weights untouched, for every method (it must not
// return a policy of NaNs, which the server would publish).
TEST(AdaptTest, ADivergingRunFailsAndLeavesTheWeightsUntouched) {
  const Data train = RandomData(500, 8, 5, 41);
  Data test = RandomData(100, 8, 5, 42);
  test.S *= 50.0f;
  const SoftmaxPolicy base = SoftmaxPolicy::Random(5, 8, 0.2f, 43);
  RunContext context;
  for (Method method : {Method::kWeighted, Method::kDagger, Method::kFinetune}) {
    SCOPED_TRACE(std::string(MethodName(method)));
    AdaptOptions options;
    options.method = method;
    options.iterations = 200;
    options.beta = 3e38f;  // near FLT_MAX: the first steps overflow to inf
    options.gamma = 3e38f;
    ImportanceWeights weights;
    weights.p = VectorF::Constant(500, 0.25f);
    const absl::StatusOr<AdaptResult> result = Adapt(base, train.View(), test.View(), options, &weights, context);
    EXPECT_THAT(result.status(), StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("diverge")));
    EXPECT_EQ(weights.p, VectorF::Constant(500, 0.25f));
  }
}

// The ESS floor: a run whose P collapses keeps ESS at the floor in every
// report and at the end, in both orders of the p-steps and with shared
// weights; floor 0 is the run without it, bit for bit.
TEST(AdaptTest, TheEssFloorKeepsPSpreadAndZeroIsNoFloor) {
  const Data train = RandomData(1200, 10, 5, 51);
  Data test = RandomData(200, 10, 5, 52);
  test.S *= 3.0f;
  const SoftmaxPolicy base = SoftmaxPolicy::Random(5, 10, 0.2f, 53);
  AdaptOptions options;
  options.iterations = 20;
  options.scale_free_gamma = true;
  options.gamma = 5.0f;  // collapses P without the floor
  RunContext context;
  const AdaptResult free = AdaptFresh(base, train, test, options, context).first;
  ASSERT_LT(free.final_progress.effective_sample_size, 20.0);
  options.min_effective_sample_size = 0.0;
  EXPECT_EQ(AdaptFresh(base, train, test, options, context).first.policy.parameters(), free.policy.parameters());
  for (bool single_pass : {true, false}) {
    for (WeightSharing sharing : {WeightSharing::kPerSample, WeightSharing::kPerEpisode}) {
      SCOPED_TRACE(::testing::Message() << (single_pass ? "single pass " : "two pass ") << WeightSharingName(sharing));
      options.single_pass = single_pass;
      options.sharing = sharing;
      options.min_effective_sample_size = sharing == WeightSharing::kPerSample ? 100.0 : 30.0;
      std::vector<double> reported;
      RunContext watching;
      watching.progress = [&](const Progress& p) {
        reported.push_back(p.effective_sample_size);
        return true;
      };
      const AdaptResult floored = AdaptFresh(base, train, test, options, watching).first;
      ASSERT_FALSE(reported.empty());
      for (double ess : reported) EXPECT_GE(ess, 0.99 * options.min_effective_sample_size);
      EXPECT_GE(floored.final_progress.effective_sample_size, 0.99 * options.min_effective_sample_size);
      EXPECT_NEAR(EffectiveSampleSize(floored.P), floored.final_progress.effective_sample_size, 1e-3);
    }
  }
  options.state_precision = StatePrecision::kBfloat16;
  EXPECT_THAT(options.Validate(), StatusIs(absl::StatusCode::kInvalidArgument,
                                           HasSubstr("min_effective_sample_size: needs float32 states")));
}

TEST(AdaptTest, Bfloat16StatesStayCloseToFloat32AndNeedPerSampleWeights) {
  const Data train = RandomData(2500, 40, 5, 16), test = RandomData(300, 40, 5, 17);
  const SoftmaxPolicy base = SoftmaxPolicy::Random(5, 40, 0.2f, 18);
  AdaptOptions options;
  options.iterations = 8;
  options.scale_free_gamma = true;
  RunContext context;
  auto run = [&](StatePrecision precision) {
    options.state_precision = precision;
    return AdaptFresh(base, train, test, options, context).first;
  };
  const AdaptResult f32 = run(StatePrecision::kFloat32);
  const AdaptResult bf16 = run(StatePrecision::kBfloat16);
  const VectorF dphi = bf16.policy.parameters() - f32.policy.parameters();
  const VectorF moved = f32.policy.parameters() - base.parameters();
  // Another result (the states were rounded), but a small change next to
  // what adaptation did.
  EXPECT_GT(dphi.cwiseAbs().maxCoeff(), 0.0f);
  EXPECT_LT(dphi.cwiseAbs().maxCoeff(), 0.02f * moved.cwiseAbs().maxCoeff());
  EXPECT_LT((bf16.P - f32.P).cwiseAbs().maxCoeff(), 0.02f * f32.P.maxCoeff());
  // Minibatches gather their rows from the bfloat16 copy.
  options.train_batch_size = 700;
  const AdaptResult f32_batch = run(StatePrecision::kFloat32);
  const AdaptResult bf16_batch = run(StatePrecision::kBfloat16);
  EXPECT_LT((bf16_batch.policy.parameters() - f32_batch.policy.parameters()).cwiseAbs().maxCoeff(),
            0.02f * (f32_batch.policy.parameters() - base.parameters()).cwiseAbs().maxCoeff());
  options.train_batch_size = 0;

  options.sharing = WeightSharing::kPerTask;
  options.state_precision = StatePrecision::kBfloat16;
  ImportanceWeights weights;
  EXPECT_THAT(Adapt(base, train.View(), test.View(), options, &weights, context).status(),
              StatusIs(absl::StatusCode::kInvalidArgument,
                       HasSubstr("state_precision: BFLOAT16 needs per-sample weights")));
}

TEST(AdaptTest, ReportsHowWellTheWeightedGradientPointsAtTheTestGradient) {
  // cos(G^T P, g_test) and ||g_test|| at the returned policy, against the
  // reference's explicit G (a cosine near 0 says no reweighting
  // of D_train reaches the test gradient).
  const int A = 4, d = 6;
  const Data train = RandomData(300, d, A, 21), test = RandomData(60, d, A, 22);
  const SoftmaxPolicy base = SoftmaxPolicy::Random(A, d, 0.3f, 23);
  AdaptOptions options;
  options.iterations = 5;
  options.scale_free_gamma = true;
  RunContext context;
  ImportanceWeights weights;
  ASSERT_OK_AND_ASSIGN(AdaptResult result, Adapt(base, train.View(), test.View(), options, &weights, context));
  const VectorD theta = result.policy.parameters().cast<double>();
  const VectorD GtP = reference::PerSampleGradients(theta, A, d, train.S, train.a).transpose() *
                      result.P.cast<double>();
  const VectorD g_test =
      reference::PerSampleGradients(theta, A, d, test.S, test.a).colwise().mean().transpose();
  const double cosine = GtP.dot(g_test) / (GtP.norm() * g_test.norm());
  EXPECT_NEAR(result.final_progress.gradient_cosine, cosine, 1e-4);
  EXPECT_NEAR(result.final_progress.test_gradient_norm, g_test.norm(), 1e-5 * g_test.norm());
  EXPECT_GT(std::abs(cosine), 1e-3);  // a figure worth checking, not 0 by construction
  // The other methods have no weighted gradient to compare.
  options.method = Method::kFinetune;
  ASSERT_OK_AND_ASSIGN(AdaptResult finetune, Adapt(base, train.View(), test.View(), options, nullptr, context));
  EXPECT_EQ(finetune.final_progress.gradient_cosine, 0.0);
}

TEST(AdaptTest, EveryReportSaysHowFarTheTestStatesLieFromTheTrainingStates) {
  const Data train = RandomData(400, 5, 3, 31), test = RandomData(50, 5, 3, 32);
  const SoftmaxPolicy base = SoftmaxPolicy::Random(3, 5, 0.3f, 33);
  const ManifoldDistance expected = DistanceToTraining(train.S, test.S, train.episode.data());
  ASSERT_GT(expected.train_median, 0.0);
  for (Method method : {Method::kWeighted, Method::kDagger, Method::kFinetune}) {
    SCOPED_TRACE(MethodName(method));
    AdaptOptions options;
    options.method = method;
    options.iterations = 4;
    options.progress_every = 2;
    std::vector<Progress> reports;
    RunContext context;
    context.progress = [&reports](const Progress& p) {
      reports.push_back(p);
      return true;
    };
    ImportanceWeights weights;
    ASSERT_OK_AND_ASSIGN(AdaptResult result,
                         Adapt(base, train.View(), test.View(), options, &weights, context));
    ASSERT_FALSE(reports.empty());
    for (const Progress& p : reports) {
      EXPECT_EQ(p.test_manifold_distance, expected.test_median);
      EXPECT_EQ(p.train_manifold_distance, expected.train_median);
    }
    EXPECT_EQ(result.final_progress.test_manifold_distance, expected.test_median);
  }
}

TEST(AdaptTest, MinibatchRunsAreDeterministicGivenTheSeed) {
  const Data train = RandomData(500, 6, 3, 9), test = RandomData(80, 6, 3, 10);
  const SoftmaxPolicy base(3, 6);
  AdaptOptions options;
  options.iterations = 6;
  options.train_batch_size = 64;
  options.test_batch_size = 16;
  options.scale_free_gamma = true;
  auto run = [&](uint64_t seed) {
    options.seed = seed;
    ImportanceWeights weights;
    absl::StatusOr<AdaptResult> result =
        Adapt(base, train.View(), test.View(), options, &weights, RunContext());
    EXPECT_OK(result);
    return weights.p;
  };
  const VectorF first = run(1);
  EXPECT_EQ(first, run(1));
  EXPECT_NE(first, run(2));
  // Only the minibatches' logits move: at most 6 * 64 of the 500.
  EXPECT_LE((first.array() != 0.0f).count(), 6 * 64);
  EXPECT_GT((first.array() != 0.0f).count(), 64);
}

TEST(AdaptTest, CancelsThroughTheFlagOrTheCallbackAndLeavesWeightsUntouched) {
  const Data train = RandomData(200, 5, 3, 11), test = RandomData(30, 5, 3, 12);
  const SoftmaxPolicy base(3, 5);
  AdaptOptions options;
  options.iterations = 50;
  options.progress_every = 1;
  ImportanceWeights weights;
  weights.p = VectorF::Constant(200, 0.25f);
  std::atomic<bool> cancel{true};
  RunContext context;
  context.cancel = &cancel;
  EXPECT_THAT(Adapt(base, train.View(), test.View(), options, &weights, context).status(),
              StatusIs(absl::StatusCode::kCancelled, HasSubstr("iteration 0")));
  cancel = false;
  std::vector<int64_t> seen;
  context.progress = [&](const Progress& progress) {
    seen.push_back(progress.iteration);
    return progress.iteration < 3;
  };
  EXPECT_THAT(Adapt(base, train.View(), test.View(), options, &weights, context).status(),
              StatusIs(absl::StatusCode::kCancelled, HasSubstr("iteration 3")));
  EXPECT_THAT(seen, ::testing::ElementsAre(0, 1, 2, 3));
  EXPECT_EQ(weights.p, VectorF::Constant(200, 0.25f));
  options.method = Method::kFinetune;
  seen.clear();
  EXPECT_THAT(Adapt(base, train.View(), test.View(), options, nullptr, context).status(),
              StatusIs(absl::StatusCode::kCancelled, HasSubstr("cancelled")));
  EXPECT_EQ(seen.size(), 4u);
}

TEST(AdaptTest, ReportsProgressEveryNIterationsAndAtTheEnd) {
  const Data train = RandomData(100, 5, 3, 13), test = RandomData(20, 5, 3, 14);
  AdaptOptions options;
  options.iterations = 25;
  options.progress_every = 10;
  std::vector<Progress> reports;
  RunContext context;
  context.progress = [&](const Progress& progress) {
    reports.push_back(progress);
    return true;
  };
  ImportanceWeights weights;
  ASSERT_OK(Adapt(SoftmaxPolicy(3, 5), train.View(), test.View(), options, &weights, context));
  ASSERT_EQ(reports.size(), 4u);
  EXPECT_EQ(reports[1].iteration, 10);
  EXPECT_EQ(reports[3].iteration, 25);
  EXPECT_EQ(reports[3].iterations, 25);
  for (const Progress& progress : reports) {
    EXPECT_GT(progress.J, 0.0);
    EXPECT_GT(progress.test_loss, 0.0);
    EXPECT_GT(progress.weighted_train_loss, 0.0);
    EXPECT_GT(progress.effective_sample_size, 1.0);
    EXPECT_LE(progress.effective_sample_size, 100.0 + 1e-3);
  }
  EXPECT_GE(reports[3].elapsed_seconds, reports[0].elapsed_seconds);
}

TEST(AdaptTest, WeightsPersistAndGrowWithDTrain) {
  const Data train = RandomData(300, 5, 3, 15), test = RandomData(40, 5, 3, 16);
  const SoftmaxPolicy base(3, 5);
  AdaptOptions options;
  options.iterations = 5;
  options.scale_free_gamma = true;
  ImportanceWeights weights;
  Data first = train;
  first.S.conservativeResize(200, Eigen::NoChange);
  first.a.conservativeResize(200);
  first.episode.conservativeResize(200);
  first.task.conservativeResize(200);
  ASSERT_OK(Adapt(base, first.View(), test.View(), options, &weights, RunContext()));
  const VectorF after_first = weights.p;
  ASSERT_EQ(after_first.size(), 200);
  // A second trial with D_train grown by 100 rows: old logits carry over,
  // the new rows start at 0.
  options.iterations = 0;
  ASSERT_OK_AND_ASSIGN(AdaptResult result,
                       Adapt(base, train.View(), test.View(), options, &weights, RunContext()));
  ASSERT_EQ(weights.p.size(), 300);
  EXPECT_EQ(weights.p.head(200), after_first);
  EXPECT_TRUE((weights.p.tail(100).array() == 0.0f).all());
  EXPECT_EQ(result.P.size(), 300);
  // Shrinking is refused, and so is changing the sharing of existing weights.
  options.iterations = 1;
  EXPECT_THAT(Adapt(base, first.View(), test.View(), options, &weights, RunContext()).status(),
              StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("only grow")));
  options.sharing = WeightSharing::kPerTask;
  EXPECT_THAT(Adapt(base, train.View(), test.View(), options, &weights, RunContext()).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("sharing")));
}

TEST(TrainPolicyTest, LearnsALinearRuleAndValidates) {
  std::mt19937_64 rng(17);
  const MatrixRM rule = RandomStates(4, 6, rng);
  Data train{RandomStates(2000, 6, rng), {}, {}, {}};
  train.a = Label(rule, train.S);
  TrainPolicyOptions options;
  options.steps = 400;
  options.alpha = 0.5f;
  std::vector<double> losses;
  RunContext context;
  context.progress = [&](const Progress& progress) {
    losses.push_back(progress.weighted_train_loss);
    return true;
  };
  ASSERT_OK_AND_ASSIGN(TrainPolicyResult result,
                       TrainPolicy(train.View(), 4, nullptr, options, context));
  EXPECT_GT(result.train.accuracy, 0.9);
  EXPECT_NEAR(losses.front(), std::log(4.0), 1e-5);  // theta = 0: uniform
  EXPECT_LT(losses.back(), 0.5 * losses.front());
  options.batch_size = 100;
  ASSERT_OK_AND_ASSIGN(TrainPolicyResult batched,
                       TrainPolicy(train.View(), 4, nullptr, options, RunContext()));
  EXPECT_GT(batched.train.accuracy, 0.85);
  EXPECT_THAT(TrainPolicy(Demonstrations(), 4, nullptr, options, RunContext()).status(),
              StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("D_train is empty")));
  options.steps = -1;
  EXPECT_THAT(TrainPolicy(train.View(), 4, nullptr, options, RunContext()).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("steps")));
}

// ---------------------------------------------------------------------------
// Behaviour on synthetic data.
//
// Task shift: kTasks training tasks draw states from the same distribution
// (their inputs overlap completely) but label them by different linear
// rules; the test task follows rule kMatching. theta* is trained on the
// mixture, so it is mediocre on every rule.

constexpr int kA = 3, kD = 8, kTasks = 4, kPerTask = 600, kMatching = 2;

struct TaskShift {
  Data train, test, held_out;
  SoftmaxPolicy theta_star;
};

TaskShift MakeTaskShift(bool shuffle_test_labels) {
  std::mt19937_64 rng(2024);
  std::vector<MatrixRM> rules;
  for (int t = 0; t < kTasks; ++t) rules.push_back(RandomStates(kA, kD, rng));
  TaskShift shift;
  Data& train = shift.train;
  train.S = RandomStates(kTasks * kPerTask, kD, rng);
  train.a.resize(kTasks * kPerTask);
  train.task.resize(kTasks * kPerTask);
  train.episode.resize(kTasks * kPerTask);
  for (int t = 0; t < kTasks; ++t) {
    train.a.segment(t * kPerTask, kPerTask) =
        Label(rules[t], train.S.middleRows(t * kPerTask, kPerTask));
    train.task.segment(t * kPerTask, kPerTask).setConstant(t);
    for (int i = 0; i < kPerTask; ++i) train.episode[t * kPerTask + i] = t * 10 + i / 60;
  }
  shift.test.S = RandomStates(300, kD, rng);
  shift.test.a = Label(rules[kMatching], shift.test.S);
  if (shuffle_test_labels) std::shuffle(shift.test.a.begin(), shift.test.a.end(), rng);
  shift.held_out.S = RandomStates(2000, kD, rng);
  shift.held_out.a = Label(rules[kMatching], shift.held_out.S);
  TrainPolicyOptions train_options;
  train_options.steps = 300;
  train_options.alpha = 0.5f;
  shift.theta_star = TrainPolicy(train.View(), kA, nullptr, train_options, RunContext())->policy;
  return shift;
}

double HeldOutAccuracy(const SoftmaxPolicy& policy, const Data& held_out) {
  MatrixRM R;
  return ComputeResiduals(policy, held_out.S, held_out.a, &R, nullptr).accuracy;
}

AdaptOptions TaskShiftOptions() {
  AdaptOptions options;
  options.iterations = 150;
  options.scale_free_gamma = true;
  options.gamma = 0.05f;  // the paper's, with the scale-free step: gamma * N
  options.beta = 0.5f;
  options.progress_every = 150;
  return options;
}

// The audit GetImportanceWeights gives of a run's P (SummarizeWeights over
// D_train's tasks, 10 rows each way).
WeightsSummary Audit(const AdaptResult& result, const Demonstrations& train) {
  return SummarizeWeights(result.P, train.task_ids, train.episode_ids, 10);
}

TEST(BehaviourTest, TaskShiftPutsTheMassOnTheMatchingTask) {
  const TaskShift shift = MakeTaskShift(false);
  ImportanceWeights weights;
  ASSERT_OK_AND_ASSIGN(AdaptResult result,
                       Adapt(shift.theta_star, shift.train.View(), shift.test.View(),
                             TaskShiftOptions(), &weights, RunContext()));
  const WeightsSummary summary = Audit(result, shift.train.View());
  const double mass = summary.mass_per_task.at(kMatching);
  std::printf("task shift: P mass on the matching task %.3f (uniform share %.3f), ESS %.0f of %d\n",
              mass, 1.0 / kTasks, result.final_progress.effective_sample_size, kTasks * kPerTask);
  EXPECT_GT(mass, 0.7);  // uniform: 0.25
  for (int t = 0; t < kTasks; ++t) {
    if (t != kMatching) {
      EXPECT_LT(summary.mass_per_task[t], 0.15) << "task " << t;
    }
  }
  // The audit list: the highest-weighted rows are mostly the matching task's.
  int matching_in_top = 0;
  for (int64_t n : summary.highest) matching_in_top += shift.train.task[n] == kMatching;
  std::printf("  of the 10 highest-weighted rows, %d are the matching task's\n", matching_in_top);
  EXPECT_EQ(shift.train.task[summary.highest[0]], kMatching);
  EXPECT_GE(matching_in_top, 7);

  // The three methods, on held-out states of the test task (recorded for
  // the experiment runner; the paper's ordering is DAgger < fine-tune < ours).
  AdaptOptions options = TaskShiftOptions();
  const double base = HeldOutAccuracy(shift.theta_star, shift.held_out);
  std::printf("held-out accuracy on the test task: theta* %.3f", base);
  for (Method method : {Method::kDagger, Method::kFinetune, Method::kWeighted}) {
    options.method = method;
    ImportanceWeights fresh;
    ASSERT_OK_AND_ASSIGN(AdaptResult adapted,
                         Adapt(shift.theta_star, shift.train.View(), shift.test.View(), options,
                               &fresh, RunContext()));
    std::printf(", %s %.3f (D_test %.3f)", std::string(MethodName(method)).c_str(),
                HeldOutAccuracy(adapted.policy, shift.held_out),
                adapted.final_progress.test_accuracy);
    if (method == Method::kWeighted) {
      EXPECT_GT(HeldOutAccuracy(adapted.policy, shift.held_out), base + 0.1);
    }
  }
  std::printf("\n");
}

// The same with the test task's labels shuffled: no task's rule explains
// them, so no task gets the mass a real match gets.
TEST(BehaviourTest, TaskShiftWithShuffledTestLabelsFindsNoTask) {
  const TaskShift shift = MakeTaskShift(true);
  ImportanceWeights weights;
  ASSERT_OK_AND_ASSIGN(AdaptResult result,
                       Adapt(shift.theta_star, shift.train.View(), shift.test.View(),
                             TaskShiftOptions(), &weights, RunContext()));
  const std::vector<double> mass = Audit(result, shift.train.View()).mass_per_task;
  std::printf("shuffled labels: P mass per task %.3f %.3f %.3f %.3f\n", mass[0], mass[1], mass[2],
              mass[3]);
  EXPECT_LT(*std::max_element(mass.begin(), mass.end()), 0.5);
}

// Label noise: one task, 50 % of the training labels replaced by another
// action, a clean test task with the same rule.
TEST(BehaviourTest, LabelNoiseGetsLowerWeights) {
  std::mt19937_64 rng(99);
  const MatrixRM rule = RandomStates(kA, kD, rng);
  const int64_t N = 2000;
  Data train{RandomStates(N, kD, rng), {}, {}, {}};
  train.a = Label(rule, train.S);
  std::vector<bool> corrupted(N);
  std::uniform_int_distribution<int> other(1, kA - 1);
  for (int64_t n = 0; n < N; ++n) {
    corrupted[n] = n % 2 == 1;
    if (corrupted[n]) train.a[n] = (train.a[n] + other(rng)) % kA;
  }
  Data test{RandomStates(300, kD, rng), {}, {}, {}};
  test.a = Label(rule, test.S);
  TrainPolicyOptions train_options;
  train_options.steps = 300;
  train_options.alpha = 0.5f;
  ASSERT_OK_AND_ASSIGN(TrainPolicyResult theta_star,
                       TrainPolicy(train.View(), kA, nullptr, train_options, RunContext()));
  AdaptOptions options = TaskShiftOptions();
  ImportanceWeights weights;
  ASSERT_OK_AND_ASSIGN(AdaptResult result, Adapt(theta_star.policy, train.View(), test.View(),
                                                 options, &weights, RunContext()));
  double clean_mean = 0, corrupted_mean = 0;
  std::vector<float> clean_P, corrupted_P;
  for (int64_t n = 0; n < N; ++n) (corrupted[n] ? corrupted_P : clean_P).push_back(result.P[n]);
  for (float x : clean_P) clean_mean += x / clean_P.size();
  for (float x : corrupted_P) corrupted_mean += x / corrupted_P.size();
  // AUROC: the probability that a random clean sample outweighs a random
  // corrupted one (ties count half).
  std::sort(corrupted_P.begin(), corrupted_P.end());
  double wins = 0;
  for (float x : clean_P) {
    const auto lo = std::lower_bound(corrupted_P.begin(), corrupted_P.end(), x);
    const auto hi = std::upper_bound(corrupted_P.begin(), corrupted_P.end(), x);
    wins += (lo - corrupted_P.begin()) + 0.5 * (hi - lo);
  }
  const double auroc = wins / (double(clean_P.size()) * corrupted_P.size());
  std::printf("label noise: mean P clean %.3g, corrupted %.3g (uniform %.3g), AUROC %.3f\n",
              clean_mean, corrupted_mean, 1.0 / N, auroc);
  EXPECT_LT(corrupted_mean, 0.5 * clean_mean);
  EXPECT_GT(auroc, 0.8);
}

// The KL penalty and weight sharing raise the effective sample size.
TEST(BehaviourTest, PenaltyAndSharingRaiseTheEffectiveSampleSize) {
  const TaskShift shift = MakeTaskShift(false);
  auto ess = [&](float kl_weight, WeightSharing sharing) {
    AdaptOptions options = TaskShiftOptions();
    options.kl_weight = kl_weight;
    options.sharing = sharing;
    ImportanceWeights weights;
    absl::StatusOr<AdaptResult> result = Adapt(shift.theta_star, shift.train.View(),
                                               shift.test.View(), options, &weights, RunContext());
    EXPECT_OK(result);
    return std::make_pair(result->final_progress.effective_sample_size,
                          Audit(*result, shift.train.View()).mass_per_task.at(kMatching));
  };
  const auto plain = ess(0.0f, WeightSharing::kPerSample);
  const auto penalised = ess(0.01f, WeightSharing::kPerSample);
  const auto per_episode = ess(0.0f, WeightSharing::kPerEpisode);
  const auto per_task = ess(0.0f, WeightSharing::kPerTask);
  std::printf(
      "ESS (matching-task mass): per sample %.0f (%.2f), + KL 0.01 %.0f (%.2f), "
      "per episode %.0f (%.2f), per task %.0f (%.2f)\n",
      plain.first, plain.second, penalised.first, penalised.second, per_episode.first,
      per_episode.second, per_task.first, per_task.second);
  EXPECT_GT(penalised.first, 1.2 * plain.first);
  EXPECT_GT(per_episode.first, 1.2 * plain.first);
  EXPECT_GT(per_task.first, 1.2 * plain.first);
  // Sharing keeps finding the task.
  EXPECT_GT(per_task.second, 0.7);
  EXPECT_GT(per_episode.second, 0.7);
}

}  // namespace
}  // namespace metaadapt::learning
