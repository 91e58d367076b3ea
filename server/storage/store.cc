#include "server/storage/store.h"

#include <sqlite3.h>
#include <sys/stat.h>

#include <chrono>
#include <filesystem>
#include <future>

#include "absl/strings/str_cat.h"
#include "common/log.h"
#include "common/observation.h"
#include "common/status.h"
#include "common/time.h"
#include "server/storage/schema.h"
#include "common/sqlite/sqlite.h"

namespace metaadapt::storage {
namespace {

std::string SerializeLabels(const google::protobuf::Map<std::string, std::string>& labels) {
  v1::Task holder;  // any message with a labels map; only the map is kept
  *holder.mutable_labels() = labels;
  std::string out;
  holder.SerializeToString(&out);
  return out;
}

google::protobuf::Map<std::string, std::string> ParseLabels(absl::string_view blob) {
  v1::Task holder;
  holder.ParseFromArray(blob.data(), static_cast<int>(blob.size()));
  return holder.labels();
}

int64_t FileSize(const std::string& path) {
  struct stat st;
  return ::stat(path.c_str(), &st) == 0 ? static_cast<int64_t>(st.st_size) : 0;
}

v1::ImageEncoding EncodingOf(ObsKind kind) {
  switch (kind) {
    case ObsKind::kPng: return v1::IMAGE_ENCODING_PNG;
    case ObsKind::kJpeg: return v1::IMAGE_ENCODING_JPEG;
    case ObsKind::kRawRgb8: return v1::IMAGE_ENCODING_RAW_RGB8;
    default: return v1::IMAGE_ENCODING_UNSPECIFIED;
  }
}

}  // namespace

class Store::ReaderLease {
 public:
  ReaderLease(Store* store, std::unique_ptr<Database> db) : store_(store), db_(std::move(db)) {}
  ReaderLease(ReaderLease&&) = default;
  ~ReaderLease() {
    if (db_ != nullptr) store_->ReleaseReader(std::move(db_));
  }
  Database& operator*() const { return *db_; }
  Database* operator->() const { return db_.get(); }

