// Small helpers for the benchmarks: repeated measurements, medians, and
// one table row per figure. Benchmarks measure their baseline in the same
// run and print both figures and the ratio (these machines are shared and
// noisy: medians of interleaved repetitions, not single runs).
#ifndef METAADAPT_TESTS_BENCH_BENCH_UTIL_H_
#define METAADAPT_TESTS_BENCH_BENCH_UTIL_H_

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <string>
#include <vector>

namespace metaadapt::bench {

inline double Median(std::vector<double> values) {
  if (values.empty()) return 0.0;
  std::sort(values.begin(), values.end());
  const size_t n = values.size();
  return n % 2 == 1 ? values[n / 2] : 0.5 * (values[n / 2 - 1] + values[n / 2]);
}

inline double Seconds(std::chrono::steady_clock::duration d) {
  return std::chrono::duration<double>(d).count();
}

inline std::string Join(const std::vector<double>& values, const char* format = "%.0f") {
  std::string out;
  char buffer[64];
  for (size_t i = 0; i < values.size(); ++i) {
    std::snprintf(buffer, sizeof(buffer), format, values[i]);
    if (i > 0) out += " ";
    out += buffer;
  }
  return out;
}

}  // namespace metaadapt::bench

#endif  // METAADAPT_TESTS_BENCH_BENCH_UTIL_H_
