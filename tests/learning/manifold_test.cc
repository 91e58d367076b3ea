// Distance of test states to the training states, in D_train's z-units,
// against a plain all-pairs reference; and what it says of a shifted task.
#include "common/learning/manifold.h"

#include <algorithm>
#include <cmath>
#include <random>
#include <vector>

#include <gtest/gtest.h>

#include "common/learning/standardize.h"
#include "tests/learning/synthetic.h"

namespace metaadapt::learning {
namespace {

using testing::RandomStates;

// Median nearest-neighbour distance, all pairs, in double: the reference.
double ReferenceMedian(const MatrixRM& from, const MatrixRM& to, const StateStandardization& z,
                       bool skip_same_index) {
  std::vector<double> nearest;
  for (int64_t i = 0; i < from.rows(); ++i) {
    double best = INFINITY;
    for (int64_t k = 0; k < to.rows(); ++k) {
      if (skip_same_index && i == k) continue;
      double sum = 0;
      for (int64_t j = 0; j < from.cols(); ++j) {
        const double diff = (double{from(i, j)} - to(k, j)) / z.scale[j];
        sum += diff * diff;
      }
      best = std::min(best, sum);
    }
    nearest.push_back(std::sqrt(best));
  }
  std::nth_element(nearest.begin(), nearest.begin() + nearest.size() / 2, nearest.end());
  return nearest[nearest.size() / 2];
}

TEST(ManifoldTest, EqualsAllPairsNearestNeighboursInZUnits) {
  std::mt19937_64 rng(3);
  MatrixRM train = RandomStates(300, 5, rng), test = RandomStates(41, 5, rng);
  for (int64_t n = 0; n < 300; ++n) train(n, 2) *= 1e-3f;  // z-units make this dimension count
  for (int64_t n = 0; n < 41; ++n) test(n, 2) *= 1e-3f;
  const StateStandardization z = ComputeStandardization(train);
  ManifoldOptions all;
  all.max_query_rows = 1000;
  all.max_reference_rows = 1000;
  const ManifoldDistance d = DistanceToTraining(train, test, nullptr, all);
  EXPECT_NEAR(d.test_median, ReferenceMedian(test, train, z, false), 1e-4);
  EXPECT_NEAR(d.train_median, ReferenceMedian(train, train, z, true), 1e-4);
  EXPECT_GT(d.train_median, 0.0);  // a row's own copy is skipped
}

TEST(ManifoldTest, TheTrainingReferenceLooksOnlyAtOtherEpisodes) {
  // Episodes of near-duplicate rows (consecutive frames): against its own
  // episode a row is ~0 away, against the other episodes it is not.
  std::mt19937_64 rng(5);
  const MatrixRM centres = RandomStates(20, 4, rng);
  MatrixRM train(200, 4);
  std::vector<int32_t> episode(200);
  for (int64_t n = 0; n < 200; ++n) {
    episode[n] = static_cast<int32_t>(n / 10);
    train.row(n) = centres.row(n / 10) + 1e-3f * RandomStates(1, 4, rng);
  }
  const ManifoldDistance any = DistanceToTraining(train, train, nullptr);
  const ManifoldDistance others = DistanceToTraining(train, train, episode.data());
  EXPECT_LT(any.train_median, 0.01);
  EXPECT_GT(others.train_median, 0.2);
  // Brute force over other episodes' rows, in z-units.
  const StateStandardization z = ComputeStandardization(train);
  std::vector<double> nearest;
  for (int64_t i = 0; i < 200; ++i) {
    double best = INFINITY;
    for (int64_t k = 0; k < 200; ++k) {
      if (episode[i] == episode[k]) continue;
      double sum = 0;
      for (int j = 0; j < 4; ++j) {
        const double diff = (double{train(i, j)} - train(k, j)) / z.scale[j];
        sum += diff * diff;
      }
      best = std::min(best, sum);
    }
    nearest.push_back(std::sqrt(best));
  }
  std::nth_element(nearest.begin(), nearest.begin() + 100, nearest.end());
  EXPECT_NEAR(others.train_median, nearest[100], 1e-4);
}

TEST(ManifoldTest, AShiftedTaskIsFartherThanTheTrainingDataIsFromItself) {
  std::mt19937_64 rng(4);
  const MatrixRM train = RandomStates(2000, 8, rng);
  const MatrixRM near = RandomStates(200, 8, rng);
  MatrixRM far = RandomStates(200, 8, rng);
  far.array() += 6.0f;  // six standard deviations away in every dimension
  const ManifoldDistance same = DistanceToTraining(train, near);
  const ManifoldDistance shifted = DistanceToTraining(train, far);
  EXPECT_NEAR(same.ratio(), 1.0, 0.35);
  EXPECT_GT(shifted.ratio(), 3.0);
  EXPECT_NEAR(shifted.train_median, same.train_median, 1e-9);  // the reference depends on D_train only
}

TEST(ManifoldTest, EmptyOrMismatchedInputsGiveZeros) {
  const MatrixRM a(0, 3), b(5, 3), c(5, 4);
  EXPECT_EQ(DistanceToTraining(a, b).test_median, 0.0);
  EXPECT_EQ(DistanceToTraining(b, c).test_median, 0.0);
  EXPECT_EQ(DistanceToTraining(b, a).ratio(), 0.0);
}

}  // namespace
}  // namespace metaadapt::learning