 private:
  Store* store_;
  std::unique_ptr<Database> db_;
};

absl::StatusOr<std::unique_ptr<Store>> Store::Open(const StoreOptions& options) {
  std::unique_ptr<Store> store(new Store(options));
  RETURN_IF_ERROR(store->Init());
  return store;
}

absl::Status Store::Init() {
  const std::filesystem::path parent = std::filesystem::path(options_.path).parent_path();
  if (!parent.empty()) {
    std::error_code ec;
    std::filesystem::create_directories(parent, ec);
    if (ec) {
      return absl::FailedPreconditionError(
          absl::StrCat("db: cannot create directory '", parent.string(), "': ", ec.message()));
    }
  }
  // Before the first connection: a second server must not even migrate a
  // database that another one serves.
  ASSIGN_OR_RETURN(lock_, FileLock::Acquire(options_.path + ".lock"));
  OpenOptions open;
  open.synchronous = options_.synchronous;
  // Errors here are the operator's to fix (a corrupt or unwritable file):
  // name the file.
  const std::string what = absl::StrCat("db '", options_.path, "'");
  absl::StatusOr<std::unique_ptr<Database>> db = Database::Open(options_.path, open);
  if (!db.ok()) return Annotate(db.status(), what);
  writer_db_ = *std::move(db);
  if (absl::Status migrated = Migrate(*writer_db_); !migrated.ok()) return Annotate(migrated, what);
  ASSIGN_OR_RETURN(int64_t max_episode, writer_db_->QueryInt("SELECT IFNULL(MAX(id), 0) FROM episodes"));
  next_episode_id_.store(max_episode + 1);
  {
    ASSIGN_OR_RETURN(StatementLease q, writer_db_->Prepare(
        "SELECT id, name, split, action_count, labels, create_time_ns FROM tasks"));
    absl::MutexLock lock(&tasks_mu_);
    while (true) {
      ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      TaskRecord record;
      record.id = q->ColumnInt(0);
      record.task.set_name(std::string(q->ColumnText(1)));
      record.task.set_split(static_cast<v1::Split>(q->ColumnInt(2)));
      record.task.set_action_count(static_cast<int32_t>(q->ColumnInt(3)));
      *record.task.mutable_labels() = ParseLabels(q->ColumnBlob(4));
      *record.task.mutable_create_time() = ToTimestamp(q->ColumnInt(5));
      task_names_[record.id] = record.task.name();
      tasks_[record.task.name()] = std::move(record);
    }
  }
  if (options_.background_checkpoint) {
    absl::StatusOr<std::unique_ptr<Database>> checkpointer = Database::Open(options_.path, open);
    if (!checkpointer.ok()) return Annotate(checkpointer.status(), what);
    checkpoint_db_ = *std::move(checkpointer);
    // Replaces SQLite's automatic checkpoint on the writer connection (which
    // is itself a wal hook): from here on only the checkpointer folds the
    // WAL back.
    sqlite3_wal_hook(writer_db_->raw(), &Store::OnWalCommit, this);
    checkpoint_thread_ = std::thread([this] { CheckpointerLoop(); });
  } else {
    sqlite3_wal_autocheckpoint(writer_db_->raw(), options_.checkpoint_wal_pages);
  }
  start_time_ns_ = NowNs();
  writer_thread_ = std::thread([this] { WriterLoop(); });
  return absl::OkStatus();
}

int Store::OnWalCommit(void* arg, sqlite3* /*db*/, const char* /*schema*/, int wal_pages) {
  Store* store = static_cast<Store*>(arg);
  const bool restarted = wal_pages < store->wal_frames_;
  store->wal_frames_ = wal_pages;
  absl::MutexLock lock(&store->checkpoint_mu_);
  if (restarted) {
    ++store->wal_generation_;
    store->checkpoint_copied_frames_ = 0;
  }
  if (wal_pages - store->checkpoint_copied_frames_ >= store->options_.checkpoint_wal_pages) {
    store->checkpoint_wanted_ = true;
  }
  if (wal_pages >= store->options_.wal_cap_pages) store->checkpoint_wanted_ = store->restart_wanted_ = true;
  return SQLITE_OK;
}

void Store::CheckpointerLoop() {
  // After a checkpoint that could not copy the whole WAL (a reader's
  // snapshot still needs its end, or the disk is full), the next commit
  // may ask again at once; wait this long first rather than spin.
  constexpr absl::Duration kRetryPause = absl::Milliseconds(100);
  // A RESTART holds the writer while it waits for readers to leave the WAL:
  // it waits at most kRestartWaitMs (the connection's busy timeout, which
  // only RESTART uses), and after one that gave up (a long read, such as a
  // training job's), the next comes kRestartBackoff later.
  constexpr int kRestartWaitMs = 100;
  constexpr int64_t kRestartBackoffNs = 5'000'000'000;
  sqlite3_busy_timeout(checkpoint_db_->raw(), kRestartWaitMs);
  int64_t next_restart_ns = 0;
  bool pause = false;
  bool failing = false;
  while (true) {
    int64_t generation = 0;
    bool restart = false;
    {
      absl::MutexLock lock(&checkpoint_mu_);
      if (pause) {
        checkpoint_mu_.AwaitWithTimeout(absl::Condition(&checkpoint_stopping_), kRetryPause);
      }
      checkpoint_mu_.Await(absl::Condition(
          +[](Store* s) ABSL_EXCLUSIVE_LOCKS_REQUIRED(s->checkpoint_mu_) {
            return s->checkpoint_wanted_ || s->checkpoint_stopping_;
          },
          this));
      if (checkpoint_stopping_) return;
      checkpoint_wanted_ = false;
      restart = restart_wanted_ && NowNs() >= next_restart_ns;
      if (restart) {
        restart_wanted_ = false;
        // The writer stops before its next batch: SQLite's busy handler
        // polls for the write lock, and a writer that never pauses would
        // leave it no moment to take it.
        restart_pending_ = true;
      }
      generation = wal_generation_;
    }
    // PASSIVE copies what no reader still needs, without the write lock:
    // the writer keeps committing meanwhile. RESTART, at the cap, takes
    // the write lock (waiting for the writer's transaction), copies the
    // rest, and waits for the readers to leave the WAL, so that the
    // writer's next transaction starts it over: what ingest waits for.
    const int64_t began = NowNs();
    int wal_frames = 0;
    int copied_frames = 0;
    const int rc = sqlite3_wal_checkpoint_v2(checkpoint_db_->raw(), nullptr,
                                             restart ? SQLITE_CHECKPOINT_RESTART : SQLITE_CHECKPOINT_PASSIVE,
                                             &wal_frames, &copied_frames);
    // A PASSIVE checkpoint that the writer overtook (it committed during the
    // copy) does not flush the database file; SQLite leaves that to the one
    // that catches up, which at the cap is the RESTART, holding the writer.
    // Flush here instead, beside the writer, so that the RESTART finds
    // little left to flush.
    if (rc == SQLITE_OK && !restart && copied_frames > 0 && copied_frames < wal_frames) {
      sqlite3_file* file = nullptr;
      if (sqlite3_file_control(checkpoint_db_->raw(), "main", SQLITE_FCNTL_FILE_POINTER, &file) == SQLITE_OK &&
          file != nullptr && file->pMethods != nullptr) {
        (void)file->pMethods->xSync(file, options_.synchronous == Synchronous::kFull ? SQLITE_SYNC_FULL
                                                                                      : SQLITE_SYNC_NORMAL);
      }
    }
    const double ms = static_cast<double>(NowNs() - began) / 1e6;
    pause = rc != SQLITE_OK || copied_frames < wal_frames;
    {
      absl::MutexLock lock(&checkpoint_mu_);
      if (restart) restart_pending_ = false;
      // Frame numbers count from the WAL's start: from before a restart
      // they say nothing.
      if (rc == SQLITE_OK && generation == wal_generation_) checkpoint_copied_frames_ = copied_frames;
      // Not done (a reader stayed past the wait): again, after the backoff.
      if (restart && (rc != SQLITE_OK || copied_frames < wal_frames)) {
        restart_wanted_ = true;
        next_restart_ns = NowNs() + kRestartBackoffNs;
      }
    }
    if (rc == SQLITE_BUSY) continue;  // the destructor's checkpoint runs, or a reader stayed: not a failure
    if (rc != SQLITE_OK) {
      {
        absl::MutexLock lock(&stats_mu_);
        ++checkpoint_failures_;
      }
      // Commits keep asking while it fails: say it once per run of failures.
      if (!failing) {
        METAADAPT_LOG(WARNING) << "checkpoint of '" << options_.path << "' failed, will retry: "
                               << SqliteStatus(rc, checkpoint_db_->raw(), "wal_checkpoint");
      }
      failing = true;
      continue;
    }
    if (failing) METAADAPT_LOG(INFO) << "checkpoint of '" << options_.path << "' succeeds again";
    failing = false;
    absl::MutexLock lock(&stats_mu_);
    (restart ? restart_checkpoint_ms_ : checkpoint_ms_).Observe(ms);
  }
}

Store::Store(StoreOptions options) : options_(std::move(options)) {}

Store::~Store() {
  {
    absl::MutexLock lock(&queue_mu_);
    stopping_ = true;
  }
  if (writer_thread_.joinable()) writer_thread_.join();
  if (checkpoint_thread_.joinable()) {
    {
      absl::MutexLock lock(&checkpoint_mu_);
      checkpoint_stopping_ = true;
    }
    checkpoint_thread_.join();
  }
  checkpoint_db_.reset();
  {
    absl::MutexLock lock(&readers_mu_);
    idle_readers_.clear();
  }
  if (writer_db_ != nullptr) {
    // Fold the WAL back into the main file so the file is whole on its own.
    (void)writer_db_->Exec("PRAGMA wal_checkpoint(TRUNCATE)");
  }
  writer_db_.reset();
}

void Store::Enqueue(WriteOp op) {
  {
    absl::MutexLock lock(&queue_mu_);
    // While the writer runs (also while the destructor waits for it, which
    // drains the queue), every op is applied and its `done` runs on the
    // writer thread: never inline here, where the caller may hold locks
    // that `done` takes (the lock order in service/record_session.h).
    if (!writer_exited_) {
      queue_.push_back(std::move(op));
      return;
    }
  }
  // Only a use of the Store during its destruction gets here.
  op.done(absl::UnavailableError("store is shutting down"));
}

void Store::WriterLoop() {
  std::vector<WriteOp> batch;
  batch.reserve(options_.max_batch_ops);
  while (true) {
    {
      absl::MutexLock lock(&queue_mu_);
      queue_mu_.Await(absl::Condition(
          +[](Store* s) ABSL_EXCLUSIVE_LOCKS_REQUIRED(s->queue_mu_) {
            return !s->queue_.empty() || s->stopping_;
          },
          this));
      if (queue_.empty() && stopping_) {
        writer_exited_ = true;
        return;
      }
      while (!queue_.empty() && static_cast<int>(batch.size()) < options_.max_batch_ops) {
        batch.push_back(std::move(queue_.front()));
        queue_.pop_front();
      }
    }
    {
      // A RESTART checkpoint runs (see store.h): let it take the write lock.
      absl::MutexLock lock(&checkpoint_mu_);
      checkpoint_mu_.Await(absl::Condition(+[](bool* pending) { return !*pending; }, &restart_pending_));
    }
    ApplyBatch(batch);
    batch.clear();
  }
}

void Store::ApplyBatch(std::vector<WriteOp>& batch) {
  auto run_all = [&]() -> absl::Status {
    ASSIGN_OR_RETURN(Transaction txn, Transaction::Begin(*writer_db_));
    for (WriteOp& op : batch) RETURN_IF_ERROR(op.apply(*writer_db_));
    return txn.Commit();
  };
  const int64_t began = NowNs();
  absl::Status status = run_all();
  if (status.ok()) {
    int64_t steps = 0;
    for (const WriteOp& op : batch) steps += op.steps;
    RecordCommit(steps, static_cast<double>(NowNs() - began) / 1e6);
    for (WriteOp& op : batch) op.done(absl::OkStatus());
    return;
  }
  if (batch.size() > 1) {
    METAADAPT_LOG(WARNING) << "write batch of " << batch.size()
                           << " ops failed, replaying one by one: " << status;
  }
  for (WriteOp& op : batch) {
    const int64_t one_began = NowNs();
    absl::Status one = [&]() -> absl::Status {
      ASSIGN_OR_RETURN(Transaction txn, Transaction::Begin(*writer_db_));
      RETURN_IF_ERROR(op.apply(*writer_db_));
      return txn.Commit();
    }();
    if (one.ok()) {
      RecordCommit(op.steps, static_cast<double>(NowNs() - one_began) / 1e6);
    } else {
      absl::MutexLock lock(&stats_mu_);
      if (first_write_error_.ok()) first_write_error_ = one;
    }
    op.done(one);
  }
}

void Store::RecordCommit(int64_t steps, double ms) {
  const int64_t second = NowNs() / 1000000000;
  absl::MutexLock lock(&stats_mu_);
  committed_steps_ += steps;
  ++transactions_;
  commit_ms_.Observe(ms);
  if (steps > 0) {
    ++step_transactions_;
    batch_steps_.Observe(static_cast<double>(steps));
  }
  const int slot = static_cast<int>(second % kRateSeconds);
  if (rate_second_[slot] != second) {
    rate_second_[slot] = second;
    rate_count_[slot] = 0;
  }
  rate_count_[slot] += steps;
}

int64_t Store::database_bytes() const { return FileSize(options_.path) + FileSize(options_.path + "-wal"); }

WriterStats Store::writer_stats() const {
  const int64_t now = NowNs() / 1000000000;
  WriterStats stats;
  {
    absl::MutexLock lock(&queue_mu_);
    stats.queue_depth = static_cast<int64_t>(queue_.size());
  }
  absl::MutexLock lock(&stats_mu_);
  stats.batch_steps = batch_steps_;
  stats.commit_ms = commit_ms_;
  stats.checkpoint_ms = checkpoint_ms_;
  stats.checkpoint_failures = checkpoint_failures_;
  stats.restart_checkpoint_ms = restart_checkpoint_ms_;
  stats.committed_steps = committed_steps_;
  stats.transactions = transactions_;
  stats.step_transactions = step_transactions_;
  int64_t last10 = 0, last60 = 0;
  // Whole seconds before the current (partial) one.
  for (int i = 0; i < kRateSeconds; ++i) {
    const int64_t age = now - rate_second_[i];
    if (age >= 1 && age <= 10) last10 += rate_count_[i];
    if (age >= 1 && age <= 60) last60 += rate_count_[i];
  }
  const double uptime = std::max(1.0, (NowNs() - start_time_ns_) / 1e9 - 1.0);
  stats.steps_per_second_10s = last10 / std::min(10.0, uptime);
  stats.steps_per_second_60s = last60 / std::min(60.0, uptime);
  return stats;
}

void Store::AfterQueuedWrites(Done done) {
  // Ops commit in queue order, so an empty op queued now completes after
  // every op queued before it.
  Enqueue(WriteOp{[](Database&) { return absl::OkStatus(); }, std::move(done), 0});
}

void Store::Write(std::function<absl::Status(Database&)> apply, Done done) {
  Enqueue(WriteOp{std::move(apply), std::move(done), 0});
}

absl::Status Store::Read(const std::function<absl::Status(Database&)>& read) {
  ASSIGN_OR_RETURN(ReaderLease db, AcquireReader());
  return read(*db);
}

absl::Status Store::Flush() {
  auto promise = std::make_shared<std::promise<absl::Status>>();
  std::future<absl::Status> future = promise->get_future();
  AfterQueuedWrites([this, promise](const absl::Status& status) {
    // Writes apply in queue order, so any failure recorded by now is of a
    // write queued before this barrier.
    absl::Status first_error;
    {
      absl::MutexLock lock(&stats_mu_);
      first_error = first_write_error_;
    }
    promise->set_value(status.ok() ? first_error : status);
  });
  return future.get();
}

void Store::CreateTask(v1::Task task, std::function<void(absl::StatusOr<v1::Task>)> done) {
  const int64_t now = NowNs();
  *task.mutable_create_time() = ToTimestamp(now);
  auto record = std::make_shared<TaskRecord>();
  record->task = std::move(task);
  Enqueue(WriteOp{
      [this, record, now](Database& db) -> absl::Status {
        ASSIGN_OR_RETURN(StatementLease q, db.Prepare(
            "INSERT INTO tasks(name, split, action_count, labels, create_time_ns) "
            "VALUES(?, ?, ?, ?, ?)"));
        q->BindText(1, record->task.name());
        q->BindInt(2, record->task.split());
        q->BindInt(3, record->task.action_count());
        q->BindBlob(4, SerializeLabels(record->task.labels()));
        q->BindInt(5, now);
        absl::Status s = q->Run();
        if (absl::IsAlreadyExists(s)) {
          return absl::AlreadyExistsError(
              absl::StrCat("task.name: a task named '", record->task.name(), "' already exists"));
        }
        RETURN_IF_ERROR(s);
        record->id = db.LastInsertRowId();
        return absl::OkStatus();
      },
      [this, record, done = std::move(done)](const absl::Status& status) {
        if (!status.ok()) return done(status);
        {
          absl::MutexLock lock(&tasks_mu_);
          task_names_[record->id] = record->task.name();
          tasks_[record->task.name()] = *record;
        }
        done(record->task);
      },
      0});
}

void Store::InsertEpisode(EpisodeRow row, Done done) {
  Enqueue(WriteOp{
      [row = std::move(row)](Database& db) -> absl::Status {
        ASSIGN_OR_RETURN(StatementLease q, db.Prepare(
            "INSERT INTO episodes(id, episode_key, task_id, trial, source, policy_version, "
            "labels, start_time_ns) VALUES(?, ?, ?, ?, ?, ?, ?, ?)"));
        q->BindInt(1, row.id);
        q->BindText(2, row.start.episode_id());
        q->BindInt(3, row.task_id);
        q->BindInt(4, row.start.trial());
        q->BindInt(5, row.start.source());
        q->BindInt(6, row.start.policy_version());
        q->BindBlob(7, SerializeLabels(row.start.labels()));
        q->BindInt(8, row.start_time_ns);
        return q->Run();
      },
      std::move(done), 0});
}


void Store::InsertSteps(std::vector<StepRow> rows, Done done) {
  if (rows.empty()) return AfterQueuedWrites(std::move(done));
  // The group's callback fires when its last op completes; ops complete in
  // queue order, but a replayed batch reports errors op by op, so the first
  // error is kept.
  struct Group {
    absl::Mutex mu;
    size_t remaining;
    absl::Status first_error;
    Done done;
  };
  auto group = std::make_shared<Group>();
  group->remaining = rows.size();
  group->done = std::move(done);
  std::vector<WriteOp> ops;
  ops.reserve(rows.size());
  for (StepRow& row : rows) {
    ops.push_back(StepOp(std::move(row), [group](const absl::Status& status) {
      absl::Status result;
      {
        absl::MutexLock lock(&group->mu);
        if (!status.ok() && group->first_error.ok()) group->first_error = status;
        if (--group->remaining > 0) return;
        result = group->first_error;
      }
      group->done(result);
    }));
  }
  EnqueueAll(std::move(ops));
}

void Store::EnqueueAll(std::vector<WriteOp> ops) {
  if (ops.empty()) return;
  {
    absl::MutexLock lock(&queue_mu_);
    if (!writer_exited_) {  // as in Enqueue
      for (WriteOp& op : ops) queue_.push_back(std::move(op));
      return;
    }
  }
  for (WriteOp& op : ops) op.done(absl::UnavailableError("store is shutting down"));
}

Store::WriteOp Store::StepOp(StepRow row, Done done) {
  return WriteOp{
      [row = std::move(row)](Database& db) -> absl::Status {
        if (row.sets_shape.has_value()) {
          ASSIGN_OR_RETURN(StatementLease u, db.Prepare(
              "UPDATE episodes SET obs_kind = ?, obs_width = ?, obs_height = ?, "
              "obs_channels = ?, feature_dim = ? WHERE id = ?"));
          u->BindInt(1, static_cast<int>(row.sets_shape->kind));
          u->BindInt(2, row.sets_shape->width);
          u->BindInt(3, row.sets_shape->height);
          u->BindInt(4, row.sets_shape->channels);
          u->BindInt(5, row.sets_shape->feature_dim);
          u->BindInt(6, row.episode_id);
          RETURN_IF_ERROR(u->Run());
        }
        ASSIGN_OR_RETURN(StatementLease q, db.Prepare(kInsertStepSql));
        q->BindInt(1, row.episode_id);
        q->BindInt(2, row.index);
        q->BindInt(3, row.timestamp_ns);
        if (row.expert_action) q->BindInt(4, *row.expert_action); else q->BindNull(4);
        if (row.agent_action) q->BindInt(5, *row.agent_action); else q->BindNull(5);
        q->BindInt(6, row.expert_in_control ? 1 : 0);
        q->BindInt(7, static_cast<int64_t>(row.content_hash));
        q->BindInt(8, static_cast<int>(row.obs_kind));
        q->BindInt(9, row.obs_width);
        q->BindInt(10, row.obs_height);
        q->BindBlobNoCopy(11, row.obs);
        return q->Run();
      },
      std::move(done), 1};
}

void Store::InsertOverride(int64_t episode_id, v1::OverrideEvent event, Done done) {
  Enqueue(WriteOp{
      [episode_id, event = std::move(event)](Database& db) -> absl::Status {
        ASSIGN_OR_RETURN(StatementLease q, db.Prepare(
            "INSERT INTO overrides(episode_id, step_index, kind, reason) VALUES(?, ?, ?, ?)"));
        q->BindInt(1, episode_id);
        q->BindInt(2, event.step_index());
        q->BindInt(3, event.kind());
        q->BindText(4, event.reason());
        return q->Run();
      },
      std::move(done), 0});
}

void Store::EndEpisode(int64_t episode_id, int64_t step_count, Done done) {
  const int64_t now = NowNs();
  Enqueue(WriteOp{
      [episode_id, step_count, now](Database& db) -> absl::Status {
        ASSIGN_OR_RETURN(StatementLease q, db.Prepare(
            "UPDATE episodes SET ended = 1, final_step_count = ?, end_time_ns = ? WHERE id = ?"));
        q->BindInt(1, step_count);
        q->BindInt(2, now);
        q->BindInt(3, episode_id);
        return q->Run();
      },
      std::move(done), 0});
}

void Store::DeleteEpisode(
    int64_t episode_id, std::function<void(absl::StatusOr<std::pair<int64_t, int64_t>>)> done) {
  auto counts = std::make_shared<std::pair<int64_t, int64_t>>(0, 0);
  Enqueue(WriteOp{
      [episode_id, counts](Database& db) -> absl::Status {
        {
          ASSIGN_OR_RETURN(StatementLease q, db.Prepare(
              "SELECT (SELECT COUNT(*) FROM steps WHERE episode_id = ?1), "
              "(SELECT COUNT(*) FROM overrides WHERE episode_id = ?1)"));
          q->BindInt(1, episode_id);
          ASSIGN_OR_RETURN(bool row, q->Step());
          if (row) *counts = {q->ColumnInt(0), q->ColumnInt(1)};
        }
        ASSIGN_OR_RETURN(StatementLease d, db.Prepare("DELETE FROM episodes WHERE id = ?"));
        d->BindInt(1, episode_id);
        RETURN_IF_ERROR(d->Run());
        if (db.Changes() != 1) return absl::NotFoundError("episode was already deleted");
        return absl::OkStatus();
      },
      [counts, done = std::move(done)](const absl::Status& status) {
        if (!status.ok()) return done(status);
        done(*counts);
      },
      0});
}

absl::StatusOr<Store::ReaderLease> Store::AcquireReader() {
  {
    absl::MutexLock lock(&readers_mu_);
    if (!idle_readers_.empty()) {
      std::unique_ptr<Database> db = std::move(idle_readers_.back());
      idle_readers_.pop_back();
      return ReaderLease(this, std::move(db));
    }
  }
  OpenOptions open;
  open.synchronous = options_.synchronous;
  ASSIGN_OR_RETURN(std::unique_ptr<Database> db, Database::Open(options_.path, open));
  return ReaderLease(this, std::move(db));
}

void Store::ReleaseReader(std::unique_ptr<Database> db) {
  absl::MutexLock lock(&readers_mu_);
  // Keep a few warm connections; close the rest.
  if (idle_readers_.size() < 8) idle_readers_.push_back(std::move(db));
}

absl::StatusOr<TaskRecord> Store::FindTask(absl::string_view name) const {
  absl::MutexLock lock(&tasks_mu_);
  auto it = tasks_.find(name);
  if (it == tasks_.end()) return absl::NotFoundError(absl::StrCat("task '", name, "' not found"));
  return it->second;
}

std::vector<v1::Task> Store::ListTasks(v1::Split split) const {
  std::vector<v1::Task> tasks;
  {
    absl::MutexLock lock(&tasks_mu_);
    for (const auto& [name, record] : tasks_) {
      if (split == v1::SPLIT_UNSPECIFIED || record.task.split() == split) tasks.push_back(record.task);
    }
  }
  std::sort(tasks.begin(), tasks.end(),
            [](const v1::Task& a, const v1::Task& b) { return a.name() < b.name(); });
  return tasks;
}

absl::StatusOr<std::optional<EpisodeSnapshot>> Store::LoadEpisode(absl::string_view episode_key) {
  ASSIGN_OR_RETURN(ReaderLease db, AcquireReader());
  // One read transaction, so that the episode, its steps and overrides are
  // seen at the same commit.
  ASSIGN_OR_RETURN(ReadTransaction read, ReadTransaction::Begin(*db));
  EpisodeSnapshot snapshot;
  {
    ASSIGN_OR_RETURN(StatementLease q, db->Prepare(
        "SELECT id, task_id, trial, source, policy_version, labels, obs_kind, obs_width, "
        "obs_height, obs_channels, feature_dim, ended FROM episodes WHERE episode_key = ?"));
    q->BindText(1, episode_key);
    ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) return std::optional<EpisodeSnapshot>();
    snapshot.id = q->ColumnInt(0);
    const int64_t task_id = q->ColumnInt(1);
    snapshot.start.set_episode_id(std::string(episode_key));
    snapshot.start.set_trial(static_cast<int32_t>(q->ColumnInt(2)));
    snapshot.start.set_source(static_cast<v1::Source>(q->ColumnInt(3)));
    snapshot.start.set_policy_version(q->ColumnInt(4));
    *snapshot.start.mutable_labels() = ParseLabels(q->ColumnBlob(5));
    if (!q->ColumnIsNull(6)) {
      EpisodeShape shape;
      shape.kind = static_cast<ObsKind>(q->ColumnInt(6));
      shape.width = static_cast<int>(q->ColumnInt(7));
      shape.height = static_cast<int>(q->ColumnInt(8));
      shape.channels = static_cast<int>(q->ColumnInt(9));
      shape.feature_dim = static_cast<int>(q->ColumnInt(10));
      snapshot.shape = shape;
    }
    snapshot.ended = q->ColumnInt(11) != 0;
    absl::MutexLock lock(&tasks_mu_);
    auto name = task_names_.find(task_id);
    if (name == task_names_.end()) {
      return absl::DataLossError(absl::StrCat("episode '", episode_key, "' refers to task id ",
                                              task_id, " which is not in the tasks table"));
    }
    snapshot.task = tasks_.at(name->second);
    snapshot.start.set_task(name->second);
  }
  {
    ASSIGN_OR_RETURN(StatementLease q, db->Prepare(
        "SELECT idx, content_hash FROM steps WHERE episode_id = ? ORDER BY idx"));
    q->BindInt(1, snapshot.id);
    while (true) {
      ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      if (q->ColumnInt(0) != static_cast<int64_t>(snapshot.step_hashes.size())) {
        return absl::DataLossError(absl::StrCat("episode '", episode_key, "': step ",
                                                snapshot.step_hashes.size(), " is missing"));
      }
      snapshot.step_hashes.push_back(static_cast<uint64_t>(q->ColumnInt(1)));
    }
  }
  {
    ASSIGN_OR_RETURN(StatementLease q, db->Prepare(
        "SELECT step_index, kind, reason FROM overrides WHERE episode_id = ? ORDER BY id"));
    q->BindInt(1, snapshot.id);
    while (true) {
      ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      v1::OverrideEvent& event = snapshot.overrides.emplace_back();
      event.set_episode_id(std::string(episode_key));
      event.set_step_index(q->ColumnInt(0));
      event.set_kind(static_cast<v1::OverrideEvent::Kind>(q->ColumnInt(1)));
      event.set_reason(std::string(q->ColumnText(2)));
    }
  }
  return std::optional<EpisodeSnapshot>(std::move(snapshot));
}

