// Conv2d and ConvTranspose2d: the im2col / col2im path against plain loops
// in double (forward and backward, several sizes and strides), and central
// finite differences of the layers' own forward for every input and
// parameter.
#include <cmath>
#include <random>

#include <gtest/gtest.h>

#include "common/world_model/conv.h"
#include "common/world_model/gradient_check.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::world_model {
namespace {

using ::metaadapt::testing::StatusIs;

MatrixRM Random(int64_t rows, int64_t cols, std::mt19937& rng, float lo = -1.0f, float hi = 1.0f) {
  return RandomMatrix(rows, cols, rng, lo, hi);
}

struct RefResult {
  MatrixRMd y, dx, dw;
  Eigen::VectorXd db;
};

// Valid convolution by its definition: y[n,o,oy,ox] = b[o] +
// sum_{c,i,j} W[o,c,i,j] x[n,c,oy s + i,ox s + j]; and the adjoints for
// dy (no activation).
RefResult ReferenceConv(const ConvOptions& opt, const MatrixRM& x, const VectorF& params,
                        const MatrixRM& dy) {
  const Shape3 in = opt.input;
  const int k = opt.kernel, s = opt.stride, oc = opt.out_channels;
  const int oh = ConvOutputSize(in.height, k, s), ow = ConvOutputSize(in.width, k, s);
  const int64_t n = x.rows();
  auto W = [&](int o, int c, int i, int j) -> double {
    return params[((int64_t{o} * in.channels + c) * k + i) * k + j];
  };
  const int64_t nw = int64_t{oc} * in.channels * k * k;
  RefResult r;
  r.y = MatrixRMd::Zero(n, int64_t{oc} * oh * ow);
  r.dx = MatrixRMd::Zero(n, in.size());
  r.dw = MatrixRMd::Zero(1, nw);
  r.db = Eigen::VectorXd::Zero(oc);
  for (int64_t b = 0; b < n; ++b) {
    for (int o = 0; o < oc; ++o) {
      for (int oy = 0; oy < oh; ++oy) {
        for (int ox = 0; ox < ow; ++ox) {
          const int64_t yi = (int64_t{o} * oh + oy) * ow + ox;
          double acc = params[nw + o];
          const double g = dy(b, yi);
          r.db[o] += g;
          for (int c = 0; c < in.channels; ++c) {
            for (int i = 0; i < k; ++i) {
              for (int j = 0; j < k; ++j) {
                const int64_t xi = (int64_t{c} * in.height + oy * s + i) * in.width + ox * s + j;
                acc += W(o, c, i, j) * x(b, xi);
                r.dx(b, xi) += W(o, c, i, j) * g;
                r.dw(0, ((int64_t{o} * in.channels + c) * k + i) * k + j) += x(b, xi) * g;
              }
            }
          }
          r.y(b, yi) = acc;
        }
      }
    }
  }
  return r;
}

// Transposed convolution by its definition: y[n,o,iy s + i,ix s + j] +=
// W[c,o,i,j] x[n,c,iy,ix], plus b[o]; and the adjoints.
RefResult ReferenceDeconv(const ConvOptions& opt, const MatrixRM& x, const VectorF& params,
                          const MatrixRM& dy) {
  const Shape3 in = opt.input;
  const int k = opt.kernel, s = opt.stride, oc = opt.out_channels;
  const int oh = ConvTransposeOutputSize(in.height, k, s);
  const int ow = ConvTransposeOutputSize(in.width, k, s);
  const int64_t n = x.rows();
  const int64_t nw = int64_t{in.channels} * oc * k * k;
  auto wi = [&](int c, int o, int i, int j) { return ((int64_t{c} * oc + o) * k + i) * k + j; };
  RefResult r;
  r.y = MatrixRMd::Zero(n, int64_t{oc} * oh * ow);
  r.dx = MatrixRMd::Zero(n, in.size());
  r.dw = MatrixRMd::Zero(1, nw);
  r.db = Eigen::VectorXd::Zero(oc);
  for (int64_t b = 0; b < n; ++b) {
    for (int o = 0; o < oc; ++o) {
      for (int64_t p = 0; p < int64_t{oh} * ow; ++p) {
        r.y(b, o * oh * ow + p) = params[nw + o];
        r.db[o] += dy(b, o * oh * ow + p);
      }
    }
    for (int c = 0; c < in.channels; ++c) {
      for (int iy = 0; iy < in.height; ++iy) {
        for (int ix = 0; ix < in.width; ++ix) {
          const int64_t xi = (int64_t{c} * in.height + iy) * in.width + ix;
          for (int o = 0; o < oc; ++o) {
            for (int i = 0; i < k; ++i) {
              for (int j = 0; j < k; ++j) {
                const int64_t yi = (int64_t{o} * oh + iy * s + i) * ow + ix * s + j;
                const double w = params[wi(c, o, i, j)];
                r.y(b, yi) += w * x(b, xi);
                r.dx(b, xi) += w * dy(b, yi);
                r.dw(0, wi(c, o, i, j)) += x(b, xi) * dy(b, yi);
              }
            }
          }
        }
      }
    }
  }
  return r;
}

double MaxRelError(const MatrixRM& a, const MatrixRMd& b) {
  return ((a.cast<double>() - b).cwiseAbs().array() / (1.0 + b.cwiseAbs().array())).maxCoeff();
}

struct ConvCase {
  Shape3 input;
  int out_channels, kernel, stride;
};

// Square and not, stride 1 to 3, windows that do not tile the input
// ((H - k) % s != 0), 1x1 kernels, a single output pixel.
const ConvCase kConvCases[] = {
    {{1, 5, 5}, 1, 3, 1}, {{2, 8, 7}, 3, 3, 2}, {{3, 9, 11}, 4, 4, 2},
    {{4, 10, 10}, 2, 4, 3}, {{2, 6, 6}, 5, 1, 1}, {{3, 4, 4}, 2, 4, 2},
    {{5, 16, 13}, 6, 4, 2},
};

// One layer (Conv2d or ConvTranspose2d) on a case against its loop
// reference: outputs, input gradient, weight and bias gradients.
template <typename Layer, typename Reference>
void ExpectMatchesReference(const ConvCase& cc, std::mt19937& rng, const Reference& reference) {
  const ConvOptions opt{cc.input, cc.out_channels, cc.kernel, cc.stride, Activation::kNone};
  ASSERT_OK_AND_ASSIGN(Layer layer, Layer::Create(opt));
  layer.Initialize(rng);
  const MatrixRM x = Random(3, cc.input.size(), rng);
  const MatrixRM y = layer.Forward(x);
  const MatrixRM dy = Random(3, y.cols(), rng);
  layer.Backward(x, dy);
  const RefResult ref = reference(opt, x, layer.parameters(), dy);
  const int64_t nw = layer.weight().size();
  SCOPED_TRACE(cc.input.ToString() + " k" + std::to_string(cc.kernel) + " s" +
               std::to_string(cc.stride));
  ASSERT_EQ(y.cols(), ref.y.cols());
  EXPECT_LT(MaxRelError(y, ref.y), 1e-5);
  EXPECT_LT(MaxRelError(layer.dx(), ref.dx), 1e-5);
  EXPECT_LT(MaxRelError(layer.gradients().head(nw).transpose(), ref.dw), 1e-5);
  EXPECT_LT(MaxRelError(layer.gradients().tail(cc.out_channels), ref.db), 1e-5);
}

TEST(Conv2dTest, MatchesLoopReferenceForwardAndBackward) {
  std::mt19937 rng(1);
  for (const ConvCase& cc : kConvCases) ExpectMatchesReference<Conv2d>(cc, rng, ReferenceConv);
}

TEST(ConvTranspose2dTest, MatchesLoopReferenceForwardAndBackward) {
  std::mt19937 rng(2);
  const ConvCase cases[] = {
      {{1, 1, 1}, 2, 5, 2}, {{3, 3, 2}, 2, 3, 2}, {{2, 4, 4}, 3, 4, 1},
      {{4, 2, 3}, 2, 6, 3}, {{3, 5, 5}, 4, 2, 2}, {{6, 5, 4}, 3, 5, 2},
  };
  for (const ConvCase& cc : cases) ExpectMatchesReference<ConvTranspose2d>(cc, rng, ReferenceDeconv);
}

// Finite differences of loss = sum(r .* layer(x)) over every entry of x
// and of the parameters, against Backward(x, r). The layer is float32;
// the loss is summed in double. Tolerances: |a - n| <= 2e-3 + 1e-2 |n|,
// against entries of order 1, so a wrong index or transpose cannot pass.
template <typename Layer>
void ExpectFiniteDifferencesMatch(Layer& layer, MatrixRM x, std::mt19937& rng, double step) {
  const MatrixRM r = Random(x.rows(), layer.Forward(x).cols(), rng);
  auto loss = [&] { return (layer.Forward(x).template cast<double>().array() * r.template cast<double>().array()).sum(); };
  layer.Forward(x);
  layer.Backward(x, r);
  const MatrixRM dx = layer.dx();
  const VectorF grads = layer.gradients();
  const std::vector<double> num_dx = NumericalGradient(x.data(), x.size(), step, loss);
  const GradientError ex = CompareGradients(dx.data(), num_dx, 2e-3, 1e-2);
  EXPECT_LE(ex.max_error, 1.0) << "dx: " << ex.ToString();
  const std::vector<double> num_dp =
      NumericalGradient(layer.parameters().data(), layer.parameters().size(), step, loss);
  const GradientError ep = CompareGradients(grads.data(), num_dp, 2e-3, 1e-2);
  EXPECT_LE(ep.max_error, 1.0) << "parameters: " << ep.ToString();
}

TEST(Conv2dTest, BackwardMatchesFiniteDifferences) {
  std::mt19937 rng(3);
  for (Activation act : {Activation::kNone, Activation::kSigmoid, Activation::kTanh}) {
    for (const ConvCase& cc : {ConvCase{{2, 8, 7}, 3, 3, 2}, ConvCase{{3, 5, 6}, 2, 2, 1}}) {
      SCOPED_TRACE(std::string(ActivationName(act)) + " " + cc.input.ToString());
      ASSERT_OK_AND_ASSIGN(Conv2d conv, Conv2d::Create({cc.input, cc.out_channels, cc.kernel,
                                                        cc.stride, act}));
      conv.Initialize(rng);
      ExpectFiniteDifferencesMatch(conv, Random(2, cc.input.size(), rng), rng, 1e-2);
    }
  }
}

TEST(ConvTranspose2dTest, BackwardMatchesFiniteDifferences) {
  std::mt19937 rng(4);
  for (Activation act : {Activation::kNone, Activation::kSigmoid, Activation::kTanh}) {
    for (const ConvCase& cc : {ConvCase{{3, 3, 2}, 2, 3, 2}, ConvCase{{2, 2, 2}, 3, 4, 1}}) {
      SCOPED_TRACE(std::string(ActivationName(act)) + " " + cc.input.ToString());
      ASSERT_OK_AND_ASSIGN(ConvTranspose2d deconv,
                           ConvTranspose2d::Create({cc.input, cc.out_channels, cc.kernel,
                                                    cc.stride, act}));
      deconv.Initialize(rng);
      ExpectFiniteDifferencesMatch(deconv, Random(2, cc.input.size(), rng), rng, 1e-2);
    }
  }
}

TEST(Conv2dTest, ReluZeroesTheGradientOfInactiveOutputs) {
  std::mt19937 rng(5);
  const ConvOptions opt{{2, 6, 6}, 3, 3, 1, Activation::kRelu};
  ASSERT_OK_AND_ASSIGN(Conv2d relu, Conv2d::Create(opt));
  relu.Initialize(rng);
  ConvOptions linear_opt = opt;
  linear_opt.activation = Activation::kNone;
  ASSERT_OK_AND_ASSIGN(Conv2d linear, Conv2d::Create(linear_opt));
  linear.parameters() = relu.parameters();
  const MatrixRM x = Random(2, opt.input.size(), rng);
  const MatrixRM z = linear.Forward(x);
  const MatrixRM y = relu.Forward(x);
  EXPECT_EQ(MatrixRM(y), MatrixRM(z.cwiseMax(0.0f)));
  // Backward(dy) of relu = Backward(dy .* [z > 0]) of the linear layer.
  const MatrixRM dy = Random(2, y.cols(), rng);
  const MatrixRM masked = (z.array() > 0.0f).select(dy, 0.0f);
  relu.Backward(x, dy);
  linear.Backward(x, masked);
  EXPECT_EQ(relu.dx(), linear.dx());
  EXPECT_EQ(relu.gradients(), linear.gradients());
}

TEST(Conv2dTest, CreateRejectsBadOptions) {
  EXPECT_THAT(Conv2d::Create({{3, 4, 4}, 8, 5, 2}).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, ::testing::HasSubstr("exceeds")));
  EXPECT_THAT(Conv2d::Create({{3, 4, 4}, 0, 2, 2}).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, ::testing::HasSubstr("out_channels")));
  EXPECT_THAT(ConvTranspose2d::Create({{3, 4, 4}, 2, 2, 0}).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, ::testing::HasSubstr("stride")));
}

}  // namespace
}  // namespace metaadapt::world_model
