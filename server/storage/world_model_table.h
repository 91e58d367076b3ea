// Versioned world models (schema v3): for each version the header (the
// WorldModel message without parameters, for listings), the whole
// serialised message with its XXH64 (what GetWorldModel streams, byte for
// byte) and the reconstruction sheet PNG.
//
// Thread safety: thread safe (table.h).
#ifndef METAADAPT_SERVER_STORAGE_WORLD_MODEL_TABLE_H_
#define METAADAPT_SERVER_STORAGE_WORLD_MODEL_TABLE_H_

#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "metaadapt/v1/world_model.pb.h"
#include "server/storage/table.h"

namespace metaadapt::storage {

struct StoredWorldModel {
  std::string header;  // serialized v1::WorldModel without parameters
  std::string model;   // serialized v1::WorldModel, parameters included
  uint64_t xxh64 = 0;  // of `model`, as stored
};

class WorldModelTable : public Table {
 public:
  explicit WorldModelTable(Store* store) : Table(store) {}

  // Inside one writer transaction: assigns message's version (latest + 1)
  // and create_time (now_ns), then stores it with `sheet_png`. `done` on the
  // writer thread after the commit.
  void Insert(std::shared_ptr<v1::WorldModel> message, std::shared_ptr<const std::string> sheet_png,
              int64_t now_ns, Store::Done done);

  // 0 if there is none.
  absl::StatusOr<int64_t> LatestVersion();
  // version 0: the latest. nullopt if there is none. with_model: also the
  // full message (~18 MB), else only the header.
  absl::StatusOr<std::optional<StoredWorldModel>> Get(int64_t version, bool with_model);
  // The reconstruction sheet (empty if none was stored); nullopt if the
  // version does not exist.
  absl::StatusOr<std::optional<std::string>> GetSheet(int64_t version);
  // Serialized headers, newest first.
  absl::StatusOr<std::vector<std::string>> ListHeaders();
};

}  // namespace metaadapt::storage

#endif  // METAADAPT_SERVER_STORAGE_WORLD_MODEL_TABLE_H_