namespace {
constexpr char kEpisodeColumns[] =
    "SELECT e.episode_key, e.task_id, e.trial, e.source, e.policy_version, e.labels, "
    "e.obs_kind, e.obs_width, e.obs_height, e.obs_channels, e.feature_dim, e.ended, "
    "e.start_time_ns, e.end_time_ns, "
    "(SELECT COUNT(*) FROM steps s WHERE s.episode_id = e.id), "
    "(SELECT COUNT(*) FROM steps s WHERE s.episode_id = e.id AND s.expert_action IS NOT NULL), "
    "(SELECT COUNT(*) FROM overrides o WHERE o.episode_id = e.id) "
    "FROM episodes e ";
}  // namespace

absl::StatusOr<v1::Episode> Store::EpisodeFromRow(Statement& q) {
  v1::Episode e;
  e.set_episode_id(std::string(q.ColumnText(0)));
  {
    absl::MutexLock lock(&tasks_mu_);
    auto name = task_names_.find(q.ColumnInt(1));
    if (name != task_names_.end()) e.set_task(name->second);
  }
  e.set_trial(static_cast<int32_t>(q.ColumnInt(2)));
  e.set_source(static_cast<v1::Source>(q.ColumnInt(3)));
  e.set_policy_version(q.ColumnInt(4));
  *e.mutable_labels() = ParseLabels(q.ColumnBlob(5));
  if (!q.ColumnIsNull(6)) {
    const auto kind = static_cast<ObsKind>(q.ColumnInt(6));
    if (kind == ObsKind::kFeatures) {
      e.set_observation_kind("features");
      e.set_feature_dim(static_cast<int32_t>(q.ColumnInt(10)));
    } else {
      e.set_observation_kind("image");
      e.set_width(static_cast<int32_t>(q.ColumnInt(7)));
      e.set_height(static_cast<int32_t>(q.ColumnInt(8)));
      e.set_channels(static_cast<int32_t>(q.ColumnInt(9)));
    }
  }
  e.set_ended(q.ColumnInt(11) != 0);
  *e.mutable_start_time() = ToTimestamp(q.ColumnInt(12));
  if (!q.ColumnIsNull(13)) *e.mutable_end_time() = ToTimestamp(q.ColumnInt(13));
  e.set_step_count(q.ColumnInt(14));
  e.set_labeled_step_count(q.ColumnInt(15));
  e.set_override_count(q.ColumnInt(16));
  return e;
}

