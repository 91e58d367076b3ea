// The test helpers themselves: a failing EXPECT_OK evaluates its argument
// once and prints the status.
#include "tests/testing/status_matchers.h"

#include <future>

#include <gtest/gtest-spi.h>
#include <gtest/gtest.h>

namespace metaadapt::testing {
namespace {

int evaluations = 0;

absl::Status CountedFailure() {
  ++evaluations;
  return absl::NotFoundError("task 'night' not found");
}

// Defect: EXPECT_OK evaluated its argument a second time to print it, so a
// failing EXPECT_OK(promise.get_future().get()) threw future_error instead
// of printing the status.
TEST(StatusMatchersTest, AFailingExpectOkEvaluatesItsArgumentOnceAndPrintsTheStatus) {
  evaluations = 0;
  EXPECT_NONFATAL_FAILURE(EXPECT_OK(CountedFailure()), "task 'night' not found");
  EXPECT_EQ(evaluations, 1);
}

std::promise<absl::Status>* promise = nullptr;

TEST(StatusMatchersTest, AFailingExpectOkOnAFutureReportsItsStatus) {
  std::promise<absl::Status> p;
  promise = &p;
  p.set_value(absl::InternalError("write failed"));
  EXPECT_NONFATAL_FAILURE(EXPECT_OK(promise->get_future().get()), "write failed");
}

TEST(StatusMatchersTest, ExpectOkPassesOnOkStatusesOfEveryKind) {
  EXPECT_OK(absl::OkStatus());
  EXPECT_OK(absl::StatusOr<int>(3));
  EXPECT_OK(grpc::Status::OK);
}

}  // namespace
}  // namespace metaadapt::testing
