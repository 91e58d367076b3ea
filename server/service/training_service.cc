#include "server/service/training_service.h"

#include <algorithm>
#include <deque>
#include <numeric>
#include <optional>

#include "absl/container/flat_hash_map.h"
#include "absl/strings/str_cat.h"
#include "absl/synchronization/mutex.h"
#include "common/status.h"
#include "server/service/reactors.h"
#include "server/jobs/dataset.h"
#include "server/jobs/state_cache.h"
#include "server/jobs/world_model_jobs.h"
#include "server/jobs/world_model_store.h"

namespace metaadapt::service {
namespace {

// A server stream fed from another thread: Push() queues a message; while a
// write is in flight only the newest non-final message is kept (progress
// and policies supersede each other); a final message is always written and
// then the stream finishes OK. on_done runs once, before the reactor is
// deleted (unsubscribe there).
template <typename T>
class PushWriter final : public grpc::ServerWriteReactor<T> {
 public:
  explicit PushWriter(std::function<void()> on_done = nullptr) : on_done_(std::move(on_done)) {}

  void set_on_done(std::function<void()> on_done) {
    absl::MutexLock lock(&mu_);
    on_done_ = std::move(on_done);
  }

  // final_status: the status the stream ends with after a final message.
  void Push(const T& message, bool final, const absl::Status& final_status = absl::OkStatus()) {
    absl::MutexLock lock(&mu_);
    if (finished_ || final_queued_) return;
    if (final) error_ = final_status;
    if (!pending_.empty() && !pending_final_.back()) {
      pending_.back() = message;
      pending_final_.back() = final;
    } else {
      pending_.push_back(message);
      pending_final_.push_back(final);
    }
    final_queued_ = final;
    WriteNextLocked();
  }

  void FinishWith(const absl::Status& status) {
    absl::MutexLock lock(&mu_);
    if (finished_) return;
    error_ = status;
    if (!writing_ && pending_.empty()) {
      finished_ = true;
      this->Finish(ToGrpcStatus(status));
    }
  }

  void OnWriteDone(bool ok) override {
    absl::MutexLock lock(&mu_);
    writing_ = false;
    if (!ok) {
      if (!finished_) {
        finished_ = true;
        this->Finish(grpc::Status(grpc::StatusCode::CANCELLED, "client went away"));
      }
      return;
    }
    if (!pending_.empty()) return WriteNextLocked();
    if (current_final_ || !error_.ok()) {
      finished_ = true;
      this->Finish(ToGrpcStatus(error_));
    }
  }

  void OnCancel() override {
    absl::MutexLock lock(&mu_);
    if (!finished_ && !writing_) {
      finished_ = true;
      this->Finish(grpc::Status(grpc::StatusCode::CANCELLED, "cancelled by the client"));
    }
    cancelled_ = true;
  }

  void OnDone() override {
    std::function<void()> on_done;
    {
      absl::MutexLock lock(&mu_);
      on_done = std::move(on_done_);
    }
    if (on_done) on_done();
    delete this;
  }

 private:
  void WriteNextLocked() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_) {
    if (writing_ || finished_ || pending_.empty()) return;
    if (cancelled_) {
      finished_ = true;
      this->Finish(grpc::Status(grpc::StatusCode::CANCELLED, "cancelled by the client"));
      return;
    }
    current_ = std::move(pending_.front());
    current_final_ = pending_final_.front();
    pending_.pop_front();
    pending_final_.pop_front();
    writing_ = true;
    this->StartWrite(&current_);
  }

