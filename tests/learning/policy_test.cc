// SoftmaxPolicy, the per-sample gradient and the fast passes over S
// (kernels.h), against finite differences and the reference.
#include "common/learning/policy.h"

#include <cmath>
#include <memory>
#include <random>
#include <tuple>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "common/learning/kernels.h"
#include "common/learning/optim.h"
#include "common/learning/reference.h"
#include "tests/learning/synthetic.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::learning {
namespace {

using ::metaadapt::testing::StatusIs;
using ::testing::HasSubstr;
using testing::RandomActions;
using testing::ForEachIsaAndThreadCount;
using testing::RandomStates;

// max |x - y| / (1 + max |y|)
double RelativeError(const Eigen::MatrixXd& x, const Eigen::MatrixXd& y) {
  return (x - y).cwiseAbs().maxCoeff() / (1.0 + y.cwiseAbs().maxCoeff());
}

TEST(SoftmaxPolicyTest, ParameterLayoutIsWRowMajorThenB) {
  SoftmaxPolicy policy(3, 4);
  policy.W()(1, 2) = 5.0f;
  policy.b()(2) = 7.0f;
  EXPECT_EQ(policy.num_parameters(), 3 * (4 + 1));
  EXPECT_EQ(policy.parameters()[1 * 4 + 2], 5.0f);
  EXPECT_EQ(policy.parameters()[3 * 4 + 2], 7.0f);
}

TEST(SoftmaxPolicyTest, FromParametersChecksTheSize) {
  EXPECT_THAT(SoftmaxPolicy::FromParameters(3, 4, VectorF::Zero(14)).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("parameters: size")));
  ASSERT_OK_AND_ASSIGN(SoftmaxPolicy policy,
                       SoftmaxPolicy::FromParameters(3, 4, VectorF::Ones(15)));
  EXPECT_EQ(policy.b()(0), 1.0f);
}

TEST(SoftmaxPolicyTest, RandomIsDeterministicGivenTheSeed) {
  const SoftmaxPolicy x = SoftmaxPolicy::Random(5, 7, 0.1f, 42);
  const SoftmaxPolicy y = SoftmaxPolicy::Random(5, 7, 0.1f, 42);
  const SoftmaxPolicy z = SoftmaxPolicy::Random(5, 7, 0.1f, 43);
  EXPECT_EQ(x.parameters(), y.parameters());
  EXPECT_NE(x.parameters(), z.parameters());
}

TEST(SoftmaxPolicyTest, ProbabilitiesAreStableForLargeLogits) {
  SoftmaxPolicy policy(3, 1);
  policy.W() << 1000.0f, 999.0f, -1000.0f;
  MatrixRM S(1, 1);
  S << 1.0f;
  MatrixRM probs;
  policy.Probabilities(S, &probs);
  ASSERT_TRUE(probs.allFinite());
  EXPECT_NEAR(probs(0, 0), 1.0 / (1.0 + std::exp(-1.0)), 1e-6);
  EXPECT_EQ(policy.Act(S.row(0).transpose()), 0);
  VectorI a(1);
  a << 2;
  MatrixRM R;
  VectorF loss;
  const Evaluation evaluation = ComputeResiduals(policy, S, a, &R, &loss);
  EXPECT_NEAR(loss[0], 2000.0 + std::log1p(std::exp(-1.0)), 1e-2);  // no overflow to inf
  EXPECT_EQ(evaluation.accuracy, 0.0);
}

// g_n = dL_n / dtheta = [r_n s_n^T, r_n], checked by central differences of
// the reference loss in double precision.
TEST(PerSampleGradientTest, MatchesFiniteDifferences) {
  std::mt19937_64 rng(1);
  const int A = 4, d = 6, N = 5;
  const MatrixRM S = RandomStates(N, d, rng);
  const VectorI a = RandomActions(N, A, rng);
  const VectorD theta = SoftmaxPolicy::Random(A, d, 0.5f, 2).parameters().cast<double>();
  const MatrixRMd G = reference::PerSampleGradients(theta, A, d, S, a);
  const double h = 1e-6;
  for (int n = 0; n < N; ++n) {
    for (int64_t k = 0; k < theta.size(); ++k) {
      VectorD plus = theta, minus = theta;
      plus[k] += h;
      minus[k] -= h;
      const double fd = (reference::MeanLoss(plus, A, d, S.row(n), a.segment(n, 1)) -
                         reference::MeanLoss(minus, A, d, S.row(n), a.segment(n, 1))) /
                        (2 * h);
      EXPECT_NEAR(G(n, k), fd, 1e-7) << "n=" << n << " k=" << k;
    }
  }
}

// The fast passes at every instruction set the CPU has, 1 and 2 threads,
// against the reference: N = 1, odd N, N around the block size, large N;
// d below, at and off the vector width; A through the unrolled range and
// beyond it (the generic loops).
class FastPassTest : public ::testing::TestWithParam<std::tuple<int64_t, int, int>> {};

