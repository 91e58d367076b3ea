#include "common/learning/reference.h"

#include <algorithm>
#include <cmath>

#include "common/learning/kernels.h"

namespace metaadapt::learning::reference {

MatrixRMd Probabilities(const VectorD& theta, int A, int d, const ConstMatrixRef& S) {
  const int64_t N = S.rows();
  MatrixRMd pi(N, A);
  for (int64_t n = 0; n < N; ++n) {
    double z_max = -INFINITY;
    for (int a = 0; a < A; ++a) {
      double z = theta[int64_t{A} * d + a];
      for (int j = 0; j < d; ++j) z += theta[int64_t{a} * d + j] * double{S(n, j)};
      pi(n, a) = z;
      z_max = std::max(z_max, z);
    }
    double sum = 0.0;
    for (int a = 0; a < A; ++a) sum += (pi(n, a) = std::exp(pi(n, a) - z_max));
    for (int a = 0; a < A; ++a) pi(n, a) /= sum;
  }
  return pi;
}

double MeanLoss(const VectorD& theta, int A, int d, const ConstMatrixRef& S,
                const ConstVectorIRef& a) {
  const MatrixRMd pi = Probabilities(theta, A, d, S);
  double sum = 0.0;
  for (int64_t n = 0; n < S.rows(); ++n) sum -= std::log(pi(n, a[n]));
  return sum / static_cast<double>(S.rows());
}

MatrixRMd PerSampleGradients(const VectorD& theta, int A, int d, const ConstMatrixRef& S,
                             const ConstVectorIRef& a) {
  const int64_t N = S.rows();
  const MatrixRMd pi = Probabilities(theta, A, d, S);
  MatrixRMd G(N, int64_t{A} * (d + 1));
  for (int64_t n = 0; n < N; ++n) {
    for (int k = 0; k < A; ++k) {
      const double r = pi(n, k) - (a[n] == k ? 1.0 : 0.0);
      for (int j = 0; j < d; ++j) G(n, int64_t{k} * d + j) = r * double{S(n, j)};
      G(n, int64_t{A} * d + k) = r;
    }
  }
  return G;
}

VectorD RowWeights(const VectorD& p, int64_t n, const int32_t* index, const double* offset) {
  VectorD l(n);
  for (int64_t i = 0; i < n; ++i) {
    l[i] = p[index != nullptr ? index[i] : i] + (offset != nullptr ? offset[i] : 0.0);
  }
  const VectorD e = (l.array() - l.maxCoeff()).exp();
  return e / e.sum();
}

MatrixRMd WeightJacobian(const VectorD& P, int64_t num_logits, const int32_t* index) {
  const int64_t n = P.size();
  const MatrixRMd softmax_jacobian = MatrixRMd(P.asDiagonal()) - P * P.transpose();
  MatrixRMd E = MatrixRMd::Zero(n, num_logits);
  for (int64_t i = 0; i < n; ++i) E(i, index != nullptr ? index[i] : i) = 1.0;
  return softmax_jacobian * E;
}

double J(const MatrixRMd& G, const VectorD& P, const VectorD& g_test) {
  return 0.5 * (G.transpose() * P - g_test).squaredNorm();
}

VectorD GradJWrtP(const MatrixRMd& G, const VectorD& P, const VectorD& g_test) {
  const VectorD u = G.transpose() * P - g_test;
  return G * u;
}

double KlToUniform(const VectorD& P) {
  const double n = static_cast<double>(P.size());
  double kl = 0.0;
  for (int64_t i = 0; i < P.size(); ++i) {
    if (P[i] > 0.0) kl += P[i] * std::log(n * P[i]);
  }
  return kl;
}

VectorD GradKlWrtP(const VectorD& P) {
  const double n = static_cast<double>(P.size());
  return (n * P.array()).log() + 1.0;
}

VectorD GradObjectiveWrtLogits(const MatrixRMd& G, const VectorD& p, const int32_t* index,
                               const double* offset, const VectorD& g_test, double kl_weight) {
  const VectorD P = RowWeights(p, G.rows(), index, offset);
  VectorD grad_P = GradJWrtP(G, P, g_test);
  if (kl_weight != 0.0) grad_P += kl_weight * GradKlWrtP(P);
  return WeightJacobian(P, p.size(), index).transpose() * grad_P;
}

void WeightedIteration(const ConstMatrixRef& S_train, const ConstVectorIRef& a_train,
                       const ConstMatrixRef& S_test, const ConstVectorIRef& a_test,
                       const int32_t* index, const double* offset, int A, int d, double gamma,
                       int K, double beta, double lambda, double kl_weight, VectorD* theta,
                       VectorD* p, bool normalize) {
  const MatrixRMd G_test = PerSampleGradients(*theta, A, d, S_test, a_test);
  const VectorD g_test = G_test.colwise().mean().transpose();
  MatrixRMd G = PerSampleGradients(*theta, A, d, S_train, a_train);
  for (int64_t n = 0; normalize && n < G.rows(); ++n) {
    const double norm = G.row(n).norm();
    if (norm > 0) G.row(n) /= norm;
  }
  for (int k = 0; k < K; ++k) {
    *p -= gamma * GradObjectiveWrtLogits(G, *p, index, offset, g_test, kl_weight);
  }
  const VectorD P = RowWeights(*p, G.rows(), index, offset);
  *theta -= beta * (G.transpose() * P + lambda * g_test);
}

void MaterializedWeights::Form(const SoftmaxPolicy& policy, const ConstMatrixRef& S,
                               const ConstVectorIRef& a) {
  const int64_t N = S.rows();
  const int A = policy.num_actions();
  const int d = policy.state_dim();
  MatrixRM pi;
  policy.Probabilities(S, &pi);
  G_.resize(N, int64_t{A} * (d + 1));
  for (int64_t n = 0; n < N; ++n) {
    for (int k = 0; k < A; ++k) {
      const float r = pi(n, k) - (a[n] == k ? 1.0f : 0.0f);
      G_.row(n).segment(int64_t{k} * d, d) = r * S.row(n);
      G_(n, int64_t{A} * d + k) = r;
    }
  }
}

void MaterializedWeights::GtP(ThreadPool* pool) {
  const int64_t blocks = internal::NumBlocks(G_.rows());
  partials_.resize(blocks);
  internal::ForEachBlock(pool, G_.rows(), [&](int64_t block, int64_t begin, int64_t end) {
    partials_[block].noalias() =
        G_.middleRows(begin, end - begin).transpose() * P_.segment(begin, end - begin);
  });
  u_.setZero(G_.cols());
  for (const VectorF& partial : partials_) u_ += partial;
}

double MaterializedWeights::Step(const ConstVectorRef& g_test, float gamma, VectorF* p,
                                 ThreadPool* pool) {
  P_ = (p->array() - p->maxCoeff()).exp();
  P_ /= P_.sum();
  GtP(pool);  // G^T P
  u_ -= g_test;
  v_.resize(G_.rows());
  internal::ForEachBlock(pool, G_.rows(), [&](int64_t, int64_t begin, int64_t end) {
    v_.segment(begin, end - begin).noalias() = G_.middleRows(begin, end - begin) * u_;
  });  // v = G (G^T P - g_test)
  const float c = P_.dot(v_);
  *p -= gamma * (P_.array() * (v_.array() - c)).matrix();  // (diag(P) - P P^T) v
  return 0.5 * double{u_.squaredNorm()};
}

VectorF MaterializedWeights::WeightedGradient(const VectorF& p, ThreadPool* pool) {
  P_ = (p.array() - p.maxCoeff()).exp();
  P_ /= P_.sum();
  GtP(pool);
  return u_;
}

}  // namespace metaadapt::learning::reference