  absl::Mutex mu_;
  std::function<void()> on_done_ ABSL_GUARDED_BY(mu_);
  std::deque<T> pending_ ABSL_GUARDED_BY(mu_);
  std::deque<bool> pending_final_ ABSL_GUARDED_BY(mu_);
  T current_ ABSL_GUARDED_BY(mu_);
  bool current_final_ ABSL_GUARDED_BY(mu_) = false;
  bool writing_ ABSL_GUARDED_BY(mu_) = false;
  bool final_queued_ ABSL_GUARDED_BY(mu_) = false;
  bool finished_ ABSL_GUARDED_BY(mu_) = false;
  bool cancelled_ ABSL_GUARDED_BY(mu_) = false;
  absl::Status error_ ABSL_GUARDED_BY(mu_);
};

template <typename T>
grpc::ServerWriteReactor<T>* Refuse(const absl::Status& status) {
  return new RefusedWriter<T>(status);
}

// Streams a job's progress until it ends.
grpc::ServerWriteReactor<v1::JobProgress>* WatchUntilEnd(jobs::JobManager* jobs, const std::string& id) {
  auto* writer = new PushWriter<v1::JobProgress>();
  absl::StatusOr<int64_t> token = jobs->Watch(id, [writer](const v1::JobProgress& progress) {
    const bool final = jobs::IsFinal(progress.state());
    // The stream ends with the job's own status, after its final report.
    writer->Push(progress, final,
                 progress.error_code() == 0
                     ? absl::OkStatus()
                     : absl::Status(static_cast<absl::StatusCode>(progress.error_code()),
                                    absl::StrCat("job ", progress.job_id(), ": ", progress.error())));
  });
  if (!token.ok()) {
    writer->FinishWith(token.status());
  } else if (*token != 0) {
    writer->set_on_done([jobs, id, t = *token] { jobs->Unwatch(id, t); });
  }
  return writer;
}

}  // namespace

grpc::ServerWriteReactor<v1::JobProgress>* TrainingServiceImpl::StartAndWatch(
    v1::Job job, absl::StatusOr<jobs::JobManager::Run> run) {
  if (!run.ok()) return Refuse<v1::JobProgress>(run.status());
  absl::StatusOr<v1::Job> started = jobs_->Start(std::move(job), *std::move(run));
  if (!started.ok()) return Refuse<v1::JobProgress>(started.status());
  return WatchUntilEnd(jobs_, started->job_id());
}

grpc::ServerWriteReactor<v1::JobProgress>* TrainingServiceImpl::TrainPolicy(
    grpc::CallbackServerContext* context, const v1::TrainPolicyRequest* request) {
  v1::Job job;
  job.set_kind(v1::JOB_KIND_TRAIN_POLICY);
  job.set_task("");
  *job.mutable_train_request() = *request;
  return StartAndWatch(std::move(job), jobs::PrepareTrainPolicy(deps_, *request));
}

grpc::ServerWriteReactor<v1::JobProgress>* TrainingServiceImpl::Adapt(grpc::CallbackServerContext* context,
                                                                      const v1::AdaptRequest* request) {
  if (request->test_task().empty()) {
    return Refuse<v1::JobProgress>(absl::InvalidArgumentError("test_task: empty"));
  }
  v1::Job job;
  job.set_kind(v1::JOB_KIND_ADAPT);
  job.set_task(request->test_task());
  *job.mutable_adapt_request() = *request;
  return StartAndWatch(std::move(job), jobs::PrepareAdapt(deps_, *request));
}

grpc::ServerWriteReactor<v1::JobProgress>* TrainingServiceImpl::TrainWorldModel(
    grpc::CallbackServerContext* context, const v1::TrainWorldModelRequest* request) {
  v1::Job job;
  job.set_kind(v1::JOB_KIND_TRAIN_WORLD_MODEL);
  job.set_task("");
  *job.mutable_train_world_model_request() = *request;
  return StartAndWatch(std::move(job), jobs::PrepareTrainWorldModel(deps_, *request));
}

grpc::ServerUnaryReactor* TrainingServiceImpl::GetJob(grpc::CallbackServerContext* context,
                                                      const v1::GetJobRequest* request, v1::Job* response) {
  absl::StatusOr<v1::Job> job = jobs_->Get(request->job_id());
  if (job.ok()) *response = *std::move(job);
  return FinishNow(context, job.status());
}

grpc::ServerUnaryReactor* TrainingServiceImpl::ListJobs(grpc::CallbackServerContext* context,
                                                        const v1::ListJobsRequest* request,
                                                        v1::ListJobsResponse* response) {
  for (v1::Job& job : jobs_->List(request->task())) *response->add_jobs() = std::move(job);
  return FinishNow(context, absl::OkStatus());
}

grpc::ServerWriteReactor<v1::JobProgress>* TrainingServiceImpl::WatchJob(
    grpc::CallbackServerContext* context, const v1::WatchJobRequest* request) {
  return WatchUntilEnd(jobs_, request->job_id());
}

