#include "client/lib/client.h"

#include <thread>
#include <utility>

#include "absl/strings/str_cat.h"
#include "absl/synchronization/mutex.h"
#include "absl/synchronization/notification.h"
#include "client/lib/models.h"
#include "common/grpc_status.h"
#include "common/status.h"

namespace metaadapt::client {
namespace {

// The server's code and message as they are: its messages name the field,
// the task or the job already, and tools print them unchanged.
absl::Status CallStatus(const grpc::Status& status, absl::string_view /*method*/) {
  return FromGrpcStatus(status);
}

// How often a follower looks at its cancel flag, and how long it waits for
// the stream to name its job once the flag is set.
constexpr absl::Duration kCancelPoll = absl::Milliseconds(50);
constexpr absl::Duration kCancelGrace = absl::Seconds(5);

}  // namespace

absl::StatusOr<std::unique_ptr<Client>> Client::Connect(const std::string& target, const ChannelOptions& options) {
  ASSIGN_OR_RETURN(std::shared_ptr<grpc::Channel> channel, ConnectToServer(target, options));
  return std::make_unique<Client>(std::move(channel), target);
}

Client::Client(std::shared_ptr<grpc::Channel> channel, std::string target)
    : channel_(std::move(channel)),
      target_(std::move(target)),
      demonstrations_(v1::DemonstrationService::NewStub(channel_)),
      training_(v1::TrainingService::NewStub(channel_)),
      models_(v1::ModelService::NewStub(channel_)),
      auth_(v1::AuthService::NewStub(channel_)),
      ops_(v1::OpsService::NewStub(channel_)) {}

std::unique_ptr<grpc::ClientContext> Client::Context() const {
  auto context = std::make_unique<grpc::ClientContext>();
  context->set_deadline(absl::ToChronoTime(absl::Now() + timeout_));
  return context;
}

absl::StatusOr<v1::Task> Client::CreateTask(const v1::Task& task) {
  v1::CreateTaskRequest request;
  *request.mutable_task() = task;
  v1::Task created;
  RETURN_IF_ERROR(CallStatus(demonstrations_->CreateTask(Context().get(), request, &created), "CreateTask"));
  return created;
}

absl::StatusOr<std::vector<v1::Task>> Client::ListTasks(v1::Split split) {
  v1::ListTasksRequest request;
  request.set_split(split);
  v1::ListTasksResponse response;
  RETURN_IF_ERROR(CallStatus(demonstrations_->ListTasks(Context().get(), request, &response), "ListTasks"));
  return std::vector<v1::Task>(response.tasks().begin(), response.tasks().end());
}

absl::StatusOr<std::vector<v1::Episode>> Client::ListEpisodes(const std::string& task) {
  v1::ListEpisodesRequest request;
  request.set_task(task);
  v1::ListEpisodesResponse response;
  RETURN_IF_ERROR(CallStatus(demonstrations_->ListEpisodes(Context().get(), request, &response), "ListEpisodes"));
  return std::vector<v1::Episode>(response.episodes().begin(), response.episodes().end());
}

absl::StatusOr<v1::GetEpisodeResponse> Client::GetEpisode(const std::string& episode_id, bool include_overrides) {
  v1::GetEpisodeRequest request;
  request.set_episode_id(episode_id);
  request.set_include_overrides(include_overrides);
  v1::GetEpisodeResponse response;
  RETURN_IF_ERROR(CallStatus(demonstrations_->GetEpisode(Context().get(), request, &response), "GetEpisode"));
  return response;
}

absl::StatusOr<v1::GetStatsResponse> Client::GetStats() {
  v1::GetStatsResponse response;
  RETURN_IF_ERROR(CallStatus(demonstrations_->GetStats(Context().get(), v1::GetStatsRequest(), &response),
                             "GetStats"));
  return response;
}

absl::StatusOr<v1::JobProgress> Client::FollowJob(
    const char* method, const FollowOptions& follow,
    const std::function<std::unique_ptr<grpc::ClientReader<v1::JobProgress>>(grpc::ClientContext*)>& start) {
  grpc::ClientContext context;
  if (follow.deadline != absl::InfiniteDuration()) {
    context.set_deadline(absl::ToChronoTime(absl::Now() + follow.deadline));
  }
  std::unique_ptr<grpc::ClientReader<v1::JobProgress>> reader = start(&context);
  // Cancellation: a thread watches the flag while the stream is read, and
  // cancels the job on the server once its id is known (the first report
  // carries it); the stream then ends with the job's CANCELLED report. An
  // unreachable server is asked again at the next poll; a stream that has
  // not named its job kCancelGrace after the flag is set is given up
  // (TryCancel: the call ends CANCELLED, the job may run on).
  absl::Mutex mu;
  std::string job_id;  // guarded by mu
  absl::Notification done;
  std::thread canceller;
  if (follow.cancel != nullptr) {
    canceller = std::thread([&] {
      bool sent = false;
      absl::Time asked = absl::InfiniteFuture();
      while (!done.WaitForNotificationWithTimeout(kCancelPoll)) {
        if (sent || !follow.cancel->load()) continue;
        if (asked == absl::InfiniteFuture()) asked = absl::Now();
        std::string id;
        {
          absl::MutexLock lock(&mu);
          id = job_id;
        }
        if (id.empty()) {
          if (absl::Now() - asked > kCancelGrace) {
            context.TryCancel();
            sent = true;
          }
          continue;
        }
        // A job that ended meanwhile answers FAILED_PRECONDITION: nothing
        // left to cancel.
        sent = !absl::IsUnavailable(CancelJob(id).status());
      }
    });
  }
  v1::JobProgress progress, last;
  while (reader->Read(&progress)) {
    if (last.job_id().empty()) {
      absl::MutexLock lock(&mu);
      job_id = progress.job_id();
    }
    if (follow.on_progress) follow.on_progress(progress);
    last = progress;
  }
  const grpc::Status status = reader->Finish();
  done.Notify();
  if (canceller.joinable()) canceller.join();
  RETURN_IF_ERROR(CallStatus(status, method));
  return last;
}

absl::StatusOr<v1::JobProgress> Client::TrainPolicy(const v1::TrainPolicyRequest& request,
                                                    const FollowOptions& follow) {
  return FollowJob("TrainPolicy", follow,
                   [&](grpc::ClientContext* context) { return training_->TrainPolicy(context, request); });
}

absl::StatusOr<v1::JobProgress> Client::Adapt(const v1::AdaptRequest& request, const FollowOptions& follow) {
  return FollowJob("Adapt", follow,
                   [&](grpc::ClientContext* context) { return training_->Adapt(context, request); });
}

absl::StatusOr<v1::JobProgress> Client::TrainWorldModel(const v1::TrainWorldModelRequest& request,
                                                        const FollowOptions& follow) {
  return FollowJob("TrainWorldModel", follow,
                   [&](grpc::ClientContext* context) { return training_->TrainWorldModel(context, request); });
}

absl::StatusOr<v1::JobProgress> Client::WatchJob(const std::string& job_id, const FollowOptions& follow) {
  v1::WatchJobRequest request;
  request.set_job_id(job_id);
  return FollowJob("WatchJob", follow,
                   [&](grpc::ClientContext* context) { return training_->WatchJob(context, request); });
}

absl::StatusOr<v1::Job> Client::CancelJob(const std::string& job_id) {
  v1::CancelJobRequest request;
  request.set_job_id(job_id);
  v1::Job job;
  RETURN_IF_ERROR(CallStatus(training_->CancelJob(Context().get(), request, &job), "CancelJob"));
  return job;
}

absl::StatusOr<v1::Policy> Client::GetPolicy(const std::string& task, int64_t version, bool metadata_only) {
  return FetchPolicy(*models_, task, version, absl::ToInt64Milliseconds(timeout_), metadata_only);
}

absl::StatusOr<v1::WeightsSummary> Client::GetImportanceWeights(const std::string& test_task, int64_t limit,
                                                                std::vector<v1::ImportanceWeight>* rows) {
  v1::GetImportanceWeightsRequest request;
  request.set_test_task(test_task);
  request.set_limit(limit);
  grpc::ClientContext context;
  context.set_deadline(absl::ToChronoTime(absl::Now() + timeout_));
  auto reader = models_->GetImportanceWeights(&context, request);
  v1::ImportanceWeightsChunk chunk;
  v1::WeightsSummary summary;
  while (reader->Read(&chunk)) {
    if (chunk.has_summary()) summary = chunk.summary();
    if (chunk.has_weight() && rows != nullptr) rows->push_back(chunk.weight());
  }
  RETURN_IF_ERROR(CallStatus(reader->Finish(), "GetImportanceWeights"));
  return summary;
}

absl::StatusOr<v1::WorldModel> Client::GetWorldModel(int64_t version, std::string* sheet_png) {
  return FetchWorldModel(*models_, version, sheet_png);
}

}  // namespace metaadapt::client
