// Training theta* on badly conditioned states: states
// standardised with D_train's statistics, and training to convergence with
// Adam and a stopping rule on the gradient norm.
#include "common/learning/standardize.h"

#include <random>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "common/learning/adapt.h"
#include "tests/learning/synthetic.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::learning {
namespace {

using ::metaadapt::testing::StatusIs;
using ::testing::HasSubstr;
using testing::RandomStates;

TEST(StandardizeTest, StatisticsAreEachColumnsMeanAndStandardDeviation) {
  MatrixRM S(4, 3);
  S << 1, 10, 5,  //
      2, 20, 5,   //
      3, 30, 5,   //
      4, 40, 5;
  const StateStandardization z = ComputeStandardization(S);
  EXPECT_NEAR(z.mean[0], 2.5f, 1e-6f);
  EXPECT_NEAR(z.mean[1], 25.0f, 1e-5f);
  EXPECT_NEAR(z.scale[0], std::sqrt(1.25f), 1e-6f);  // population standard deviation
  EXPECT_NEAR(z.scale[1], 10 * std::sqrt(1.25f), 1e-5f);
  EXPECT_EQ(z.mean[2], 5.0f);
  EXPECT_EQ(z.scale[2], 1.0f);  // constant: only centred
  MatrixRM Sz = S;
  Standardize(z, &Sz);
  for (int j = 0; j < 2; ++j) {
    EXPECT_NEAR(Sz.col(j).mean(), 0.0f, 1e-6f);
    EXPECT_NEAR(Sz.col(j).squaredNorm() / 4, 1.0f, 1e-5f);
  }
  EXPECT_EQ(Sz.col(2).cwiseAbs().maxCoeff(), 0.0f);
}

TEST(StandardizeTest, SmallSpreadsAroundLargeMeansAreMeasuredExactly) {
  // E[s^2] - E[s]^2 would lose these to cancellation in float.
  MatrixRM S(1000, 1);
  const float hi = 1e4f + 1e-2f, lo = 1e4f - 1e-2f;  // as float stores them
  for (int n = 0; n < 1000; ++n) S(n, 0) = n % 2 == 0 ? hi : lo;
  const StateStandardization z = ComputeStandardization(S);
  EXPECT_NEAR(z.scale[0], (double{hi} - lo) / 2, 1e-6);
}

TEST(StandardizeTest, StoredValuesAreCheckedAgainstThePolicy) {
  const float mean[3] = {1, 2, 3}, scale[3] = {1, 0.5f, 2};
  ASSERT_OK_AND_ASSIGN(StateStandardization z, StandardizationFromValues(mean, 3, scale, 3, 3));
  float s[3] = {2, 2, 7};
  StandardizeState(z, s);
  EXPECT_EQ(s[0], 1.0f);
  EXPECT_EQ(s[1], 0.0f);
  EXPECT_EQ(s[2], 2.0f);
  ASSERT_OK_AND_ASSIGN(StateStandardization none, StandardizationFromValues(nullptr, 0, nullptr, 0, 3));
  EXPECT_TRUE(none.empty());
  EXPECT_THAT(StandardizationFromValues(mean, 3, scale, 3, 4).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("for a policy on 4 state values")));
  const float bad_scale[3] = {1, 0, 1};
  EXPECT_THAT(StandardizationFromValues(mean, 3, bad_scale, 3, 3).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("dimension 1")));
}

// n rows of 4 N(0, 1) dimensions labelled by the sign of the first two's
// sum, with those two then scaled by 1e-2 and 1e2: the informative
// dimensions at very different spreads, as the world model's mu and h are.
std::pair<MatrixRM, VectorI> IllConditioned(int64_t n, uint64_t seed) {
  std::mt19937_64 rng(seed);
  MatrixRM S = RandomStates(n, 4, rng);
  VectorI a(n);
  for (int64_t i = 0; i < n; ++i) {
    a[i] = (S(i, 0) + S(i, 1) > 0) ? 1 : 0;
    S(i, 0) *= 1e-2f;
    S(i, 1) *= 1e2f;
  }
  return {S, a};
}

TEST(StandardizeTest, TrainingOnStandardisedStatesLearnsWhatRawStatesStallOn) {
  // The label depends on two dimensions whose spreads differ by 1e4, as
  // the world model's mu and h do: with the same steps and step size,
  // SGD on raw states barely moves along the small one.
  const int64_t N = 2000;
  const auto [S, a] = IllConditioned(N, 11);
  TrainPolicyOptions options;
  options.steps = 300;
  options.alpha = 1e-4f;  // what the large dimension allows on raw states
  RunContext context;
  ASSERT_OK_AND_ASSIGN(TrainPolicyResult raw, TrainPolicy(Demonstrations::Of(S, a), 2, nullptr, options, context));
  const StateStandardization z = ComputeStandardization(S);
  MatrixRM Sz = S;
  Standardize(z, &Sz);
  options.alpha = 0.5f;  // well conditioned: a large step is stable
  ASSERT_OK_AND_ASSIGN(TrainPolicyResult zs, TrainPolicy(Demonstrations::Of(Sz, a), 2, nullptr, options, context));
  EXPECT_GT(zs.train.accuracy, 0.95);
  EXPECT_LT(raw.train.accuracy, zs.train.accuracy - 0.1);
}

TEST(TrainPolicyConvergenceTest, AdamAndAGradientToleranceTrainToConvergence) {
  // Raw, badly conditioned states as above: Adam's per-parameter steps
  // reach what SGD stalls short of, and the tolerance ends the run once
  // the gradient is small, reporting the steps it took.
  const auto [S, a] = IllConditioned(2000, 12);
  TrainPolicyOptions options;
  options.steps = 2000;
  options.alpha = 1e-4f;
  RunContext context;
  ASSERT_OK_AND_ASSIGN(TrainPolicyResult sgd, TrainPolicy(Demonstrations::Of(S, a), 2, nullptr, options, context));
  EXPECT_EQ(sgd.steps_taken, 2000);
  options.optimizer = PolicyOptimizer::kAdam;
  options.alpha = 0.05f;
  ASSERT_OK_AND_ASSIGN(TrainPolicyResult adam, TrainPolicy(Demonstrations::Of(S, a), 2, nullptr, options, context));
  EXPECT_GT(adam.train.accuracy, sgd.train.accuracy + 0.05);
  EXPECT_LT(adam.train.mean_loss, sgd.train.mean_loss);
  // The stopping rule: the same run, ended once ||grad L|| < 0.05.
  options.gradient_tolerance = 0.05f;
  ASSERT_OK_AND_ASSIGN(TrainPolicyResult stopped, TrainPolicy(Demonstrations::Of(S, a), 2, nullptr, options, context));
  EXPECT_LT(stopped.steps_taken, 2000);
  EXPECT_GT(stopped.steps_taken, 0);
  EXPECT_LT(stopped.final_gradient_norm, 0.05);
  EXPECT_GE(adam.final_gradient_norm, 0.0);
  // Bad settings name the field.
  options.gradient_tolerance = -1.0f;
  EXPECT_THAT(TrainPolicy(Demonstrations::Of(S, a), 2, nullptr, options, context).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("gradient_tolerance")));
}

}  // namespace
}  // namespace metaadapt::learning
