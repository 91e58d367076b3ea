// Versioned world models in SQLite (PAPER.md section 1), and the loaded
// models that jobs and the state cache compute with.
//
// Publish() assigns the next version in the writer's transaction and stores
// three forms: the header (the WorldModel message without parameters, for
// listings), the full serialised message with its XXH64 (what
// GetWorldModel streams, byte for byte), and the reconstruction sheet PNG.
//
// Load() parses a version once and keeps it (the last kKeptModels used);
// a LoadedModel's mutex serialises its use, since the layers keep buffers.
//
// Thread safety: all methods are thread safe.
#ifndef METAADAPT_SERVER_JOBS_WORLD_MODEL_STORE_H_
#define METAADAPT_SERVER_JOBS_WORLD_MODEL_STORE_H_

#include <cstdint>
#include <functional>
#include <list>
#include <memory>
#include <string>
#include <vector>

#include "absl/base/thread_annotations.h"
#include "absl/status/statusor.h"
#include "absl/synchronization/mutex.h"
#include "common/thread_pool.h"
#include "common/world_model/world_model.h"
#include "metaadapt/v1/world_model.pb.h"
#include "server/storage/store.h"
#include "server/storage/world_model_table.h"

namespace metaadapt::jobs {

struct LoadedModel {
  int64_t version = 0;
  v1::WorldModel header;
  absl::Mutex mu;  // guards model: one computation at a time
  std::unique_ptr<world_model::WorldModel> model ABSL_PT_GUARDED_BY(mu);
};

struct SerializedWorldModel {
  v1::WorldModel header;
  std::string bytes;  // the whole message, parameters included
  uint64_t xxh64 = 0;
};

class WorldModelStore {
 public:
  // pool: the threads loaded models compute with (not owned; may be null).
  WorldModelStore(storage::Store* store, ThreadPool* pool) : table_(store), pool_(pool) {}

  // message: the full model (version and create_time are set here).
  // Blocks until committed; returns the version.
  absl::StatusOr<int64_t> Publish(v1::WorldModel message, std::string sheet_png);

  // version 0: the latest. NOT_FOUND ("no world model yet: run
  // TrainWorldModel first" / "world model version N not found").
  absl::StatusOr<v1::WorldModel> GetHeader(int64_t version);
  absl::StatusOr<SerializedWorldModel> GetSerialized(int64_t version);
  absl::StatusOr<std::string> GetSheet(int64_t version);
  // Newest first.
  absl::StatusOr<std::vector<v1::WorldModel>> List();
  // 0 if none.
  absl::StatusOr<int64_t> LatestVersion();

  absl::StatusOr<std::shared_ptr<LoadedModel>> Load(int64_t version) ABSL_LOCKS_EXCLUDED(mu_);

 private:
  static constexpr size_t kKeptModels = 2;
  storage::WorldModelTable table_;
  ThreadPool* const pool_;
  absl::Mutex mu_;  // guards loaded_
  std::list<std::shared_ptr<LoadedModel>> loaded_ ABSL_GUARDED_BY(mu_);  // most recent first
};

}  // namespace metaadapt::jobs

#endif  // METAADAPT_SERVER_JOBS_WORLD_MODEL_STORE_H_
