// The demonstration store: tasks, episodes, steps and overrides in one SQLite
// file (schema.h).
//
// Ownership and threads:
//   Store owns one writer connection, used only by its writer thread, and a
//   pool of reader connections lent out to any thread. WAL lets readers run
//   while the writer commits.
//   Writes are queued (Submit*) and applied by the writer thread in batches,
//   one transaction per batch ("group commit"): under load, the cost of a
//   commit is shared by hundreds of steps. A write's callback runs on the
//   writer thread once its transaction is durable (or has failed); callbacks
//   must be quick and must not call back into the Store's blocking methods.
//   If one op of a batch fails, the batch is rolled back and its ops are
//   replayed one transaction each, so that a bad op cannot take others down.
//   Checkpoints (copying the WAL back into the database file, with its
//   fsync) run on a checkpointer thread with its own connection, each
//   time the WAL has grown by checkpoint_wal_pages, not in a writer's
//   commit: SQLite's automatic checkpoint would run inside the commit that
//   crosses its threshold, and every client's acks would wait for the
//   database file's flush. These are PASSIVE: the writer goes on
//   committing. SQLite starts the WAL over only when a writer begins with
//   every frame copied back and no reader still in the WAL, which a busy
//   writer and busy readers never leave, with either kind of checkpoint:
//   the WAL would grow with everything written. So once it reaches
//   wal_cap_pages, the checkpointer runs one RESTART checkpoint, which
//   holds the writer (it waits before its next batch) while it copies and
//   flushes what is left (little: the PASSIVE ones copied the rest, and the
//   checkpointer flushed it) and waits up to 100 ms for the readers to
//   leave the WAL: ingest waits for one such checkpoint per cap's worth of
//   WAL. A reader that stays longer (a long read, such as a training
//   job's) makes it give up, and the next comes 5 s later; meanwhile the
//   WAL grows past the cap.
//
// All public methods are thread safe.
#ifndef METAADAPT_SERVER_STORAGE_STORE_H_
#define METAADAPT_SERVER_STORAGE_STORE_H_

#include <atomic>
#include <cstdint>
#include <deque>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "absl/base/thread_annotations.h"
#include "absl/container/flat_hash_map.h"
#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/synchronization/mutex.h"
#include "common/histogram.h"
#include "metaadapt/v1/demonstration.pb.h"
#include "common/sqlite/file_lock.h"
#include "server/storage/types.h"

struct sqlite3;

