// Dense and the elementwise activations: finite differences of the layer's
// own forward for every input and parameter, with each activation.
#include <cmath>
#include <random>

#include <gtest/gtest.h>

#include "common/world_model/activation.h"
#include "common/world_model/dense.h"
#include "common/world_model/gradient_check.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::world_model {
namespace {

using ::metaadapt::testing::StatusIs;

MatrixRM Random(int64_t rows, int64_t cols, std::mt19937& rng, float lo = -1.0f, float hi = 1.0f) {
  return RandomMatrix(rows, cols, rng, lo, hi);
}

TEST(DenseTest, ForwardIsXWTransposePlusB) {
  std::mt19937 rng(10);
  ASSERT_OK_AND_ASSIGN(Dense dense, Dense::Create({4, 3, Activation::kNone}));
  dense.Initialize(rng);
  const MatrixRM x = Random(5, 4, rng);
  const MatrixRM y = dense.Forward(x);
  const MatrixRMd expected = (x.cast<double>() * dense.weight().cast<double>().transpose()).rowwise() +
                             dense.bias().cast<double>().transpose();
  EXPECT_LT((y.cast<double>() - expected).cwiseAbs().maxCoeff(), 1e-6);
}

// Checks dx and the parameter gradients of loss = sum(r .* dense(x)) by
// central differences (step h) with |a - n| <= 2e-3 + 1e-2 |n|.
void ExpectFiniteDifferencesMatch(Dense& dense, MatrixRM x, std::mt19937& rng, double step) {
  const MatrixRM r = Random(x.rows(), dense.options().out, rng);
  auto loss = [&] { return (dense.Forward(x).cast<double>().array() * r.cast<double>().array()).sum(); };
  dense.Forward(x);
  dense.Backward(x, r);
  const MatrixRM dx = dense.dx();
  const VectorF grads = dense.gradients();
  const GradientError ex =
      CompareGradients(dx.data(), NumericalGradient(x.data(), x.size(), step, loss), 2e-3, 1e-2);
  EXPECT_LE(ex.max_error, 1.0) << "dx: " << ex.ToString();
  const GradientError ep = CompareGradients(
      grads.data(), NumericalGradient(dense.parameters().data(), dense.parameters().size(), step, loss),
      2e-3, 1e-2);
  EXPECT_LE(ep.max_error, 1.0) << "parameters: " << ep.ToString();
}

TEST(DenseTest, BackwardMatchesFiniteDifferences) {
  std::mt19937 rng(11);
  for (Activation act : {Activation::kNone, Activation::kSigmoid, Activation::kTanh}) {
    SCOPED_TRACE(ActivationName(act));
    ASSERT_OK_AND_ASSIGN(Dense dense, Dense::Create({5, 4, act}));
    dense.Initialize(rng);
    ExpectFiniteDifferencesMatch(dense, Random(3, 5, rng), rng, 1e-2);
  }
}

TEST(DenseTest, ReluBackwardMatchesFiniteDifferencesAwayFromTheKink) {
  std::mt19937 rng(12);
  ASSERT_OK_AND_ASSIGN(Dense dense, Dense::Create({5, 6, Activation::kRelu}));
  dense.Initialize(rng);
  const MatrixRM x = Random(4, 5, rng);
  // Central differences are only valid where no pre-activation crosses 0
  // within the step: every |z| here is above 5e-3, and a step of 1e-3 in
  // one entry of x, W or b moves z by at most 1e-3 max(|W|, |x|, 1) = 1e-3.
  ASSERT_OK_AND_ASSIGN(Dense linear, Dense::Create({5, 6, Activation::kNone}));
  linear.parameters() = dense.parameters();
  const MatrixRM z = linear.Forward(x);
  ASSERT_GT(z.cwiseAbs().minCoeff(), 5e-3f);
  ASSERT_GT((z.array() > 0.0f).count(), 0);
  ASSERT_GT((z.array() < 0.0f).count(), 0);
  ExpectFiniteDifferencesMatch(dense, x, rng, 1e-3);
}

TEST(ActivationTest, BackwardMatchesFiniteDifferences) {
  std::mt19937 rng(13);
  for (Activation act : {Activation::kNone, Activation::kRelu, Activation::kSigmoid, Activation::kTanh}) {
    SCOPED_TRACE(ActivationName(act));
    MatrixRM x = Random(3, 7, rng, -3.0f, 3.0f);
    x(0, 0) = 0.5f;  // relu: at least one of each sign, none near the kink
    x(0, 1) = -0.5f;
    for (int64_t i = 0; i < x.size(); ++i) {
      if (std::abs(x.data()[i]) < 0.05f) x.data()[i] = 0.1f;
    }
    const MatrixRM r = Random(3, 7, rng);
    MatrixRM y = x;
    ActivationForward(act, y);
    MatrixRM dz(3, 7);
    ActivationBackward(act, y, r, dz);
    auto loss = [&] {
      MatrixRM yy = x;
      ActivationForward(act, yy);
      return (yy.cast<double>().array() * r.cast<double>().array()).sum();
    };
    const GradientError e =
        CompareGradients(dz.data(), NumericalGradient(x.data(), x.size(), 1e-3, loss), 1e-3, 1e-2);
    EXPECT_LE(e.max_error, 1.0) << e.ToString();
  }
}

TEST(ActivationTest, SigmoidSaturatesWithoutNans) {
  MatrixRM y(1, 4);
  y << -200.0f, -90.0f, 90.0f, 200.0f;
  ActivationForward(Activation::kSigmoid, y);
  EXPECT_EQ(y(0, 0), 0.0f);
  EXPECT_GE(y(0, 1), 0.0f);
  EXPECT_LT(y(0, 1), 1e-30f);
  EXPECT_EQ(y(0, 2), 1.0f);
  EXPECT_EQ(y(0, 3), 1.0f);
}

TEST(DenseTest, CreateRejectsBadSizes) {
  EXPECT_THAT(Dense::Create({0, 3}).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, ::testing::HasSubstr("in and out")));
}

}  // namespace
}  // namespace metaadapt::world_model
