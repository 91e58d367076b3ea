// The Adapt and TrainPolicy parameters of the API as the engine receives
// them (ToOptions): zero means the paper's default, every field beyond the
// paper reaches its option, and a bad value is refused naming the field.
#include "server/jobs/training_jobs.h"

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "tests/testing/status_matchers.h"

namespace metaadapt::jobs {
namespace {

using ::metaadapt::testing::StatusIs;
using ::testing::HasSubstr;

TEST(AdaptToOptionsTest, ZeroIsThePapersDefaults) {
  ASSERT_OK_AND_ASSIGN(const learning::AdaptOptions o,
                       ToOptions(v1::AdaptParameters(), v1::ADAPT_METHOD_UNSPECIFIED));
  const learning::AdaptOptions paper;
  EXPECT_EQ(o.method, learning::Method::kWeighted);
  EXPECT_EQ(o.iterations, paper.iterations);
  EXPECT_EQ(o.beta, paper.beta);
  EXPECT_EQ(o.gamma, paper.gamma);
  EXPECT_EQ(o.inner_steps, paper.inner_steps);
  EXPECT_EQ(o.objective, learning::MatchObjective::kMagnitude);
  EXPECT_FALSE(o.normalize_sample_gradients);
  EXPECT_EQ(o.min_effective_sample_size, 0.0);
  EXPECT_EQ(o.state_precision, learning::StatePrecision::kFloat32);
}

TEST(AdaptToOptionsTest, EveryFieldBeyondThePaperReachesItsOption) {
  v1::AdaptParameters p;
  p.set_iterations(123);
  p.set_beta(0.5f);
  p.set_gamma(0.25f);
  p.set_inner_steps_zero(true);
  p.set_scale_free_gamma(true);
  p.set_test_gradient_weight(0.75f);
  p.set_kl_weight(0.125f);
  p.set_min_effective_sample_size(40.0f);
  p.set_objective(v1::MATCH_OBJECTIVE_DIRECTION);
  p.set_normalize_sample_gradients(true);
  p.set_sharing(v1::WEIGHT_SHARING_PER_EPISODE);
  p.set_seed(9);
  ASSERT_OK_AND_ASSIGN(const learning::AdaptOptions o, ToOptions(p, v1::ADAPT_METHOD_WEIGHTED));
  EXPECT_EQ(o.iterations, 123);
  EXPECT_EQ(o.beta, 0.5f);
  EXPECT_EQ(o.gamma, 0.25f);
  EXPECT_EQ(o.inner_steps, 0);
  EXPECT_TRUE(o.scale_free_gamma);
  EXPECT_EQ(o.lambda, 0.75f);
  EXPECT_EQ(o.kl_weight, 0.125f);
  EXPECT_EQ(o.min_effective_sample_size, 40.0);
  EXPECT_EQ(o.objective, learning::MatchObjective::kDirection);
  EXPECT_TRUE(o.normalize_sample_gradients);
  EXPECT_EQ(o.sharing, learning::WeightSharing::kPerEpisode);
  EXPECT_EQ(o.seed, 9u);

  v1::AdaptParameters bf16;
  bf16.set_state_precision(v1::STATE_PRECISION_BFLOAT16);
  ASSERT_OK_AND_ASSIGN(const learning::AdaptOptions b, ToOptions(bf16, v1::ADAPT_METHOD_DAGGER));
  EXPECT_EQ(b.state_precision, learning::StatePrecision::kBfloat16);
  EXPECT_EQ(b.method, learning::Method::kDagger);
}

TEST(AdaptToOptionsTest, RefusesBadValuesNamingTheField) {
  v1::AdaptParameters p;
  p.set_iterations(-1);
  EXPECT_THAT(ToOptions(p, v1::ADAPT_METHOD_WEIGHTED),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("parameters.iterations")));
  p = v1::AdaptParameters();
  p.set_objective(static_cast<v1::MatchObjective>(99));
  EXPECT_THAT(ToOptions(p, v1::ADAPT_METHOD_WEIGHTED),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("parameters.objective")));
  p = v1::AdaptParameters();
  p.set_min_effective_sample_size(-2.0f);
  EXPECT_THAT(ToOptions(p, v1::ADAPT_METHOD_WEIGHTED),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("min_effective_sample_size")));
  p.set_min_effective_sample_size(10.0f);
  p.set_state_precision(v1::STATE_PRECISION_BFLOAT16);
  EXPECT_THAT(ToOptions(p, v1::ADAPT_METHOD_WEIGHTED),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("min_effective_sample_size")));
  p = v1::AdaptParameters();
  p.set_test_gradient_weight(-0.5f);
  EXPECT_THAT(ToOptions(p, v1::ADAPT_METHOD_WEIGHTED),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("parameters.test_gradient_weight")));
  EXPECT_THAT(ToOptions(v1::AdaptParameters(), static_cast<v1::AdaptMethod>(42)),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("method")));
}

}  // namespace
}  // namespace metaadapt::jobs