grpc::ServerUnaryReactor* TrainingServiceImpl::CancelJob(grpc::CallbackServerContext* context,
                                                         const v1::CancelJobRequest* request,
                                                         v1::Job* response) {
  absl::StatusOr<v1::Job> job = jobs_->Cancel(request->job_id());
  if (job.ok()) *response = *std::move(job);
  return FinishNow(context, job.status());
}

grpc::ServerUnaryReactor* ModelServiceImpl::GetPolicy(grpc::CallbackServerContext* context,
                                                      const v1::GetPolicyRequest* request,
                                                      v1::Policy* response) {
  if (request->version() < 0) return FinishNow(context, absl::InvalidArgumentError("version: negative"));
  if (!request->task().empty() && !deps_.store->FindTask(request->task()).ok()) {
    return FinishNow(context, absl::NotFoundError(absl::StrCat("task '", request->task(), "' not found")));
  }
  absl::StatusOr<v1::Policy> policy =
      deps_.policies->Get(request->task(), request->version(), !request->metadata_only());
  if (policy.ok()) *response = *std::move(policy);
  return FinishNow(context, policy.status());
}

grpc::ServerUnaryReactor* ModelServiceImpl::ListPolicies(grpc::CallbackServerContext* context,
                                                         const v1::ListPoliciesRequest* request,
                                                         v1::ListPoliciesResponse* response) {
  absl::StatusOr<std::vector<v1::Policy>> policies =
      deps_.policies->List(request->task(), request->all_tasks());
  if (policies.ok()) {
    for (v1::Policy& p : *policies) *response->add_policies() = std::move(p);
  }
  return FinishNow(context, policies.status());
}

grpc::ServerWriteReactor<v1::Policy>* ModelServiceImpl::WatchPolicy(grpc::CallbackServerContext* context,
                                                                    const v1::WatchPolicyRequest* request) {
  if (!request->task().empty() && !deps_.store->FindTask(request->task()).ok()) {
    return Refuse<v1::Policy>(absl::NotFoundError(absl::StrCat("task '", request->task(), "' not found")));
  }
  auto* writer = new PushWriter<v1::Policy>();
  jobs::PolicyStore* policies = deps_.policies;
  const int64_t token = policies->Watch(request->task(), [writer](const v1::Policy& policy) {
    writer->Push(policy, /*final=*/false);
  });
  writer->set_on_done([policies, token] { policies->Unwatch(token); });
  if (request->include_current()) {
    absl::StatusOr<v1::Policy> current = policies->Get(request->task(), 0, true);
    if (current.ok()) writer->Push(*current, false);
  }
  return writer;
}

