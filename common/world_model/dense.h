// Fully connected layer: y = act(x W^T + b).
//   x: N x in, y: N x out, W: out x in (row-major), b: out;
//   parameters() = [vec(W), b].
// Backward(x, dy) as in conv.h: dy = dLoss/dy after the activation; sets
// dx() and gradients(). Not thread safe; the pool is not owned.
#ifndef METAADAPT_COMMON_WORLD_MODEL_DENSE_H_
#define METAADAPT_COMMON_WORLD_MODEL_DENSE_H_

#include <cstdint>
#include <random>

#include "absl/status/statusor.h"
#include "common/thread_pool.h"
#include "common/world_model/activation.h"
#include "common/world_model/tensor.h"

namespace metaadapt::world_model {

struct DenseOptions {
  int in = 0;
  int out = 0;
  Activation activation = Activation::kNone;
};

class Dense {
 public:
  static absl::StatusOr<Dense> Create(const DenseOptions& options, ThreadPool* pool = nullptr);

  // W, b ~ U(-1/sqrt(in), 1/sqrt(in)).
  void Initialize(std::mt19937& rng);

  const MatrixRM& Forward(const ConstMatrixRef& x);
  void Backward(const ConstMatrixRef& x, const ConstMatrixRef& dy, bool input_grad = true);
  const MatrixRM& dx() const { return dx_; }
  // The last Forward's output (what it returned).
  const MatrixRM& y() const { return y_; }

  const DenseOptions& options() const { return options_; }
  VectorF& parameters() { return parameters_; }
  const VectorF& parameters() const { return parameters_; }
  const VectorF& gradients() const { return gradients_; }
  ConstMatrixRMMap weight() const { return {parameters_.data(), options_.out, options_.in}; }
  ConstVectorFMap bias() const {
    return {parameters_.data() + int64_t{options_.out} * options_.in, options_.out};
  }

 private:
  Dense(const DenseOptions& options, ThreadPool* pool);

  DenseOptions options_;
  ThreadPool* pool_;
  VectorF parameters_;
  VectorF gradients_;
  MatrixRM y_;   // N x out
  MatrixRM dz_;  // N x out, dLoss/dz, z = y before act
  MatrixRM dx_;  // N x in
};

}  // namespace metaadapt::world_model

#endif  // METAADAPT_COMMON_WORLD_MODEL_DENSE_H_