absl::StatusOr<v1::Episode> Store::GetEpisode(absl::string_view episode_key) {
  ASSIGN_OR_RETURN(ReaderLease db, AcquireReader());
  ASSIGN_OR_RETURN(StatementLease q,
                   db->Prepare(absl::StrCat(kEpisodeColumns, "WHERE e.episode_key = ?")));
  q->BindText(1, episode_key);
  ASSIGN_OR_RETURN(bool row, q->Step());
  if (!row) return absl::NotFoundError(absl::StrCat("episode '", episode_key, "' not found"));
  return EpisodeFromRow(*q);
}

absl::StatusOr<std::vector<v1::OverrideEvent>> Store::GetOverrides(absl::string_view episode_key) {
  ASSIGN_OR_RETURN(ReaderLease db, AcquireReader());
  ASSIGN_OR_RETURN(StatementLease q, db->Prepare(
      "SELECT o.step_index, o.kind, o.reason FROM overrides o JOIN episodes e ON "
      "o.episode_id = e.id WHERE e.episode_key = ? ORDER BY o.id"));
  q->BindText(1, episode_key);
  std::vector<v1::OverrideEvent> events;
  while (true) {
    ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) break;
    v1::OverrideEvent& event = events.emplace_back();
    event.set_episode_id(std::string(episode_key));
    event.set_step_index(q->ColumnInt(0));
    event.set_kind(static_cast<v1::OverrideEvent::Kind>(q->ColumnInt(1)));
    event.set_reason(std::string(q->ColumnText(2)));
  }
  return events;
}

