// Small helpers for the benchmarks: repeated measurements, medians, and
// one table row per figure. Benchmarks measure their baseline in the same
// run and print both figures and the ratio (these machines are shared and
// noisy: medians of interleaved repetitions, not single runs).
#ifndef METAADAPT_TESTS_BENCH_BENCH_UTIL_H_
#define METAADAPT_TESTS_BENCH_BENCH_UTIL_H_

#include <sys/wait.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <optional>
#include <string>
#include <vector>

namespace metaadapt::bench {

inline double Median(std::vector<double> values) {
  if (values.empty()) return 0.0;
  std::sort(values.begin(), values.end());
  const size_t n = values.size();
  return n % 2 == 1 ? values[n / 2] : 0.5 * (values[n / 2 - 1] + values[n / 2]);
}

// The q-quantile (0 < q <= 1) by the nearest-rank method; 0 if empty.
inline double Percentile(std::vector<double> values, double q) {
  if (values.empty()) return 0.0;
  std::sort(values.begin(), values.end());
  const size_t rank = std::clamp<size_t>(static_cast<size_t>(std::ceil(q * values.size())), 1, values.size());
  return values[rank - 1];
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

// The value of "key" in one line of flat JSON: a string's contents or a
// number's (or boolean's) text. nullopt if absent.
inline std::optional<std::string> JsonField(const std::string& json, const std::string& key) {
  const std::string needle = "\"" + key + "\"";
  size_t pos = json.find(needle);
  if (pos == std::string::npos) return std::nullopt;
  pos += needle.size();
  while (pos < json.size() && (json[pos] == ' ' || json[pos] == ':')) ++pos;
  if (pos >= json.size()) return std::nullopt;
  std::string out;
  if (json[pos] == '"') {
    for (++pos; pos < json.size() && json[pos] != '"'; ++pos) {
      if (json[pos] == '\\' && pos + 1 < json.size()) ++pos;
      out += json[pos];
    }
    return out;
  }
  while (pos < json.size() && json[pos] != ',' && json[pos] != '}') out += json[pos++];
  while (!out.empty() && out.back() == ' ') out.pop_back();
  return out;
}

inline std::string ShellQuote(const std::string& s) {
  std::string out = "'";
  for (char ch : s) {
    if (ch == '\'') out += "'\\''";
    else out += ch;
  }
  return out + "'";
}

// A baseline script run as a subprocess (the PyTorch baselines): its exit
// code, its whole output, and the last line of it that starts with '{' (the
// script's --json result; warnings may precede it).
struct ScriptRun {
  int exit_code = -1;
  std::string output;
  std::string json;
  // The output's last 400 characters on one line, for a failure message.
  std::string Tail() const {
    std::string tail = output.size() > 400 ? output.substr(output.size() - 400) : output;
    std::replace(tail.begin(), tail.end(), '\n', ' ');
    return tail;
  }
};

// `command` is run by the shell, with stderr merged into stdout.
inline ScriptRun RunScript(const std::string& command) {
  ScriptRun run;
  std::fflush(stdout);
  FILE* pipe = popen((command + " 2>&1").c_str(), "r");
  if (pipe == nullptr) {
    run.output = "popen failed";
    return run;
  }
  char buffer[4096];
  while (std::fgets(buffer, sizeof(buffer), pipe) != nullptr) run.output += buffer;
  const int status = pclose(pipe);
  run.exit_code = WIFEXITED(status) ? WEXITSTATUS(status) : -1;
  size_t begin = 0;
  while (begin < run.output.size()) {
    size_t end = run.output.find('\n', begin);
    if (end == std::string::npos) end = run.output.size();
    if (run.output[begin] == '{') run.json = run.output.substr(begin, end - begin);
    begin = end + 1;
  }
  return run;
}

}  // namespace metaadapt::bench

#endif  // METAADAPT_TESTS_BENCH_BENCH_UTIL_H_
