// Eqs. 5 to 8 (J, grad_P J, grad_p J), the penalty and the grouped weights:
// the reference against finite differences, then the fast factored
// GradientMatcher against the reference.
#include "common/learning/importance_weights.h"

#include <algorithm>
#include <cmath>
#include <functional>
#include <numeric>
#include <random>
#include <tuple>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "common/learning/kernels.h"
#include "common/learning/reference.h"
#include "tests/learning/synthetic.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::learning {
namespace {

using ::metaadapt::testing::StatusIs;
using ::testing::ElementsAre;
using ::testing::HasSubstr;
using testing::RandomActions;
using testing::ForEachIsaAndThreadCount;
using testing::RandomStates;

double RelativeError(const Eigen::MatrixXd& x, const Eigen::MatrixXd& y) {
  return (x - y).cwiseAbs().maxCoeff() / (1e-30 + y.cwiseAbs().maxCoeff());
}

// A random matching problem: D_train rows (S, a) at a random theta, g_test
// the mean gradient of other random rows, random logits p.
struct Problem {
  int A, d;
  MatrixRM S;
  VectorI a;
  SoftmaxPolicy policy;
  MatrixRMd G;     // reference G at policy
  VectorD g_test;  // reference g_test
  MatrixRM R;      // fast residuals
  VectorF g_test_f;
};

// bf16: the states rounded to bfloat16 first, so that a bfloat16 copy of S
// holds them exactly and the reference applies to it as well.
MatrixRM MaybeRounded(MatrixRM S, bool bf16) {
  if (bf16) {
    for (int64_t i = 0; i < S.size(); ++i) S.data()[i] = internal::Bf16ToFloat(internal::ToBf16(S.data()[i]));
  }
  return S;
}

Problem MakeProblem(int64_t N, int d, int A, uint64_t seed, bool bf16 = false) {
  std::mt19937_64 rng(seed);
  Problem problem{A,
                  d,
                  MaybeRounded(RandomStates(N, d, rng), bf16),
                  RandomActions(N, A, rng),
                  SoftmaxPolicy::Random(A, d, 0.3f, seed + 1),
                  {},
                  {},
                  {},
                  {}};
  const MatrixRM S_test = RandomStates(9, d, rng);
  const VectorI a_test = RandomActions(9, A, rng);
  const VectorD theta = problem.policy.parameters().cast<double>();
  problem.G = reference::PerSampleGradients(theta, A, d, problem.S, problem.a);
  problem.g_test =
      reference::PerSampleGradients(theta, A, d, S_test, a_test).colwise().mean().transpose();
  problem.g_test_f = problem.g_test.cast<float>();
  ComputeResiduals(problem.policy, problem.S, problem.a, &problem.R, nullptr);
  return problem;
}

// Groups 0..G-1 of uneven sizes (row n in group (n * n) % G), with one
// unused id G (no rows) to check that empty groups are harmless.
std::vector<int32_t> UnevenGroups(int64_t N, int G) {
  std::vector<int32_t> group(N);
  for (int64_t n = 0; n < N; ++n) group[n] = static_cast<int32_t>((n * n + n / 3) % G);
  return group;
}

VectorD RandomLogits(int64_t size, double scale, uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::normal_distribution<double> normal(0.0, scale);
  VectorD p(size);
  for (int64_t i = 0; i < size; ++i) p[i] = normal(rng);
  return p;
}

TEST(ReferenceTest, GradJWrtPMatchesFiniteDifferences) {  // Eq. 6
  const Problem problem = MakeProblem(6, 4, 3, 11);
  const VectorD P = reference::RowWeights(RandomLogits(6, 1.0, 1), 6, nullptr, nullptr);
  const VectorD grad = reference::GradJWrtP(problem.G, P, problem.g_test);
  const double h = 1e-6;
  for (int n = 0; n < 6; ++n) {
    VectorD plus = P, minus = P;
    plus[n] += h;
    minus[n] -= h;
    const double fd = (reference::J(problem.G, plus, problem.g_test) -
                       reference::J(problem.G, minus, problem.g_test)) /
                      (2 * h);
    EXPECT_NEAR(grad[n], fd, 1e-8 * (1 + std::abs(fd)));
  }
}

TEST(ReferenceTest, GradKlWrtPMatchesFiniteDifferences) {
  const VectorD P = reference::RowWeights(RandomLogits(7, 1.0, 2), 7, nullptr, nullptr);
  const VectorD grad = reference::GradKlWrtP(P);
  const double h = 1e-7;
  for (int n = 0; n < 7; ++n) {
    VectorD plus = P, minus = P;
    plus[n] += h;
    minus[n] -= h;
    const double fd = (reference::KlToUniform(plus) - reference::KlToUniform(minus)) / (2 * h);
    EXPECT_NEAR(grad[n], fd, 1e-6);
  }
}

// grad_p (J + kl KL) through the explicit Jacobian, against central
// differences in p: per sample and shared, with and without the penalty.
class ReferenceLogitGradientTest : public ::testing::TestWithParam<std::tuple<bool, double>> {};

TEST_P(ReferenceLogitGradientTest, MatchesFiniteDifferences) {
  const auto [shared, kl_weight] = GetParam();
  const int64_t N = 12;
  const Problem problem = MakeProblem(N, 5, 4, 21);
  const std::vector<int32_t> groups = UnevenGroups(N, 4);
  std::vector<double> offset(N);
  std::vector<int64_t> size(5, 0);
  for (int64_t n = 0; n < N; ++n) ++size[groups[n]];
  for (int64_t n = 0; n < N; ++n) offset[n] = -std::log(double(size[groups[n]]));
  const int32_t* index = shared ? groups.data() : nullptr;
  const double* off = shared ? offset.data() : nullptr;
  const VectorD p = RandomLogits(shared ? 5 : N, 0.7, 3);
  auto objective = [&](const VectorD& logits) {
    const VectorD P = reference::RowWeights(logits, N, index, off);
    return reference::J(problem.G, P, problem.g_test) + kl_weight * reference::KlToUniform(P);
  };
  const VectorD grad =
      reference::GradObjectiveWrtLogits(problem.G, p, index, off, problem.g_test, kl_weight);
  ASSERT_EQ(grad.size(), p.size());
  const double h = 1e-6;
  for (int64_t k = 0; k < p.size(); ++k) {
    VectorD plus = p, minus = p;
    plus[k] += h;
    minus[k] -= h;
    const double fd = (objective(plus) - objective(minus)) / (2 * h);
    EXPECT_NEAR(grad[k], fd, 1e-8 + 1e-6 * std::abs(fd)) << "logit " << k;
  }
  if (shared) {
    EXPECT_EQ(grad[4], 0.0);  // the empty group's logit does not move
  }
}

INSTANTIATE_TEST_SUITE_P(Cases, ReferenceLogitGradientTest,
                         ::testing::Combine(::testing::Bool(), ::testing::Values(0.0, 0.3)));

TEST(ReferenceTest, GroupedWeightsSpreadEachGroupsMassEvenly) {
  const std::vector<int32_t> groups = {0, 0, 0, 1, 2, 2};
  const std::vector<double> offset = {-std::log(3.0), -std::log(3.0), -std::log(3.0), 0.0,
                                      -std::log(2.0), -std::log(2.0)};
  const VectorD p = (VectorD(3) << 0.5, -1.0, 2.0).finished();
  const VectorD P = reference::RowWeights(p, 6, groups.data(), offset.data());
  const VectorD q = (p.array().exp() / p.array().exp().sum()).matrix();  // softmax over groups
  EXPECT_NEAR(P[0], q[0] / 3, 1e-12);
  EXPECT_NEAR(P[3], q[1], 1e-12);
  EXPECT_NEAR(P[5], q[2] / 2, 1e-12);
  EXPECT_NEAR(P.sum(), 1.0, 1e-12);
}

// The fast matcher against the reference, every ISA, 1 and 2 threads.
class GradientMatcherTest
    : public ::testing::TestWithParam<std::tuple<int64_t, int, int, bool, float>> {};

TEST_P(GradientMatcherTest, EqualsTheReference) {
  const auto [N, d, A, shared, kl_weight] = GetParam();
  const Problem problem = MakeProblem(N, d, A, N + d + A);
  const int G = 5;
  ASSERT_OK_AND_ASSIGN(WeightLayout layout, WeightLayout::Make(shared ? WeightSharing::kPerTask
                                                                      : WeightSharing::kPerSample,
                                                               UnevenGroups(N, G).data(), N));
  const VectorD p = RandomLogits(layout.num_logits(), 0.5, 5);
  const VectorF p_f = p.cast<float>();
  std::vector<double> offset_d(N);
  for (int64_t n = 0; n < N; ++n) offset_d[n] = layout.offset(n);
  const int32_t* index = shared ? layout.group_of().data() : nullptr;
  const double* offset = shared ? offset_d.data() : nullptr;

  // Reference, in double. The N x N Jacobian only where it fits.
  const VectorD P = reference::RowWeights(p, N, index, offset);
  VectorD grad_P = reference::GradJWrtP(problem.G, P, problem.g_test);
  if (kl_weight != 0.0f) grad_P += kl_weight * reference::GradKlWrtP(P);
  VectorD grad_p;
  if (N <= 600) {
    grad_p = reference::WeightJacobian(P, layout.num_logits(), index).transpose() * grad_P;
  } else {
    const VectorD per_row = P.array() * (grad_P.array() - P.dot(grad_P));
    grad_p = VectorD::Zero(layout.num_logits());
    for (int64_t n = 0; n < N; ++n) grad_p[layout.index(n)] += per_row[n];
  }
  const double J = reference::J(problem.G, P, problem.g_test);
  const double kl = reference::KlToUniform(P);
  const VectorD GtP = problem.G.transpose() * P;

  ForEachIsaAndThreadCount([&](ThreadPool* threads) {
    Workspace workspace;
    GradientMatcher matcher(threads, &workspace);
    matcher.Evaluate(problem.S, problem.R, problem.g_test_f, index,
                     shared ? layout.offsets().data() : nullptr, p_f, kl_weight, true);
    EXPECT_NEAR(matcher.J(), J, 1e-4 * J);
    EXPECT_NEAR(matcher.kl(), kl, 1e-4 * (1e-3 + kl));
    EXPECT_NEAR(matcher.objective(), J + kl_weight * kl, 1e-4 * (J + kl_weight * kl));
    EXPECT_NEAR(matcher.effective_sample_size(), 1.0 / P.squaredNorm(), 1e-4 / P.squaredNorm());
    EXPECT_LT(RelativeError(matcher.GtP().cast<double>(), GtP), 1e-4);
    EXPECT_LT(RelativeError(matcher.P().cast<double>(), P), 1e-5);
    EXPECT_LT(RelativeError(matcher.grad_P().cast<double>(), grad_P), 1e-4);
    ASSERT_EQ(matcher.grad_p().size(), layout.num_logits());
    EXPECT_LT(RelativeError(matcher.grad_p().cast<double>(), grad_p), 2e-3);
  });
}

INSTANTIATE_TEST_SUITE_P(Sizes, GradientMatcherTest,
                         ::testing::Values(std::make_tuple(1, 3, 2, false, 0.0f),
                                           std::make_tuple(7, 5, 3, false, 0.0f),
                                           std::make_tuple(7, 5, 3, true, 0.2f),
                                           std::make_tuple(31, 17, 5, false, 0.5f),
                                           std::make_tuple(257, 8, 4, true, 0.0f),
                                           std::make_tuple(600, 33, 5, false, 0.0f),
                                           std::make_tuple(1025, 9, 10, true, 0.1f),
                                           std::make_tuple(5000, 64, 5, false, 0.0f),
                                           std::make_tuple(5000, 288, 5, true, 0.05f),
                                           std::make_tuple(3001, 7, 1, false, 0.0f)));

// The fast objective and its fast gradient agree with each other (float
// central differences in p), grouped and with the penalty.
// grad (at logits p) against central differences of objective, step 1e-2,
// to `tolerance` relative to the entry and the gradient's largest entry.
void ExpectCentralDifferences(const std::function<double(const VectorF&)>& objective, const VectorF& p,
                              const VectorF& grad, double tolerance) {
  const float h = 1e-2f;
  for (int64_t k = 0; k < p.size(); ++k) {
    VectorF plus = p, minus = p;
    plus[k] += h;
    minus[k] -= h;
    const double fd = (objective(plus) - objective(minus)) / (2 * h);
    EXPECT_NEAR(grad[k], fd, tolerance * (std::abs(fd) + grad.cwiseAbs().maxCoeff())) << "logit " << k;
  }
}

TEST(GradientMatcherTest, FastGradientMatchesFastFiniteDifferences) {
  const int64_t N = 40;
  const Problem problem = MakeProblem(N, 6, 3, 77);
  ASSERT_OK_AND_ASSIGN(WeightLayout layout, WeightLayout::Make(WeightSharing::kPerEpisode,
                                                               UnevenGroups(N, 6).data(), N));
  VectorF p = RandomLogits(layout.num_logits(), 1.0, 8).cast<float>();
  Workspace workspace;
  GradientMatcher matcher(nullptr, &workspace);
  auto objective = [&](const VectorF& logits) {
    matcher.Evaluate(problem.S, problem.R, problem.g_test_f, layout.group_of().data(),
                     layout.offsets().data(), logits, 0.25f, false);
    return matcher.objective();
  };
  matcher.Evaluate(problem.S, problem.R, problem.g_test_f, layout.group_of().data(),
                   layout.offsets().data(), p, 0.25f, true);
  ExpectCentralDifferences(objective, p, matcher.grad_p(), 1e-3);
}

// ---------------------------------------------------------------------------
// MatchObjective::kDirection: J = |g|^2 (1 - cos(m, g)).

TEST(MatchResidualTest, DirectionIsTheCosineCriterionWithItsGradient) {
  std::mt19937_64 rng(5);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  VectorF m(30), g(30);
  for (int i = 0; i < 30; ++i) {
    m[i] = normal(rng);
    g[i] = 3.0f * normal(rng) + 0.5f * m[i];
  }
  VectorF u;
  const double J = MatchResidual(MatchObjective::kDirection, m, g, &u);
  // Plainly: |g|^2 (1 - cos) with |m| smoothed by e = kDirectionEpsilon |g|,
  // in double; within 1e-6 of the exact cosine criterion here.
  const VectorD md = m.cast<double>(), gd = g.cast<double>();
  auto J_at = [&](const VectorD& x) {
    const double e2 = kDirectionEpsilon * kDirectionEpsilon * gd.squaredNorm();
    return gd.squaredNorm() - gd.norm() * x.dot(gd) / std::sqrt(x.squaredNorm() + e2);
  };
  const double cosine = md.dot(gd) / (md.norm() * gd.norm());
  EXPECT_NEAR(J, J_at(md), 1e-9 * gd.squaredNorm());
  EXPECT_NEAR(J, gd.squaredNorm() * (1 - cosine), 1e-5 * gd.squaredNorm());
  for (int i = 0; i < 30; ++i) {
    VectorD plus = md, minus = md;
    plus[i] += 1e-6;
    minus[i] -= 1e-6;
    EXPECT_NEAR(u[i], (J_at(plus) - J_at(minus)) / 2e-6, 1e-4 * u.cwiseAbs().maxCoeff()) << i;
  }
  // It matches the direction only: any positive multiple of m has the same J.
  VectorF u2;
  EXPECT_NEAR(MatchResidual(MatchObjective::kDirection, (7.0f * m).eval(), g, &u2), J, 1e-5 * J);
  // m -> 0 (P on samples already fitted): the gradient stays bounded, by |g|^2 / e.
  MatchResidual(MatchObjective::kDirection, (1e-30f * m).eval(), g, &u2);
  EXPECT_TRUE(u2.allFinite());
  EXPECT_LT(u2.cast<double>().norm(), 1.01 * gd.norm() / kDirectionEpsilon);
  // c* minimises 1/2 |c m - g|^2 over c >= 0: checked on a fine grid.
  const double c = MatchScale(MatchObjective::kDirection, m, g);
  ASSERT_GT(c, 0.0);
  auto half_sq = [&](double x) { return 0.5 * (x * md - gd).squaredNorm(); };
  for (double x = 0.0; x < 4 * c; x += c / 200) EXPECT_LE(half_sq(c), half_sq(x) + 1e-9);
  // Pointing away from g: c* = 0 (no step), but J still has a gradient.
  EXPECT_EQ(MatchScale(MatchObjective::kDirection, (-m).eval(), g), 0.0);
  MatchResidual(MatchObjective::kDirection, (-m).eval(), g, &u2);
  EXPECT_GT(u2.norm(), 0.0f);
  // The paper's: u = m - g, J = 1/2 |u|^2, scale 1.
  EXPECT_NEAR(MatchResidual(MatchObjective::kMagnitude, m, g, &u2), 0.5 * (md - gd).squaredNorm(),
              1e-5 * (md - gd).squaredNorm());
  EXPECT_EQ(MatchScale(MatchObjective::kMagnitude, m, g), 1.0);
}

TEST(GradientMatcherTest, DirectionObjectiveGradientMatchesFiniteDifferences) {
  const int64_t N = 40;
  const Problem problem = MakeProblem(N, 6, 3, 78);
  for (bool shared : {false, true}) {
    SCOPED_TRACE(shared ? "per episode" : "per sample");
    const std::vector<int32_t> groups = UnevenGroups(N, 6);
    ASSERT_OK_AND_ASSIGN(WeightLayout layout,
                         WeightLayout::Make(shared ? WeightSharing::kPerEpisode : WeightSharing::kPerSample,
                                            groups.data(), N));
    VectorF p = RandomLogits(layout.num_logits(), 1.0, 9).cast<float>();
    const int32_t* index = shared ? layout.group_of().data() : nullptr;
    const float* offset = shared ? layout.offsets().data() : nullptr;
    Workspace workspace;
    GradientMatcher matcher(nullptr, &workspace);
    matcher.set_objective(MatchObjective::kDirection);
    auto objective = [&](const VectorF& logits) {
      matcher.Evaluate(problem.S, problem.R, problem.g_test_f, index, offset, logits, 0.1f, false);
      return matcher.objective();
    };
    matcher.Evaluate(problem.S, problem.R, problem.g_test_f, index, offset, p, 0.1f, true);
    // J against the reference's explicit G.
    const VectorD offsets = shared ? VectorD(layout.offsets().cast<double>()) : VectorD();
    const VectorD P = reference::RowWeights(p.cast<double>(), N, index, shared ? offsets.data() : nullptr);
    const VectorD m = problem.G.transpose() * P;
    const double cosine = m.dot(problem.g_test) / (m.norm() * problem.g_test.norm());
    EXPECT_NEAR(matcher.J(), problem.g_test.squaredNorm() * (1 - cosine), 1e-4 * problem.g_test.squaredNorm());
    // (Within the smoothing's 1e-6 of the exact criterion.)
    ExpectCentralDifferences(objective, p, matcher.grad_p(), 2e-3);
  }
}

TEST(GradientMatcherTest, IsBitwiseDeterministicAndThreadCountIndependent) {
  const Problem problem = MakeProblem(5000, 40, 5, 9);
  const VectorF p = RandomLogits(5000, 1.0, 10).cast<float>();
  ThreadPool pool(1);
  auto run = [&](ThreadPool* threads) {
    Workspace workspace;
    GradientMatcher matcher(threads, &workspace);
    matcher.Evaluate(problem.S, problem.R, problem.g_test_f, nullptr, nullptr, p, 0.1f, true);
    return std::make_tuple(matcher.J(), matcher.GtP(), VectorF(matcher.grad_P()), matcher.grad_p());
  };
  const auto first = run(&pool);
  EXPECT_EQ(first, run(&pool));
  EXPECT_EQ(first, run(nullptr));
}

// ---------------------------------------------------------------------------
// SinglePassWeights: K p-steps with one pass over S each, against the
// reference (double, explicit G) step by step, every ISA, 1 and 2 threads,
// KL on and off, rows on their own logits or on a minibatch's (indexed).

VectorF FusedP(const SinglePassWeights& fused) {
  VectorF P;
  fused.P(&P);
  return P;
}

struct SinglePassCase {
  int64_t N;
  int d, A;
  float kl_weight;
  bool indexed;       // rows use logits index[n] of a longer p (a minibatch's rows)
  bool bf16 = false;  // S as bfloat16 (the problem's states are representable)
};

class SinglePassWeightsTest : public ::testing::TestWithParam<SinglePassCase> {};

TEST_P(SinglePassWeightsTest, EqualsTheReferenceStepByStep) {
  const auto [N, d, A, kl_weight, indexed, bf16] = GetParam();
  const Problem problem = MakeProblem(N, d, A, 3 * N + d, bf16);
  const Bf16States S16 = Bf16States::From(problem.S);
  const int64_t num_logits = indexed ? N + 11 : N;
  // Indexed: N distinct logits out of num_logits, in shuffled order.
  std::vector<int32_t> index(num_logits);
  std::iota(index.begin(), index.end(), 0);
  std::mt19937_64 shuffle_rng(N);
  std::shuffle(index.begin(), index.end(), shuffle_rng);
  index.resize(N);
  const int32_t* row_index = indexed ? index.data() : nullptr;
  const VectorD p0 = RandomLogits(num_logits, 0.7, N + 1);
  // The scale-free step of Adapt's default (gamma 0.05 times the rows): in
  // a stable regime, where float and double runs stay close. (At ten
  // times that, J jumps between steps and any two roundings diverge
  // exponentially, the two-pass matcher's as much.)
  const int K = 3;
  const double gamma = 0.05 * N;

  // The reference: P, J, KL, G^T P at each of the K + 1 logit vectors.
  struct At {
    VectorD P, GtP;
    double J, kl;
  };
  std::vector<At> expected;
  std::vector<VectorD> logits = {p0};
  VectorD p_ref = p0;
  for (int k = 0; k <= K; ++k) {
    const VectorD P = reference::RowWeights(p_ref, N, row_index, nullptr);
    expected.push_back({P, problem.G.transpose() * P, reference::J(problem.G, P, problem.g_test),
                        reference::KlToUniform(P)});
    VectorD grad_P = reference::GradJWrtP(problem.G, P, problem.g_test);
    if (kl_weight != 0.0f) grad_P += kl_weight * reference::GradKlWrtP(P);
    const VectorD per_row = P.array() * (grad_P.array() - P.dot(grad_P));
    for (int64_t n = 0; n < N; ++n) p_ref[row_index != nullptr ? row_index[n] : n] -= gamma * per_row[n];
    logits.push_back(p_ref);
  }

  ForEachIsaAndThreadCount([&](ThreadPool* threads) {
    Workspace workspace;
    SinglePassWeights fused(threads, &workspace);
    VectorF p = p0.cast<float>();
    MatrixRM R;
    VectorF loss;
    const Evaluation evaluation =
        bf16 ? fused.Begin(problem.policy, S16, problem.a, row_index, problem.g_test_f, kl_weight,
                           &p, &R, &loss)
             : fused.Begin(problem.policy, problem.S, problem.a, row_index, problem.g_test_f,
                           kl_weight, &p, &R, &loss);
    // Its residuals are ComputeResiduals', bit for bit on float32 states
    // (the same kernels); on bfloat16 ones, whose values are the same,
    // up to the order the compiler sums a row's tail in.
    MatrixRM R_alone;
    VectorF loss_alone;
    const Evaluation alone =
        ComputeResiduals(problem.policy, problem.S, problem.a, &R_alone, &loss_alone, threads);
    if (bf16) {
      EXPECT_LT(RelativeError(R.cast<double>(), R_alone.cast<double>()), 1e-5);
      EXPECT_LT(RelativeError(loss.cast<double>(), loss_alone.cast<double>()), 1e-5);
      EXPECT_NEAR(evaluation.mean_loss, alone.mean_loss, 1e-5 * alone.mean_loss);
    } else {
      EXPECT_EQ(R, R_alone);
      EXPECT_EQ(loss, loss_alone);
      EXPECT_EQ(evaluation.mean_loss, alone.mean_loss);
      EXPECT_EQ(evaluation.accuracy, alone.accuracy);
    }
    for (int k = 0; k <= K; ++k) {
      SCOPED_TRACE(::testing::Message() << "after " << k << " steps");
      if (k > 0) fused.Step(static_cast<float>(gamma));
      const At& want = expected[k];
      const double tolerance = 1e-4 * (1 + k);
      EXPECT_NEAR(fused.J(), want.J, tolerance * want.J);
      EXPECT_NEAR(fused.kl(), want.kl, tolerance * (1e-3 + want.kl));
      EXPECT_NEAR(fused.effective_sample_size(), 1.0 / want.P.squaredNorm(),
                  tolerance / want.P.squaredNorm());
      EXPECT_LT(RelativeError(fused.GtP().cast<double>(), want.GtP), tolerance);
      EXPECT_LT(RelativeError(FusedP(fused).cast<double>(), want.P), tolerance);
      EXPECT_LT(RelativeError(p.cast<double>(), logits[k]), tolerance);
    }
    // The steps did move p (they cannot with one row, or with one action,
    // where every r_n is 0).
    if (N > 1 && A > 1) {
      EXPECT_GT((logits[K] - p0).cwiseAbs().maxCoeff(), 1e-3);
    }
  });
}

INSTANTIATE_TEST_SUITE_P(Sizes, SinglePassWeightsTest,
                         ::testing::Values(SinglePassCase{1, 3, 2, 0.0f, false},
                                           SinglePassCase{7, 5, 3, 0.2f, false},
                                           SinglePassCase{7, 5, 3, 0.0f, true},
                                           SinglePassCase{33, 17, 5, 0.5f, true},
                                           SinglePassCase{1023, 24, 5, 0.0f, false},
                                           SinglePassCase{1025, 9, 4, 0.1f, true},
                                           SinglePassCase{2049, 33, 5, 0.05f, false},
                                           SinglePassCase{5000, 40, 5, 0.0f, true},
                                           SinglePassCase{5000, 288, 5, 0.01f, false},
                                           SinglePassCase{3001, 7, 1, 0.0f, false},
                                           SinglePassCase{1, 3, 2, 0.0f, false, true},
                                           SinglePassCase{33, 17, 5, 0.5f, true, true},
                                           SinglePassCase{1025, 9, 4, 0.1f, true, true},
                                           SinglePassCase{2049, 33, 5, 0.0f, false, true},
                                           SinglePassCase{5000, 288, 5, 0.01f, false, true}));

// Normalised per-sample gradients: the rescaled r_n, expanded as the
// reference expands g_n, are the reference's rows divided by their norms,
// in both state precisions, and a row with r_n = 0 stays 0.
TEST(NormalizeGradientRowsTest, RescalesEachGradientToUnitNormInBothPrecisions) {
  for (bool bf16 : {false, true}) {
    SCOPED_TRACE(bf16 ? "bfloat16" : "float32");
    Problem problem = MakeProblem(40, 7, 4, 61, bf16);
    const int A = problem.A, d = problem.d;
    problem.R.row(3).setZero();
    MatrixRM R = problem.R;
    if (bf16) {
      const Bf16States S16 = Bf16States::From(problem.S);
      NormalizeGradientRows(S16.values.data(), d, 40, d, A, R.data());
    } else {
      NormalizeGradientRows(problem.S.data(), d, 40, d, A, R.data());
    }
    for (int64_t n = 0; n < 40; ++n) {
      VectorD g(int64_t{A} * (d + 1));  // g_n from the rescaled r_n, as PerSampleGradients lays it out
      for (int a = 0; a < A; ++a) {
        g.segment(int64_t{a} * d, d) = double{R(n, a)} * problem.S.row(n).transpose().cast<double>();
        g[int64_t{A} * d + a] = R(n, a);
      }
      if (n == 3) {
        EXPECT_EQ(g.norm(), 0.0);
        continue;
      }
      const VectorD expected = problem.G.row(n).transpose() / problem.G.row(n).norm();
      EXPECT_LT((g - expected).cwiseAbs().maxCoeff(), 1e-6) << "row " << n;
      EXPECT_NEAR(R.row(n).sum(), 0.0f, 1e-6f);  // rows still sum to 0
    }
  }
}

// A fitted sample: r_n's entries underflow (1e-40 is a float denormal).
// Its unit vector would be float noise and 1 / ||g_n|| overflows float, so
// ||r_n|| is floored and the row shrinks instead: finite, still summing to
// 0, and of norm ||r_n|| / kGradientNormFloor (an Adapt on such data
// diverged to NaN before the floor).
TEST(NormalizeGradientRowsTest, AFittedSampleIsShrunkNotBlownUp) {
  const int A = 3, d = 2;
  const float S[d] = {0.5f, -0.25f};
  float R[A] = {2e-40f, 1e-40f, -3e-40f};
  NormalizeGradientRows(S, d, 1, d, A, R);
  for (float r : R) EXPECT_TRUE(std::isfinite(r)) << r;
  EXPECT_EQ(R[0] + R[1] + R[2], 0.0f);
  const double r_norm = std::sqrt(14e-80);
  const double g_norm = std::sqrt(double{R[0]} * R[0] + double{R[1]} * R[1] + double{R[2]} * R[2]) *
                        std::sqrt(1.0 + 0.25 + 0.0625);
  EXPECT_NEAR(g_norm, r_norm / kGradientNormFloor, 1e-3 * r_norm / kGradientNormFloor);
  EXPECT_LT(g_norm, 1e-30);
}

TEST(Bf16Test, RoundsToNearestEvenAndWidensExactly) {
  EXPECT_EQ(internal::ToBf16(1.0f), 0x3f80);
  EXPECT_EQ(internal::Bf16ToFloat(0x3f80), 1.0f);
  // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: to even (1).
  EXPECT_EQ(internal::ToBf16(1.0f + 1.0f / 256), 0x3f80);
  // 1 + 3 * 2^-8 is halfway between 1 + 2^-7 and 1 + 2^-6: to even (1 + 2^-6).
  EXPECT_EQ(internal::ToBf16(1.0f + 3.0f / 256), 0x3f82);
  EXPECT_EQ(internal::ToBf16(-2.5f), 0xc020);
  EXPECT_TRUE(std::isnan(internal::Bf16ToFloat(internal::ToBf16(NAN))));
  EXPECT_EQ(internal::Bf16ToFloat(internal::ToBf16(INFINITY)), INFINITY);
  // Relative error at most 2^-9 over a range of magnitudes.
  for (float x : {1e-20f, 3.14159f, -123.456f, 6.02e23f}) {
    EXPECT_LE(std::abs(internal::Bf16ToFloat(internal::ToBf16(x)) - x), std::abs(x) / 512) << x;
  }
}

TEST(SinglePassWeightsTest, IsBitwiseDeterministicAndThreadCountIndependent) {
  const Problem problem = MakeProblem(5000, 40, 5, 19);
  const VectorF p0 = RandomLogits(5000, 1.0, 20).cast<float>();
  ThreadPool pool(1);
  auto run = [&](ThreadPool* threads) {
    Workspace workspace;
    SinglePassWeights fused(threads, &workspace);
    VectorF p = p0;
    MatrixRM R;
    fused.Begin(problem.policy, problem.S, problem.a, nullptr, problem.g_test_f, 0.1f, &p, &R, nullptr);
    for (int k = 0; k < 4; ++k) fused.Step(900.0f);
    return std::make_tuple(fused.J(), fused.kl(), fused.GtP(), p);
  };
  const auto first = run(&pool);
  EXPECT_EQ(first, run(&pool));
  EXPECT_EQ(first, run(nullptr));
}

TEST(SinglePassWeightsTest, LogitsThatOverflowWithoutTheRunningMaxAreExact) {
  // Logits rising along the rows to 600 (exp(600) overflows float and
  // double): every sub-block raises the block's max, so the accumulators
  // are rescaled again and again; nothing may overflow or lose mass.
  const int64_t N = 3000;
  const Problem problem = MakeProblem(N, 12, 4, 23);
  VectorD p0(N);
  for (int64_t n = 0; n < N; ++n) p0[n] = 600.0 * n / N + 0.3 * std::sin(n * 1.7);
  const VectorD P = reference::RowWeights(p0, N, nullptr, nullptr);
  Workspace workspace;
  SinglePassWeights fused(nullptr, &workspace);
  VectorF p = p0.cast<float>();
  MatrixRM R;
  fused.Begin(problem.policy, problem.S, problem.a, nullptr, problem.g_test_f, 0.0f, &p, &R, nullptr);
  ASSERT_TRUE(std::isfinite(fused.J()));
  EXPECT_LT(RelativeError(fused.GtP().cast<double>(), problem.G.transpose() * P), 1e-4);
  EXPECT_LT(RelativeError(FusedP(fused).cast<double>(), P), 1e-4);
  EXPECT_NEAR(fused.kl(), reference::KlToUniform(P), 1e-3 * reference::KlToUniform(P));
}

TEST(WeightLayoutTest, SharedLayoutNeedsIdsAndRejectsNegativeOnes) {
  EXPECT_THAT(WeightLayout::Make(WeightSharing::kPerEpisode, nullptr, 3).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("episode ids")));
  const std::vector<int32_t> ids = {0, -1, 2};
  EXPECT_THAT(WeightLayout::Make(WeightSharing::kPerTask, ids.data(), 3).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("row 1")));
}

