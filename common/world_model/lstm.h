// LSTM of the MDN-RNN (PAPER.md section 1: World Models' M), one layer,
// gate order i, f, g, o as in PyTorch:
//   [i f g o]_t = [sigma sigma tanh sigma](x_t W_x^T + h_{t-1} W_h^T + b)
//   c_t = f_t .* c_{t-1} + i_t .* g_t,   h_t = o_t .* tanh(c_t)
// Shapes (tensor.h): x: (T N) x I, rows [t N, (t + 1) N) are step t;
// h0, c0: N x H; outputs h: (T N) x H likewise. W_x: 4H x I, W_h: 4H x H,
// b: 4H; parameters() = [vec(W_x), vec(W_h), b].
//
// Forward keeps the gates and states of the T steps; Backward runs
// backpropagation through time over them: given dLoss/dh_t for every step
// (dh: (T N) x H) and optionally dLoss/dc_T, it sets gradients(),
// dx() ((T N) x I) and dh0(), dc0() (N x H), the gradient that truncated
// BPTT drops at the sequence's start. Step() is the cache-free single step
// for inference (the Agent's one M step per frame); it sums in Forward's
// order, so it matches Forward to float rounding (not bitwise: the GEMM
// sizes differ).
//
// Not thread safe; the pool is not owned.
#ifndef METAADAPT_COMMON_WORLD_MODEL_LSTM_H_
#define METAADAPT_COMMON_WORLD_MODEL_LSTM_H_

#include <cstdint>
#include <random>

#include "absl/status/statusor.h"
#include "common/thread_pool.h"
#include "common/world_model/tensor.h"

namespace metaadapt::world_model {

struct LstmOptions {
  int input_size = 0;   // I
  int hidden_size = 0;  // H
};

class Lstm {
 public:
  static absl::StatusOr<Lstm> Create(const LstmOptions& options, ThreadPool* pool = nullptr);

  // Every parameter ~ U(-1/sqrt(H), 1/sqrt(H)) (PyTorch's default).
  void Initialize(std::mt19937& rng);

  // x: (T N) x I with T = steps; h0, c0: N x H. Returns h_1..h_T:
  // (T N) x H, valid until the next Forward; final_cell() is c_T.
  ConstMatrixRMMap Forward(const ConstMatrixRef& x, int steps, const ConstMatrixRef& h0,
                           const ConstMatrixRef& c0);
  ConstMatrixRMMap final_cell() const;

  // dh: (T N) x H; dc_final: N x H, or 0 x 0 for none. After Forward.
  void Backward(const ConstMatrixRef& x, const ConstMatrixRef& dh, const ConstMatrixRef& dc_final);
  const MatrixRM& dx() const { return dx_; }
  const MatrixRM& dh0() const { return dh_next_; }
  const MatrixRM& dc0() const { return dc_; }

  // One step in place: h, c (N x H) <- the LSTM's next state for x (N x I).
  // Uses its own buffers; does not disturb a Forward/Backward pair's cache.
  void Step(const ConstMatrixRef& x, MatrixRef h, MatrixRef c);

  const LstmOptions& options() const { return options_; }
  VectorF& parameters() { return parameters_; }
  const VectorF& parameters() const { return parameters_; }
  const VectorF& gradients() const { return gradients_; }
  ConstMatrixRMMap weight_input() const {
    return {parameters_.data(), 4 * options_.hidden_size, options_.input_size};
  }
  ConstMatrixRMMap weight_hidden() const {
    return {parameters_.data() + int64_t{4} * options_.hidden_size * options_.input_size,
            4 * options_.hidden_size, options_.hidden_size};
  }
  ConstVectorFMap bias() const {
    return {parameters_.data() + parameters_.size() - 4 * options_.hidden_size,
            4 * options_.hidden_size};
  }

 private:
  Lstm(const LstmOptions& options, ThreadPool* pool);

  // gates (N x 4H, pre-activations in, activations out), c_prev -> c, h.
  void GateStep(MatrixRef gates, const ConstMatrixRef& c_prev, MatrixRef c, MatrixRef tanh_c,
                MatrixRef h);

  LstmOptions options_;
  ThreadPool* pool_;
  VectorF parameters_;
  VectorF gradients_;
  int steps_ = 0;
  int64_t batch_ = 0;
  MatrixRM gates_;   // (T N) x 4H: [i f g o] after their activations
  MatrixRM h_;       // ((T + 1) N) x H: h0, h_1 .. h_T
  MatrixRM c_;       // ((T + 1) N) x H: c0, c_1 .. c_T
  MatrixRM tanh_c_;  // (T N) x H: tanh(c_t)
  MatrixRM dgates_;  // (T N) x 4H: dLoss / pre-activations
  MatrixRM dx_;      // (T N) x I
  MatrixRM dh_next_; // N x H: dLoss/dh_{t-1} through step t; dh0 at the end
  MatrixRM dc_;      // N x H: dLoss/dc_t running; dc0 at the end
  MatrixRM step_gates_, step_tanh_c_;  // Step()'s own buffers
};

}  // namespace metaadapt::world_model

#endif  // METAADAPT_COMMON_WORLD_MODEL_LSTM_H_
