#include "server/jobs/world_model_store.h"

#include <future>
#include <utility>

#include "absl/strings/str_cat.h"
#include "common/hash.h"
#include "common/status.h"
#include "common/time.h"

namespace metaadapt::jobs {
namespace {

absl::Status ParseHeader(absl::string_view blob, int64_t version, v1::WorldModel* header) {
  if (!header->ParseFromArray(blob.data(), static_cast<int>(blob.size()))) {
    return absl::DataLossError(absl::StrCat("world model header of version ", version, " is corrupt"));
  }
  return absl::OkStatus();
}

absl::Status NotFound(int64_t version) {
  return absl::NotFoundError(version == 0
                                 ? std::string("no world model yet: run TrainWorldModel first")
                                 : absl::StrCat("world model version ", version, " not found"));
}

}  // namespace

absl::StatusOr<int64_t> WorldModelStore::Publish(v1::WorldModel message, std::string sheet_png) {
  auto shared = std::make_shared<v1::WorldModel>(std::move(message));
  auto sheet = std::make_shared<const std::string>(std::move(sheet_png));
  std::promise<absl::Status> committed;
  table_.Insert(shared, sheet, NowNs(),
                [&committed](const absl::Status& status) { committed.set_value(status); });
  RETURN_IF_ERROR(committed.get_future().get());
  return shared->version();
}

absl::StatusOr<int64_t> WorldModelStore::LatestVersion() { return table_.LatestVersion(); }

absl::StatusOr<v1::WorldModel> WorldModelStore::GetHeader(int64_t version) {
  ASSIGN_OR_RETURN(std::optional<storage::StoredWorldModel> stored, table_.Get(version, false));
  if (!stored.has_value()) return NotFound(version);
  v1::WorldModel header;
  RETURN_IF_ERROR(ParseHeader(stored->header, version, &header));
  return header;
}

absl::StatusOr<SerializedWorldModel> WorldModelStore::GetSerialized(int64_t version) {
  ASSIGN_OR_RETURN(std::optional<storage::StoredWorldModel> stored, table_.Get(version, true));
  if (!stored.has_value()) return NotFound(version);
  SerializedWorldModel out;
  RETURN_IF_ERROR(ParseHeader(stored->header, version, &out.header));
  out.bytes = std::move(stored->model);
  out.xxh64 = stored->xxh64;
  if (Hash64(out.bytes) != out.xxh64) {
    return absl::DataLossError(absl::StrCat("world model version ", out.header.version(),
                                            ": stored bytes do not match their hash"));
  }
  return out;
}

absl::StatusOr<std::string> WorldModelStore::GetSheet(int64_t version) {
  ASSIGN_OR_RETURN(std::optional<std::string> sheet, table_.GetSheet(version));
  if (!sheet.has_value()) return NotFound(version);
  return *std::move(sheet);
}

absl::StatusOr<std::vector<v1::WorldModel>> WorldModelStore::List() {
  ASSIGN_OR_RETURN(std::vector<std::string> headers, table_.ListHeaders());
  std::vector<v1::WorldModel> out(headers.size());
  for (size_t i = 0; i < headers.size(); ++i) RETURN_IF_ERROR(ParseHeader(headers[i], 0, &out[i]));
  return out;
}

absl::StatusOr<std::shared_ptr<LoadedModel>> WorldModelStore::Load(int64_t version) {
  if (version == 0) {
    ASSIGN_OR_RETURN(version, LatestVersion());
    if (version == 0) return NotFound(0);
  }
  {
    absl::MutexLock lock(&mu_);
    for (auto it = loaded_.begin(); it != loaded_.end(); ++it) {
      if ((*it)->version == version) {
        std::shared_ptr<LoadedModel> found = *it;
        loaded_.erase(it);
        loaded_.push_front(found);
        return found;
      }
    }
  }
  // Parsed outside the lock: a full model is ~18 MB.
  ASSIGN_OR_RETURN(SerializedWorldModel serialized, GetSerialized(version));
  v1::WorldModel message;
  if (!message.ParseFromString(serialized.bytes)) {
    return absl::DataLossError(absl::StrCat("world model version ", version, " does not parse"));
  }
  ASSIGN_OR_RETURN(world_model::WorldModel model, world_model::WorldModel::FromProto(message, pool_));
  auto loaded = std::make_shared<LoadedModel>();
  loaded->version = message.version();
  loaded->header = serialized.header;
  loaded->model = std::make_unique<world_model::WorldModel>(std::move(model));
  absl::MutexLock lock(&mu_);
  for (const std::shared_ptr<LoadedModel>& m : loaded_) {
    if (m->version == loaded->version) return m;  // another thread loaded it meanwhile
  }
  loaded_.push_front(loaded);
  if (loaded_.size() > kKeptModels) loaded_.pop_back();
  return loaded;
}

}  // namespace metaadapt::jobs
