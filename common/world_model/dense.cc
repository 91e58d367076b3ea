#include "common/world_model/dense.h"

#include <cmath>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "common/world_model/parallel.h"

namespace metaadapt::world_model {

absl::StatusOr<Dense> Dense::Create(const DenseOptions& options, ThreadPool* pool) {
  if (options.in < 1 || options.out < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("in and out: must be >= 1, got ", options.in, " and ", options.out));
  }
  return Dense(options, pool);
}

Dense::Dense(const DenseOptions& options, ThreadPool* pool)
    : options_(options),
      pool_(pool),
      parameters_(VectorF::Zero(int64_t{options.out} * options.in + options.out)),
      gradients_(VectorF::Zero(parameters_.size())) {}

void Dense::Initialize(std::mt19937& rng) {
  std::uniform_real_distribution<float> u(-1.0f / std::sqrt(static_cast<float>(options_.in)),
                                          1.0f / std::sqrt(static_cast<float>(options_.in)));
  for (float& v : parameters_) v = u(rng);
}

const MatrixRM& Dense::Forward(const ConstMatrixRef& x) {
  METAADAPT_WM_CHECK(x.cols() == options_.in, "Dense::Forward: x must be N x in");
  y_.resize(x.rows(), options_.out);
  ParallelProduct(pool_, x, weight().transpose(), y_);  // y = x W^T
  y_.rowwise() += bias().transpose();
  ActivationForward(options_.activation, y_.data(), y_.size());
  return y_;
}

void Dense::Backward(const ConstMatrixRef& x, const ConstMatrixRef& dy, bool input_grad) {
  METAADAPT_WM_CHECK(x.rows() == y_.rows() && x.cols() == options_.in && dy.rows() == y_.rows() &&
                         dy.cols() == options_.out,
                     "Dense::Backward: call Forward(x) first; dy must be N x out");
  dz_.resize(y_.rows(), options_.out);
  ActivationBackward(options_.activation, y_, dy, dz_);
  if (input_grad) {
    dx_.resize(x.rows(), options_.in);
    ParallelProduct(pool_, dz_, weight(), dx_);  // dx = dz W
  }
  MatrixRMMap dw(gradients_.data(), options_.out, options_.in);
  ParallelProduct(pool_, dz_.transpose(), x, dw);  // dW = dz^T x
  VectorFMap(gradients_.data() + dw.size(), options_.out) = dz_.colwise().sum().transpose();
}

}  // namespace metaadapt::world_model
