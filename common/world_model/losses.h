// Losses of the world model (PAPER.md section 1) and their gradients.
//
// MDN (World Models' M head). For each sample n and latent dimension d,
// z_{t+1} is modelled by a K-component Gaussian mixture:
//   p(z) = sum_k pi_k N(z; mu_k, sigma_k^2),  pi = softmax(logits),
//   sigma_k = exp(log_sigma_k).
//   head: N x (3 Z K) = [logits | mu | log_sigma], each block Z K wide with
//         component k of dimension d at d K + k; target: N x Z.
//   loss = (1 / (N Z)) sum_{n,d} -log p(target_{n,d})   (World Models'
//         mean over batch, time and dimensions), by log-sum-exp twice:
//   log pi_k = logit_k - lse(logits),
//   log p = lse_k(log pi_k - log_sigma_k - log(2 pi) / 2 - u_k^2 / 2),
//   u_k = (z - mu_k) / sigma_k.
//   With the posterior gamma_k = pi_k N_k / p (softmax of the terms above):
//   dloss/dlogit_k     = (pi_k - gamma_k) / (N Z)
//   dloss/dmu_k        = -gamma_k u_k / sigma_k / (N Z)
//   dloss/dlog_sigma_k = gamma_k (1 - u_k^2) / (N Z)
//
// VAE. Reconstruction: loss = (1 / N) sum_n sum_i (x_hat - x)^2 (summed over
// pixels, mean over the batch, as World Models).
// KL with free bits, per sample:
//   KL_n = -1/2 sum_j (1 + logvar_j - mu_j^2 - exp(logvar_j))
//        = KL(N(mu, sigma^2) || N(0, 1)),  sigma^2 = exp(logvar),
//   loss = (1 / N) sum_n max(KL_n, free_bits)   (PAPER.md: 0.5 * 32);
//   a sample whose KL_n <= free_bits contributes no gradient, otherwise
//   dloss/dmu = mu / N, dloss/dlogvar = (exp(logvar) - 1) / (2 N).
// Reparameterisation: z = mu + exp(logvar / 2) .* eps, eps given.
//
// Gradient outputs are caller-owned matrices, resized when their shape
// differs (so a reused one allocates once); pass nullptr to skip.
#ifndef METAADAPT_COMMON_WORLD_MODEL_LOSSES_H_
#define METAADAPT_COMMON_WORLD_MODEL_LOSSES_H_

#include "common/thread_pool.h"
#include "common/world_model/tensor.h"

namespace metaadapt::world_model {

// Mixtures of at most this many components (a stack array per entry).
inline constexpr int kMaxMixtureComponents = 64;

// head: N x 3 Z K, target: N x Z, 1 <= components <= kMaxMixtureComponents.
// d_head: N x 3 Z K. Deterministic with any pool.
float MdnNegativeLogLikelihood(const ConstMatrixRef& head, const ConstMatrixRef& target,
                               int components, MatrixRM* d_head, ThreadPool* pool = nullptr);

// x_hat, x: N x D; d_x_hat = 2 (x_hat - x) / N.
double ReconstructionLoss(const ConstMatrixRef& x_hat, const ConstMatrixRef& x, MatrixRM* d_x_hat);

// mu, logvar: N x Z. Sets d_mu, d_logvar (N x Z).
double KlFreeBitsLoss(const ConstMatrixRef& mu, const ConstMatrixRef& logvar, float free_bits,
                     MatrixRM* d_mu, MatrixRM* d_logvar);

// z = mu + exp(logvar / 2) .* eps; all N x Z.
void Reparameterize(const ConstMatrixRef& mu, const ConstMatrixRef& logvar,
                    const ConstMatrixRef& eps, MatrixRM* z);

// Adds the gradient through the reparameterisation to d_mu and d_logvar
// (which already hold, say, KlFreeBitsLoss's): d_mu += dz,
// d_logvar += dz .* eps .* exp(logvar / 2) / 2. d_mu, d_logvar: N x Z.
void ReparameterizeBackward(const ConstMatrixRef& logvar, const ConstMatrixRef& eps,
                            const ConstMatrixRef& dz, MatrixRef d_mu, MatrixRef d_logvar);

}  // namespace metaadapt::world_model

#endif  // METAADAPT_COMMON_WORLD_MODEL_LOSSES_H_
