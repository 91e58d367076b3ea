#include "common/world_model/mdn_rnn.h"

#include <algorithm>
#include <utility>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "common/status.h"
#include "common/world_model/losses.h"

namespace metaadapt::world_model {

absl::StatusOr<MdnRnn> MdnRnn::Create(const MdnRnnArchitecture& arch, ThreadPool* pool) {
  if (arch.latent < 1 || arch.actions < 1 || arch.hidden < 1 || arch.components < 1 ||
      arch.components > kMaxMixtureComponents) {
    return absl::InvalidArgumentError(absl::StrCat(
        "mdn_rnn: latent, actions, hidden must be >= 1 and components in [1, ",
        kMaxMixtureComponents, "], got ", arch.latent, ", ", arch.actions, ", ", arch.hidden,
        ", ", arch.components));
  }
  ASSIGN_OR_RETURN(Lstm lstm, Lstm::Create({arch.latent + arch.actions, arch.hidden}, pool));
  ASSIGN_OR_RETURN(Dense head, Dense::Create({arch.hidden, 3 * arch.latent * arch.components,
                                              Activation::kNone},
                                             pool));
  return MdnRnn(arch, std::move(lstm), std::move(head));
}

MdnRnn::MdnRnn(const MdnRnnArchitecture& arch, Lstm lstm, Dense head)
    : arch_(arch), lstm_(std::move(lstm)), head_(std::move(head)) {}

void MdnRnn::Initialize(std::mt19937& rng) {
  lstm_.Initialize(rng);
  head_.Initialize(rng);
}

void MdnRnn::MakeInput(const float* z, int action, float* row) const {
  METAADAPT_WM_CHECK(action >= 0 && action < arch_.actions, "MdnRnn: action out of range");
  std::copy(z, z + arch_.latent, row);
  std::fill(row + arch_.latent, row + arch_.latent + arch_.actions, 0.0f);
  row[arch_.latent + action] = 1.0f;
}

double MdnRnn::Chunk(const ConstMatrixRef& x, int steps, const ConstMatrixRef& h0,
                     const ConstMatrixRef& c0, const ConstMatrixRef& target,
                     const std::vector<uint8_t>& mask, bool gradients) {
  const int64_t n = h0.rows();
  const int64_t rows = int64_t{steps} * n;
  METAADAPT_WM_CHECK(x.rows() == rows && x.cols() == input_size(), "MdnRnn: x must be (T N) x (Z + A)");
  METAADAPT_WM_CHECK(target.rows() == rows && target.cols() == arch_.latent,
                     "MdnRnn: target must be (T N) x Z");
  METAADAPT_WM_CHECK(static_cast<int64_t>(mask.size()) == rows, "MdnRnn: mask must have T N entries");
  steps_ = steps;
  batch_ = n;
  h_all_ = lstm_.Forward(x, steps, h0, c0);
  const MatrixRM& head = head_.Forward(h_all_);

  // The loss over the valid rows only, gathered into compact matrices.
  valid_rows_.clear();
  for (int64_t r = 0; r < rows; ++r) {
    if (mask[r] != 0) valid_rows_.push_back(r);
  }
  const int64_t valid = static_cast<int64_t>(valid_rows_.size());
  head_valid_.resize(valid, head.cols());
  target_valid_.resize(valid, arch_.latent);
  for (int64_t i = 0; i < valid; ++i) {
    head_valid_.row(i) = head.row(valid_rows_[i]);
    target_valid_.row(i) = target.row(valid_rows_[i]);
  }
  double loss = 0.0;
  if (valid > 0) {
    loss = MdnNegativeLogLikelihood(head_valid_, target_valid_, arch_.components,
                                    gradients ? &d_head_valid_ : nullptr);
  }
  if (!gradients) return loss;

  d_head_.setZero(rows, head.cols());
  for (int64_t i = 0; i < valid; ++i) d_head_.row(valid_rows_[i]) = d_head_valid_.row(i);
  head_.Backward(h_all_, d_head_);
  lstm_.Backward(x, head_.dx(), MatrixRM());
  return loss;
}

ConstMatrixRMMap MdnRnn::final_hidden() const {
  return {h_all_.data() + (int64_t{steps_} - 1) * batch_ * arch_.hidden, batch_, arch_.hidden};
}

std::vector<ParameterTensor> MdnRnn::tensors() {
  return {{"mdn_rnn.lstm", &lstm_.parameters(), &lstm_.gradients()},
          {"mdn_rnn.head", &head_.parameters(), &head_.gradients()}};
}

int64_t MdnRnn::parameter_count() const {
  return lstm_.parameters().size() + head_.parameters().size();
}

}  // namespace metaadapt::world_model
