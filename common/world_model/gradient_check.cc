#include "common/world_model/gradient_check.h"

#include <cmath>

#include "absl/strings/str_cat.h"

namespace metaadapt::world_model {

std::vector<double> NumericalGradient(float* x, int64_t n, double step,
                                      const std::function<double()>& f) {
  std::vector<double> g(n);
  for (int64_t i = 0; i < n; ++i) {
    const float x0 = x[i];
    const float plus = static_cast<float>(x0 + step);
    const float minus = static_cast<float>(x0 - step);
    x[i] = plus;
    const double f_plus = f();
    x[i] = minus;
    const double f_minus = f();
    x[i] = x0;
    g[i] = (f_plus - f_minus) / (static_cast<double>(plus) - static_cast<double>(minus));
  }
  return g;
}

GradientError CompareGradients(const float* analytic, const std::vector<double>& numeric,
                               double atol, double rtol) {
  GradientError e;
  for (size_t i = 0; i < numeric.size(); ++i) {
    const double err =
        std::abs(analytic[i] - numeric[i]) / (atol + rtol * std::abs(numeric[i]));
    if (e.worst < 0 || err > e.max_error) {
      e.max_error = err;
      e.worst = static_cast<int64_t>(i);
      e.analytic = analytic[i];
      e.numeric = numeric[i];
    }
  }
  return e;
}

std::string GradientError::ToString() const {
  return absl::StrCat("worst entry ", worst, ": analytic ", analytic, " numeric ", numeric,
                      " (error / tolerance = ", max_error, ")");
}

}  // namespace metaadapt::world_model
