// A plain reference implementation of PAPER.md sections 2 and 3, for the
// tests and the benchmark: G (N x D) materialised, the softmax Jacobian
// diag(P) - P P^T formed as an N x N matrix, straightforward loops, double
// precision. Slow and memory hungry on purpose; never on a serving path.
// The layout of every D-vector is the policy's (policy.h).
#ifndef METAADAPT_COMMON_LEARNING_REFERENCE_H_
#define METAADAPT_COMMON_LEARNING_REFERENCE_H_

#include <cstdint>
#include <vector>

#include "common/learning/eigen.h"
#include "common/learning/policy.h"
#include "common/thread_pool.h"

namespace metaadapt::learning::reference {

// pi: N x A, row n is f(s_n) = softmax(W s_n + b). S: N x d.
MatrixRMd Probabilities(const VectorD& theta, int A, int d, const ConstMatrixRef& S);
// (1/N) sum_n -log f(s_n)[a_n].
double MeanLoss(const VectorD& theta, int A, int d, const ConstMatrixRef& S,
                const ConstVectorIRef& a);
// G: N x D, row n is g_n = [vec_rowmajor((pi_n - y_n) s_n^T) ; pi_n - y_n].
MatrixRMd PerSampleGradients(const VectorD& theta, int A, int d, const ConstMatrixRef& S,
                             const ConstVectorIRef& a);

// P = softmax_n(l_n), l_n = p[index[n]] + offset[n] (index null: n; offset
// null: 0), over n rows.
VectorD RowWeights(const VectorD& p, int64_t n, const int32_t* index, const double* offset);
// dP/dp: n x p.size(), = (diag(P) - P P^T) E with E[n, u] = [index[n] == u].
MatrixRMd WeightJacobian(const VectorD& P, int64_t num_logits, const int32_t* index);

// Eq. 5: 1/2 ||G^T P - g_test||^2.
double J(const MatrixRMd& G, const VectorD& P, const VectorD& g_test);
// Eq. 6: G (G^T P - g_test).
VectorD GradJWrtP(const MatrixRMd& G, const VectorD& P, const VectorD& g_test);
// KL(P || uniform) = sum_n P_n log(n P_n) and its gradient log(n P_n) + 1.
double KlToUniform(const VectorD& P);
VectorD GradKlWrtP(const VectorD& P);
// grad_p (J + kl_weight KL) = WeightJacobian^T (grad_P J + kl_weight grad_P KL)
// (Eqs. 7, 8 with the Jacobian formed explicitly).
VectorD GradObjectiveWrtLogits(const MatrixRMd& G, const VectorD& p, const int32_t* index,
                               const double* offset, const VectorD& g_test, double kl_weight);

// One outer iteration of WEIGHTED over all rows, as Algorithm 1 reads:
// g_test at theta, K times p <- p - gamma grad_p (J + kl_weight KL), then
// theta <- theta - beta (G^T P + lambda g_test). With normalize, every row
// of G is divided by its norm first (rows of norm 0 stay 0).
void WeightedIteration(const ConstMatrixRef& S_train, const ConstVectorIRef& a_train,
                       const ConstMatrixRef& S_test, const ConstVectorIRef& a_test,
                       const int32_t* index, const double* offset, int A, int d, double gamma,
                       int K, double beta, double lambda, double kl_weight, VectorD* theta,
                       VectorD* p, bool normalize = false);

// The materialised float baseline of the benchmark (PAPER.md section 3:
// "materialising G costs about 5.5 ms a step"): G formed at phi, then each
// p-step is two matrix-vector products with G (Eigen) and the Jacobian
// applied in O(N). The products are split over row blocks of G on `pool`
// (null: one thread), so that it is compared at equal thread counts.
class MaterializedWeights {
 public:
  // Forms G: N x D at the policy. S: N x d; a: N.
  void Form(const SoftmaxPolicy& policy, const ConstMatrixRef& S, const ConstVectorIRef& a);
  // p <- p - gamma (diag(P) - P P^T) G (G^T P - g_test), P = softmax(p). Returns J.
  double Step(const ConstVectorRef& g_test, float gamma, VectorF* p, ThreadPool* pool = nullptr);
  // sum_n P_n g_n = G^T P at P = softmax(p).
  VectorF WeightedGradient(const VectorF& p, ThreadPool* pool = nullptr);
  const MatrixRM& G() const { return G_; }

 private:
  void GtP(ThreadPool* pool);  // u_ = G^T P_

  MatrixRM G_;  // N x D, row n is g_n
  VectorF P_, u_, v_;
  std::vector<VectorF> partials_;
};

}  // namespace metaadapt::learning::reference

#endif  // METAADAPT_COMMON_LEARNING_REFERENCE_H_
