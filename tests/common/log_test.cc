#include "common/log.h"

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "tests/testing/status_matchers.h"

namespace metaadapt {
namespace {

int Touch(int* counter) { return ++*counter; }

TEST(LogTest, MessagesBelowTheLevelAreNotEvenFormatted) {
  SetLogLevel(LogLevel::kWarning);
  int evaluated = 0;
  METAADAPT_LOG(INFO) << "hidden " << Touch(&evaluated);
  EXPECT_EQ(evaluated, 0);
  METAADAPT_LOG(ERROR) << "shown " << Touch(&evaluated);
  EXPECT_EQ(evaluated, 1);
  // Usable as the statement of an unbraced if (an expression, no dangling else).
  if (evaluated == 1) METAADAPT_LOG(ERROR) << "branch " << Touch(&evaluated);
  else
    Touch(&evaluated);
  EXPECT_EQ(evaluated, 2);
  SetLogLevel(LogLevel::kInfo);
}

TEST(LogTest, LevelsParseByNameAndUnknownNamesAreRefused) {
  EXPECT_EQ(ParseLogLevel("debug").value(), LogLevel::kDebug);
  EXPECT_EQ(ParseLogLevel("WARNING").value(), LogLevel::kWarning);
  EXPECT_THAT(ParseLogLevel("loud"),
              testing::StatusIs(absl::StatusCode::kInvalidArgument, ::testing::HasSubstr("'loud'")));
}

}  // namespace
}  // namespace metaadapt
