#include "server/storage/world_model_table.h"

#include "common/hash.h"
#include "common/status.h"
#include "common/time.h"

namespace metaadapt::storage {
namespace {

constexpr char kLatestVersionSql[] = "SELECT IFNULL(MAX(version), 0) FROM world_models";

}  // namespace

void WorldModelTable::Insert(std::shared_ptr<v1::WorldModel> message,
                             std::shared_ptr<const std::string> sheet_png, int64_t now_ns,
                             Store::Done done) {
  Write(
      [message, sheet_png, now_ns](Database& db) -> absl::Status {
        ASSIGN_OR_RETURN(int64_t latest, db.QueryInt(kLatestVersionSql));
        message->set_version(latest + 1);
        *message->mutable_create_time() = ToTimestamp(now_ns);
        const std::string bytes = message->SerializeAsString();
        v1::WorldModel header = *message;
        header.clear_parameters();
        ASSIGN_OR_RETURN(StatementLease q, db.Prepare(
            "INSERT INTO world_models(version, job_id, state_dim, header, model, model_xxh64, "
            "reconstruction_sheet, create_time_ns) VALUES(?, ?, ?, ?, ?, ?, ?, ?)"));
        q->BindInt(1, message->version());
        q->BindText(2, message->provenance().job_id());
        q->BindInt(3, message->state_dim());
        q->BindBlob(4, header.SerializeAsString());
        q->BindBlobNoCopy(5, bytes);
        q->BindInt(6, static_cast<int64_t>(Hash64(bytes)));
        q->BindBlobNoCopy(7, *sheet_png);
        q->BindInt(8, now_ns);
        return q->Run();
      },
      std::move(done));
}

absl::StatusOr<int64_t> WorldModelTable::LatestVersion() {
  int64_t version = 0;
  RETURN_IF_ERROR(Read([&](Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(version, db.QueryInt(kLatestVersionSql));
    return absl::OkStatus();
  }));
  return version;
}

absl::StatusOr<std::optional<StoredWorldModel>> WorldModelTable::Get(int64_t version, bool with_model) {
  std::optional<StoredWorldModel> out;
  RETURN_IF_ERROR(Read([&](Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(StatementLease q, db.Prepare(
        "SELECT header, CASE WHEN ?2 THEN model ELSE NULL END, model_xxh64 FROM world_models "
        "WHERE ?1 = 0 OR version = ?1 ORDER BY version DESC LIMIT 1"));
    q->BindInt(1, version);
    q->BindInt(2, with_model ? 1 : 0);
    ASSIGN_OR_RETURN(bool found, q->Step());
    if (!found) return absl::OkStatus();
    StoredWorldModel& m = out.emplace();
    m.header = std::string(q->ColumnBlob(0));
    m.model = std::string(q->ColumnBlob(1));
    m.xxh64 = static_cast<uint64_t>(q->ColumnInt(2));
    return absl::OkStatus();
  }));
  return out;
}

absl::StatusOr<std::optional<std::string>> WorldModelTable::GetSheet(int64_t version) {
  std::optional<std::string> sheet;
  RETURN_IF_ERROR(Read([&](Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(StatementLease q, db.Prepare(
        "SELECT IFNULL(reconstruction_sheet, x'') FROM world_models "
        "WHERE ?1 = 0 OR version = ?1 ORDER BY version DESC LIMIT 1"));
    q->BindInt(1, version);
    ASSIGN_OR_RETURN(bool found, q->Step());
    if (found) sheet = std::string(q->ColumnBlob(0));
    return absl::OkStatus();
  }));
  return sheet;
}

absl::StatusOr<std::vector<std::string>> WorldModelTable::ListHeaders() {
  std::vector<std::string> out;
  RETURN_IF_ERROR(Read([&](Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(StatementLease q, db.Prepare("SELECT header FROM world_models ORDER BY version DESC"));
    while (true) {
      ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      out.emplace_back(q->ColumnBlob(0));
    }
    return absl::OkStatus();
  }));
  return out;
}

}  // namespace metaadapt::storage
