#include "client/lib/spool.h"

#include "absl/strings/str_cat.h"
#include "common/log.h"
#include "common/status.h"
#include "common/sqlite/file_lock.h"
#include "common/sqlite/sqlite.h"

namespace metaadapt::client {
namespace {

constexpr char kSchema[] = R"sql(
CREATE TABLE IF NOT EXISTS episodes (
  seq INTEGER PRIMARY KEY,
  episode_id TEXT NOT NULL UNIQUE,
  start BLOB NOT NULL,
  steps_added INTEGER NOT NULL DEFAULT 0,
  overrides_added INTEGER NOT NULL DEFAULT 0,
  end_added INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS messages (
  id INTEGER PRIMARY KEY,
  episode_id TEXT NOT NULL,
  kind INTEGER NOT NULL,
  ordinal INTEGER NOT NULL,
  bytes INTEGER NOT NULL,
  request BLOB NOT NULL
);
-- Acks delete a prefix of one episode's steps or overrides.
CREATE INDEX IF NOT EXISTS messages_by_episode ON messages(episode_id, kind, ordinal);
)sql";

}  // namespace

absl::StatusOr<std::unique_ptr<Spool>> Spool::Open(const SpoolOptions& options) {
  if (options.path.empty()) return absl::InvalidArgumentError("spool: path is empty");
  if (options.max_bytes <= 0) return absl::InvalidArgumentError("spool: max_bytes must be positive");
  absl::StatusOr<storage::FileLock> lock = storage::FileLock::Acquire(options.path + ".lock");
  if (!lock.ok()) return Annotate(lock.status(), absl::StrCat("spool '", options.path, "' is in use"));
  std::unique_ptr<Spool> spool(new Spool(options));
  storage::OpenOptions open;
  open.synchronous = options.sync_every_message ? storage::Synchronous::kFull : storage::Synchronous::kNormal;
  absl::MutexLock guard(&spool->mu_);
  ASSIGN_OR_RETURN(spool->db_, storage::Database::Open(options.path, open));
  RETURN_IF_ERROR(spool->db_->Exec(kSchema));
  ASSIGN_OR_RETURN(spool->bytes_, spool->db_->QueryInt("SELECT COALESCE(SUM(bytes), 0) FROM messages"));
  spool->lock_ = std::make_unique<storage::FileLock>(*std::move(lock));
  return spool;
}

Spool::Spool(SpoolOptions options) : options_(std::move(options)) {}
Spool::~Spool() = default;

absl::Status Spool::Load(std::vector<Episode>* episodes, std::vector<Message>* messages) {
  absl::MutexLock guard(&mu_);
  storage::Database& db = *db_;
  ASSIGN_OR_RETURN(storage::ReadTransaction read, storage::ReadTransaction::Begin(db));
  {
    ASSIGN_OR_RETURN(storage::StatementLease q,
                     db.Prepare("SELECT start, steps_added, overrides_added, end_added FROM episodes ORDER BY seq"));
    while (true) {
      ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      Episode e;
      if (!e.start.ParseFromString(std::string(q->ColumnBlob(0)))) {
        return absl::DataLossError(absl::StrCat("spool '", options_.path, "': an episode's start does not parse"));
      }
      e.steps_added = q->ColumnInt(1);
      e.overrides_added = q->ColumnInt(2);
      e.end_added = q->ColumnInt(3) != 0;
      episodes->push_back(std::move(e));
    }
  }
  ASSIGN_OR_RETURN(storage::StatementLease q,
                   db.Prepare("SELECT id, episode_id, kind, ordinal, bytes FROM messages ORDER BY id"));
  while (true) {
    ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) break;
    Message m;
    m.id = q->ColumnInt(0);
    m.episode_id = std::string(q->ColumnText(1));
    m.kind = static_cast<Kind>(q->ColumnInt(2));
    m.ordinal = q->ColumnInt(3);
    m.bytes = q->ColumnInt(4);
    messages->push_back(std::move(m));
  }
  return absl::OkStatus();
}

absl::Status Spool::AddEpisode(const v1::EpisodeStart& start) {
  absl::MutexLock guard(&mu_);
  ASSIGN_OR_RETURN(storage::StatementLease q,
                   db_->Prepare("INSERT INTO episodes (episode_id, start) VALUES (?1, ?2)"));
  q->BindText(1, start.episode_id());
  q->BindBlob(2, start.SerializeAsString());
  absl::Status status = q->Run();
  if (!status.ok()) return Annotate(status, absl::StrCat("spool: episode '", start.episode_id(), "'"));
  return absl::OkStatus();
}