TEST(WeightLayoutTest, TheLayoutsLogitsGiveTheGroupSoftmaxOverGroupSizes) {
  const std::vector<int32_t> ids = {2, 0, 0, 2, 2, 2};  // group 1 is empty
  ASSERT_OK_AND_ASSIGN(WeightLayout layout,
                       WeightLayout::Make(WeightSharing::kPerTask, ids.data(), 6));
  EXPECT_EQ(layout.num_logits(), 3);
  EXPECT_THAT(layout.group_sizes(), ElementsAre(2, 0, 4));
  const VectorF p = (VectorF(3) << 1.0f, 5.0f, 0.0f).finished();
  // P_n = softmax_n(p[index(n)] + offset(n)), written out plainly.
  VectorF P(6);
  double Z = 0;
  for (int64_t n = 0; n < 6; ++n) Z += std::exp(double{p[layout.index(n)]} + layout.offset(n));
  for (int64_t n = 0; n < 6; ++n) P[n] = static_cast<float>(std::exp(double{p[layout.index(n)]} + layout.offset(n)) / Z);
  const double q0 = std::exp(1.0) / (std::exp(1.0) + 1.0);  // the empty group takes no mass
  EXPECT_NEAR(P[1], q0 / 2, 1e-6);
  EXPECT_NEAR(P[0], (1 - q0) / 4, 1e-6);
  EXPECT_NEAR(P.sum(), 1.0f, 1e-6);
  EXPECT_NEAR(EffectiveSampleSize(P), 1.0 / P.squaredNorm(), 1e-3);
}

TEST(SummarizeWeightsTest, ReportsMassPerTaskAndTheExtremes) {
  const VectorF P = (VectorF(5) << 0.1f, 0.4f, 0.05f, 0.3f, 0.15f).finished();
  const std::vector<int32_t> tasks = {0, 1, 0, 1, 2};
  const WeightsSummary summary = SummarizeWeights(P, tasks.data(), nullptr, 2);
  EXPECT_EQ(summary.num_samples, 5);
  ASSERT_EQ(summary.mass_per_task.size(), 3u);
  EXPECT_NEAR(summary.mass_per_task[0], 0.15, 1e-6);
  EXPECT_NEAR(summary.mass_per_task[1], 0.7, 1e-6);
  EXPECT_TRUE(summary.mass_per_episode.empty());
  EXPECT_THAT(summary.lowest, ElementsAre(2, 0));
  EXPECT_THAT(summary.highest, ElementsAre(1, 3));
  EXPECT_NEAR(summary.effective_sample_size, 1.0 / P.squaredNorm(), 1e-4);
}

}  // namespace
}  // namespace metaadapt::learning