TEST_P(FastPassTest, ResidualsAndWeightedGradientEqualTheReference) {
  const auto [N, d, A] = GetParam();
  std::mt19937_64 rng(N * 1000 + d * 10 + A);
  const MatrixRM S = RandomStates(N, d, rng);
  const VectorI a = RandomActions(N, A, rng);
  const SoftmaxPolicy policy = SoftmaxPolicy::Random(A, d, 0.3f, 7);
  VectorF w(N);
  std::uniform_real_distribution<float> uniform(0.0f, 1.0f);
  for (int64_t n = 0; n < N; ++n) w[n] = uniform(rng);

  const VectorD theta = policy.parameters().cast<double>();
  const MatrixRMd pi_ref = reference::Probabilities(theta, A, d, S);
  const MatrixRMd G_ref = reference::PerSampleGradients(theta, A, d, S, a);
  const VectorD grad_ref = G_ref.transpose() * w.cast<double>();
  const VectorD mean_ref = G_ref.colwise().mean().transpose();
  const double loss_ref = reference::MeanLoss(theta, A, d, S, a);

  ForEachIsaAndThreadCount([&](ThreadPool* p) {
    MatrixRM R, probs;
    VectorF loss, grad, mean;
    Workspace workspace;
    const Evaluation evaluation = ComputeResiduals(policy, S, a, &R, &loss, p);
    policy.Probabilities(S, &probs, p);
    EXPECT_LT(RelativeError(probs.cast<double>(), pi_ref), 1e-5);
    MatrixRMd Y = MatrixRMd::Zero(N, A);
    for (int64_t n = 0; n < N; ++n) Y(n, a[n]) = 1.0;
    EXPECT_LT(RelativeError(R.cast<double>(), pi_ref - Y), 1e-5);
    EXPECT_NEAR(evaluation.mean_loss, loss_ref, 1e-4 * (1 + loss_ref));
    EXPECT_NEAR(loss.cast<double>().mean(), loss_ref, 1e-4 * (1 + loss_ref));
    for (int64_t n = 0; n < N; ++n) EXPECT_NEAR(R.row(n).sum(), 0.0f, 1e-6f) << "row " << n;
    WeightedGradient(S, R, w.data(), 0.0f, &grad, &workspace, p);
    EXPECT_LT(RelativeError(grad.cast<double>(), grad_ref), 1e-4);
    WeightedGradient(S, R, nullptr, 1.0f / N, &mean, &workspace, p);
    EXPECT_LT(RelativeError(mean.cast<double>(), mean_ref), 1e-4);
  });
}

INSTANTIATE_TEST_SUITE_P(Sizes, FastPassTest,
                         ::testing::Values(std::make_tuple(1, 1, 2), std::make_tuple(1, 8, 5),
                                           std::make_tuple(7, 3, 3), std::make_tuple(7, 17, 5),
                                           std::make_tuple(33, 9, 1), std::make_tuple(1023, 16, 4),
                                           std::make_tuple(1025, 13, 9),
                                           std::make_tuple(2049, 31, 10),
                                           std::make_tuple(5000, 64, 5),
                                           std::make_tuple(5000, 288, 5)));

TEST(WeightedGradientTest, AcceptsStridedBlocks) {
  std::mt19937_64 rng(3);
  const MatrixRM big = RandomStates(50, 20, rng);
  const MatrixRM S = big.block(5, 2, 30, 11);
  const VectorI a = RandomActions(30, 3, rng);
  const SoftmaxPolicy policy = SoftmaxPolicy::Random(3, 11, 0.3f, 1);
  MatrixRM R_block, R_copy;
  VectorF g_block, g_copy;
  Workspace workspace;
  ComputeResiduals(policy, big.block(5, 2, 30, 11), a, &R_block, nullptr);
  ComputeResiduals(policy, S, a, &R_copy, nullptr);
  EXPECT_EQ(R_block, R_copy);
  WeightedGradient(big.block(5, 2, 30, 11), R_block, nullptr, 0.5f, &g_block, &workspace);
  WeightedGradient(S, R_copy, nullptr, 0.5f, &g_copy, &workspace);
  EXPECT_EQ(g_block, g_copy);
}

TEST(OptimTest, AdamMinimisesAQuadratic) {
  // f(x) = 1/2 ||x - c||^2, gradient x - c.
  const VectorF c = (VectorF(3) << 1.0f, -2.0f, 3.0f).finished();
  VectorF x_adam = VectorF::Zero(3);
  AdamOptions adam_options;
  adam_options.learning_rate = 0.05f;
  ASSERT_OK(adam_options.Validate());
  Adam adam(3, adam_options);
  for (int t = 0; t < 2000; ++t) adam.Step(x_adam, x_adam - c);
  EXPECT_LT((x_adam - c).norm(), 1e-2);
  EXPECT_EQ(adam.steps(), 2000);
}

TEST(OptimTest, AdamFirstStepIsLearningRateTimesSign) {
  AdamOptions options;
  options.learning_rate = 0.1f;
  Adam adam(2, options);
  VectorF x = VectorF::Zero(2);
  adam.Step(x, (VectorF(2) << 3.0f, -0.5f).finished());
  EXPECT_NEAR(x[0], -0.1f, 1e-6);  // bias-corrected: mhat / sqrt(vhat) = sign(g)
  EXPECT_NEAR(x[1], 0.1f, 1e-6);
}

TEST(OptimTest, AdamOptionsValidateNamesTheField) {
  AdamOptions options;
  options.beta2 = 1.0f;
  EXPECT_THAT(options.Validate(), StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("beta2")));
}

}  // namespace
}  // namespace metaadapt::learning
