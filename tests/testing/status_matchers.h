// Test helpers for absl::Status and grpc::Status.
//
//   EXPECT_OK(store->Flush());
//   ASSERT_OK_AND_ASSIGN(auto store, Store::Open(options));
//   EXPECT_THAT(status, StatusIs(absl::StatusCode::kNotFound, HasSubstr("task 'x'")));
#ifndef METAADAPT_TESTS_TESTING_STATUS_MATCHERS_H_
#define METAADAPT_TESTS_TESTING_STATUS_MATCHERS_H_

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <grpcpp/support/status.h>

#include "absl/status/status.h"
#include "absl/status/statusor.h"

namespace metaadapt::testing {

inline absl::Status ToAbsl(const absl::Status& s) { return s; }
template <typename T>
absl::Status ToAbsl(const absl::StatusOr<T>& s) { return s.status(); }
inline absl::Status ToAbsl(const grpc::Status& s) {
  return absl::Status(static_cast<absl::StatusCode>(s.error_code()), s.error_message());
}

MATCHER_P2(StatusIs, code, message_matcher, "") {
  const absl::Status status = ToAbsl(arg);
  *result_listener << "status is " << status;
  return status.code() == code &&
         ::testing::Matches(message_matcher)(std::string(status.message()));
}

// EXPECT_OK's check: the status is evaluated once (the argument may have
// effects, such as a future's get()), and printed on failure.
inline ::testing::AssertionResult IsOk(const char* expr, const absl::Status& status) {
  if (status.ok()) return ::testing::AssertionSuccess();
  return ::testing::AssertionFailure() << expr << " is " << status;
}

}  // namespace metaadapt::testing

#define EXPECT_OK(expr) EXPECT_PRED_FORMAT1(::metaadapt::testing::IsOk, ::metaadapt::testing::ToAbsl(expr))
#define ASSERT_OK(expr)                                          \
  do {                                                           \
    const ::absl::Status _s = ::metaadapt::testing::ToAbsl(expr); \
    ASSERT_TRUE(_s.ok()) << _s;                                  \
  } while (0)
#define METAADAPT_TEST_CONCAT_INNER_(a, b) a##b
#define METAADAPT_TEST_CONCAT_(a, b) METAADAPT_TEST_CONCAT_INNER_(a, b)
#define ASSERT_OK_AND_ASSIGN(lhs, expr) \
  METAADAPT_ASSERT_OK_AND_ASSIGN_IMPL_(METAADAPT_TEST_CONCAT_(_statusor_, __LINE__), lhs, expr)
#define METAADAPT_ASSERT_OK_AND_ASSIGN_IMPL_(statusor, lhs, expr) \
  auto statusor = (expr);                                          \
  ASSERT_TRUE(statusor.ok()) << statusor.status();                 \
  lhs = std::move(statusor).value()

#endif  // METAADAPT_TESTS_TESTING_STATUS_MATCHERS_H_
