// Central finite differences, for the layers' gradient tests (and the
// world model's): g_i = (f(x + h e_i) - f(x - h e_i)) / (x_i^+ - x_i^-),
// with the actual float steps in the denominator, in double.
#ifndef METAADAPT_COMMON_WORLD_MODEL_GRADIENT_CHECK_H_
#define METAADAPT_COMMON_WORLD_MODEL_GRADIENT_CHECK_H_

#include <cstdint>
#include <functional>
#include <string>
#include <random>
#include <vector>

#include "common/world_model/tensor.h"

namespace metaadapt::world_model {

// x[0, n) is perturbed one entry at a time and restored; f evaluates the
// loss at the current x.
std::vector<double> NumericalGradient(float* x, int64_t n, double step,
                                      const std::function<double()>& f);

struct GradientError {
  double max_error = 0.0;  // max_i |a_i - b_i| / (atol + rtol |b_i|) ; ok iff <= 1
  int64_t worst = -1;      // its index
  double analytic = 0.0;   // a_worst
  double numeric = 0.0;    // b_worst
  std::string ToString() const;
};

// Compares analytic a (float) with numeric b entry by entry.
GradientError CompareGradients(const float* analytic, const std::vector<double>& numeric,
                               double atol, double rtol);

// rows x cols of uniform values in [lo, hi), drawn from rng: the inputs of
// the gradient checks.
inline MatrixRM RandomMatrix(int64_t rows, int64_t cols, std::mt19937& rng, float lo = -1.0f,
                             float hi = 1.0f) {
  std::uniform_real_distribution<float> u(lo, hi);
  MatrixRM m(rows, cols);
  for (int64_t i = 0; i < m.size(); ++i) m.data()[i] = u(rng);
  return m;
}

}  // namespace metaadapt::world_model

#endif  // METAADAPT_COMMON_WORLD_MODEL_GRADIENT_CHECK_H_
