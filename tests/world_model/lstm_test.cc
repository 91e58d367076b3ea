// LSTM: backpropagation through time over 5 steps against central finite
// differences of the summed loss, for the inputs, the initial state and
// every parameter; the single inference step against the sequence forward.
#include <cmath>
#include <random>

#include <gtest/gtest.h>

#include "common/world_model/gradient_check.h"
#include "common/world_model/lstm.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::world_model {
namespace {

using ::metaadapt::testing::StatusIs;

MatrixRM Random(int64_t rows, int64_t cols, std::mt19937& rng, float lo = -1.0f, float hi = 1.0f) {
  return RandomMatrix(rows, cols, rng, lo, hi);
}

double Dot(const ConstMatrixRef& a, const MatrixRM& b) {
  return (a.cast<double>().array() * b.cast<double>().array()).sum();
}

TEST(LstmTest, BpttOverFiveStepsMatchesFiniteDifferences) {
  constexpr int kSteps = 5, kBatch = 2, kInput = 3, kHidden = 4;
  std::mt19937 rng(20);
  ASSERT_OK_AND_ASSIGN(Lstm lstm, Lstm::Create({kInput, kHidden}));
  // Larger than the default init so that the gates are not all near 1/2.
  for (float& v : lstm.parameters()) v = std::uniform_real_distribution<float>(-1.0f, 1.0f)(rng);
  MatrixRM x = Random(kSteps * kBatch, kInput, rng);
  MatrixRM h0 = Random(kBatch, kHidden, rng);
  MatrixRM c0 = Random(kBatch, kHidden, rng);
  // loss = sum_t r_t . h_t + r_c . c_T: every step's output and the final
  // cell feed the loss.
  const MatrixRM r_h = Random(kSteps * kBatch, kHidden, rng);
  const MatrixRM r_c = Random(kBatch, kHidden, rng);
  auto loss = [&] {
    const double lh = Dot(lstm.Forward(x, kSteps, h0, c0), r_h);
    return lh + Dot(lstm.final_cell(), r_c);
  };
  lstm.Forward(x, kSteps, h0, c0);
  lstm.Backward(x, r_h, r_c);
  const MatrixRM dx = lstm.dx(), dh0 = lstm.dh0(), dc0 = lstm.dc0();
  const VectorF grads = lstm.gradients();
  constexpr double kStep = 5e-3, kAtol = 1e-3, kRtol = 1e-2;
  struct Case {
    const char* name;
    float* data;
    int64_t size;
    const float* analytic;
  };
  for (const Case& c : {Case{"x", x.data(), x.size(), dx.data()},
                        Case{"h0", h0.data(), h0.size(), dh0.data()},
                        Case{"c0", c0.data(), c0.size(), dc0.data()},
                        Case{"parameters", lstm.parameters().data(), lstm.parameters().size(),
                             grads.data()}}) {
    const GradientError e =
        CompareGradients(c.analytic, NumericalGradient(c.data, c.size, kStep, loss), kAtol, kRtol);
    EXPECT_LE(e.max_error, 1.0) << c.name << ": " << e.ToString();
  }
}

TEST(LstmTest, BackwardWithoutFinalCellGradient) {
  std::mt19937 rng(21);
  ASSERT_OK_AND_ASSIGN(Lstm lstm, Lstm::Create({2, 3}));
  lstm.Initialize(rng);
  MatrixRM x = Random(3 * 2, 2, rng);
  const MatrixRM h0 = MatrixRM::Zero(2, 3), c0 = MatrixRM::Zero(2, 3);
  const MatrixRM r = Random(3 * 2, 3, rng);
  auto loss = [&] { return Dot(lstm.Forward(x, 3, h0, c0), r); };
  lstm.Forward(x, 3, h0, c0);
  lstm.Backward(x, r, MatrixRM());
  const MatrixRM dx = lstm.dx();
  const GradientError e =
      CompareGradients(dx.data(), NumericalGradient(x.data(), x.size(), 5e-3, loss), 1e-3, 1e-2);
  EXPECT_LE(e.max_error, 1.0) << e.ToString();
}

TEST(LstmTest, StepMatchesSequenceForward) {
  constexpr int kSteps = 4, kBatch = 3;
  std::mt19937 rng(22);
  ASSERT_OK_AND_ASSIGN(Lstm lstm, Lstm::Create({5, 6}));
  lstm.Initialize(rng);
  const MatrixRM x = Random(kSteps * kBatch, 5, rng);
  const MatrixRM h0 = Random(kBatch, 6, rng), c0 = Random(kBatch, 6, rng);
  const MatrixRM seq = lstm.Forward(x, kSteps, h0, c0);
  const MatrixRM c_final = lstm.final_cell();
  MatrixRM h = h0, c = c0;
  for (int t = 0; t < kSteps; ++t) {
    lstm.Step(x.middleRows(t * kBatch, kBatch), h, c);
    EXPECT_LT((h - seq.middleRows(t * kBatch, kBatch)).cwiseAbs().maxCoeff(), 1e-6f) << "step " << t;
  }
  EXPECT_LT((c - c_final).cwiseAbs().maxCoeff(), 1e-6f);
}

TEST(LstmTest, CreateRejectsBadSizes) {
  EXPECT_THAT(Lstm::Create({3, 0}).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, ::testing::HasSubstr("hidden_size")));
}

}  // namespace
}  // namespace metaadapt::world_model
