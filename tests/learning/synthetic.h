// Synthetic data for the learning tests: random states, labelling rules,
// random policies and residuals. Deterministic given the seed.
#ifndef METAADAPT_TESTS_LEARNING_SYNTHETIC_H_
#define METAADAPT_TESTS_LEARNING_SYNTHETIC_H_

#include <cstdint>
#include <random>

#include <gtest/gtest.h>

#include "common/learning/eigen.h"
#include "common/learning/kernels.h"
#include "common/learning/policy.h"
#include "common/thread_pool.h"

namespace metaadapt::learning::testing {

// Runs body(pool) for every instruction set this CPU has, on 1 thread (pool
// null) and on 2 (a pool of one worker and the caller), each under a
// SCOPED_TRACE naming the case; the best instruction set is restored after.
template <typename Body>
void ForEachIsaAndThreadCount(Body body) {
  ThreadPool pool(1);
  for (internal::Isa isa : internal::SupportedIsas()) {
    ASSERT_TRUE(internal::SetIsa(isa));
    for (ThreadPool* threads : {static_cast<ThreadPool*>(nullptr), &pool}) {
      SCOPED_TRACE(::testing::Message()
                   << internal::IsaName(isa) << (threads ? " 2 threads" : " 1 thread"));
      body(threads);
    }
  }
  internal::SetIsa(internal::SupportedIsas().back());
}

// S: n x d with entries N(0, 1).
inline MatrixRM RandomStates(int64_t n, int d, std::mt19937_64& rng) {
  std::normal_distribution<float> normal(0.0f, 1.0f);
  MatrixRM S(n, d);
  for (int64_t i = 0; i < n; ++i) {
    for (int j = 0; j < d; ++j) S(i, j) = normal(rng);
  }
  return S;
}

inline VectorI RandomActions(int64_t n, int A, std::mt19937_64& rng) {
  std::uniform_int_distribution<int32_t> pick(0, A - 1);
  VectorI a(n);
  for (int64_t i = 0; i < n; ++i) a[i] = pick(rng);
  return a;
}

// A labelling rule: a_n = argmax_k (rule s_n)_k, rule: A x d.
inline VectorI Label(const MatrixRM& rule, const MatrixRM& S) {
  const MatrixRM scores = S * rule.transpose();
  VectorI a(S.rows());
  for (int64_t i = 0; i < S.rows(); ++i) {
    Eigen::Index best;
    scores.row(i).maxCoeff(&best);
    a[i] = static_cast<int32_t>(best);
  }
  return a;
}

inline VectorD ToDouble(const VectorF& x) { return x.cast<double>(); }

}  // namespace metaadapt::learning::testing

#endif  // METAADAPT_TESTS_LEARNING_SYNTHETIC_H_
