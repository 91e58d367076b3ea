// Adam over flat parameter vectors (SoftmaxPolicy::mutable_parameters(),
// the world model's layers): the paper's SGD steps are written where they
// are taken (adapt.cc).
//
//   Adam: Kingma & Ba 2015, with bias correction:
//         m <- b1 m + (1 - b1) g,  v <- b2 v + (1 - b2) g.^2,
//         x <- x - lr * mhat ./ (sqrt(vhat) + eps),
//         mhat = m / (1 - b1^t), vhat = v / (1 - b2^t).
#ifndef METAADAPT_COMMON_LEARNING_OPTIM_H_
#define METAADAPT_COMMON_LEARNING_OPTIM_H_

#include <cmath>
#include <cstdint>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "common/learning/eigen.h"

namespace metaadapt::learning {

struct AdamOptions {
  float learning_rate = 1e-3f;
  float beta1 = 0.9f;
  float beta2 = 0.999f;
  float epsilon = 1e-8f;

  absl::Status Validate() const {
    if (!(learning_rate > 0.0f)) {
      return absl::InvalidArgumentError(
          absl::StrCat("learning_rate: must be > 0, got ", learning_rate));
    }
    if (!(beta1 >= 0.0f && beta1 < 1.0f)) {
      return absl::InvalidArgumentError(absl::StrCat("beta1: must be in [0, 1), got ", beta1));
    }
    if (!(beta2 >= 0.0f && beta2 < 1.0f)) {
      return absl::InvalidArgumentError(absl::StrCat("beta2: must be in [0, 1), got ", beta2));
    }
    if (!(epsilon > 0.0f)) {
      return absl::InvalidArgumentError(absl::StrCat("epsilon: must be > 0, got ", epsilon));
    }
    return absl::OkStatus();
  }
};

class Adam {
 public:
  // State for `size` parameters; options must be valid (Validate()).
  Adam(int64_t size, const AdamOptions& options)
      : options_(options), m_(VectorF::Zero(size)), v_(VectorF::Zero(size)) {}

  void Step(Eigen::Ref<VectorF> x, const ConstVectorRef& g) {
    ++t_;
    const float b1 = options_.beta1;
    const float b2 = options_.beta2;
    m_ = b1 * m_ + (1.0f - b1) * g;                                // m = b1 m + (1 - b1) g
    v_ = b2 * v_ + (1.0f - b2) * g.cwiseAbs2();                    // v = b2 v + (1 - b2) g.^2
    const float c1 = 1.0f - std::pow(b1, static_cast<float>(t_));  // 1 - b1^t
    const float c2 = 1.0f - std::pow(b2, static_cast<float>(t_));  // 1 - b2^t
    x.array() -=
        options_.learning_rate * (m_.array() / c1) / ((v_.array() / c2).sqrt() + options_.epsilon);
  }

  int64_t steps() const { return t_; }

 private:
  AdamOptions options_;
  VectorF m_;  // first moment estimate
  VectorF v_;  // second moment estimate
  int64_t t_ = 0;
};

}  // namespace metaadapt::learning

#endif  // METAADAPT_COMMON_LEARNING_OPTIM_H_
