#include "common/world_model/lstm.h"

#include <cmath>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "common/world_model/parallel.h"

namespace metaadapt::world_model {
namespace {

using Array = Eigen::ArrayXf;
using ArrayMap = Eigen::Map<Array>;
using ConstArrayMap = Eigen::Map<const Array>;

// z = sigma(z) in place (no temporary: the hot path allocates nothing).
inline void SigmoidInPlace(ArrayMap& z) { z = (1.0f + (-z).exp()).inverse(); }

// Rows per part below which a step's elementwise work is not split.
constexpr int64_t kMinRowsPerPart = 16;

}  // namespace

absl::StatusOr<Lstm> Lstm::Create(const LstmOptions& options, ThreadPool* pool) {
  if (options.input_size < 1 || options.hidden_size < 1) {
    return absl::InvalidArgumentError(absl::StrCat("input_size and hidden_size: must be >= 1, got ",
                                                   options.input_size, " and ",
                                                   options.hidden_size));
  }
  return Lstm(options, pool);
}

Lstm::Lstm(const LstmOptions& options, ThreadPool* pool)
    : options_(options),
      pool_(pool),
      parameters_(VectorF::Zero(int64_t{4} * options.hidden_size *
                                (options.input_size + options.hidden_size + 1))),
      gradients_(VectorF::Zero(parameters_.size())) {}

void Lstm::Initialize(std::mt19937& rng) {
  const float bound = 1.0f / std::sqrt(static_cast<float>(options_.hidden_size));
  std::uniform_real_distribution<float> u(-bound, bound);
  for (float& v : parameters_) v = u(rng);
}

void Lstm::GateStep(MatrixRef gates, const ConstMatrixRef& c_prev, MatrixRef c, MatrixRef tanh_c,
                    MatrixRef h) {
  const int hs = options_.hidden_size;
  const int64_t n = gates.rows();
  ForEachPart(pool_, NumParts(pool_, n, kMinRowsPerPart), n, [&](int, int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      float* z = gates.row(r).data();
      ArrayMap i(z, hs), f(z + hs, hs), g(z + 2 * hs, hs), o(z + 3 * hs, hs);
      SigmoidInPlace(i);
      SigmoidInPlace(f);
      g = g.tanh();
      SigmoidInPlace(o);
      ArrayMap c_r(c.row(r).data(), hs);
      c_r = f * ConstArrayMap(c_prev.row(r).data(), hs) + i * g;  // c may alias c_prev
      ArrayMap tc(tanh_c.row(r).data(), hs);
      tc = c_r.tanh();
      ArrayMap(h.row(r).data(), hs) = o * tc;
    }
  });
}

ConstMatrixRMMap Lstm::Forward(const ConstMatrixRef& x, int steps, const ConstMatrixRef& h0,
                               const ConstMatrixRef& c0) {
  const int hs = options_.hidden_size;
  const int64_t n = h0.rows();
  METAADAPT_WM_CHECK(steps >= 1 && x.cols() == options_.input_size && x.rows() == steps * n &&
                         h0.cols() == hs && c0.rows() == n && c0.cols() == hs,
                     "Lstm::Forward: x must be (T N) x I, h0 and c0 N x H");
  steps_ = steps;
  batch_ = n;
  gates_.resize(steps * n, 4 * hs);
  h_.resize((steps + 1) * n, hs);
  c_.resize((steps + 1) * n, hs);
  tanh_c_.resize(steps * n, hs);
  h_.topRows(n) = h0;
  c_.topRows(n) = c0;
  ParallelProduct(pool_, x, weight_input().transpose(), gates_);  // all steps' x W_x^T at once
  gates_.rowwise() += bias().transpose();
  for (int t = 0; t < steps; ++t) {
    auto z = gates_.middleRows(t * n, n);
    ParallelProduct(pool_, h_.middleRows(t * n, n), weight_hidden().transpose(), z,
                    /*accumulate=*/true);
    GateStep(z, c_.middleRows(t * n, n), c_.middleRows((t + 1) * n, n),
             tanh_c_.middleRows(t * n, n), h_.middleRows((t + 1) * n, n));
  }
  return {h_.data() + n * hs, steps * n, hs};
}

ConstMatrixRMMap Lstm::final_cell() const {
  return {c_.data() + steps_ * batch_ * options_.hidden_size, batch_, options_.hidden_size};
}