absl::StatusOr<std::vector<v1::Episode>> Store::ListEpisodes(absl::string_view task) {
  int64_t task_id = 0;
  if (!task.empty()) {
    ASSIGN_OR_RETURN(TaskRecord record, FindTask(task));
    task_id = record.id;
  }
  ASSIGN_OR_RETURN(ReaderLease db, AcquireReader());
  ASSIGN_OR_RETURN(StatementLease q,
                   db->Prepare(absl::StrCat(kEpisodeColumns,
                                            "WHERE (?1 = 0 OR e.task_id = ?1) ORDER BY e.id")));
  q->BindInt(1, task_id);
  std::vector<v1::Episode> episodes;
  while (true) {
    ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) break;
    ASSIGN_OR_RETURN(v1::Episode e, EpisodeFromRow(*q));
    episodes.push_back(std::move(e));
  }
  return episodes;
}

absl::StatusOr<std::vector<v1::Step>> Store::ReadSteps(absl::string_view episode_key, int64_t from,
                                                       int64_t max_steps, bool skip_observations,
                                                       int64_t max_bytes) {
  ASSIGN_OR_RETURN(ReaderLease db, AcquireReader());
  ASSIGN_OR_RETURN(StatementLease q, db->Prepare(
      "SELECT s.idx, s.timestamp_ns, s.expert_action, s.agent_action, s.expert_in_control, "
      "s.obs_kind, s.obs_width, s.obs_height, CASE WHEN ?4 THEN NULL ELSE s.obs END "
      "FROM steps s JOIN episodes e ON s.episode_id = e.id "
      "WHERE e.episode_key = ?1 AND s.idx >= ?2 ORDER BY s.idx LIMIT ?3"));
  q->BindText(1, episode_key);
  q->BindInt(2, from);
  q->BindInt(3, max_steps);
  q->BindInt(4, skip_observations ? 1 : 0);
  std::vector<v1::Step> steps;
  int64_t bytes = 0;
  while (true) {
    ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) break;
    if (!skip_observations) {
      const int64_t obs_bytes = static_cast<int64_t>(q->ColumnBlob(8).size());
      if (!steps.empty() && bytes + obs_bytes > max_bytes) break;
      bytes += obs_bytes;
    }
    v1::Step& step = steps.emplace_back();
    step.set_episode_id(std::string(episode_key));
    step.set_index(q->ColumnInt(0));
    step.set_timestamp_ns(q->ColumnInt(1));
    if (!q->ColumnIsNull(2)) step.set_expert_action(static_cast<int32_t>(q->ColumnInt(2)));
    if (!q->ColumnIsNull(3)) step.set_agent_action(static_cast<int32_t>(q->ColumnInt(3)));
    step.set_expert_in_control(q->ColumnInt(4) != 0);
    if (skip_observations) continue;
    const auto kind = static_cast<ObsKind>(q->ColumnInt(5));
    if (kind == ObsKind::kFeatures) {
      ASSIGN_OR_RETURN(std::vector<float> values, UnpackFeatures(q->ColumnBlob(8)));
      step.mutable_observation()->mutable_features()->mutable_values()->Add(values.begin(),
                                                                            values.end());
    } else {
      v1::EncodedImage* image = step.mutable_observation()->mutable_image();
      image->set_encoding(EncodingOf(kind));
      image->set_width(static_cast<int32_t>(q->ColumnInt(6)));
      image->set_height(static_cast<int32_t>(q->ColumnInt(7)));
      image->set_data(std::string(q->ColumnBlob(8)));
    }
  }
  return steps;
}

