#include "common/world_model/vae.h"

#include <utility>

#include "absl/strings/str_cat.h"
#include "common/status.h"
#include "common/world_model/losses.h"

namespace metaadapt::world_model {

absl::StatusOr<Vae> Vae::Create(const VaeArchitecture& arch, ThreadPool* pool) {
  ASSIGN_OR_RETURN(VaeShapes shapes, ComputeVaeShapes(arch));
  std::vector<Conv2d> encoder;
  for (size_t i = 0; i < arch.encoder_channels.size(); ++i) {
    ASSIGN_OR_RETURN(Conv2d conv, Conv2d::Create({shapes.encoder[i], arch.encoder_channels[i],
                                                  arch.encoder_kernel, arch.encoder_stride,
                                                  Activation::kRelu},
                                                 pool));
    encoder.push_back(std::move(conv));
  }
  const int features = static_cast<int>(shapes.encoder_features);
  ASSIGN_OR_RETURN(Dense mu, Dense::Create({features, arch.latent, Activation::kNone}, pool));
  ASSIGN_OR_RETURN(Dense logvar, Dense::Create({features, arch.latent, Activation::kNone}, pool));
  ASSIGN_OR_RETURN(Dense decoder_in,
                   Dense::Create({arch.latent, arch.decoder_dense, Activation::kNone}, pool));
  std::vector<ConvTranspose2d> decoder;
  for (size_t i = 0; i < arch.decoder_channels.size(); ++i) {
    const bool last = i + 1 == arch.decoder_channels.size();
    ASSIGN_OR_RETURN(ConvTranspose2d deconv,
                     ConvTranspose2d::Create({shapes.decoder[i], arch.decoder_channels[i],
                                              arch.decoder_kernels[i], arch.decoder_stride,
                                              last ? Activation::kSigmoid : Activation::kRelu},
                                             pool));
    decoder.push_back(std::move(deconv));
  }
  return Vae(arch, shapes, std::move(encoder), std::move(mu), std::move(logvar),
             std::move(decoder_in), std::move(decoder));
}

Vae::Vae(const VaeArchitecture& arch, const VaeShapes& shapes, std::vector<Conv2d> encoder,
         Dense mu, Dense logvar, Dense decoder_in, std::vector<ConvTranspose2d> decoder)
    : arch_(arch),
      shapes_(shapes),
      encoder_(std::move(encoder)),
      mu_(std::move(mu)),
      logvar_(std::move(logvar)),
      decoder_in_(std::move(decoder_in)),
      decoder_(std::move(decoder)) {}

void Vae::Initialize(std::mt19937& rng) {
  for (Conv2d& conv : encoder_) conv.Initialize(rng);
  mu_.Initialize(rng);
  logvar_.Initialize(rng);
  decoder_in_.Initialize(rng);
  for (ConvTranspose2d& deconv : decoder_) deconv.Initialize(rng);
}

void Vae::Encode(const ConstMatrixRef& x) {
  METAADAPT_WM_CHECK(x.cols() == input_size(), "Vae::Encode: x has the wrong width");
  const MatrixRM* h = nullptr;
  for (size_t i = 0; i < encoder_.size(); ++i) {
    h = i == 0 ? &encoder_[i].Forward(x) : &encoder_[i].Forward(*h);
  }
  mu_value_ = mu_.Forward(*h);
  logvar_value_ = logvar_.Forward(*h);
}

const MatrixRM& Vae::Decode(const ConstMatrixRef& z) {
  METAADAPT_WM_CHECK(z.cols() == arch_.latent, "Vae::Decode: z has the wrong width");
  const MatrixRM* h = &decoder_in_.Forward(z);
  for (ConvTranspose2d& deconv : decoder_) h = &deconv.Forward(*h);
  return *h;
}

VaeLosses Vae::Forward(const ConstMatrixRef& x, const ConstMatrixRef& eps, float free_bits,
                       bool gradients) {
  METAADAPT_WM_CHECK(eps.rows() == x.rows() && eps.cols() == arch_.latent,
                     "Vae: eps must be N x latent");
  Encode(x);
  Reparameterize(mu_value_, logvar_value_, eps, &z_);
  const MatrixRM& x_hat = Decode(z_);
  VaeLosses losses;
  losses.reconstruction = ReconstructionLoss(x_hat, x, gradients ? &d_x_hat_ : nullptr);
  losses.kl = KlFreeBitsLoss(mu_value_, logvar_value_, free_bits, gradients ? &d_mu_ : nullptr,
                             gradients ? &d_logvar_ : nullptr);
  if (!gradients) return losses;

  // Decoder, last layer first. Each layer's input is the previous one's
  // output, which the layers still hold from the forward pass.
  const MatrixRM* dy = &d_x_hat_;
  for (size_t i = decoder_.size(); i-- > 0;) {
    const MatrixRM& in = i == 0 ? decoder_in_.y() : decoder_[i - 1].y();
    decoder_[i].Backward(in, *dy);
    dy = &decoder_[i].dx();
  }
  decoder_in_.Backward(z_, *dy);
  // dLoss/dz into mu and logvar through z = mu + exp(logvar / 2) eps.
  ReparameterizeBackward(logvar_value_, eps, decoder_in_.dx(), d_mu_, d_logvar_);

  const MatrixRM& features = encoder_.back().y();
  mu_.Backward(features, d_mu_);
  logvar_.Backward(features, d_logvar_);
  d_features_ = mu_.dx();
  d_features_ += logvar_.dx();
  dy = &d_features_;
  for (size_t i = encoder_.size(); i-- > 0;) {
    if (i == 0) {
      encoder_[0].Backward(x, *dy, /*input_grad=*/false);
    } else {
      encoder_[i].Backward(encoder_[i - 1].y(), *dy);
      dy = &encoder_[i].dx();
    }
  }
  return losses;
}

VaeLosses Vae::TrainingGradients(const ConstMatrixRef& x, const ConstMatrixRef& eps,
                                 float free_bits) {
  return Forward(x, eps, free_bits, /*gradients=*/true);
}

VaeLosses Vae::Evaluate(const ConstMatrixRef& x, const ConstMatrixRef& eps, float free_bits) {
  return Forward(x, eps, free_bits, /*gradients=*/false);
}

std::vector<ParameterTensor> Vae::tensors() {
  std::vector<ParameterTensor> out;
  auto add = [&](std::string name, auto& layer) {
    out.push_back({std::move(name), &layer.parameters(), &layer.gradients()});
  };
  for (size_t i = 0; i < encoder_.size(); ++i) add(absl::StrCat("vae.encoder.conv", i), encoder_[i]);
  add("vae.encoder.mu", mu_);
  add("vae.encoder.logvar", logvar_);
  add("vae.decoder.dense", decoder_in_);
  for (size_t i = 0; i < decoder_.size(); ++i) add(absl::StrCat("vae.decoder.deconv", i), decoder_[i]);
  return out;
}

int64_t Vae::parameter_count() const {
  int64_t n = mu_.parameters().size() + logvar_.parameters().size() +
              decoder_in_.parameters().size();
  for (const Conv2d& conv : encoder_) n += conv.parameters().size();
  for (const ConvTranspose2d& deconv : decoder_) n += deconv.parameters().size();
  return n;
}

}  // namespace metaadapt::world_model
