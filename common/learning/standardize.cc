#include "common/learning/standardize.h"

#include <cmath>

#include "absl/strings/str_cat.h"

namespace metaadapt::learning {

StateStandardization ComputeStandardization(const ConstMatrixRef& S) {
  const int64_t N = S.rows();
  const int d = static_cast<int>(S.cols());
  VectorD sum = VectorD::Zero(d), sum_sq = VectorD::Zero(d);
  for (int64_t n = 0; n < N; ++n) {
    for (int j = 0; j < d; ++j) sum[j] += S(n, j);
  }
  const double rows = static_cast<double>(std::max<int64_t>(N, 1));
  const VectorD mean = sum / rows;
  // Two passes (deviations from the mean) rather than E[s^2] - E[s]^2,
  // which cancels catastrophically for large means and small spreads.
  for (int64_t n = 0; n < N; ++n) {
    for (int j = 0; j < d; ++j) {
      const double dev = S(n, j) - mean[j];
      sum_sq[j] += dev * dev;
    }
  }
  StateStandardization z;
  z.mean = mean.cast<float>();
  z.scale.resize(d);
  for (int j = 0; j < d; ++j) {
    const double sd = std::sqrt(sum_sq[j] / rows);
    const bool constant = !(sd > 1e-12 * std::max(1.0, std::abs(mean[j])));
    z.scale[j] = constant ? 1.0f : static_cast<float>(sd);
  }
  return z;
}

absl::StatusOr<StateStandardization> StandardizationFromValues(const float* mean, int mean_count,
                                                               const float* scale, int scale_count,
                                                               int state_dim) {
  StateStandardization z;
  if (mean_count == 0 && scale_count == 0) return z;
  if (mean_count != state_dim || scale_count != state_dim) {
    return absl::InvalidArgumentError(absl::StrCat(
        "state_standardization: ", mean_count, " means and ", scale_count,
        " scales for a policy on ", state_dim, " state values"));
  }
  z.mean = Eigen::Map<const VectorF>(mean, state_dim);
  z.scale = Eigen::Map<const VectorF>(scale, state_dim);
  for (int j = 0; j < state_dim; ++j) {
    if (!(z.scale[j] > 0.0f) || !std::isfinite(z.scale[j]) || !std::isfinite(z.mean[j])) {
      return absl::InvalidArgumentError(absl::StrCat(
          "state_standardization: dimension ", j, " has mean ", z.mean[j], " and scale ",
          z.scale[j], "; scales must be positive and finite"));
    }
  }
  return z;
}

void Standardize(const StateStandardization& z, MatrixRM* S) {
  if (z.empty()) return;
  for (int64_t n = 0; n < S->rows(); ++n) StandardizeState(z, S->row(n).data());
}

void StandardizeState(const StateStandardization& z, float* s) {
  for (int64_t j = 0; j < z.mean.size(); ++j) s[j] = (s[j] - z.mean[j]) / z.scale[j];
}

}  // namespace metaadapt::learning