namespace metaadapt::storage {

class Database;
class Statement;

// The database file of a server started without --db.
inline constexpr char kDefaultDatabasePath[] = "./var/metaadapt.db";

struct StoreOptions {
  // The SQLite file; created with its schema if absent.
  std::string path = kDefaultDatabasePath;
  Synchronous synchronous = Synchronous::kNormal;
  // Upper bound on write ops per transaction.
  int max_batch_ops = 512;
  // WAL growth, in pages, since the last checkpoint at which a commit wakes
  // the checkpointer thread (SQLite's automatic checkpoint uses the same
  // default, 1000 pages).
  int checkpoint_wal_pages = 1000;
  // WAL size, in pages, at which the checkpointer makes the WAL start over
  // (see above): 64 MiB of 4 KiB pages.
  int wal_cap_pages = 16000;
  // false: no checkpointer thread; SQLite checkpoints inside the commit
  // that crosses checkpoint_wal_pages, on the writer thread. Only the
  // benchmark's baseline and the tests turn this off.
  bool background_checkpoint = true;
};

// A task as stored, with its row id.
struct TaskRecord {
  int64_t id = 0;
  v1::Task task;
};

// The shape an episode's first step fixed.
struct EpisodeShape {
  ObsKind kind = ObsKind::kPng;
  int width = 0;      // images: decoded pixels
  int height = 0;
  int channels = 0;
  int feature_dim = 0;  // feature vectors
};

// What it takes to validate and resume an episode that exists in the file.
struct EpisodeSnapshot {
  int64_t id = 0;
  TaskRecord task;
  v1::EpisodeStart start;
  std::optional<EpisodeShape> shape;
  // step_hashes[i] is the content hash of committed step i; contiguous.
  std::vector<uint64_t> step_hashes;
  std::vector<v1::OverrideEvent> overrides;  // in the order received
  bool ended = false;
};

// A validated step, ready to insert. obs holds the encoded image bytes as
// received, or the packed float32 features.
struct StepRow {
  int64_t episode_id = 0;
  int64_t index = 0;
  int64_t timestamp_ns = 0;
  std::optional<int32_t> expert_action;
  std::optional<int32_t> agent_action;
  bool expert_in_control = false;
  uint64_t content_hash = 0;
  ObsKind obs_kind = ObsKind::kPng;
  int32_t obs_width = 0;   // as declared by the client (0: not declared)
  int32_t obs_height = 0;
  std::string obs;
  // Set on an episode's first step: the shape to record on the episode.
  std::optional<EpisodeShape> sets_shape;
};

struct EpisodeRow {
  int64_t id = 0;
  int64_t task_id = 0;
  v1::EpisodeStart start;
  int64_t start_time_ns = 0;
};

// An episode of image steps, as the world model's training lists them.
struct ImageEpisode {
  int64_t id = 0;
  std::string key;
  int width = 0;
  int height = 0;
  int64_t steps = 0;
};

// Which image episodes to list: by id (if any are given), else those of
// the tasks (tasks.id) whose source is one of `sources` (v1::Source).
struct ImageEpisodeFilter {
  std::vector<int64_t> episode_ids;
  std::vector<int64_t> task_ids;
  std::vector<int64_t> sources;
};

// The client's episode id and the task name of a stored episode.
struct EpisodeName {
  std::string key;
  std::string task;
};

struct WriterStats {
  int64_t committed_steps = 0;
  int64_t transactions = 0;
  // Transactions that committed at least one step: the denominator of the
  // writer's batching (steps per transaction).
  int64_t step_transactions = 0;
  double steps_per_second_10s = 0;
  double steps_per_second_60s = 0;
  // Writes waiting for the writer now.
  int64_t queue_depth = 0;
  // Steps per transaction that wrote steps, and the time per transaction
  // (begin to commit, every transaction), in milliseconds.
  Histogram batch_steps{Histogram::PowersOfTwo(1024)};
  Histogram commit_ms{Histogram::LatencyMsBounds()};
  // Checkpoints the checkpointer thread ran and their time each, in
  // milliseconds; those that failed (for example SQLITE_FULL: a checkpoint
  // needs free space for what it copies). Empty with background_checkpoint
  // off.
  Histogram checkpoint_ms{Histogram::LatencyMsBounds()};
  int64_t checkpoint_failures = 0;
  // The RESTART checkpoints at the cap (see above), and their time each,
  // in milliseconds: the checkpoints that ingest waits for.
  Histogram restart_checkpoint_ms{Histogram::LatencyMsBounds()};
};

class Store {
 public:
  using Done = std::function<void(const absl::Status&)>;

  // Takes the database's lock ("<path>.lock", see file_lock.h), opens or
  // creates the file, migrates it, loads the task table and starts the
  // writer thread. FAILED_PRECONDITION if another Store holds the lock.
  static absl::StatusOr<std::unique_ptr<Store>> Open(const StoreOptions& options);
  // Commits everything queued, stops the writer, closes the connections.
  ~Store();
  Store(const Store&) = delete;
  Store& operator=(const Store&) = delete;

  // ---- writes (queued; `done` runs on the writer thread after commit) ----
  void CreateTask(v1::Task task, std::function<void(absl::StatusOr<v1::Task>)> done);
  void InsertEpisode(EpisodeRow row, Done done);
  // Queues several steps at once (one queue operation, one writer wake-up),
  // so that they usually commit in one transaction. `done` runs once, after
  // the last of them commits, with the first error among them if any.
  void InsertSteps(std::vector<StepRow> rows, Done done);
  void InsertOverride(int64_t episode_id, v1::OverrideEvent event, Done done);
  void EndEpisode(int64_t episode_id, int64_t step_count, Done done);
  // Removes an episode with its steps and overrides; reports the counts.
  void DeleteEpisode(int64_t episode_id,
                     std::function<void(absl::StatusOr<std::pair<int64_t, int64_t>>)> done);
  // Calls done once every write queued before it has committed (a barrier;
  // writes commit in queue order).
  void AfterQueuedWrites(Done done);
  // Blocks until every write queued before the call is committed. Returns the
  // first error of those writes, if any (the first write that failed since the
  // Store was opened; each write's own callback also reports its error).
  absl::Status Flush();

