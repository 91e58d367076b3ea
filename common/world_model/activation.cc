#include "common/world_model/activation.h"

#include <cmath>

namespace metaadapt::world_model {

const char* ActivationName(Activation activation) {
  switch (activation) {
    case Activation::kNone:
      return "none";
    case Activation::kRelu:
      return "relu";
    case Activation::kSigmoid:
      return "sigmoid";
    case Activation::kTanh:
      return "tanh";
  }
  return "unknown";
}

void ActivationForward(Activation activation, float* y, int64_t n) {
  Eigen::Map<Eigen::ArrayXf> a(y, n);
  switch (activation) {
    case Activation::kNone:
      return;
    case Activation::kRelu:
      a = a.max(0.0f);
      return;
    case Activation::kSigmoid:
      // 1 / (1 + e^-x): e^-x overflows to inf for x < -88, giving 0 as it should.
      a = (1.0f + (-a).exp()).inverse();
      return;
    case Activation::kTanh:
      a = a.tanh();
      return;
  }
}

void ActivationBackward(Activation activation, const float* y, const float* dy, float* dz,
                        int64_t n) {
  Eigen::Map<const Eigen::ArrayXf> ya(y, n);
  Eigen::Map<const Eigen::ArrayXf> dya(dy, n);
  Eigen::Map<Eigen::ArrayXf> dza(dz, n);
  switch (activation) {
    case Activation::kNone:
      if (dz != dy) dza = dya;
      return;
    case Activation::kRelu:
      dza = (ya > 0.0f).select(dya, 0.0f);
      return;
    case Activation::kSigmoid:
      dza = dya * ya * (1.0f - ya);
      return;
    case Activation::kTanh:
      dza = dya * (1.0f - ya.square());
      return;
  }
}

void ActivationForward(Activation activation, MatrixRef y) {
  for (int64_t r = 0; r < y.rows(); ++r) ActivationForward(activation, y.row(r).data(), y.cols());
}

void ActivationBackward(Activation activation, const ConstMatrixRef& y, const ConstMatrixRef& dy,
                        MatrixRef dz) {
  METAADAPT_WM_CHECK(y.rows() == dy.rows() && y.cols() == dy.cols() && dz.rows() == y.rows() &&
                         dz.cols() == y.cols(),
                     "y, dy and dz must have one shape");
  for (int64_t r = 0; r < y.rows(); ++r) {
    ActivationBackward(activation, y.row(r).data(), dy.row(r).data(), dz.row(r).data(), y.cols());
  }
}

}  // namespace metaadapt::world_model
