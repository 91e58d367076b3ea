#include "common/world_model/world_model.h"

#include <algorithm>
#include <cstring>
#include <numeric>
#include <utility>
#include <vector>

#include <opencv2/imgproc.hpp>

#include "absl/strings/str_cat.h"
#include "common/status.h"

namespace metaadapt::world_model {

v1::VaeArchitecture ToProto(const VaeArchitecture& arch) {
  v1::VaeArchitecture out;
  out.set_input_channels(arch.input.channels);
  out.set_input_height(arch.input.height);
  out.set_input_width(arch.input.width);
  for (int c : arch.encoder_channels) out.add_encoder_channels(c);
  out.set_encoder_kernel(arch.encoder_kernel);
  out.set_encoder_stride(arch.encoder_stride);
  out.set_latent(arch.latent);
  out.set_decoder_dense(arch.decoder_dense);
  for (int c : arch.decoder_channels) out.add_decoder_channels(c);
  for (int k : arch.decoder_kernels) out.add_decoder_kernels(k);
  out.set_decoder_stride(arch.decoder_stride);
  return out;
}

absl::StatusOr<VaeArchitecture> FromProto(const v1::VaeArchitecture& in) {
  VaeArchitecture arch;
  arch.input = {in.input_channels(), in.input_height(), in.input_width()};
  arch.encoder_channels.assign(in.encoder_channels().begin(), in.encoder_channels().end());
  arch.encoder_kernel = in.encoder_kernel();
  arch.encoder_stride = in.encoder_stride();
  arch.latent = in.latent();
  arch.decoder_dense = in.decoder_dense();
  arch.decoder_channels.assign(in.decoder_channels().begin(), in.decoder_channels().end());
  arch.decoder_kernels.assign(in.decoder_kernels().begin(), in.decoder_kernels().end());
  arch.decoder_stride = in.decoder_stride();
  if (absl::Status s = ComputeVaeShapes(arch).status(); !s.ok()) return Annotate(s, "vae");
  return arch;
}

v1::Preprocessing DefaultPreprocessing(int frame_width, int frame_height) {
  v1::Preprocessing pre;
  pre.set_frame_width(frame_width);
  pre.set_frame_height(frame_height);
  // CarRacing's render: 96 x 96, of which rows 84..95 are the indicator bar.
  pre.set_crop_top_rows(frame_width == 96 && frame_height == 96 ? 84 : frame_height);
  return pre;
}

absl::Status Preprocess(const v1::Preprocessing& pre, const Shape3& input, const cv::Mat& rgb,
                        uint8_t* chw) {
  if (rgb.type() != CV_8UC3 || input.channels != 3) {
    return absl::InvalidArgumentError("observation.image: the world model takes RGB frames");
  }
  if (rgb.cols != pre.frame_width() || rgb.rows != pre.frame_height()) {
    return absl::InvalidArgumentError(absl::StrCat(
        "observation.image: frame is ", rgb.cols, "x", rgb.rows, ", the world model takes ",
        pre.frame_width(), "x", pre.frame_height()));
  }
  const int rows = std::clamp(pre.crop_top_rows(), 1, rgb.rows);
  cv::Mat cropped = rgb.rowRange(0, rows);
  cv::Mat resized;
  if (cropped.cols == input.width && cropped.rows == input.height) {
    resized = cropped;
  } else {
    cv::resize(cropped, resized, cv::Size(input.width, input.height), 0, 0, cv::INTER_AREA);
  }
  const int64_t plane = input.plane();
  for (int y = 0; y < input.height; ++y) {
    const uint8_t* row = resized.ptr<uint8_t>(y);
    for (int x = 0; x < input.width; ++x) {
      for (int c = 0; c < 3; ++c) chw[c * plane + int64_t{y} * input.width + x] = row[3 * x + c];
    }
  }
  return absl::OkStatus();
}

absl::StatusOr<WorldModel> WorldModel::Create(const VaeArchitecture& vae_arch,
                                              const std::optional<MdnRnnArchitecture>& mdn,
                                              const v1::Preprocessing& pre, ThreadPool* pool) {
  if (pre.frame_width() < 1 || pre.frame_height() < 1 || pre.crop_top_rows() < 1 ||
      pre.crop_top_rows() > pre.frame_height()) {
    return absl::InvalidArgumentError(absl::StrCat(
        "preprocessing: frame ", pre.frame_width(), "x", pre.frame_height(), " with crop_top_rows ",
        pre.crop_top_rows(), " is not valid"));
  }
  ASSIGN_OR_RETURN(Vae vae, Vae::Create(vae_arch, pool));
  std::optional<MdnRnn> rnn;
  if (mdn) {
    if (mdn->latent != vae_arch.latent) {
      return absl::InvalidArgumentError(absl::StrCat("mdn_rnn: latent ", mdn->latent,
                                                     " differs from the VAE's ", vae_arch.latent));
    }
    ASSIGN_OR_RETURN(MdnRnn m, MdnRnn::Create(*mdn, pool));
    rnn.emplace(std::move(m));
  }
  return WorldModel(std::move(vae), std::move(rnn), pre);
}

absl::StatusOr<WorldModel> WorldModel::FromProto(const v1::WorldModel& message, ThreadPool* pool) {
  ASSIGN_OR_RETURN(VaeArchitecture arch, world_model::FromProto(message.vae()));
  std::optional<MdnRnnArchitecture> mdn;
  if (message.state_kind() == v1::STATE_KIND_Z_AND_H) {
    mdn = MdnRnnArchitecture{arch.latent, message.mdn_rnn().action_count(),
                             message.mdn_rnn().hidden(), message.mdn_rnn().components()};
  } else if (message.state_kind() != v1::STATE_KIND_Z) {
    return absl::InvalidArgumentError("state_kind: must be STATE_KIND_Z_AND_H or STATE_KIND_Z");
  }
  ASSIGN_OR_RETURN(WorldModel model, Create(arch, mdn, message.preprocessing(), pool));
  std::vector<ParameterTensor> tensors = model.vae_.tensors();
  if (model.rnn_) {
    for (ParameterTensor& t : model.rnn_->tensors()) tensors.push_back(std::move(t));
  }
  if (static_cast<size_t>(message.parameters_size()) != tensors.size()) {
    return absl::InvalidArgumentError(absl::StrCat("parameters: ", message.parameters_size(),
                                                   " blocks, the architecture has ", tensors.size()));
  }
  for (size_t i = 0; i < tensors.size(); ++i) {
    const v1::ParameterTensor& p = message.parameters(static_cast<int>(i));
    if (p.name() != tensors[i].name || p.values_size() != tensors[i].values->size()) {
      return absl::InvalidArgumentError(absl::StrCat(
          "parameters[", i, "]: '", p.name(), "' of ", p.values_size(), " values, expected '",
          tensors[i].name, "' of ", tensors[i].values->size()));
    }
    std::memcpy(tensors[i].values->data(), p.values().data(), sizeof(float) * p.values_size());
  }
  return model;
}

void WorldModel::Initialize(std::mt19937& rng) {
  vae_.Initialize(rng);
  if (rnn_) rnn_->Initialize(rng);
}

void WorldModel::ToProto(v1::WorldModel* out) {
  out->set_state_kind(state_kind());
  out->set_state_dim(state_dim());
  *out->mutable_vae() = world_model::ToProto(vae_.architecture());
  if (rnn_) {
    out->mutable_mdn_rnn()->set_hidden(rnn_->architecture().hidden);
    out->mutable_mdn_rnn()->set_components(rnn_->architecture().components);
    out->mutable_mdn_rnn()->set_action_count(rnn_->architecture().actions);
  } else {
    out->clear_mdn_rnn();
  }
  *out->mutable_preprocessing() = pre_;
  out->clear_parameters();
  std::vector<ParameterTensor> tensors = vae_.tensors();
  if (rnn_) {
    for (ParameterTensor& t : rnn_->tensors()) tensors.push_back(std::move(t));
  }
  for (const ParameterTensor& t : tensors) {
    v1::ParameterTensor* p = out->add_parameters();
    p->set_name(t.name);
    p->mutable_values()->Add(t.values->data(), t.values->data() + t.values->size());
  }
}

int WorldModel::state_dim() const {
  return vae_.architecture().latent + (rnn_ ? rnn_->architecture().hidden : 0);
}

void WorldModel::EncodeFrames(const FrameSet& frames, int64_t first, int64_t count, MatrixRM* mu,
                              int batch) {
  METAADAPT_WM_CHECK(first >= 0 && first + count <= frames.count(), "EncodeFrames: range out of frames");
  mu->resize(count, vae_.latent());
  std::vector<int64_t> indices(static_cast<size_t>(std::max(1, batch)));
  for (int64_t begin = 0; begin < count; begin += batch) {
    const int64_t rows = std::min<int64_t>(batch, count - begin);
    std::iota(indices.begin(), indices.begin() + rows, first + begin);
    x_.resize(rows, vae_.input_size());
    FramesToBatch(frames, indices.data(), rows, x_);
    vae_.Encode(x_);
    mu->middleRows(begin, rows) = vae_.mu();
  }
}

absl::Status WorldModel::EpisodeStates(const FrameSet& frames, std::span<const int32_t> actions,
                                       MatrixRM* states, int batch) {
  if (!(frames.shape == input())) {
    return absl::InvalidArgumentError(absl::StrCat("frames: shape ", frames.shape.ToString(),
                                                   ", the world model takes ", input().ToString()));
  }
  EncodeFrames(frames, 0, frames.count(), &mu_, batch);
  return LatentStates(mu_, actions, states);
}

absl::Status WorldModel::LatentStates(const ConstMatrixRef& mu, std::span<const int32_t> actions,
                                      MatrixRM* states) {
  const int64_t steps = mu.rows();
  const int z = vae_.latent();
  if (mu.cols() != z || static_cast<int64_t>(actions.size()) != steps) {
    return absl::InvalidArgumentError(absl::StrCat("actions: ", actions.size(), " for ", steps,
                                                   " frames (latent means of ", mu.cols(), ")"));
  }
  states->resize(steps, state_dim());
  states->leftCols(z) = mu;
  if (!rnn_) return absl::OkStatus();
  const MdnRnnArchitecture& a = rnn_->architecture();
  for (int64_t t = 0; t < steps; ++t) {
    if (actions[t] < 0 || actions[t] >= a.actions) {
      return absl::InvalidArgumentError(
          absl::StrCat("actions[", t, "]: ", actions[t], " not in [0, ", a.actions, ")"));
    }
  }
  h_.setZero(1, a.hidden);
  c_.setZero(1, a.hidden);
  input_row_.resize(1, rnn_->input_size());
  for (int64_t t = 0; t < steps; ++t) {
    states->block(t, z, 1, a.hidden) = h_;  // s_t = [mu_t, h_{t-1}]
    rnn_->MakeInput(states->row(t).data(), actions[t], input_row_.data());
    rnn_->Step(input_row_, h_, c_);
  }
  return absl::OkStatus();
}

}  // namespace metaadapt::world_model
