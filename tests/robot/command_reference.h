// The reference the robot client's frame/command pairing is checked
// against: the command in force at a time, by a plain linear search.
#ifndef METAADAPT_TESTS_ROBOT_COMMAND_REFERENCE_H_
#define METAADAPT_TESTS_ROBOT_COMMAND_REFERENCE_H_

#include <cstdint>
#include <vector>

#include "client/robot/robot_log.h"

namespace metaadapt::testing {

inline constexpr int64_t kMs = 1'000'000;

// The command in force at t: the latest at or before t within tolerance,
// by a linear search (the reference for PairFrames).
inline int Expected(const std::vector<robot::Command>& commands, int64_t t, int64_t tolerance) {
  int best = -1;
  for (size_t i = 0; i < commands.size(); ++i) {
    if (commands[i].timestamp_ns <= t) best = static_cast<int>(i);
  }
  return best >= 0 && t - commands[best].timestamp_ns <= tolerance ? best : -1;
}

}  // namespace metaadapt::testing

#endif  // METAADAPT_TESTS_ROBOT_COMMAND_REFERENCE_H_
