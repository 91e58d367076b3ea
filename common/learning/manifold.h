// How far a test task's states lie from the training states:
// the paper's reweighting can only draw on training gradients, so a test
// task whose states sit far from every training state (a world model that
// never saw its frames) is one no choice of P can serve. The service
// reports this figure with every adaptation so that a user can tell.
//
// Distances are Euclidean in D_train's z-units (each dimension divided by
// its standard deviation over D_train, standardize.h), to the nearest
// training row. The reference figure is the same for training rows to the
// nearest training row of *another episode* (consecutive frames of one
// episode are near-duplicates; without episode ids, any other row), so the
// ratio of the two medians says how much farther the test states are than
// a held-out episode of the training tasks would be.
//
// Pure function; thread safe; O(Q R d) with Q, R the rows compared (both
// capped, rows taken evenly spaced, so the cost is bounded and
// deterministic).
#ifndef METAADAPT_COMMON_LEARNING_MANIFOLD_H_
#define METAADAPT_COMMON_LEARNING_MANIFOLD_H_

#include <cstdint>

#include "common/learning/eigen.h"

namespace metaadapt::learning {

struct ManifoldDistance {
  double test_median = 0.0;   // median over test rows of the distance to the nearest training row
  double train_median = 0.0;  // the same for training rows, to other episodes' rows
  // test_median / train_median (0 if train_median is 0).
  double ratio() const { return train_median > 0.0 ? test_median / train_median : 0.0; }
};

struct ManifoldOptions {
  int64_t max_query_rows = 500;       // test rows (and training rows for the reference) examined
  int64_t max_reference_rows = 8000;  // training rows searched
};

// S_train: N x d (N >= 2 for the reference figure); S_test: M x d;
// train_episodes: N episode ids of the training rows, or null. Either
// empty or of different widths: all zeros.
ManifoldDistance DistanceToTraining(const ConstMatrixRef& S_train, const ConstMatrixRef& S_test,
                                    const int32_t* train_episodes = nullptr,
                                    const ManifoldOptions& options = {});

}  // namespace metaadapt::learning

#endif  // METAADAPT_COMMON_LEARNING_MANIFOLD_H_
