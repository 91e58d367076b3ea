// Wall-clock time as the store keeps it (nanoseconds since the Unix epoch)
// and as the API shows it (google.protobuf.Timestamp).
#ifndef METAADAPT_COMMON_TIME_H_
#define METAADAPT_COMMON_TIME_H_

#include <chrono>
#include <cstdint>

#include <google/protobuf/timestamp.pb.h>

namespace metaadapt {

inline int64_t NowNs() {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}

inline google::protobuf::Timestamp ToTimestamp(int64_t ns) {
  google::protobuf::Timestamp t;
  t.set_seconds(ns / 1000000000);
  t.set_nanos(static_cast<int32_t>(ns % 1000000000));
  return t;
}

}  // namespace metaadapt

#endif  // METAADAPT_COMMON_TIME_H_
