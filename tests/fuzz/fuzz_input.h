// Reading structured values from a fuzzer's bytes: each call consumes from
// the front, and an exhausted input reads as zeros and empty strings, so
// every input is a valid (if short) program. A small stand-in for clang's
// FuzzedDataProvider, which gcc builds (the regression runs) do not have.
//
// Thread safety: one thread per FuzzInput; it does not own the bytes.
#ifndef METAADAPT_TESTS_FUZZ_FUZZ_INPUT_H_
#define METAADAPT_TESTS_FUZZ_FUZZ_INPUT_H_

#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>

namespace metaadapt::fuzz {

// Ends the run on a broken invariant: libFuzzer (or the regression driver)
// reports the abort together with the input that caused it.
[[noreturn]] inline void Fail(const char* target, const std::string& what) {
  std::fprintf(stderr, "%s: %s\n", target, what.c_str());
  std::abort();
}

class FuzzInput {
 public:
  FuzzInput(const uint8_t* data, size_t size) : data_(data), size_(size) {}

  bool empty() const { return size_ == 0; }
  size_t remaining() const { return size_; }

  uint8_t Byte() {
    if (size_ == 0) return 0;
    --size_;
    return *data_++;
  }
  // An integer in [lo, hi] (hi - lo < 2^32).
  int64_t Int(int64_t lo, int64_t hi) {
    uint32_t v = 0;
    for (int i = 0; i < 4; ++i) v = (v << 8) | Byte();
    return lo + static_cast<int64_t>(v % static_cast<uint64_t>(hi - lo + 1));
  }
  bool Bool() { return (Byte() & 1) != 0; }
  float Float() {
    uint32_t bits = 0;
    for (int i = 0; i < 4; ++i) bits = (bits << 8) | Byte();
    float f;
    std::memcpy(&f, &bits, sizeof(f));
    return f;
  }
  // Up to max_size bytes, the length read first.
  std::string Bytes(size_t max_size) {
    const size_t n = std::min<size_t>(static_cast<size_t>(Int(0, static_cast<int64_t>(max_size))), size_);
    std::string out(reinterpret_cast<const char*>(data_), n);
    data_ += n;
    size_ -= n;
    return out;
  }
  // Everything left.
  std::string Rest() {
    std::string out(reinterpret_cast<const char*>(data_), size_);
    data_ += size_;
    size_ = 0;
    return out;
  }

 private:
  const uint8_t* data_;
  size_t size_;
};

}  // namespace metaadapt::fuzz

#endif  // METAADAPT_TESTS_FUZZ_FUZZ_INPUT_H_
