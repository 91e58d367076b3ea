// Values of the schema that code outside storage/ names: the observation
// kinds of steps.obs_kind, and (from common/sqlite) the durability level of
// the connections.
// Nothing here needs SQLite, so that jobs/ and service/ can include it
// without the SQL layer.
#ifndef METAADAPT_SERVER_STORAGE_TYPES_H_
#define METAADAPT_SERVER_STORAGE_TYPES_H_

#include <cstdint>

#include "common/sqlite/synchronous.h"  // Synchronous, the connections' durability

namespace metaadapt::storage {

// A step's identity that survives restarts, as the importance weights'
// blobs store it: episodes.id << 24 | index. An episode holds at most
// kMaxStepIndex + 1 steps; Record refuses a step beyond.
inline constexpr int kStepIndexBits = 24;
inline constexpr int64_t kMaxStepIndex = (int64_t{1} << kStepIndexBits) - 1;
inline int64_t StepKey(int64_t episode_id, int64_t index) { return (episode_id << kStepIndexBits) | index; }
inline int64_t StepKeyEpisode(int64_t key) { return key >> kStepIndexBits; }
inline int64_t StepKeyIndex(int64_t key) { return key & kMaxStepIndex; }

// Observation kinds as stored in steps.obs_kind and episodes.obs_kind.
enum class ObsKind : int {
  kPng = 1,
  kJpeg = 2,
  kRawRgb8 = 3,
  kFeatures = 4,
};

}  // namespace metaadapt::storage

#endif  // METAADAPT_SERVER_STORAGE_TYPES_H_
