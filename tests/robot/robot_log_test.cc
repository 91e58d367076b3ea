// The robot client's pairing of frames with commands (against a plain
// search written here) and the parsing of its logs: no server, no network.
#include <algorithm>
#include <filesystem>
#include <fstream>
#include <random>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "absl/strings/str_cat.h"
#include "client/robot/robot_log.h"
#include "tests/robot/command_reference.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::testing {
namespace {

using ::metaadapt::robot::Command;
using ::testing::HasSubstr;

TEST(PairFramesTest, EachFrameTakesTheCommandInForceWithinTheTolerance) {
  std::mt19937 rng(5);
  std::uniform_int_distribution<int64_t> jitter(-8 * kMs, 8 * kMs);
  std::vector<Command> commands;
  for (int i = 0; i < 200; ++i) {
    if (i >= 80 && i < 95) continue;  // a gap: the link dropped commands
    commands.push_back({1000 * kMs + i * 33 * kMs + jitter(rng), i % 5});
  }
  std::sort(commands.begin(), commands.end(),
            [](const Command& a, const Command& b) { return a.timestamp_ns < b.timestamp_ns; });
  std::vector<int64_t> frames;
  for (int i = 0; i < 220; ++i) frames.push_back(990 * kMs + i * 30 * kMs);  // 33 fps, from before the first command
  const int64_t tolerance = 40 * kMs;
  const robot::Pairing pairing = robot::PairFrames(frames, commands, tolerance);
  size_t k = 0;
  int64_t dropped = 0;
  for (size_t f = 0; f < frames.size(); ++f) {
    const int expected = Expected(commands, frames[f], tolerance);
    if (expected < 0) {
      ++dropped;
      continue;
    }
    ASSERT_LT(k, pairing.frame.size());
    EXPECT_EQ(pairing.frame[k], f);
    EXPECT_EQ(pairing.command[k], static_cast<size_t>(expected)) << "frame " << f;
    ++k;
  }
  EXPECT_EQ(k, pairing.frame.size());
  EXPECT_EQ(pairing.dropped, dropped);
  EXPECT_GT(dropped, 10) << "the first frame, the gap and the tail";
  EXPECT_GT(pairing.offset_p99_ms, pairing.offset_p50_ms);
  EXPECT_LE(pairing.offset_p99_ms, 40.0);
  EXPECT_THAT(robot::Describe(pairing, tolerance), HasSubstr(absl::StrCat("dropped ", dropped, " (no command within 40 ms)")));
}

TEST(RobotLogTest, MalformedRowsAreRefusedNamingTheFileAndLine) {
  const std::string dir = MakeTempDir("metaadapt-robot-log");
  std::ofstream(dir + "/commands.csv") << "timestamp_ns,action\n100,1\n200,x\n";
  EXPECT_THAT(robot::ReadCommands(dir + "/commands.csv").status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("line 3: expected timestamp_ns,action")));
  std::ofstream(dir + "/takeovers.csv") << "100,START,bumper\n200,STOP\n";
  EXPECT_THAT(robot::ReadTakeovers(dir + "/takeovers.csv").status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("line 2")));
  std::ofstream(dir + "/ok.csv") << "300,2\n100,1\n";
  ASSERT_OK_AND_ASSIGN(std::vector<Command> sorted, robot::ReadCommands(dir + "/ok.csv"));
  ASSERT_EQ(sorted.size(), 2u);
  EXPECT_EQ(sorted[0].timestamp_ns, 100);
  std::filesystem::remove_all(dir);
}

}  // namespace
}  // namespace metaadapt::testing
