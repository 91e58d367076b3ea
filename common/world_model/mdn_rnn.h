// M of the world model (PAPER.md section 1): an LSTM over [z_t, onehot(a_t)]
// with a mixture-density head that models z_{t+1}.
//
//   input:  x_t = [z_t, onehot(a_t)]                    ((T N) x (Z + A))
//   LSTM:   h_t, c_t = LSTM(x_t, h_{t-1}, c_{t-1})       (lstm.h)
//   head:   Dense(h_t) = [logits | mu | log_sigma]       ((T N) x 3 Z K)
//   loss:   mean over the valid rows and the Z dimensions of
//           -log p(z_{t+1} | h_t)                        (losses.h, MDN)
//
// The state the controller sees at step t is s_t = [z_t, h_{t-1}]: h before
// step t's input, i.e. the summary of steps 0..t-1 (World Models' [z_t,
// h_t] with h_t predicting z_t). h_{-1} = 0.
//
// Sequences are stacked as in tensor.h (rows [t N, (t + 1) N) are step t).
// A chunk may have invalid rows (streams whose episode ended inside the
// chunk, padded with zeros): mask(r) = 0 leaves them out of the loss, and
// since the LSTM is causal, their inputs cannot reach a valid row's loss.
//
// Not thread safe; the pool (not owned) parallelises the layers.
#ifndef METAADAPT_COMMON_WORLD_MODEL_MDN_RNN_H_
#define METAADAPT_COMMON_WORLD_MODEL_MDN_RNN_H_

#include <cstdint>
#include <random>
#include <vector>

#include "absl/status/statusor.h"
#include "common/thread_pool.h"
#include "common/world_model/dense.h"
#include "common/world_model/lstm.h"
#include "common/world_model/tensor.h"
#include "common/world_model/vae.h"

namespace metaadapt::world_model {

struct MdnRnnArchitecture {
  int latent = 32;     // Z
  int actions = 5;     // A
  int hidden = 256;    // H
  int components = 5;  // K, mixture components per latent dimension
};

class MdnRnn {
 public:
  // InvalidArgument if a size is < 1 or components > kMaxMixtureComponents.
  static absl::StatusOr<MdnRnn> Create(const MdnRnnArchitecture& arch, ThreadPool* pool = nullptr);

  MdnRnn(MdnRnn&&) = default;
  MdnRnn& operator=(MdnRnn&&) = default;

  void Initialize(std::mt19937& rng);

  // Writes [z, onehot(action)] into row (Z + A wide); action in [0, A).
  void MakeInput(const float* z, int action, float* row) const;

  // One chunk of `steps` steps for N = h0.rows() streams. x: (T N) x (Z + A),
  // target: (T N) x Z (z_{t+1} of each row), mask: T N entries (1 valid,
  // 0 padding). Returns the mean NLL over valid rows and dimensions (0 if
  // none); with gradients, also sets gradients(). final_hidden(),
  // final_cell(): the streams' (h, c) after the chunk, to carry into the
  // next chunk (truncated BPTT).
  double Chunk(const ConstMatrixRef& x, int steps, const ConstMatrixRef& h0,
               const ConstMatrixRef& c0, const ConstMatrixRef& target,
               const std::vector<uint8_t>& mask, bool gradients);
  ConstMatrixRMMap final_hidden() const;
  ConstMatrixRMMap final_cell() const { return lstm_.final_cell(); }

  // Inference: h, c (N x H) <- the next state after input x (N x (Z + A)).
  void Step(const ConstMatrixRef& x, MatrixRef h, MatrixRef c) { lstm_.Step(x, h, c); }

  const MdnRnnArchitecture& architecture() const { return arch_; }
  int input_size() const { return arch_.latent + arch_.actions; }

  std::vector<ParameterTensor> tensors();
  int64_t parameter_count() const;

 private:
  MdnRnn(const MdnRnnArchitecture& arch, Lstm lstm, Dense head);

  MdnRnnArchitecture arch_;
  Lstm lstm_;
  Dense head_;
  int steps_ = 0;
  int64_t batch_ = 0;
  MatrixRM h_all_;          // (T N) x H, the LSTM outputs (copied: the head reads them)
  MatrixRM head_valid_, target_valid_, d_head_valid_, d_head_;
  std::vector<int64_t> valid_rows_;
};

}  // namespace metaadapt::world_model

#endif  // METAADAPT_COMMON_WORLD_MODEL_MDN_RNN_H_
