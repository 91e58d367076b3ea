#include "common/world_model/conv.h"

#include <cmath>
#include <utility>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "common/world_model/parallel.h"

namespace metaadapt::world_model {
namespace {

absl::Status ValidateCommon(const ConvOptions& o) {
  if (o.input.channels < 1 || o.input.height < 1 || o.input.width < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("input: every size must be >= 1, got ", o.input.ToString()));
  }
  if (o.out_channels < 1) {
    return absl::InvalidArgumentError(absl::StrCat("out_channels: must be >= 1, got ", o.out_channels));
  }
  if (o.kernel < 1) return absl::InvalidArgumentError(absl::StrCat("kernel: must be >= 1, got ", o.kernel));
  if (o.stride < 1) return absl::InvalidArgumentError(absl::StrCat("stride: must be >= 1, got ", o.stride));
  return absl::OkStatus();
}

void UniformFill(std::mt19937& rng, float bound, float* data, int64_t n) {
  std::uniform_real_distribution<float> u(-bound, bound);
  for (int64_t i = 0; i < n; ++i) data[i] = u(rng);
}

// Sample rows of a batch: n-th row as a pointer (honours the outer stride).
inline const float* Row(const ConstMatrixRef& m, int64_t n) { return m.data() + n * m.outerStride(); }

}  // namespace

// ---------------------------------------------------------------- Conv2d

absl::StatusOr<Conv2d> Conv2d::Create(const ConvOptions& options, ThreadPool* pool) {
  if (absl::Status s = ValidateCommon(options); !s.ok()) return s;
  if (options.kernel > options.input.height || options.kernel > options.input.width) {
    return absl::InvalidArgumentError(absl::StrCat("kernel ", options.kernel,
                                                   " exceeds the input ", options.input.ToString()));
  }
  return Conv2d(options, pool);
}

Conv2d::Conv2d(const ConvOptions& options, ThreadPool* pool)
    : options_(options),
      output_{options.out_channels, ConvOutputSize(options.input.height, options.kernel, options.stride),
              ConvOutputSize(options.input.width, options.kernel, options.stride)},
      depth_(int64_t{options.input.channels} * options.kernel * options.kernel),
      pool_(pool),
      parameters_(VectorF::Zero(output_.channels * depth_ + output_.channels)),
      gradients_(VectorF::Zero(parameters_.size())) {}

void Conv2d::Initialize(std::mt19937& rng) {
  UniformFill(rng, 1.0f / std::sqrt(static_cast<float>(depth_)), parameters_.data(),
              parameters_.size());
}

const MatrixRM& Conv2d::Forward(const ConstMatrixRef& x) {
  METAADAPT_WM_CHECK(x.cols() == input().size(), "Conv2d::Forward: x must be N x C H W");
  const int64_t n = x.rows();
  const int64_t p = output_.plane();
  const int oc = output_.channels;
  col_.resize(depth_, n * p);
  y_.resize(n, output_.size());
  const ConstMatrixRMMap w = weight();
  const ConstVectorFMap b = bias();
  ForEachPart(pool_, NumParts(pool_, n), n, [&](int, int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      float* col_i = col_.data() + i * p;
      Im2Col(Row(x, i), input(), options_.kernel, options_.stride, col_i, col_.cols());
      MatrixRMMap y_i(y_.row(i).data(), oc, p);  // OC x OH OW
      y_i.noalias() = w * col_.middleCols(i * p, p);
      for (int o = 0; o < oc; ++o) y_i.row(o).array() += b[o];
      ActivationForward(options_.activation, y_i.data(), y_i.size());
    }
  });
  return y_;
}

void Conv2d::Backward(const ConstMatrixRef& x, const ConstMatrixRef& dy, bool input_grad) {
  const int64_t n = x.rows();
  METAADAPT_WM_CHECK(n == y_.rows() && dy.rows() == n && dy.cols() == output_.size() &&
                         col_.cols() == n * output_.plane(),
                     "Conv2d::Backward: call Forward(x) first; dy must be N x OC OH OW");
  const int64_t p = output_.plane();
  const int oc = output_.channels;
  dz_.resize(oc, n * p);
  if (input_grad) dx_.resize(n, input().size());
  const int parts = NumParts(pool_, n);
  dcol_.resize(parts);
  const ConstMatrixRMMap w = weight();
  ForEachPart(pool_, parts, n, [&](int part, int64_t begin, int64_t end) {
    MatrixRM& dcol = dcol_[part];
    if (input_grad) dcol.resize(depth_, p);
    for (int64_t i = begin; i < end; ++i) {
      // dz_n = dy_n .* act'(z_n), into column block n of dz_ (OC x OH OW).
      for (int o = 0; o < oc; ++o) {
        ActivationBackward(options_.activation, y_.row(i).data() + o * p, Row(dy, i) + o * p,
                           dz_.row(o).data() + i * p, p);
      }
      if (!input_grad) continue;
      dcol.noalias() = w.transpose() * dz_.middleCols(i * p, p);  // dcol_n = W^T dz_n
      Col2Im(dcol.data(), p, input(), options_.kernel, options_.stride, dx_.row(i).data());
    }
  });
  MatrixRMMap dw(gradients_.data(), oc, depth_);
  ParallelProduct(pool_, dz_, col_.transpose(), dw);  // dW = sum_n dz_n im2col(x_n)^T
  VectorFMap(gradients_.data() + oc * depth_, oc) = dz_.rowwise().sum();  // db = sum_n,p dz
}