  // An id for a new episode, unique in this file (the server is its only
  // writer).
  int64_t AllocateEpisodeId() { return next_episode_id_.fetch_add(1); }

  // ---- reads (any thread) ----
  absl::StatusOr<TaskRecord> FindTask(absl::string_view name) const;
  std::vector<v1::Task> ListTasks(v1::Split split) const;
  // nullopt if no such episode.
  absl::StatusOr<std::optional<EpisodeSnapshot>> LoadEpisode(absl::string_view episode_key);
  absl::StatusOr<v1::Episode> GetEpisode(absl::string_view episode_key);
  absl::StatusOr<std::vector<v1::OverrideEvent>> GetOverrides(absl::string_view episode_key);
  // All episodes, or those of one task (empty name), in id order.
  absl::StatusOr<std::vector<v1::Episode>> ListEpisodes(absl::string_view task);
  // Up to max_steps committed steps from index `from`, in index order, and
  // no more observation bytes than max_bytes: the steps stop before the one
  // that would pass it, but the first step is always returned, so a reader
  // always makes progress.
  absl::StatusOr<std::vector<v1::Step>> ReadSteps(absl::string_view episode_key, int64_t from,
                                                  int64_t max_steps, bool skip_observations,
                                                  int64_t max_bytes = INT64_MAX);
  // Image episodes with at least one committed step, in id order.
  absl::StatusOr<std::vector<ImageEpisode>> ListImageEpisodes(const ImageEpisodeFilter& filter);
  // The ids (episodes.id) of the tasks' episodes (tasks.id), or of every
  // episode if task_ids is null; in id order.
  absl::StatusOr<std::vector<int64_t>> EpisodeIds(const std::vector<int64_t>* task_ids);
  // Keys and task names of the episodes that exist among `ids`; ids of
  // deleted episodes are absent from the map.
  absl::StatusOr<absl::flat_hash_map<int64_t, EpisodeName>> EpisodeNames(
      const std::vector<int64_t>& ids);
  absl::StatusOr<v1::GetStatsResponse> Stats();
  // The database file plus its write-ahead log, in bytes (no query).
  int64_t database_bytes() const;
  // The largest prepared-statement cache among the idle reader
  // connections (tests: statement texts do not grow with the data).
  int64_t MaxCachedStatements();
  WriterStats writer_stats() const;
  const std::string& path() const { return options_.path; }
  // When this Store was opened (the server's start), ns since the epoch.
  int64_t start_time_ns() const { return start_time_ns_; }

 private:
  // The tables of storage/ (table.h) reach the connections through these;
  // nothing outside storage/ writes SQL.
  friend class Table;
  // A write of another table: `apply` runs on the writer thread inside a
  // batch's transaction; `done` after the commit.
  void Write(std::function<absl::Status(Database&)> apply, Done done);
  // A read on a pooled reader connection, on the calling thread.
  absl::Status Read(const std::function<absl::Status(Database&)>& read);

  struct WriteOp {
    std::function<absl::Status(Database&)> apply;
    Done done;
    int64_t steps = 0;  // steps this op commits, for the ingest counters
  };

  // Readers are pooled; a lease returns its connection on destruction.
  class ReaderLease;
  absl::StatusOr<ReaderLease> AcquireReader();
  void ReleaseReader(std::unique_ptr<Database> db);

  explicit Store(StoreOptions options);
  absl::Status Init();
  void Enqueue(WriteOp op);
  void EnqueueAll(std::vector<WriteOp> ops);
  static WriteOp StepOp(StepRow row, Done done);
  void WriterLoop();
  // Applies ops in one transaction; on failure, one transaction per op.
  void ApplyBatch(std::vector<WriteOp>& batch);
  void RecordCommit(int64_t steps, double ms);
  // sqlite3_wal_hook's callback on the writer connection, after each commit
  // (writer thread): wakes the checkpointer once the WAL has grown by
  // checkpoint_wal_pages since what it last copied, and asks for a RESTART
  // at wal_cap_pages. Installing it turns SQLite's automatic checkpoint off
  // on that connection.
  static int OnWalCommit(void* store, sqlite3* db, const char* schema, int wal_pages);
  void CheckpointerLoop();
  absl::StatusOr<v1::Episode> EpisodeFromRow(Statement& row);