grpc::ServerWriteReactor<v1::ImportanceWeightsChunk>* ModelServiceImpl::GetImportanceWeights(
    grpc::CallbackServerContext* context, const v1::GetImportanceWeightsRequest* request) {
  if (request->limit() < 0) {
    return Refuse<v1::ImportanceWeightsChunk>(absl::InvalidArgumentError("limit: negative"));
  }
  if (request->audit_size() < 0 || request->audit_size() > 10000) {
    return Refuse<v1::ImportanceWeightsChunk>(
        absl::InvalidArgumentError("audit_size: outside 0..10000"));
  }
  if (!deps_.store->FindTask(request->test_task()).ok()) {
    return Refuse<v1::ImportanceWeightsChunk>(
        absl::NotFoundError(absl::StrCat("task '", request->test_task(), "' not found")));
  }
  absl::StatusOr<jobs::StoredWeights> weights = jobs::LoadWeights(*deps_.store, request->test_task());
  if (!weights.ok()) return Refuse<v1::ImportanceWeightsChunk>(weights.status());
  // Episode keys and task names of the episodes the rows come from (not of
  // every episode in the file).
  absl::flat_hash_map<int64_t, std::pair<std::string, std::string>> episodes;
  for (int64_t key : weights->row_keys) episodes[jobs::StepKeyEpisode(key)];
  absl::Status read = deps_.store->Read([&](storage::Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(storage::StatementLease q, db.Prepare(
        "SELECT e.episode_key, t.name FROM episodes e JOIN tasks t ON e.task_id = t.id WHERE e.id = ?"));
    for (auto& [id, names] : episodes) {
      q->Reset();
      q->BindInt(1, id);
      ASSIGN_OR_RETURN(bool row, q->Step());
      if (row) names = {std::string(q->ColumnText(0)), std::string(q->ColumnText(1))};
    }
    return absl::OkStatus();
  });
  if (!read.ok()) return Refuse<v1::ImportanceWeightsChunk>(read);
  const int64_t n = static_cast<int64_t>(weights->row_keys.size());
  auto weight_of = [&](int64_t i) {
    v1::ImportanceWeight w;
    const int64_t key = weights->row_keys[i];
    const auto& names = episodes.at(jobs::StepKeyEpisode(key));
    w.set_episode_id(names.first);
    w.set_task(names.second);
    w.set_step_index(jobs::StepKeyIndex(key));
    w.set_p(weights->row_logits[i]);
    w.set_weight(weights->row_weights[i]);
    return w;
  };
  std::vector<v1::ImportanceWeightsChunk> chunks;
  const int64_t rows = request->limit() > 0 ? std::min(n, request->limit()) : n;
  chunks.reserve(rows + 1);
  for (int64_t i = 0; i < rows; ++i) *chunks.emplace_back().mutable_weight() = weight_of(i);
  v1::WeightsSummary* summary = chunks.emplace_back().mutable_summary();
  summary->set_samples(n);
  summary->set_policy_version(weights->policy_version);
  summary->set_job_id(weights->job_id);
  double sum_sq = 0;
  for (int64_t i = 0; i < n; ++i) {
    const float w = weights->row_weights[i];
    sum_sq += double{w} * w;
    const std::string& task = episodes.at(jobs::StepKeyEpisode(weights->row_keys[i])).second;
    if (!task.empty()) (*summary->mutable_mass_per_task())[task] += w;
  }
  summary->set_effective_sample_size(sum_sq > 0 ? 1.0 / sum_sq : 0.0);
  const int k = static_cast<int>(std::min<int64_t>(n, request->audit_size() > 0 ? request->audit_size() : 10));
  std::vector<int64_t> order(n);
  std::iota(order.begin(), order.end(), 0);
  std::stable_sort(order.begin(), order.end(), [&](int64_t a, int64_t b) {
    return weights->row_weights[a] < weights->row_weights[b];
  });
  for (int i = 0; i < k; ++i) *summary->add_lowest() = weight_of(order[i]);
  for (int i = 0; i < k; ++i) *summary->add_highest() = weight_of(order[n - 1 - i]);
  return new QueueWriter<v1::ImportanceWeightsChunk>(std::move(chunks));
}

namespace {

// GetWorldModel's data chunks: well under gRPC's default 4 MB message limit.
constexpr size_t kWorldModelChunkBytes = 1 << 20;
// ReadStates' states per message.
constexpr int kStatesPerChunk = 256;

}  // namespace

grpc::ServerWriteReactor<v1::WorldModelChunk>* ModelServiceImpl::GetWorldModel(
    grpc::CallbackServerContext* context, const v1::GetWorldModelRequest* request) {
  if (request->version() < 0) {
    return Refuse<v1::WorldModelChunk>(absl::InvalidArgumentError("version: negative"));
  }
  std::vector<v1::WorldModelChunk> chunks;
  if (request->metadata_only()) {
    absl::StatusOr<v1::WorldModel> header = deps_.world_models->GetHeader(request->version());
    if (!header.ok()) return Refuse<v1::WorldModelChunk>(header.status());
    *chunks.emplace_back().mutable_header() = *std::move(header);
    return new QueueWriter<v1::WorldModelChunk>(std::move(chunks));
  }
  absl::StatusOr<jobs::SerializedWorldModel> model = deps_.world_models->GetSerialized(request->version());
  if (!model.ok()) return Refuse<v1::WorldModelChunk>(model.status());
  v1::WorldModelChunk& first = chunks.emplace_back();
  *first.mutable_header() = model->header;
  first.set_serialized_bytes(static_cast<int64_t>(model->bytes.size()));
  first.set_serialized_xxh64(model->xxh64);
  for (size_t at = 0; at < model->bytes.size(); at += kWorldModelChunkBytes) {
    v1::WorldModelChunk& chunk = at == 0 ? first : chunks.emplace_back();
    chunk.set_data(model->bytes.substr(at, kWorldModelChunkBytes));
  }
  if (request->include_reconstruction_sheet()) {
    absl::StatusOr<std::string> sheet = deps_.world_models->GetSheet(model->header.version());
    if (!sheet.ok()) return Refuse<v1::WorldModelChunk>(sheet.status());
    chunks.emplace_back().set_reconstruction_sheet_png(*std::move(sheet));
  }
  return new QueueWriter<v1::WorldModelChunk>(std::move(chunks));
}