absl::StatusOr<std::vector<ImageEpisode>> Store::ListImageEpisodes(const ImageEpisodeFilter& filter) {
  ASSIGN_OR_RETURN(ReaderLease db, AcquireReader());
  // ?1: episode ids (empty: by task and source), ?2: task ids, ?3: sources.
  ASSIGN_OR_RETURN(StatementLease q, db->Prepare(
      "SELECT e.id, e.episode_key, e.obs_width, e.obs_height, "
      "(SELECT COUNT(*) FROM steps s WHERE s.episode_id = e.id) FROM episodes e WHERE "
      "(CASE WHEN json_array_length(?1) > 0 THEN e.id IN (SELECT value FROM json_each(?1)) "
      " ELSE e.task_id IN (SELECT value FROM json_each(?2)) "
      "  AND e.source IN (SELECT value FROM json_each(?3)) END) "
      "AND e.obs_kind IS NOT NULL AND e.obs_kind <> ?4 ORDER BY e.id"));
  q->BindIntList(1, filter.episode_ids);
  q->BindIntList(2, filter.task_ids);
  q->BindIntList(3, filter.sources);
  q->BindInt(4, static_cast<int>(ObsKind::kFeatures));
  std::vector<ImageEpisode> episodes;
  while (true) {
    ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) break;
    if (q->ColumnInt(4) == 0) continue;
    ImageEpisode& e = episodes.emplace_back();
    e.id = q->ColumnInt(0);
    e.key = std::string(q->ColumnText(1));
    e.width = static_cast<int>(q->ColumnInt(2));
    e.height = static_cast<int>(q->ColumnInt(3));
    e.steps = q->ColumnInt(4);
  }
  return episodes;
}

