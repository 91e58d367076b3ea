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
  auto sheet = std::make_shared<std::string>(std::move(sheet_png));
  const int64_t now = NowNs();
  std::promise<absl::Status> committed;
  store_->Write(
      [shared, sheet, now](storage::Database& db) -> absl::Status {
        ASSIGN_OR_RETURN(int64_t latest, db.QueryInt("SELECT IFNULL(MAX(version), 0) FROM world_models"));
        shared->set_version(latest + 1);
        *shared->mutable_create_time() = ToTimestamp(now);
        const std::string bytes = shared->SerializeAsString();
        v1::WorldModel header = *shared;
        header.clear_parameters();
        ASSIGN_OR_RETURN(storage::StatementLease q, db.Prepare(
            "INSERT INTO world_models(version, job_id, state_dim, header, model, model_xxh64, "
            "reconstruction_sheet, create_time_ns) VALUES(?, ?, ?, ?, ?, ?, ?, ?)"));
        q->BindInt(1, shared->version());
        q->BindText(2, shared->provenance().job_id());
        q->BindInt(3, shared->state_dim());
        q->BindBlob(4, header.SerializeAsString());
        q->BindBlob(5, bytes);
        q->BindInt(6, static_cast<int64_t>(Hash64(bytes)));
        q->BindBlob(7, *sheet);
        q->BindInt(8, now);
        return q->Run();
      },
      [&committed](const absl::Status& status) { committed.set_value(status); });
  RETURN_IF_ERROR(committed.get_future().get());
  return shared->version();
}

absl::StatusOr<int64_t> WorldModelStore::LatestVersion() {
  int64_t version = 0;
  RETURN_IF_ERROR(store_->Read([&](storage::Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(version, db.QueryInt("SELECT IFNULL(MAX(version), 0) FROM world_models"));
    return absl::OkStatus();
  }));
  return version;
}

absl::Status WorldModelStore::ReadVersion(int64_t version, absl::string_view columns,
                                          const std::function<absl::Status(storage::Statement&)>& row) {
  bool found = false;
  RETURN_IF_ERROR(store_->Read([&](storage::Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(storage::StatementLease q, db.Prepare(absl::StrCat(
        "SELECT ", columns, " FROM world_models WHERE ?1 = 0 OR version = ?1 ORDER BY version DESC LIMIT 1")));
    q->BindInt(1, version);
    ASSIGN_OR_RETURN(found, q->Step());
    return found ? row(*q) : absl::OkStatus();
  }));
  return found ? absl::OkStatus() : NotFound(version);
}

absl::StatusOr<v1::WorldModel> WorldModelStore::GetHeader(int64_t version) {
  v1::WorldModel header;
  RETURN_IF_ERROR(ReadVersion(version, "header", [&](storage::Statement& q) {
    return ParseHeader(q.ColumnBlob(0), version, &header);
  }));
  return header;
}

absl::StatusOr<SerializedWorldModel> WorldModelStore::GetSerialized(int64_t version) {
  SerializedWorldModel out;
  RETURN_IF_ERROR(ReadVersion(version, "header, model, model_xxh64", [&](storage::Statement& q) {
    out.bytes = std::string(q.ColumnBlob(1));
    out.xxh64 = static_cast<uint64_t>(q.ColumnInt(2));
    return ParseHeader(q.ColumnBlob(0), version, &out.header);
  }));
  if (Hash64(out.bytes) != out.xxh64) {
    return absl::DataLossError(absl::StrCat("world model version ", out.header.version(),
                                            ": stored bytes do not match their hash"));
  }
  return out;
}

absl::StatusOr<std::string> WorldModelStore::GetSheet(int64_t version) {
  std::string sheet;
  RETURN_IF_ERROR(ReadVersion(version, "IFNULL(reconstruction_sheet, x'')", [&](storage::Statement& q) {
    sheet = std::string(q.ColumnBlob(0));
    return absl::OkStatus();
  }));
  return sheet;
}

absl::StatusOr<std::vector<v1::WorldModel>> WorldModelStore::List() {
  std::vector<v1::WorldModel> out;
  RETURN_IF_ERROR(store_->Read([&](storage::Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(storage::StatementLease q,
                     db.Prepare("SELECT header FROM world_models ORDER BY version DESC"));
    while (true) {
      ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      RETURN_IF_ERROR(ParseHeader(q->ColumnBlob(0), 0, &out.emplace_back()));
    }
    return absl::OkStatus();
  }));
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