// ------------------------------------------------------- ConvTranspose2d

absl::StatusOr<ConvTranspose2d> ConvTranspose2d::Create(const ConvOptions& options,
                                                        ThreadPool* pool) {
  if (absl::Status s = ValidateCommon(options); !s.ok()) return s;
  return ConvTranspose2d(options, pool);
}

ConvTranspose2d::ConvTranspose2d(const ConvOptions& options, ThreadPool* pool)
    : options_(options),
      output_{options.out_channels,
              ConvTransposeOutputSize(options.input.height, options.kernel, options.stride),
              ConvTransposeOutputSize(options.input.width, options.kernel, options.stride)},
      depth_(int64_t{options.out_channels} * options.kernel * options.kernel),
      pool_(pool),
      parameters_(VectorF::Zero(options.input.channels * depth_ + options.out_channels)),
      gradients_(VectorF::Zero(parameters_.size())) {}

void ConvTranspose2d::Initialize(std::mt19937& rng) {
  UniformFill(rng, 1.0f / std::sqrt(static_cast<float>(depth_)), parameters_.data(),
              parameters_.size());
}

const MatrixRM& ConvTranspose2d::Forward(const ConstMatrixRef& x) {
  METAADAPT_WM_CHECK(x.cols() == input().size(), "ConvTranspose2d::Forward: x must be N x C H W");
  const int64_t n = x.rows();
  const int c = input().channels;
  const int64_t p = input().plane();
  const int64_t q = output_.plane();
  y_.resize(n, output_.size());
  const int parts = NumParts(pool_, n);
  col_.resize(parts);
  const ConstMatrixRMMap w = weight();
  const ConstVectorFMap b = bias();
  ForEachPart(pool_, parts, n, [&](int part, int64_t begin, int64_t end) {
    MatrixRM& col = col_[part];
    col.resize(depth_, p);
    for (int64_t i = begin; i < end; ++i) {
      col.noalias() = w.transpose() * ConstMatrixRMMap(Row(x, i), c, p);  // col = W^T x_n
      float* y_i = y_.row(i).data();
      Col2Im(col.data(), p, output_, options_.kernel, options_.stride, y_i);
      for (int o = 0; o < output_.channels; ++o) {
        Eigen::Map<Eigen::ArrayXf>(y_i + o * q, q) += b[o];
      }
      ActivationForward(options_.activation, y_i, output_.size());
    }
  });
  return y_;
}

void ConvTranspose2d::Backward(const ConstMatrixRef& x, const ConstMatrixRef& dy,
                               bool input_grad) {
  const int64_t n = x.rows();
  METAADAPT_WM_CHECK(n == y_.rows() && x.cols() == input().size() && dy.rows() == n &&
                         dy.cols() == output_.size(),
                     "ConvTranspose2d::Backward: call Forward(x) first; dy must be N x OC OH OW");
  const int c = input().channels;
  const int64_t p = input().plane();
  dz_.resize(n, output_.size());
  xc_.resize(c, n * p);
  dcol_.resize(depth_, n * p);
  if (input_grad) dx_.resize(n, input().size());
  const ConstMatrixRMMap w = weight();
  ForEachPart(pool_, NumParts(pool_, n), n, [&](int, int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      ActivationBackward(options_.activation, y_.row(i).data(), Row(dy, i), dz_.row(i).data(),
                         output_.size());
      // im2col over the output has exactly H W windows, one per input pixel.
      Im2Col(dz_.row(i).data(), output_, options_.kernel, options_.stride, dcol_.data() + i * p,
             dcol_.cols());
      for (int ch = 0; ch < c; ++ch) {
        VectorFMap(xc_.row(ch).data() + i * p, p) = ConstVectorFMap(Row(x, i) + ch * p, p);
      }
      if (input_grad) {
        MatrixRMMap(dx_.row(i).data(), c, p).noalias() = w * dcol_.middleCols(i * p, p);
      }
    }
  });
  MatrixRMMap dw(gradients_.data(), c, depth_);
  ParallelProduct(pool_, xc_, dcol_.transpose(), dw);  // dW = sum_n x_n im2col(dz_n)^T
  // db[o] = sum over samples and pixels of dz, in sample order.
  const int64_t q = output_.plane();
  VectorFMap db(gradients_.data() + c * depth_, output_.channels);
  db.setZero();
  for (int64_t i = 0; i < n; ++i) {
    for (int o = 0; o < output_.channels; ++o) db[o] += ConstVectorFMap(dz_.row(i).data() + o * q, q).sum();
  }
}

}  // namespace metaadapt::world_model
