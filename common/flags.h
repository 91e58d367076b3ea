// Command-line set-up shared by every metaadapt binary.
//
//   int main(int argc, char** argv) {
//     metaadapt::InitFlagsUsage("metaadapt-server: ...");
//     absl::ParseCommandLine(argc, argv);
//
// Abseil's --help lists only the flags defined in a file named after the
// program (metaadapt-server.cc), so for binaries whose flags live in main.cc
// it printed "No flags matched". InitFlagsUsage makes --help and
// --helpshort list the project's own flags (every file outside Abseil);
// --helpfull still lists Abseil's too.
#ifndef METAADAPT_COMMON_FLAGS_H_
#define METAADAPT_COMMON_FLAGS_H_

#include "absl/flags/usage.h"
#include "absl/flags/usage_config.h"
#include "absl/strings/match.h"
#include "absl/strings/string_view.h"

namespace metaadapt {

// True for a flag defined in this project (not in Abseil itself).
inline bool IsProjectFlagFile(absl::string_view path) {
  return !absl::StrContains(path, "absl/");
}

inline void InitFlagsUsage(absl::string_view usage) {
  absl::SetProgramUsageMessage(usage);
  absl::FlagsUsageConfig config;
  config.contains_help_flags = IsProjectFlagFile;
  config.contains_helpshort_flags = IsProjectFlagFile;
  absl::SetFlagsUsageConfig(config);
}

}  // namespace metaadapt

#endif  // METAADAPT_COMMON_FLAGS_H_