absl::StatusOr<std::vector<int64_t>> Store::EpisodeIds(const std::vector<int64_t>* task_ids) {
  ASSIGN_OR_RETURN(ReaderLease db, AcquireReader());
  ASSIGN_OR_RETURN(StatementLease q, db->Prepare(
      "SELECT id FROM episodes WHERE ?1 IS NULL OR task_id IN (SELECT value FROM json_each(?1)) "
      "ORDER BY id"));
  if (task_ids != nullptr) q->BindIntList(1, *task_ids);
  std::vector<int64_t> ids;
  while (true) {
    ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) break;
    ids.push_back(q->ColumnInt(0));
  }
  return ids;
}

absl::StatusOr<absl::flat_hash_map<int64_t, EpisodeName>> Store::EpisodeNames(
    const std::vector<int64_t>& ids) {
  ASSIGN_OR_RETURN(ReaderLease db, AcquireReader());
  ASSIGN_OR_RETURN(StatementLease q, db->Prepare(
      "SELECT e.id, e.episode_key, t.name FROM episodes e JOIN tasks t ON e.task_id = t.id "
      "WHERE e.id IN (SELECT value FROM json_each(?1))"));
  q->BindIntList(1, ids);
  absl::flat_hash_map<int64_t, EpisodeName> names;
  while (true) {
    ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) break;
    names[q->ColumnInt(0)] = {std::string(q->ColumnText(1)), std::string(q->ColumnText(2))};
  }
  return names;
}