  const StoreOptions options_;
  std::optional<FileLock> lock_;  // held from Init until the connections close
  std::unique_ptr<Database> writer_db_;  // writer thread only
  std::thread writer_thread_;
  std::unique_ptr<Database> checkpoint_db_;  // checkpointer thread only
  std::thread checkpoint_thread_;
  absl::Mutex checkpoint_mu_;  // guards the checkpointer's wake-up and stop
  bool checkpoint_wanted_ ABSL_GUARDED_BY(checkpoint_mu_) = false;
  bool checkpoint_stopping_ ABSL_GUARDED_BY(checkpoint_mu_) = false;
  // The WAL reached the cap: the next checkpoint is a RESTART.
  bool restart_wanted_ ABSL_GUARDED_BY(checkpoint_mu_) = false;
  // A RESTART runs: the writer waits before its next batch.
  bool restart_pending_ ABSL_GUARDED_BY(checkpoint_mu_) = false;
  // Frames of the WAL the checkpointer has copied back, and how many times
  // the WAL has started over (frame numbers count from its start).
  int checkpoint_copied_frames_ ABSL_GUARDED_BY(checkpoint_mu_) = 0;
  int64_t wal_generation_ ABSL_GUARDED_BY(checkpoint_mu_) = 0;
  // Writer thread only (the wal hook): the WAL's size after the last
  // commit, in frames (pages).
  int wal_frames_ = 0;
  std::atomic<int64_t> next_episode_id_{1};

  mutable absl::Mutex queue_mu_;  // guards the write queue and the stop flag
  std::deque<WriteOp> queue_ ABSL_GUARDED_BY(queue_mu_);
  bool stopping_ ABSL_GUARDED_BY(queue_mu_) = false;
  // Set by the writer thread as it returns; until then, ops are queued.
  bool writer_exited_ ABSL_GUARDED_BY(queue_mu_) = false;

  mutable absl::Mutex tasks_mu_;  // guards the task cache (name -> record)
  absl::flat_hash_map<std::string, TaskRecord> tasks_ ABSL_GUARDED_BY(tasks_mu_);
  absl::flat_hash_map<int64_t, std::string> task_names_ ABSL_GUARDED_BY(tasks_mu_);

  absl::Mutex readers_mu_;  // guards the idle reader connections
  std::vector<std::unique_ptr<Database>> idle_readers_ ABSL_GUARDED_BY(readers_mu_);

  mutable absl::Mutex stats_mu_;  // guards the ingest counters
  int64_t committed_steps_ ABSL_GUARDED_BY(stats_mu_) = 0;
  int64_t transactions_ ABSL_GUARDED_BY(stats_mu_) = 0;
  int64_t step_transactions_ ABSL_GUARDED_BY(stats_mu_) = 0;
  Histogram batch_steps_ ABSL_GUARDED_BY(stats_mu_){Histogram::PowersOfTwo(1024)};
  Histogram commit_ms_ ABSL_GUARDED_BY(stats_mu_){Histogram::LatencyMsBounds()};
  Histogram checkpoint_ms_ ABSL_GUARDED_BY(stats_mu_){Histogram::LatencyMsBounds()};
  int64_t checkpoint_failures_ ABSL_GUARDED_BY(stats_mu_) = 0;
  Histogram restart_checkpoint_ms_ ABSL_GUARDED_BY(stats_mu_){Histogram::LatencyMsBounds()};
  absl::Status first_write_error_ ABSL_GUARDED_BY(stats_mu_);  // for Flush
  // Steps committed per wall-clock second, for the last kRateSeconds seconds.
  static constexpr int kRateSeconds = 64;
  int64_t rate_second_[kRateSeconds] ABSL_GUARDED_BY(stats_mu_) = {};
  int64_t rate_count_[kRateSeconds] ABSL_GUARDED_BY(stats_mu_) = {};
  int64_t start_time_ns_ = 0;
};

}  // namespace metaadapt::storage

#endif  // METAADAPT_SERVER_STORAGE_STORE_H_
