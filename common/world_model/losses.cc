#include "common/world_model/losses.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <limits>
#include <vector>

#include "common/world_model/parallel.h"

namespace metaadapt::world_model {
namespace {

constexpr float kHalfLog2Pi = 0.91893853320467274f;  // log(2 pi) / 2

// Rows per part below which the MDN loss is not split.
constexpr int64_t kMdnMinRowsPerPart = 8;

inline void Resize(MatrixRM* m, int64_t rows, int64_t cols) {
  if (m != nullptr) m->resize(rows, cols);
}

}  // namespace

float MdnNegativeLogLikelihood(const ConstMatrixRef& head, const ConstMatrixRef& target,
                               int components, MatrixRM* d_head, ThreadPool* pool) {
  const int kc = components;
  const int64_t n = target.rows();
  const int64_t zs = target.cols();
  const int64_t zk = zs * kc;
  METAADAPT_WM_CHECK(kc >= 1 && kc <= kMaxMixtureComponents, "MDN: 1 <= components <= 64");
  METAADAPT_WM_CHECK(head.rows() == n && head.cols() == 3 * zk,
                     "MDN: head must be N x 3 Z K for target N x Z");
  Resize(d_head, n, 3 * zk);
  const float scale = 1.0f / static_cast<float>(n * zs);  // the mean over N Z
  // Per-row losses, summed in row order below. The buffer is the calling
  // thread's; the workers write to it through this pointer.
  thread_local std::vector<float> row_loss_buffer;
  row_loss_buffer.resize(n);
  float* const row_loss = row_loss_buffer.data();
  ForEachPart(pool, NumParts(pool, n, kMdnMinRowsPerPart), n, [&](int, int64_t begin, int64_t end) {
    std::array<float, kMaxMixtureComponents> log_pi, log_term;
    for (int64_t r = begin; r < end; ++r) {
      const float* logits = head.row(r).data();
      const float* mu = logits + zk;
      const float* log_sigma = mu + zk;
      float* d_logits = d_head != nullptr ? d_head->row(r).data() : nullptr;
      float nll = 0.0f;
      for (int64_t d = 0; d < zs; ++d) {
        const float z = target(r, d);
        const int64_t o = d * kc;
        // log pi_k = logit_k - lse(logits)
        float max_logit = logits[o];
        for (int k = 1; k < kc; ++k) max_logit = std::max(max_logit, logits[o + k]);
        float sum = 0.0f;
        for (int k = 0; k < kc; ++k) sum += std::exp(logits[o + k] - max_logit);
        const float lse_logits = max_logit + std::log(sum);
        // log_term_k = log pi_k + log N(z; mu_k, sigma_k^2)
        float max_term = -std::numeric_limits<float>::infinity();
        for (int k = 0; k < kc; ++k) {
          log_pi[k] = logits[o + k] - lse_logits;
          const float u = (z - mu[o + k]) * std::exp(-log_sigma[o + k]);
          log_term[k] = log_pi[k] - log_sigma[o + k] - kHalfLog2Pi - 0.5f * u * u;
          max_term = std::max(max_term, log_term[k]);
        }
        sum = 0.0f;
        for (int k = 0; k < kc; ++k) sum += std::exp(log_term[k] - max_term);
        const float log_p = max_term + std::log(sum);
        nll -= log_p;
        if (d_logits == nullptr) continue;
        for (int k = 0; k < kc; ++k) {
          const float gamma = std::exp(log_term[k] - log_p);  // posterior of component k
          const float inv_sigma = std::exp(-log_sigma[o + k]);
          const float u = (z - mu[o + k]) * inv_sigma;
          d_logits[o + k] = scale * (std::exp(log_pi[k]) - gamma);
          d_logits[zk + o + k] = -scale * gamma * u * inv_sigma;
          d_logits[2 * zk + o + k] = scale * gamma * (1.0f - u * u);
        }
      }
      row_loss[r] = nll;
    }
  });
  float total = 0.0f;
  for (int64_t r = 0; r < n; ++r) total += row_loss[r];  // in row order: thread-count free
  return total * scale;
}

double ReconstructionLoss(const ConstMatrixRef& x_hat, const ConstMatrixRef& x, MatrixRM* d_x_hat) {
  METAADAPT_WM_CHECK(x_hat.rows() == x.rows() && x_hat.cols() == x.cols(),
                     "reconstruction: x_hat and x must have one shape");
  const int64_t n = x.rows();
  const float inv_n = 1.0f / static_cast<float>(n);
  Resize(d_x_hat, n, x.cols());
  double total = 0.0;  // summed in double: the loss is a sum of ~10^4 terms per frame
  for (int64_t r = 0; r < n; ++r) {
    const auto e = (x_hat.row(r) - x.row(r)).array();
    total += e.square().template cast<double>().sum();
    if (d_x_hat != nullptr) d_x_hat->row(r) = (2.0f * inv_n) * e.matrix();
  }
  return total / static_cast<double>(n);
}

double KlFreeBitsLoss(const ConstMatrixRef& mu, const ConstMatrixRef& logvar, float free_bits,
                     MatrixRM* d_mu, MatrixRM* d_logvar) {
  METAADAPT_WM_CHECK(mu.rows() == logvar.rows() && mu.cols() == logvar.cols(),
                     "KL: mu and logvar must have one shape");
  const int64_t n = mu.rows();
  const float inv_n = 1.0f / static_cast<float>(n);
  Resize(d_mu, n, mu.cols());
  Resize(d_logvar, n, mu.cols());
  double total = 0.0;
  for (int64_t r = 0; r < n; ++r) {
    const auto m = mu.row(r).array();
    const auto lv = logvar.row(r).array();
    const float kl = -0.5f * (1.0f + lv - m.square() - lv.exp()).sum();
    // Free bits: max(KL_n, free_bits). At or below the floor the loss is
    // the constant floor, so the sample has no gradient.
    const bool above = kl > free_bits;
    total += above ? kl : free_bits;
    if (d_mu != nullptr) {
      if (above) {
        d_mu->row(r) = inv_n * m.matrix();
      } else {
        d_mu->row(r).setZero();
      }
    }
    if (d_logvar != nullptr) {
      if (above) {
        d_logvar->row(r) = (0.5f * inv_n) * (lv.exp() - 1.0f).matrix();
      } else {
        d_logvar->row(r).setZero();
      }
    }
  }
  return total / static_cast<double>(n);
}

void Reparameterize(const ConstMatrixRef& mu, const ConstMatrixRef& logvar,
                    const ConstMatrixRef& eps, MatrixRM* z) {
  METAADAPT_WM_CHECK(mu.rows() == logvar.rows() && mu.cols() == logvar.cols() &&
                         eps.rows() == mu.rows() && eps.cols() == mu.cols(),
                     "reparameterisation: mu, logvar and eps must have one shape");
  z->resize(mu.rows(), mu.cols());
  z->array() = mu.array() + (0.5f * logvar.array()).exp() * eps.array();
}

void ReparameterizeBackward(const ConstMatrixRef& logvar, const ConstMatrixRef& eps,
                            const ConstMatrixRef& dz, MatrixRef d_mu, MatrixRef d_logvar) {
  METAADAPT_WM_CHECK(eps.rows() == logvar.rows() && eps.cols() == logvar.cols() &&
                         dz.rows() == logvar.rows() && dz.cols() == logvar.cols() &&
                         d_mu.rows() == logvar.rows() && d_mu.cols() == logvar.cols() &&
                         d_logvar.rows() == logvar.rows() && d_logvar.cols() == logvar.cols(),
                     "reparameterisation: every matrix must be N x Z");
  d_mu += dz;
  d_logvar.array() += 0.5f * dz.array() * eps.array() * (0.5f * logvar.array()).exp();
}

}  // namespace metaadapt::world_model
