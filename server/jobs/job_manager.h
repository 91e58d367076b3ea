// Jobs: long training and adaptation runs on the server's worker pool.
//
// A job is a record (metaadapt.v1.Job, persisted in SQLite at every state
// change and about once a second while it runs) plus a function run on a
// worker thread. The RPC that starts a job only queues it; the job outlives
// the caller's stream. Watchers get every progress report (possibly
// coalesced) and the final one. Only one job at a time may target a task
// (the global policy is target ""): Start() returns ABORTED otherwise.
//
// A cancelled or failed job publishes nothing: the run function publishes
// its policy (and weights) in one transaction at its very end, and
// cancellation is only observed before that.
//
// After a restart, jobs that were queued or running are listed as FAILED
// with the reason.
//
// Thread safety: all methods are thread safe; watcher callbacks run on the
// job's worker thread (or the caller's, for the first report) and must be
// quick.
#ifndef METAADAPT_SERVER_JOBS_JOB_MANAGER_H_
#define METAADAPT_SERVER_JOBS_JOB_MANAGER_H_

#include <atomic>
#include <functional>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "absl/base/thread_annotations.h"
#include "absl/container/flat_hash_map.h"
#include "absl/status/statusor.h"
#include "absl/synchronization/mutex.h"
#include "common/learning/adapt.h"
#include "common/thread_pool.h"
#include "metaadapt/v1/training.pb.h"
#include "server/storage/job_table.h"
#include "server/storage/store.h"

namespace metaadapt::jobs {

// What a running job sees.
class JobContext {
 public:
  const std::atomic<bool>* cancel() const { return cancel_; }
  ThreadPool* compute() const { return compute_; }
  const std::string& job_id() const { return job_id_; }
  // Reports progress; returns false once cancellation was requested.
  bool Report(const learning::Progress& progress);
  // A TrainWorldModel job's report: the phase's figures, plus iteration
  // counts and elapsed time in `progress`.
  bool Report(const learning::Progress& progress, const v1::WorldModelProgress& world_model);

 private:
  friend class JobManager;
  std::function<void(const learning::Progress&, const v1::WorldModelProgress*)> report_;
  const std::atomic<bool>* cancel_ = nullptr;
  ThreadPool* compute_ = nullptr;
  std::string job_id_;
};

struct JobManagerOptions {
  int workers = 1;          // jobs running at once
  int compute_threads = 1;  // helper threads of each job's kernels (plus the job's own)
  // Jobs queued or running at once (--max_jobs); one more is refused with
  // RESOURCE_EXHAUSTED naming the flag.
  int max_jobs = 16;
  // Niceness of the job threads (--job_nice): training and adaptation are
  // batch work, and on a machine they share with ingest they must not
  // delay the acks robots wait for (load_bench: at nice 0, an Adapt job on
  // 2 cores took p99 ack latency from 25 ms to over a second).
  int nice = 10;
};

class JobManager {
 public:
  // The run function returns the published policy version (the world-model
  // version for JOB_KIND_TRAIN_WORLD_MODEL).
  using Run = std::function<absl::StatusOr<int64_t>(JobContext&)>;
  using Watcher = std::function<void(const v1::JobProgress&)>;

  JobManager(storage::Store* store, JobManagerOptions options);
  ~JobManager();  // cancels running jobs and waits for them

  // Loads the persisted jobs; marks interrupted ones FAILED.
  absl::Status Init();

  // Queues a job (kind, task and request set in `job`). ABORTED if another
  // job targets the same task.
  absl::StatusOr<v1::Job> Start(v1::Job job, Run run) ABSL_LOCKS_EXCLUDED(mu_);
  absl::StatusOr<v1::Job> Get(const std::string& job_id) ABSL_LOCKS_EXCLUDED(mu_);
  std::vector<v1::Job> List(const std::string& task) ABSL_LOCKS_EXCLUDED(mu_);
  absl::StatusOr<v1::Job> Cancel(const std::string& job_id) ABSL_LOCKS_EXCLUDED(mu_);

  // Sends the current progress, then every report until the job ends.
  // Returns a token for Unwatch (0 if the job had already ended: the final
  // report was sent and nothing more will come).
  absl::StatusOr<int64_t> Watch(const std::string& job_id, Watcher watcher) ABSL_LOCKS_EXCLUDED(mu_);
  void Unwatch(const std::string& job_id, int64_t token) ABSL_LOCKS_EXCLUDED(mu_);

  // The helper threads of the jobs' kernels (null if none); also used by
  // the world models the server loads.
  ThreadPool* compute() const { return compute_.get(); }

  // Cancels everything and waits (server shutdown).
  void Shutdown() ABSL_LOCKS_EXCLUDED(mu_);

 private:
  struct Entry {
    v1::Job job;
    std::atomic<bool> cancel{false};
    bool interrupted = false;  // cancelled by a server shutdown
    std::map<int64_t, Watcher> watchers;
    int64_t last_persist_ns = 0;
  };

  void Execute(std::shared_ptr<Entry> entry, Run run) ABSL_LOCKS_EXCLUDED(mu_);
  void Finish(const std::shared_ptr<Entry>& entry, const absl::StatusOr<int64_t>& result)
      ABSL_LOCKS_EXCLUDED(mu_);
  void Persist(const v1::Job& job, std::function<void(const absl::Status&)> done = nullptr);
  void Notify(Entry& entry) ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_);

  storage::Store* const store_;
  storage::JobTable table_;
  const JobManagerOptions options_;
  std::unique_ptr<ThreadPool> compute_;
  std::unique_ptr<ThreadPool> workers_;

  absl::Mutex mu_;  // guards the job table
  absl::flat_hash_map<std::string, std::shared_ptr<Entry>> jobs_ ABSL_GUARDED_BY(mu_);
  absl::flat_hash_map<std::string, std::string> busy_targets_ ABSL_GUARDED_BY(mu_);  // task -> job
  int64_t next_token_ ABSL_GUARDED_BY(mu_) = 1;
  int64_t sequence_ ABSL_GUARDED_BY(mu_) = 0;
  int running_ ABSL_GUARDED_BY(mu_) = 0;
  bool shutting_down_ ABSL_GUARDED_BY(mu_) = false;
};

bool IsFinal(v1::JobState state);

}  // namespace metaadapt::jobs

#endif  // METAADAPT_SERVER_JOBS_JOB_MANAGER_H_
