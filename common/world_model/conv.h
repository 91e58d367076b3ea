// Convolution layers of the World Models VAE (PAPER.md section 1): valid
// (unpadded) convolutions for the encoder, transposed convolutions for the
// decoder, both by im2col / col2im and Eigen GEMMs.
//
//   Conv2d:           y_n = act(W * im2col(x_n) + b)
//     x: N x (C * H * W), y: N x (OC * OH * OW), OH = floor((H - k) / s) + 1
//     W: OC x (C * k * k) (PyTorch's OC x C x k x k), b: OC
//   ConvTranspose2d:  y_n = act(col2im(W^T * x_n) + b)
//     x: N x (C * H * W), y: N x (OC * OH * OW), OH = (H - 1) * s + k
//     W: C x (OC * k * k) (PyTorch's C x OC x k x k), b: OC
// (tensor.h: rows are samples in CHW order.) parameters() = [vec(W), b],
// W row-major.
//
// Backward(x, dy): dy is dLoss/dy (after the activation); sets dx() =
// dLoss/dx (unless input_grad is false, as for the first layer) and
// gradients() = [dLoss/dW, dLoss/db]. It must follow Forward on the same x:
// it uses the output and the im2col matrix Forward kept.
//
// Not thread safe: one layer object serves one caller at a time. The
// pool, if any, is not owned and must outlive the layer.
#ifndef METAADAPT_COMMON_WORLD_MODEL_CONV_H_
#define METAADAPT_COMMON_WORLD_MODEL_CONV_H_

#include <cstdint>
#include <random>
#include <vector>

#include "absl/status/statusor.h"
#include "common/thread_pool.h"
#include "common/world_model/activation.h"
#include "common/world_model/tensor.h"

namespace metaadapt::world_model {

struct ConvOptions {
  Shape3 input;          // C x H x W of one sample
  int out_channels = 0;  // OC
  int kernel = 0;        // k (square)
  int stride = 1;        // s
  Activation activation = Activation::kNone;
};

class Conv2d {
 public:
  // InvalidArgument if a size is < 1 or the kernel exceeds the input.
  static absl::StatusOr<Conv2d> Create(const ConvOptions& options, ThreadPool* pool = nullptr);

  // W, b ~ U(-1/sqrt(fan_in), 1/sqrt(fan_in)), fan_in = C k k (PyTorch's default).
  void Initialize(std::mt19937& rng);

  // x: N x input().size(). Returns y: N x output().size(), valid until the
  // next Forward.
  const MatrixRM& Forward(const ConstMatrixRef& x);
  void Backward(const ConstMatrixRef& x, const ConstMatrixRef& dy, bool input_grad = true);
  const MatrixRM& dx() const { return dx_; }
  // The last Forward's output (what it returned).
  const MatrixRM& y() const { return y_; }

  const Shape3& input() const { return options_.input; }
  const Shape3& output() const { return output_; }
  const ConvOptions& options() const { return options_; }

  VectorF& parameters() { return parameters_; }
  const VectorF& parameters() const { return parameters_; }
  const VectorF& gradients() const { return gradients_; }
  ConstMatrixRMMap weight() const { return {parameters_.data(), output_.channels, depth_}; }
  ConstVectorFMap bias() const {
    return {parameters_.data() + int64_t{output_.channels} * depth_, output_.channels};
  }

 private:
  Conv2d(const ConvOptions& options, ThreadPool* pool);

  ConvOptions options_;
  Shape3 output_;
  int64_t depth_;  // C k k, the GEMM depth
  ThreadPool* pool_;
  VectorF parameters_;
  VectorF gradients_;
  MatrixRM y_;      // N x OC OH OW, act(z)
  MatrixRM col_;    // C k k x N OH OW; column block n is im2col(x_n)
  MatrixRM dz_;     // OC x N OH OW; column block n is dLoss/dz_n, z = y before act
  MatrixRM dx_;     // N x C H W
  std::vector<MatrixRM> dcol_;  // per part: C k k x OH OW
};

class ConvTranspose2d {
 public:
  static absl::StatusOr<ConvTranspose2d> Create(const ConvOptions& options,
                                                ThreadPool* pool = nullptr);

  // U(-1/sqrt(fan_in), 1/sqrt(fan_in)) with PyTorch's fan_in = OC k k.
  void Initialize(std::mt19937& rng);

  const MatrixRM& Forward(const ConstMatrixRef& x);
  void Backward(const ConstMatrixRef& x, const ConstMatrixRef& dy, bool input_grad = true);
  const MatrixRM& dx() const { return dx_; }
  // The last Forward's output (what it returned).
  const MatrixRM& y() const { return y_; }

  const Shape3& input() const { return options_.input; }
  const Shape3& output() const { return output_; }
  const ConvOptions& options() const { return options_; }

  VectorF& parameters() { return parameters_; }
  const VectorF& parameters() const { return parameters_; }
  const VectorF& gradients() const { return gradients_; }
  ConstMatrixRMMap weight() const { return {parameters_.data(), options_.input.channels, depth_}; }
  ConstVectorFMap bias() const {
    return {parameters_.data() + int64_t{options_.input.channels} * depth_, output_.channels};
  }

 private:
  ConvTranspose2d(const ConvOptions& options, ThreadPool* pool);

  ConvOptions options_;
  Shape3 output_;
  int64_t depth_;  // OC k k, the rows of the column matrix
  ThreadPool* pool_;
  VectorF parameters_;
  VectorF gradients_;
  MatrixRM y_;     // N x OC OH OW
  MatrixRM dz_;    // N x OC OH OW, dLoss/dz, z = y before act
  MatrixRM xc_;    // C x N H W; column block n is x_n
  MatrixRM dcol_;  // OC k k x N H W; column block n is im2col(dz_n)
  MatrixRM dx_;    // N x C H W
  std::vector<MatrixRM> col_;  // per part: OC k k x H W
};

}  // namespace metaadapt::world_model

#endif  // METAADAPT_COMMON_WORLD_MODEL_CONV_H_
