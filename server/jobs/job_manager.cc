#include "server/jobs/job_manager.h"

#include <chrono>
#include <cmath>
#include <future>

#include "absl/strings/str_cat.h"
#include "common/log.h"
#include "common/status.h"
#include "common/time.h"
#include "server/jobs/policy_store.h"

namespace metaadapt::jobs {
bool IsFinal(v1::JobState state) {
  return state == v1::JOB_STATE_SUCCEEDED || state == v1::JOB_STATE_FAILED ||
         state == v1::JOB_STATE_CANCELLED;
}

bool JobContext::Report(const learning::Progress& progress) {
  if (report_) report_(progress, nullptr);
  return !(cancel_ != nullptr && cancel_->load());
}

bool JobContext::Report(const learning::Progress& progress, const v1::WorldModelProgress& world_model) {
  if (report_) report_(progress, &world_model);
  return !(cancel_ != nullptr && cancel_->load());
}

namespace {

// What a job writes: one job at a time per target. World models are their
// own target (no task name can start with '#').
std::string TargetOf(const v1::Job& job) {
  return job.kind() == v1::JOB_KIND_TRAIN_WORLD_MODEL ? std::string("#world-model") : job.task();
}

std::string DescribeJobTarget(const v1::Job& job) {
  return job.kind() == v1::JOB_KIND_TRAIN_WORLD_MODEL ? std::string("the world model")
                                                      : DescribeTarget(job.task());
}

const char* JobIdPrefix(v1::JobKind kind) {
  switch (kind) {
    case v1::JOB_KIND_ADAPT: return "adapt-";
    case v1::JOB_KIND_TRAIN_WORLD_MODEL: return "world-model-";
    default: return "train-";
  }
}

}  // namespace

JobManager::JobManager(storage::Store* store, JobManagerOptions options)
    : store_(store), table_(store), options_(options) {
  if (options_.compute_threads > 0) {
    compute_ = std::make_unique<ThreadPool>(options_.compute_threads, "job-compute", options_.nice);
  }
  workers_ = std::make_unique<ThreadPool>(std::max(1, options_.workers), "job-worker", options_.nice);
}

JobManager::~JobManager() { Shutdown(); }

absl::Status JobManager::Init() {
  ASSIGN_OR_RETURN(std::vector<v1::Job> stored, table_.LoadAll());
  std::vector<v1::Job> interrupted;
  {
    absl::MutexLock lock(&mu_);
    for (v1::Job& job : stored) {
      auto entry = std::make_shared<Entry>();
      entry->job = std::move(job);
      if (!IsFinal(entry->job.state())) {
        entry->job.set_state(v1::JOB_STATE_FAILED);
        entry->job.set_error("interrupted: the server stopped before the job finished; start it again");
        entry->job.mutable_last_progress()->set_state(v1::JOB_STATE_FAILED);
        entry->job.mutable_last_progress()->set_error(entry->job.error());
        entry->job.mutable_last_progress()->set_error_code(static_cast<int>(absl::StatusCode::kAborted));
        *entry->job.mutable_end_time() = ToTimestamp(NowNs());
        interrupted.push_back(entry->job);
      }
      ++sequence_;
      jobs_[entry->job.job_id()] = entry;
    }
  }
  for (const v1::Job& job : interrupted) Persist(job);
  return store_->Flush();
}

void JobManager::Persist(const v1::Job& job, std::function<void(const absl::Status&)> done) {
  table_.Put(job, [id = job.job_id(), done = std::move(done)](const absl::Status& status) {
    if (!status.ok()) METAADAPT_LOG(ERROR) << "job " << id << " not saved: " << status;
    if (done) done(status);
  });
}

absl::StatusOr<v1::Job> JobManager::Start(v1::Job job, Run run) {
  std::shared_ptr<Entry> entry;
  {
    absl::MutexLock lock(&mu_);
    if (shutting_down_) return absl::UnavailableError("server is shutting down");
    if (running_ >= options_.max_jobs) {
      return absl::ResourceExhaustedError(absl::StrCat(running_, " jobs are queued or running, the limit (--max_jobs=",
                                                       options_.max_jobs, "); wait for one to end or cancel one"));
    }
    if (auto it = busy_targets_.find(TargetOf(job)); it != busy_targets_.end()) {
      return absl::AbortedError(absl::StrCat("job ", it->second, " is already writing ",
                                             DescribeJobTarget(job),
                                             "; wait for it to end (WatchJob) or cancel it"));
    }
    const int64_t now = NowNs();
    job.set_job_id(absl::StrCat(JobIdPrefix(job.kind()), now / 1000000,
                                "-", ++sequence_));
    job.set_state(v1::JOB_STATE_QUEUED);
    *job.mutable_create_time() = ToTimestamp(now);
    job.mutable_last_progress()->set_job_id(job.job_id());
    job.mutable_last_progress()->set_state(v1::JOB_STATE_QUEUED);
    entry = std::make_shared<Entry>();
    entry->job = job;
    jobs_[job.job_id()] = entry;
    busy_targets_[TargetOf(job)] = job.job_id();
    ++running_;
  }
  // The job is durable before its id reaches the caller: a crash right
  // after still lists it (as interrupted).
  std::promise<absl::Status> saved;
  Persist(job, [&saved](const absl::Status& status) { saved.set_value(status); });
  if (absl::Status status = saved.get_future().get(); !status.ok()) {
    absl::MutexLock lock(&mu_);
    jobs_.erase(job.job_id());
    busy_targets_.erase(TargetOf(job));
    --running_;
    return Annotate(status, "could not save the job");
  }
  workers_->Schedule([this, entry, run = std::move(run)] { Execute(entry, run); });
  return job;
}

void JobManager::Execute(std::shared_ptr<Entry> entry, Run run) {
  {
    absl::MutexLock lock(&mu_);
    if (entry->cancel.load()) {
      // Cancelled while queued.
    } else {
      entry->job.set_state(v1::JOB_STATE_RUNNING);
      entry->job.mutable_last_progress()->set_state(v1::JOB_STATE_RUNNING);
      *entry->job.mutable_start_time() = ToTimestamp(NowNs());
      Notify(*entry);
    }
  }
  if (entry->cancel.load()) return Finish(entry, absl::CancelledError("cancelled before it started"));
  Persist(entry->job);
  JobContext context;
  context.cancel_ = &entry->cancel;
  context.compute_ = compute_.get();
  context.job_id_ = entry->job.job_id();
  context.report_ = [this, entry](const learning::Progress& p, const v1::WorldModelProgress* wm) {
    v1::Job snapshot;
    bool persist = false;
    {
      absl::MutexLock lock(&mu_);
      v1::JobProgress* progress = entry->job.mutable_last_progress();
      progress->set_iteration(p.iteration);
      progress->set_iterations(p.iterations);
      progress->set_j(p.J);
      progress->set_weighted_train_loss(p.weighted_train_loss);
      progress->set_test_loss(p.test_loss);
      progress->set_test_accuracy(p.test_accuracy);
      progress->set_effective_sample_size(p.effective_sample_size);
      progress->set_gradient_cosine(p.gradient_cosine);
      progress->set_test_gradient_norm(p.test_gradient_norm);
      progress->set_test_manifold_distance(p.test_manifold_distance);
      progress->set_train_manifold_distance(p.train_manifold_distance);
      progress->set_elapsed_seconds(p.elapsed_seconds);
      if (wm != nullptr) *progress->mutable_world_model() = *wm;
      progress->set_seconds_left(p.iteration > 0 ? p.elapsed_seconds * (p.iterations - p.iteration) /
                                                       static_cast<double>(p.iteration)
                                                 : 0.0);
      Notify(*entry);
      const int64_t now = NowNs();
      if (now - entry->last_persist_ns > 1000000000LL) {
        entry->last_persist_ns = now;
        snapshot = entry->job;
        persist = true;
      }
    }
    if (persist) Persist(snapshot);
  };
  // A run that published just as a cancel arrived succeeded: its policy
  // stands and is reported.
  Finish(entry, run(context));
}

void JobManager::Finish(const std::shared_ptr<Entry>& entry, const absl::StatusOr<int64_t>& result) {
  v1::Job job;  // the final record, applied to the entry once durable
  {
    absl::MutexLock lock(&mu_);
    job = entry->job;
    v1::JobProgress* progress = job.mutable_last_progress();
    if (result.ok()) {
      job.set_state(v1::JOB_STATE_SUCCEEDED);
      if (job.kind() == v1::JOB_KIND_TRAIN_WORLD_MODEL) {
        job.set_world_model_version(*result);
        progress->set_world_model_version(*result);
      } else {
        job.set_policy_version(*result);
        progress->set_policy_version(*result);
      }
      progress->set_seconds_left(0);
    } else if (entry->interrupted) {
      job.set_state(v1::JOB_STATE_FAILED);
      job.set_error("interrupted: the server shut down while the job ran; start it again");
    } else if (absl::IsCancelled(result.status()) || entry->cancel.load()) {
      job.set_state(v1::JOB_STATE_CANCELLED);
      job.set_error(absl::StrCat("cancelled: ", result.status().message()));
    } else {
      job.set_state(v1::JOB_STATE_FAILED);
      job.set_error(std::string(result.status().message()));
    }
    progress->set_state(job.state());
    progress->set_error(job.error());
    if (job.state() == v1::JOB_STATE_CANCELLED) {
      progress->set_error_code(static_cast<int>(absl::StatusCode::kCancelled));
    } else if (job.state() == v1::JOB_STATE_FAILED) {
      progress->set_error_code(entry->interrupted ? static_cast<int>(absl::StatusCode::kAborted)
                                                  : static_cast<int>(result.status().code()));
    }
    *job.mutable_end_time() = ToTimestamp(NowNs());
  }
  // The final state is durable before anyone hears of it (as a job is
  // durable before Start returns its id): a client told SUCCEEDED finds the
  // job SUCCEEDED after a crash too, not "interrupted" beside the policy it
  // published. A failed save is logged by Persist; the state stands in
  // memory.
  std::promise<absl::Status> saved;
  Persist(job, [&saved](const absl::Status& status) { saved.set_value(status); });
  (void)saved.get_future().get();
  {
    absl::MutexLock lock(&mu_);
    entry->job = job;
    Notify(*entry);
    entry->watchers.clear();
    busy_targets_.erase(TargetOf(job));
    --running_;
  }
  METAADAPT_LOG(INFO) << "job " << job.job_id() << " " << v1::JobState_Name(job.state())
                      << (job.error().empty() ? "" : ": ") << job.error();
}

void JobManager::Notify(Entry& entry) {
  for (auto& [token, watcher] : entry.watchers) watcher(entry.job.last_progress());
}

absl::StatusOr<v1::Job> JobManager::Get(const std::string& job_id) {
  absl::MutexLock lock(&mu_);
  auto it = jobs_.find(job_id);
  if (it == jobs_.end()) return absl::NotFoundError(absl::StrCat("job '", job_id, "' not found"));
  return it->second->job;
}

std::vector<v1::Job> JobManager::List(const std::string& task) {
  std::vector<v1::Job> jobs;
  absl::MutexLock lock(&mu_);
  for (const auto& [id, entry] : jobs_) {
    if (task.empty() || entry->job.task() == task) jobs.push_back(entry->job);
  }
  std::sort(jobs.begin(), jobs.end(), [](const v1::Job& a, const v1::Job& b) {
    return std::make_pair(a.create_time().seconds(), a.create_time().nanos()) <
           std::make_pair(b.create_time().seconds(), b.create_time().nanos());
  });
  return jobs;
}

absl::StatusOr<v1::Job> JobManager::Cancel(const std::string& job_id) {
  absl::MutexLock lock(&mu_);
  auto it = jobs_.find(job_id);
  if (it == jobs_.end()) return absl::NotFoundError(absl::StrCat("job '", job_id, "' not found"));
  if (!IsFinal(it->second->job.state())) it->second->cancel.store(true);
  return it->second->job;
}

absl::StatusOr<int64_t> JobManager::Watch(const std::string& job_id, Watcher watcher) {
  absl::MutexLock lock(&mu_);
  auto it = jobs_.find(job_id);
  if (it == jobs_.end()) return absl::NotFoundError(absl::StrCat("job '", job_id, "' not found"));
  watcher(it->second->job.last_progress());
  if (IsFinal(it->second->job.state())) return 0;
  const int64_t token = next_token_++;
  it->second->watchers[token] = std::move(watcher);
  return token;
}

void JobManager::Unwatch(const std::string& job_id, int64_t token) {
  absl::MutexLock lock(&mu_);
  auto it = jobs_.find(job_id);
  if (it != jobs_.end()) it->second->watchers.erase(token);
}

void JobManager::Shutdown() {
  {
    absl::MutexLock lock(&mu_);
    if (shutting_down_) return;
    shutting_down_ = true;
    for (auto& [id, entry] : jobs_) {
      if (IsFinal(entry->job.state())) continue;
      entry->interrupted = true;
      entry->cancel.store(true);
    }
    auto idle = [this]() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_) { return running_ == 0; };
    mu_.AwaitWithTimeout(absl::Condition(&idle), absl::Seconds(30));
  }
  workers_.reset();
  compute_.reset();
}

}  // namespace metaadapt::jobs
