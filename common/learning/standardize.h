// States standardised with D_train's statistics: the controller
// C sees s_z = (s - mean) ./ scale instead of s. The world model's states
// [mu, h] mix dimensions whose spreads differ by two to three orders of
// magnitude (condition number ~1e9 on the quickstart's data), which stalls
// gradient descent on the linear policy; z-scoring is the textbook remedy
// and leaves the model class unchanged (a softmax policy on s_z is one on
// s). The statistics are published with the policy and applied by whoever
// evaluates it: the server's jobs to their datasets, the client Agent to
// each state, with these functions. (Folding them into W and b instead
// would cost float precision wherever a dimension's mean dwarfs its
// spread.)
//
// Pure functions; no state, thread safe.
#ifndef METAADAPT_COMMON_LEARNING_STANDARDIZE_H_
#define METAADAPT_COMMON_LEARNING_STANDARDIZE_H_

#include "absl/status/statusor.h"
#include "common/learning/eigen.h"

namespace metaadapt::learning {

struct StateStandardization {
  VectorF mean;   // d: mean of each state dimension over D_train
  VectorF scale;  // d: its standard deviation (1 for a constant dimension)
  bool empty() const { return mean.size() == 0; }
};

// Mean and (population) standard deviation of each column of S (N x d, N
// >= 1), accumulated in double. A column whose standard deviation is 0 (or
// below 1e-12 of its magnitude) gets scale 1: it is only centred.
StateStandardization ComputeStandardization(const ConstMatrixRef& S);

// From stored values (d each, or 0 for none). INVALID_ARGUMENT unless the
// counts equal `state_dim` (or both are 0) and every scale is positive and
// every value finite.
absl::StatusOr<StateStandardization> StandardizationFromValues(const float* mean, int mean_count,
                                                               const float* scale, int scale_count,
                                                               int state_dim);

// S <- (S - mean) ./ scale, row by row, in place. S: N x d. No-op if empty.
void Standardize(const StateStandardization& z, MatrixRM* S);
// s <- (s - mean) ./ scale for one state (d values). No-op if empty.
void StandardizeState(const StateStandardization& z, float* s);

}  // namespace metaadapt::learning

#endif  // METAADAPT_COMMON_LEARNING_STANDARDIZE_H_
