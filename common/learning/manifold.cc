#include "common/learning/manifold.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

#include "common/learning/standardize.h"

namespace metaadapt::learning {
namespace {

// Row indices 0 <= i < n, at most `count` of them, evenly spaced.
std::vector<int64_t> EvenRows(int64_t n, int64_t count) {
  std::vector<int64_t> rows;
  const int64_t k = std::min(n, std::max<int64_t>(count, 0));
  rows.reserve(k);
  for (int64_t i = 0; i < k; ++i) rows.push_back(i * n / k);
  return rows;
}

// The chosen rows of S, standardised with z (|rows| x d).
MatrixRM Rows(const ConstMatrixRef& S, const std::vector<int64_t>& rows,
              const StateStandardization& z) {
  MatrixRM out(static_cast<int64_t>(rows.size()), S.cols());
  for (size_t i = 0; i < rows.size(); ++i) {
    for (int64_t j = 0; j < S.cols(); ++j) out(i, j) = (S(rows[i], j) - z.mean[j]) / z.scale[j];
  }
  return out;
}

double Median(std::vector<double> values) {
  if (values.empty()) return 0.0;
  const size_t mid = values.size() / 2;
  std::nth_element(values.begin(), values.begin() + mid, values.end());
  return values[mid];
}

// For each row of Q, the distance to the nearest row of R, skipping the
// pairs where skip(i, k) (a row's own copy, or its episode's rows), via
// ||q - r||^2 = ||q||^2 + ||r||^2 - 2 q.r, with R taken in blocks so that
// the products matrix stays small (|Q| x kBlock).
template <typename Skip>
std::vector<double> NearestDistances(const MatrixRM& Q, const MatrixRM& R, Skip skip) {
  constexpr int64_t kBlock = 1024;
  const Eigen::VectorXf q2 = Q.rowwise().squaredNorm(), r2 = R.rowwise().squaredNorm();
  std::vector<double> best(static_cast<size_t>(Q.rows()), std::numeric_limits<double>::infinity());
  Eigen::MatrixXf dots;
  for (int64_t begin = 0; begin < R.rows(); begin += kBlock) {
    const int64_t count = std::min(kBlock, R.rows() - begin);
    dots.noalias() = Q * R.middleRows(begin, count).transpose();
    for (int64_t i = 0; i < Q.rows(); ++i) {
      for (int64_t k = 0; k < count; ++k) {
        if (skip(i, begin + k)) continue;
        best[i] = std::min(best[i], double{q2[i]} + r2[begin + k] - 2.0 * dots(i, k));
      }
    }
  }
  for (double& b : best) b = std::isfinite(b) ? std::sqrt(std::max(b, 0.0)) : 0.0;
  return best;
}

}  // namespace

ManifoldDistance DistanceToTraining(const ConstMatrixRef& S_train, const ConstMatrixRef& S_test,
                                    const int32_t* train_episodes, const ManifoldOptions& options) {
  ManifoldDistance result;
  if (S_train.rows() == 0 || S_test.rows() == 0 || S_train.cols() != S_test.cols()) return result;
  const StateStandardization z = ComputeStandardization(S_train);
  const std::vector<int64_t> reference_rows = EvenRows(S_train.rows(), options.max_reference_rows);
  const MatrixRM R = Rows(S_train, reference_rows, z);
  const MatrixRM Q = Rows(S_test, EvenRows(S_test.rows(), options.max_query_rows), z);
  result.test_median = Median(NearestDistances(Q, R, [](int64_t, int64_t) { return false; }));
  if (reference_rows.size() >= 2) {
    // Training rows against the others: positions in R of evenly spaced
    // reference rows.
    std::vector<int64_t> positions = EvenRows(static_cast<int64_t>(reference_rows.size()),
                                              options.max_query_rows);
    MatrixRM T(static_cast<int64_t>(positions.size()), R.cols());
    for (size_t i = 0; i < positions.size(); ++i) T.row(i) = R.row(positions[i]);
    // Another episode's rows only (or, without ids, any other row).
    auto skip = [&](int64_t i, int64_t k) {
      if (train_episodes == nullptr) return positions[i] == k;
      return train_episodes[reference_rows[positions[i]]] == train_episodes[reference_rows[k]];
    };
    result.train_median = Median(NearestDistances(T, R, skip));
  }
  return result;
}

}  // namespace metaadapt::learning
