// V of the world model (PAPER.md section 1): the World Models convolutional
// VAE, assembled from the layer library.
//
//   encoder: x (N x C H W in [0, 1]) -> conv ReLU ... -> f (N x F) ->
//            mu = Dense(f), logvar = Dense(f)          (N x Z each)
//   sample:  z = mu + exp(logvar / 2) .* eps             (eps ~ N(0, 1))
//   decoder: z -> Dense (N x decoder_dense, no activation) -> deconv ReLU
//            ... -> deconv sigmoid -> x_hat (N x C H W)
//   loss:    (1/N) sum_n ||x_hat_n - x_n||^2 + (1/N) sum_n max(KL_n, free_bits)
//            (World Models' summed squared error and KL with free bits,
//            losses.h).
//
// Parameters: the layers' flat vectors, in the order of tensors() (stable:
// it is the order WorldModel::ToProto writes them in, world_model.h).
// Buffers are the layers' own,
// resized only when the batch size changes.
//
// Not thread safe: one object serves one caller at a time; the pool (not
// owned) parallelises each layer. Results do not depend on the pool size.
#ifndef METAADAPT_COMMON_WORLD_MODEL_VAE_H_
#define METAADAPT_COMMON_WORLD_MODEL_VAE_H_

#include <cstdint>
#include <random>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "common/thread_pool.h"
#include "common/world_model/architecture.h"
#include "common/world_model/conv.h"
#include "common/world_model/dense.h"
#include "common/world_model/tensor.h"

namespace metaadapt::world_model {

// One named parameter block of a model: its values and (after a backward
// pass) their gradients. Shapes are the layers' (their headers state them).
struct ParameterTensor {
  std::string name;
  VectorF* values = nullptr;         // owned by the layer
  const VectorF* gradients = nullptr;
};

struct VaeLosses {
  double reconstruction = 0.0;  // (1/N) summed squared error
  double kl = 0.0;              // (1/N) sum max(KL_n, free_bits)
  double total() const { return reconstruction + kl; }
};

class Vae {
 public:
  // InvalidArgument (from ComputeVaeShapes) if the sizes do not compose.
  static absl::StatusOr<Vae> Create(const VaeArchitecture& arch, ThreadPool* pool = nullptr);

  Vae(Vae&&) = default;
  Vae& operator=(Vae&&) = default;

  void Initialize(std::mt19937& rng);

  // x: N x input().size(). Sets mu() and logvar() (N x latent).
  void Encode(const ConstMatrixRef& x);
  const MatrixRM& mu() const { return mu_value_; }
  const MatrixRM& logvar() const { return logvar_value_; }

  // z: N x latent. Returns x_hat: N x input().size(), valid until the next
  // Decode or TrainingGradients.
  const MatrixRM& Decode(const ConstMatrixRef& z);

  // The losses at x with noise eps (N x latent), and gradients() of their
  // sum with respect to every parameter. free_bits: PAPER.md's 0.5 * 32.
  VaeLosses TrainingGradients(const ConstMatrixRef& x, const ConstMatrixRef& eps, float free_bits);

  // Losses only (no gradients), for held-out evaluation; eps as above.
  VaeLosses Evaluate(const ConstMatrixRef& x, const ConstMatrixRef& eps, float free_bits);

  const VaeArchitecture& architecture() const { return arch_; }
  const VaeShapes& shapes() const { return shapes_; }
  int latent() const { return arch_.latent; }
  int64_t input_size() const { return arch_.input.size(); }

  // Every parameter block, encoder first; pointers stay valid while the
  // Vae lives (and follow it when moved: they point into the layers'
  // heap-allocated vectors).
  std::vector<ParameterTensor> tensors();
  int64_t parameter_count() const;

 private:
  Vae(const VaeArchitecture& arch, const VaeShapes& shapes, std::vector<Conv2d> encoder,
      Dense mu, Dense logvar, Dense decoder_in, std::vector<ConvTranspose2d> decoder);

  // Forward through the encoder and the decoder; the decoder's input is
  // z_ (sampled) for training, or the given z.
  VaeLosses Forward(const ConstMatrixRef& x, const ConstMatrixRef& eps, float free_bits,
                    bool gradients);

  VaeArchitecture arch_;
  VaeShapes shapes_;
  std::vector<Conv2d> encoder_;
  Dense mu_, logvar_;
  MatrixRM mu_value_, logvar_value_;  // N x Z, copies of the heads' outputs
  Dense decoder_in_;
  std::vector<ConvTranspose2d> decoder_;
  MatrixRM z_;         // N x Z
  MatrixRM d_mu_, d_logvar_, d_x_hat_, d_z_;
  MatrixRM d_features_;
};

}  // namespace metaadapt::world_model

#endif  // METAADAPT_COMMON_WORLD_MODEL_VAE_H_