grpc::ServerUnaryReactor* ModelServiceImpl::ListWorldModels(grpc::CallbackServerContext* context,
                                                            const v1::ListWorldModelsRequest* request,
                                                            v1::ListWorldModelsResponse* response) {
  absl::StatusOr<std::vector<v1::WorldModel>> models = deps_.world_models->List();
  if (models.ok()) {
    for (v1::WorldModel& m : *models) *response->add_world_models() = std::move(m);
  }
  return FinishNow(context, models.status());
}

grpc::ServerWriteReactor<v1::StatesChunk>* ModelServiceImpl::ReadStates(
    grpc::CallbackServerContext* context, const v1::ReadStatesRequest* request) {
  if (request->world_model_version() < 0 || request->start_index() < 0 || request->limit() < 0) {
    return Refuse<v1::StatesChunk>(absl::InvalidArgumentError(
        request->world_model_version() < 0 ? "world_model_version: negative"
        : request->start_index() < 0       ? "start_index: negative"
                                           : "limit: negative"));
  }
  absl::StatusOr<v1::WorldModel> header = deps_.world_models->GetHeader(request->world_model_version());
  if (!header.ok()) return Refuse<v1::StatesChunk>(header.status());
  absl::StatusOr<std::optional<storage::EpisodeSnapshot>> episode =
      deps_.store->LoadEpisode(request->episode_id());
  if (!episode.ok()) return Refuse<v1::StatesChunk>(episode.status());
  if (!episode->has_value()) {
    return Refuse<v1::StatesChunk>(
        absl::NotFoundError(absl::StrCat("episode '", request->episode_id(), "' not found")));
  }
  const std::optional<storage::EpisodeShape>& shape = (*episode)->shape;
  if (!shape.has_value() || shape->kind == storage::ObsKind::kFeatures) {
    return Refuse<v1::StatesChunk>(absl::FailedPreconditionError(absl::StrCat(
        "episode '", request->episode_id(), "' has no frames (",
        shape.has_value() ? "feature vectors" : "no steps yet",
        "): only image steps have world-model states")));
  }
  const v1::Preprocessing& pre = header->preprocessing();
  if (shape->width != pre.frame_width() || shape->height != pre.frame_height()) {
    return Refuse<v1::StatesChunk>(absl::FailedPreconditionError(absl::StrCat(
        "episode '", request->episode_id(), "' has frames of ", shape->width, "x", shape->height,
        "; world model version ", header->version(), " takes ", pre.frame_width(), "x",
        pre.frame_height())));
  }
  const int64_t id = (*episode)->id;
  // Missing states are computed on the cache's worker, not here.
  auto* writer = new QueueWriter<v1::StatesChunk>();
  jobs::StateCache* cache = deps_.state_cache;
  const int64_t version = header->version();
  const int64_t from = request->start_index();
  const int64_t limit = request->limit();
  cache->EnsureAsync(version, {id}, [writer, cache, version, id, from, limit](
                                        absl::StatusOr<jobs::EnsureReport> report) {
    if (!report.ok()) return writer->Start({}, report.status());
    absl::StatusOr<std::vector<jobs::StateCache::Row>> rows = cache->Read(version, id, from, limit);
    if (!rows.ok()) return writer->Start({}, rows.status());
    std::vector<v1::StatesChunk> chunks;
    for (size_t i = 0; i < rows->size(); ++i) {
      if (i % kStatesPerChunk == 0) chunks.emplace_back().set_world_model_version(version);
      v1::StepState* state = chunks.back().add_states();
      state->set_step_index((*rows)[i].index);
      state->mutable_state()->Add((*rows)[i].state.begin(), (*rows)[i].state.end());
    }
    writer->Start(std::move(chunks), absl::OkStatus());
  });
  return writer;
}

}  // namespace metaadapt::service