absl::StatusOr<int64_t> Spool::Add(Kind kind, const std::string& episode_id, int64_t ordinal,
                                   const v1::RecordRequest& request) {
  const std::string payload = request.SerializeAsString();
  const int64_t bytes = static_cast<int64_t>(payload.size());
  absl::MutexLock guard(&mu_);
  if (kind == Kind::kStep && bytes_ + bytes > options_.max_bytes) {
    // Logged once per refusal run, not once per frame: a robot at 30 fps
    // against a full spool would otherwise fill its log instead.
    if (refused_++ % 1000 == 0) {
      METAADAPT_LOG(WARNING) << "spool '" << options_.path << "' is full (" << bytes_ << " of " << options_.max_bytes
                             << " bytes unacknowledged): refusing step " << ordinal << " of episode '" << episode_id
                             << "'; the oldest data is kept and uploads first (" << refused_
                             << " steps refused so far)";
    }
    return absl::ResourceExhaustedError(absl::StrCat("spool '", options_.path, "': full (", bytes_, " of ",
                                                     options_.max_bytes, " bytes unacknowledged); step ", ordinal,
                                                     " of episode '", episode_id, "' refused"));
  }
  storage::Database& db = *db_;
  ASSIGN_OR_RETURN(storage::Transaction txn, storage::Transaction::Begin(db));
  {
    ASSIGN_OR_RETURN(storage::StatementLease q,
                     db.Prepare("INSERT INTO messages (episode_id, kind, ordinal, bytes, request) "
                                "VALUES (?1, ?2, ?3, ?4, ?5)"));
    q->BindText(1, episode_id);
    q->BindInt(2, static_cast<int64_t>(kind));
    q->BindInt(3, ordinal);
    q->BindInt(4, bytes);
    q->BindBlobNoCopy(5, payload);
    RETURN_IF_ERROR(q->Run());
  }
  const int64_t id = db.LastInsertRowId();
  {
    const char* sql = kind == Kind::kStep       ? "UPDATE episodes SET steps_added = ?2 WHERE episode_id = ?1"
                      : kind == Kind::kOverride ? "UPDATE episodes SET overrides_added = ?2 WHERE episode_id = ?1"
                                                : "UPDATE episodes SET end_added = ?2 WHERE episode_id = ?1";
    ASSIGN_OR_RETURN(storage::StatementLease q, db.Prepare(sql));
    q->BindText(1, episode_id);
    q->BindInt(2, kind == Kind::kEnd ? 1 : ordinal + 1);
    RETURN_IF_ERROR(q->Run());
    if (db.Changes() != 1) {
      return absl::FailedPreconditionError(
          absl::StrCat("spool '", options_.path, "': episode '", episode_id, "' is not held"));
    }
  }
  RETURN_IF_ERROR(txn.Commit());
  bytes_ += bytes;
  return id;
}

absl::StatusOr<v1::RecordRequest> Spool::Read(int64_t id) {
  absl::MutexLock guard(&mu_);
  ASSIGN_OR_RETURN(storage::StatementLease q, db_->Prepare("SELECT request FROM messages WHERE id = ?1"));
  q->BindInt(1, id);
  ASSIGN_OR_RETURN(bool row, q->Step());
  if (!row) return absl::NotFoundError(absl::StrCat("spool '", options_.path, "': no message ", id));
  v1::RecordRequest request;
  const absl::string_view blob = q->ColumnBlob(0);
  if (!request.ParseFromArray(blob.data(), static_cast<int>(blob.size()))) {
    return absl::DataLossError(absl::StrCat("spool '", options_.path, "': message ", id, " does not parse"));
  }
  return request;
}

absl::Status Spool::Acknowledge(const std::string& episode_id, int64_t committed_steps,
                               int64_t committed_overrides, bool ended) {
  absl::MutexLock guard(&mu_);
  storage::Database& db = *db_;
  ASSIGN_OR_RETURN(storage::Transaction txn, storage::Transaction::Begin(db));
  int64_t freed = 0;
  auto drain = [&](storage::StatementLease& q) -> absl::Status {
    while (true) {
      ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) return absl::OkStatus();
      freed += q->ColumnInt(0);
    }
  };
  if (ended) {
    {
      ASSIGN_OR_RETURN(storage::StatementLease q,
                       db.Prepare("DELETE FROM messages WHERE episode_id = ?1 RETURNING bytes"));
      q->BindText(1, episode_id);
      RETURN_IF_ERROR(drain(q));
    }
    ASSIGN_OR_RETURN(storage::StatementLease q, db.Prepare("DELETE FROM episodes WHERE episode_id = ?1"));
    q->BindText(1, episode_id);
    RETURN_IF_ERROR(q->Run());
  } else {
    ASSIGN_OR_RETURN(storage::StatementLease q,
                     db.Prepare("DELETE FROM messages WHERE episode_id = ?1 AND "
                                "((kind = 1 AND ordinal < ?2) OR (kind = 2 AND ordinal < ?3)) RETURNING bytes"));
    q->BindText(1, episode_id);
    q->BindInt(2, committed_steps);
    q->BindInt(3, committed_overrides);
    RETURN_IF_ERROR(drain(q));
  }
  RETURN_IF_ERROR(txn.Commit());
  bytes_ -= freed;
  return absl::OkStatus();
}

int64_t Spool::bytes() const {
  absl::MutexLock guard(&mu_);
  return bytes_;
}

int64_t Spool::refused() const {
  absl::MutexLock guard(&mu_);
  return refused_;
}

}  // namespace metaadapt::client
