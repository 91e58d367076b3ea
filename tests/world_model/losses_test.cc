// The MDN loss against a direct (unstabilised) double computation and by
// finite differences; the VAE losses (reconstruction, KL with free bits,
// reparameterisation) likewise. The finite differences here are of double
// references evaluated at the perturbed float inputs.
#include <cmath>
#include <random>
#include <vector>

#include <gtest/gtest.h>

#include "common/thread_pool.h"
#include "common/world_model/gradient_check.h"
#include "common/world_model/losses.h"

namespace metaadapt::world_model {
namespace {

MatrixRM Random(int64_t rows, int64_t cols, std::mt19937& rng, float lo = -1.0f, float hi = 1.0f) {
  return RandomMatrix(rows, cols, rng, lo, hi);
}

// head = [logits | mu | log_sigma] for N x Z targets and K components.
MatrixRM RandomHead(int64_t n, int64_t z, int k, std::mt19937& rng) {
  MatrixRM head(n, 3 * z * k);
  head.leftCols(z * k) = Random(n, z * k, rng, -2.0f, 2.0f);
  head.middleCols(z * k, z * k) = Random(n, z * k, rng, -1.5f, 1.5f);
  head.rightCols(z * k) = Random(n, z * k, rng, -1.0f, 0.5f);
  return head;
}

// -log sum_k softmax(logits)_k N(z; mu_k, sigma_k^2), straight from the
// definition, averaged over N Z.
double DirectMdnLoss(const MatrixRM& head, const MatrixRM& target, int k) {
  const int64_t n = target.rows(), zs = target.cols(), zk = zs * k;
  double total = 0.0;
  for (int64_t r = 0; r < n; ++r) {
    for (int64_t d = 0; d < zs; ++d) {
      double norm = 0.0;
      for (int j = 0; j < k; ++j) norm += std::exp(double{head(r, d * k + j)});
      double p = 0.0;
      for (int j = 0; j < k; ++j) {
        const double pi = std::exp(double{head(r, d * k + j)}) / norm;
        const double mu = head(r, zk + d * k + j);
        const double sigma = std::exp(double{head(r, 2 * zk + d * k + j)});
        const double u = (target(r, d) - mu) / sigma;
        p += pi * std::exp(-0.5 * u * u) / (sigma * std::sqrt(2.0 * M_PI));
      }
      total -= std::log(p);
    }
  }
  return total / static_cast<double>(n * zs);
}

// The same by log-sum-exp in double: valid where the direct form underflows.
double LogSumExpMdnLoss(const MatrixRM& head, const MatrixRM& target, int k) {
  const int64_t n = target.rows(), zs = target.cols(), zk = zs * k;
  auto lse = [](const std::vector<double>& v) {
    double m = v[0];
    for (double x : v) m = std::max(m, x);
    double s = 0.0;
    for (double x : v) s += std::exp(x - m);
    return m + std::log(s);
  };
  double total = 0.0;
  for (int64_t r = 0; r < n; ++r) {
    for (int64_t d = 0; d < zs; ++d) {
      std::vector<double> logits(k), terms(k);
      for (int j = 0; j < k; ++j) logits[j] = head(r, d * k + j);
      const double norm = lse(logits);
      for (int j = 0; j < k; ++j) {
        const double mu = head(r, zk + d * k + j);
        const double log_sigma = head(r, 2 * zk + d * k + j);
        const double u = (target(r, d) - mu) / std::exp(log_sigma);
        terms[j] = logits[j] - norm - log_sigma - 0.5 * std::log(2.0 * M_PI) - 0.5 * u * u;
      }
      total -= lse(terms);
    }
  }
  return total / static_cast<double>(n * zs);
}

TEST(MdnLossTest, MatchesDirectComputation) {
  std::mt19937 rng(30);
  for (int k : {1, 3, 5}) {
    const MatrixRM head = RandomHead(4, 3, k, rng);
    const MatrixRM target = Random(4, 3, rng, -2.0f, 2.0f);
    const float loss = MdnNegativeLogLikelihood(head, target, k, nullptr);
    const double direct = DirectMdnLoss(head, target, k);
    EXPECT_NEAR(loss, direct, 1e-5 * std::abs(direct) + 1e-6) << "K = " << k;
  }
}

TEST(MdnLossTest, GradientMatchesFiniteDifferences) {
  std::mt19937 rng(31);
  constexpr int kComponents = 5;
  MatrixRM head = RandomHead(3, 2, kComponents, rng);
  const MatrixRM target = Random(3, 2, rng, -2.0f, 2.0f);
  MatrixRM d_head;
  MdnNegativeLogLikelihood(head, target, kComponents, &d_head);
  ASSERT_EQ(d_head.rows(), head.rows());
  ASSERT_EQ(d_head.cols(), head.cols());
  const std::vector<double> numeric = NumericalGradient(
      head.data(), head.size(), 1e-3, [&] { return DirectMdnLoss(head, target, kComponents); });
  // Entries are of order 1 / (N Z) = 0.17; the double FD is good to ~1e-7.
  const GradientError e = CompareGradients(d_head.data(), numeric, 1e-5, 1e-3);
  EXPECT_LE(e.max_error, 1.0) << e.ToString();
}

TEST(MdnLossTest, IsStableWhereTheDirectFormUnderflows) {
  constexpr int kComponents = 3;
  MatrixRM head(1, 3 * kComponents);
  // Logits far apart, tiny sigmas, and a target hundreds of sigmas from
  // every mean: the direct form gives p = 0 (loss inf) even in double.
  head << 60.0f, -40.0f, 0.0f,   //
      0.0f, 1.0f, -1.0f,         //
      -4.0f, -5.0f, -3.0f;
  MatrixRM target(1, 1);
  target << 3.0f;
  EXPECT_TRUE(std::isinf(DirectMdnLoss(head, target, kComponents)));
  MatrixRM d_head;
  const float loss = MdnNegativeLogLikelihood(head, target, kComponents, &d_head);
  const double reference = LogSumExpMdnLoss(head, target, kComponents);
  ASSERT_TRUE(std::isfinite(loss));
  EXPECT_NEAR(loss, reference, 1e-5 * std::abs(reference));
  EXPECT_TRUE(d_head.allFinite());
}

TEST(MdnLossTest, SameWithAndWithoutThreads) {
  std::mt19937 rng(32);
  const MatrixRM head = RandomHead(64, 4, 5, rng);
  const MatrixRM target = Random(64, 4, rng);
  MatrixRM g1, g2;
  const float l1 = MdnNegativeLogLikelihood(head, target, 5, &g1);
  ThreadPool pool(2);
  const float l2 = MdnNegativeLogLikelihood(head, target, 5, &g2, &pool);
  EXPECT_EQ(l1, l2);
  EXPECT_EQ(g1, g2);
}

double DirectKl(const MatrixRM& mu, const MatrixRM& logvar, double free_bits) {
  double total = 0.0;
  for (int64_t r = 0; r < mu.rows(); ++r) {
    double kl = 0.0;
    for (int64_t j = 0; j < mu.cols(); ++j) {
      const double m = mu(r, j), lv = logvar(r, j);
      kl += -0.5 * (1.0 + lv - m * m - std::exp(lv));
    }
    total += std::max(kl, free_bits);
  }
  return total / static_cast<double>(mu.rows());
}

TEST(KlFreeBitsTest, GradientIsZeroBelowTheFloor) {
  std::mt19937 rng(33);
  // Posteriors near the prior: KL_n of order 0.01 per sample, floor 0.5 * 4.
  const MatrixRM mu = Random(3, 4, rng, -0.1f, 0.1f);
  const MatrixRM logvar = Random(3, 4, rng, -0.1f, 0.1f);
  MatrixRM d_mu, d_logvar;
  const float loss = KlFreeBitsLoss(mu, logvar, 2.0f, &d_mu, &d_logvar);
  EXPECT_FLOAT_EQ(loss, 2.0f);
  EXPECT_TRUE((d_mu.array() == 0.0f).all());
  EXPECT_TRUE((d_logvar.array() == 0.0f).all());
}

TEST(KlFreeBitsTest, GradientMatchesFiniteDifferencesAboveTheFloor) {
  std::mt19937 rng(34);
  constexpr float kFreeBits = 1.0f;
  MatrixRM mu = Random(4, 3, rng, -2.0f, 2.0f);
  MatrixRM logvar = Random(4, 3, rng, -1.5f, 1.0f);
  // Row 1 near the prior: below the floor, in the same batch.
  mu.row(1).setConstant(0.05f);
  logvar.row(1).setConstant(-0.05f);
  MatrixRM d_mu, d_logvar;
  const float loss = KlFreeBitsLoss(mu, logvar, kFreeBits, &d_mu, &d_logvar);
  EXPECT_NEAR(loss, DirectKl(mu, logvar, kFreeBits), 1e-5);
  EXPECT_TRUE((d_mu.row(1).array() == 0.0f).all());
  auto f = [&] { return DirectKl(mu, logvar, kFreeBits); };
  const GradientError em =
      CompareGradients(d_mu.data(), NumericalGradient(mu.data(), mu.size(), 1e-3, f), 1e-5, 1e-3);
  EXPECT_LE(em.max_error, 1.0) << "mu: " << em.ToString();
  const GradientError el = CompareGradients(
      d_logvar.data(), NumericalGradient(logvar.data(), logvar.size(), 1e-3, f), 1e-5, 1e-3);
  EXPECT_LE(el.max_error, 1.0) << "logvar: " << el.ToString();
}

TEST(ReconstructionLossTest, IsSummedSquaredErrorAveragedOverTheBatch) {
  std::mt19937 rng(35);
  MatrixRM x_hat = Random(3, 10, rng, 0.0f, 1.0f);
  const MatrixRM x = Random(3, 10, rng, 0.0f, 1.0f);
  MatrixRM d;
  const float loss = ReconstructionLoss(x_hat, x, &d);
  auto f = [&] { return (x_hat.cast<double>() - x.cast<double>()).squaredNorm() / 3.0; };
  EXPECT_NEAR(loss, f(), 1e-6);
  const GradientError e =
      CompareGradients(d.data(), NumericalGradient(x_hat.data(), x_hat.size(), 1e-3, f), 1e-5, 1e-3);
  EXPECT_LE(e.max_error, 1.0) << e.ToString();
}

TEST(ReparameterizeTest, ForwardAndBackwardWithGivenNoise) {
  std::mt19937 rng(36);
  MatrixRM mu = Random(2, 3, rng), logvar = Random(2, 3, rng);
  const MatrixRM eps = Random(2, 3, rng, -2.0f, 2.0f), r = Random(2, 3, rng);
  MatrixRM z;
  Reparameterize(mu, logvar, eps, &z);
  EXPECT_NEAR(z(1, 2), mu(1, 2) + std::exp(0.5f * logvar(1, 2)) * eps(1, 2), 1e-6);
  // loss = r . z; start the gradients from a nonzero value: Backward adds.
  MatrixRM d_mu = MatrixRM::Constant(2, 3, 0.25f), d_logvar = MatrixRM::Constant(2, 3, -0.5f);
  ReparameterizeBackward(logvar, eps, r, d_mu, d_logvar);
  d_mu.array() -= 0.25f;
  d_logvar.array() += 0.5f;
  auto f = [&] {
    MatrixRM zz;
    Reparameterize(mu, logvar, eps, &zz);
    return (zz.cast<double>().array() * r.cast<double>().array()).sum();
  };
  const GradientError em =
      CompareGradients(d_mu.data(), NumericalGradient(mu.data(), mu.size(), 1e-2, f), 1e-4, 1e-3);
  EXPECT_LE(em.max_error, 1.0) << "mu: " << em.ToString();
  const GradientError el = CompareGradients(
      d_logvar.data(), NumericalGradient(logvar.data(), logvar.size(), 1e-2, f), 1e-3, 1e-2);
  EXPECT_LE(el.max_error, 1.0) << "logvar: " << el.ToString();
}

}  // namespace
}  // namespace metaadapt::world_model
