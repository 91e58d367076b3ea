// The states of image steps under each world-model version (schema v3,
// step_states): the state cache's rows. Rows are only ever added (INSERT OR
// IGNORE): a cached state never changes.
//
// Thread safety: thread safe (table.h).
#ifndef METAADAPT_SERVER_STORAGE_STEP_STATE_TABLE_H_
#define METAADAPT_SERVER_STORAGE_STEP_STATE_TABLE_H_

#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "server/storage/table.h"

namespace metaadapt::storage {

// What an episode holds and how much of it is cached under a version.
struct EpisodeStateStatus {
  std::string key;                 // the client's episode id
  std::optional<ObsKind> obs_kind;  // nullopt: no step yet
  int width = 0;                   // frames' size (images)
  int height = 0;
  int64_t steps = 0;               // committed steps
  int64_t cached = 0;              // of them, with a state under the version
};

struct CachedState {
  int64_t index = 0;
  std::vector<float> state;
};

class StepStateTable : public Table {
 public:
  explicit StepStateTable(Store* store) : Table(store) {}

  // nullopt if there is no such episode.
  absl::StatusOr<std::optional<EpisodeStateStatus>> Status(int64_t version, int64_t episode_id);

  // Stores rows states[t * dim, (t + 1) * dim) as step t's state, t <
  // count; steps already cached keep theirs. `states` is read on the writer
  // thread (shared ownership keeps it alive). Blocks until committed.
  absl::Status Insert(int64_t version, int64_t episode_id, std::shared_ptr<const float> states,
                      int64_t count, int dim);

  // Steps [from, from + limit) of the episode (limit 0: all), in index
  // order.
  absl::StatusOr<std::vector<CachedState>> Read(int64_t version, int64_t episode_id, int64_t from,
                                                int64_t limit);
};

}  // namespace metaadapt::storage

#endif  // METAADAPT_SERVER_STORAGE_STEP_STATE_TABLE_H_