int64_t Store::MaxCachedStatements() {
  absl::MutexLock lock(&readers_mu_);
  int64_t most = 0;
  for (const std::unique_ptr<Database>& db : idle_readers_) most = std::max(most, db->cached_statements());
  return most;
}

absl::StatusOr<v1::GetStatsResponse> Store::Stats() {
  v1::GetStatsResponse stats;
  {
    ASSIGN_OR_RETURN(ReaderLease db, AcquireReader());
    ASSIGN_OR_RETURN(StatementLease q, db->Prepare(
        "SELECT t.name, t.split, "
        "(SELECT COUNT(*) FROM episodes e WHERE e.task_id = t.id), "
        "(SELECT COUNT(*) FROM steps s JOIN episodes e ON s.episode_id = e.id WHERE e.task_id = t.id), "
        "(SELECT COUNT(*) FROM steps s JOIN episodes e ON s.episode_id = e.id "
        "  WHERE e.task_id = t.id AND s.expert_action IS NOT NULL), "
        "(SELECT COUNT(*) FROM overrides o JOIN episodes e ON o.episode_id = e.id WHERE e.task_id = t.id) "
        "FROM tasks t ORDER BY t.name"));
    while (true) {
      ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      v1::TaskStats* t = stats.add_tasks();
      t->set_task(std::string(q->ColumnText(0)));
      t->set_split(static_cast<v1::Split>(q->ColumnInt(1)));
      t->set_episodes(q->ColumnInt(2));
      t->set_steps(q->ColumnInt(3));
      t->set_labeled_steps(q->ColumnInt(4));
      t->set_overrides(q->ColumnInt(5));
      if (t->split() == v1::SPLIT_TRAIN) stats.set_train_steps(stats.train_steps() + t->steps());
      if (t->split() == v1::SPLIT_TEST) stats.set_test_steps(stats.test_steps() + t->steps());
    }
  }
  stats.set_database_bytes(database_bytes());
  const WriterStats writer = writer_stats();
  stats.set_ingest_steps_per_second_10s(writer.steps_per_second_10s);
  stats.set_ingest_steps_per_second_60s(writer.steps_per_second_60s);
  stats.set_committed_steps_since_start(writer.committed_steps);
  stats.set_write_transactions_since_start(writer.transactions);
  stats.set_step_transactions_since_start(writer.step_transactions);
  stats.set_mean_steps_per_transaction(
      writer.step_transactions > 0 ? double(writer.committed_steps) / writer.step_transactions
                                   : 0.0);
  *stats.mutable_server_start_time() = ToTimestamp(start_time_ns_);
  return stats;
}

}  // namespace metaadapt::storage