void Lstm::Backward(const ConstMatrixRef& x, const ConstMatrixRef& dh,
                    const ConstMatrixRef& dc_final) {
  const int hs = options_.hidden_size;
  const int64_t n = batch_;
  const int steps = steps_;
  METAADAPT_WM_CHECK(steps >= 1 && x.rows() == steps * n && x.cols() == options_.input_size &&
                         dh.rows() == steps * n && dh.cols() == hs &&
                         (dc_final.size() == 0 || (dc_final.rows() == n && dc_final.cols() == hs)),
                     "Lstm::Backward: call Forward first; dh must be (T N) x H, dc_final N x H");
  dgates_.resize(steps * n, 4 * hs);
  dh_next_.setZero(n, hs);
  if (dc_final.size() == 0) {
    dc_.setZero(n, hs);
  } else {
    dc_ = dc_final;
  }
  const ConstMatrixRMMap wh = weight_hidden();
  for (int t = steps - 1; t >= 0; --t) {
    const int64_t r0 = int64_t{t} * n;
    ForEachPart(pool_, NumParts(pool_, n, kMinRowsPerPart), n, [&](int, int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        const float* a = gates_.row(r0 + r).data();
        ConstArrayMap i(a, hs), f(a + hs, hs), g(a + 2 * hs, hs), o(a + 3 * hs, hs);
        ConstArrayMap tc(tanh_c_.row(r0 + r).data(), hs);
        ConstArrayMap c_prev(c_.row(r0 + r).data(), hs);  // c_ row block t is c_{t-1}
        // dh_t = dLoss/dh_t directly + through step t + 1, in dh_next_'s
        // row (the GEMM below overwrites it with dh_{t-1}).
        ArrayMap dh_t(dh_next_.row(r).data(), hs);
        dh_t += ConstArrayMap(dh.row(r0 + r).data(), hs);
        ArrayMap dc(dc_.row(r).data(), hs);
        dc += dh_t * o * (1.0f - tc.square());  // dc_t += dh_t o (1 - tanh^2 c_t)
        float* dz = dgates_.row(r0 + r).data();
        ArrayMap(dz, hs) = dc * g * i * (1.0f - i);                 // di . sigma'
        ArrayMap(dz + hs, hs) = dc * c_prev * f * (1.0f - f);       // df . sigma'
        ArrayMap(dz + 2 * hs, hs) = dc * i * (1.0f - g.square());   // dg . tanh'
        ArrayMap(dz + 3 * hs, hs) = dh_t * tc * o * (1.0f - o);     // do . sigma'
        dc *= f;                                                    // dc_{t-1} = dc_t f_t
      }
    });
    ParallelProduct(pool_, dgates_.middleRows(r0, n), wh, dh_next_);  // dh_{t-1} = dz_t W_h
  }
  const int64_t nx = int64_t{4} * hs * options_.input_size;
  const int64_t nh = int64_t{4} * hs * hs;
  MatrixRMMap dwx(gradients_.data(), 4 * hs, options_.input_size);
  MatrixRMMap dwh(gradients_.data() + nx, 4 * hs, hs);
  ParallelProduct(pool_, dgates_.transpose(), x, dwx);                          // dW_x = dz^T x
  ParallelProduct(pool_, dgates_.transpose(), h_.topRows(steps * n), dwh);      // dW_h = dz^T h_prev
  VectorFMap(gradients_.data() + nx + nh, 4 * hs) = dgates_.colwise().sum().transpose();
  dx_.resize(steps * n, options_.input_size);
  ParallelProduct(pool_, dgates_, weight_input(), dx_);  // dx = dz W_x
}

void Lstm::Step(const ConstMatrixRef& x, MatrixRef h, MatrixRef c) {
  const int hs = options_.hidden_size;
  const int64_t n = x.rows();
  METAADAPT_WM_CHECK(x.cols() == options_.input_size && h.rows() == n && h.cols() == hs &&
                         c.rows() == n && c.cols() == hs,
                     "Lstm::Step: x must be N x I, h and c N x H");
  step_gates_.resize(n, 4 * hs);
  step_tanh_c_.resize(n, hs);
  // The order of Forward's sums: (x W_x^T + b) + h W_h^T.
  step_gates_.noalias() = x * weight_input().transpose();
  step_gates_.rowwise() += bias().transpose();
  step_gates_.noalias() += h * weight_hidden().transpose();
  GateStep(step_gates_, c, c, step_tanh_c_, h);
}

}  // namespace metaadapt::world_model
