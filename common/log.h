// A small leveled logger (Abseil 20220623 has no absl/log). Lines go to
// stderr as "I1212 07:06:43.123 file.cc:42] message". Thread safe: one line
// is one write(2).
//
//   METAADAPT_LOG(INFO) << "listening on " << address;
#ifndef METAADAPT_COMMON_LOG_H_
#define METAADAPT_COMMON_LOG_H_

#include <sstream>
#include "absl/strings/string_view.h"

#include "absl/status/statusor.h"

namespace metaadapt {

enum class LogLevel { kDebug = 0, kInfo = 1, kWarning = 2, kError = 3 };

// Messages below the level are dropped. Default kInfo.
void SetLogLevel(LogLevel level);
LogLevel GetLogLevel();
// "debug", "info", "warning", "error".
absl::StatusOr<LogLevel> ParseLogLevel(absl::string_view name);

class LogMessage {
 public:
  LogMessage(LogLevel level, const char* file, int line);
  ~LogMessage();
  LogMessage(const LogMessage&) = delete;
  LogMessage& operator=(const LogMessage&) = delete;
  std::ostream& stream() { return stream_; }

 private:
  LogLevel level_;
  std::ostringstream stream_;
};

// METAADAPT_LOG is an expression, not an if/else, so that `if (x) METAADAPT_LOG(INFO) << y;`
// needs no braces. `&` binds looser than `<<`: the whole line is streamed
// first, then discarded as void.
struct LogVoidify {
  void operator&(std::ostream&) {}
};

}  // namespace metaadapt

#define METAADAPT_LOG_LEVEL_DEBUG ::metaadapt::LogLevel::kDebug
#define METAADAPT_LOG_LEVEL_INFO ::metaadapt::LogLevel::kInfo
#define METAADAPT_LOG_LEVEL_WARNING ::metaadapt::LogLevel::kWarning
#define METAADAPT_LOG_LEVEL_ERROR ::metaadapt::LogLevel::kError

#define METAADAPT_LOG(severity)                                                 \
  (METAADAPT_LOG_LEVEL_##severity < ::metaadapt::GetLogLevel())                 \
      ? (void)0                                                                 \
      : ::metaadapt::LogVoidify() &                                             \
            ::metaadapt::LogMessage(METAADAPT_LOG_LEVEL_##severity, __FILE__, __LINE__).stream()

#endif  // METAADAPT_COMMON_LOG_H_
