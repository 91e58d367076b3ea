// A stable 64-bit content hash (XXH64). Stable across processes, builds and
// machines, which absl::Hash is not: the store keeps these in SQLite to
// recognise a resent step after a restart.
#ifndef METAADAPT_COMMON_HASH_H_
#define METAADAPT_COMMON_HASH_H_

#include <cstddef>
#include <cstdint>
#include "absl/strings/string_view.h"

namespace metaadapt {

// XXH64 of size bytes at data. Thread safe, no allocation.
uint64_t Hash64(const void* data, size_t size, uint64_t seed = 0);
inline uint64_t Hash64(absl::string_view bytes, uint64_t seed = 0) {
  return Hash64(bytes.data(), bytes.size(), seed);
}

// Incremental form: feed fields one by one, each framed by its length, so
// that ("ab","c") and ("a","bc") differ.
class HashBuilder {
 public:
  HashBuilder& Add(absl::string_view bytes);
  HashBuilder& Add(int64_t value);
  uint64_t Finish() const { return state_; }

 private:
  uint64_t state_ = 0x6d657461616461ULL;  // "metaada"
};

}  // namespace metaadapt

#endif  // METAADAPT_COMMON_HASH_H_
