// The typed C++ client: one channel to a metaadapt server, its stubs, and
// the calls the tools make, with deadlines and statuses handled once.
//
//   ASSIGN_OR_RETURN(std::unique_ptr<client::Client> c, client::Client::Connect(address, channel));
//   ASSIGN_OR_RETURN(v1::JobProgress last, c->TrainPolicy(request, {.on_progress = print}));
//   ASSIGN_OR_RETURN(v1::Policy theta, c->GetPolicy("", last.policy_version()));
//
// Long work is a job (training.proto): TrainPolicy, Adapt, TrainWorldModel
// and WatchJob start or watch one and follow its progress stream to the
// end (FollowJob): every report goes to on_progress, the stream's status is
// the job's, and a `cancel` flag set meanwhile cancels the job on the
// server (CancelJob) and follows it to its CANCELLED report.
//
// Errors are absl::Status with the server's code and message as they are
// (common/grpc_status.h): the server's messages name the field, task or job.
//
// Thread safety: a Client may be shared by threads (gRPC channels and stubs
// are thread safe); each call has a context of its own.
#ifndef METAADAPT_CLIENT_LIB_CLIENT_H_
#define METAADAPT_CLIENT_LIB_CLIENT_H_

#include <atomic>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include <grpcpp/grpcpp.h>

#include "absl/status/statusor.h"
#include "absl/time/time.h"
#include "client/lib/channel.h"
#include "metaadapt/v1/auth.grpc.pb.h"
#include "metaadapt/v1/demonstration.grpc.pb.h"
#include "metaadapt/v1/model.grpc.pb.h"
#include "metaadapt/v1/ops.grpc.pb.h"
#include "metaadapt/v1/training.grpc.pb.h"

namespace metaadapt::client {

// How a job is followed.
struct FollowOptions {
  // Each progress report, in order, on the calling thread.
  std::function<void(const v1::JobProgress&)> on_progress;
  // Set (by any thread) to cancel the job on the server; the stream is read
  // on to the job's final report. Not owned; may be null.
  const std::atomic<bool>* cancel = nullptr;
  // The whole job's deadline (infinite: the job decides how long it takes).
  absl::Duration deadline = absl::InfiniteDuration();
};

class Client {
 public:
  // A channel sized from the server's GetServerInfo (channel.h,
  // ConnectToServer); UNAVAILABLE naming the target if it does not answer
  // within options.timeout.
  static absl::StatusOr<std::unique_ptr<Client>> Connect(const std::string& target,
                                                         const ChannelOptions& options = {});
  // Over a channel the caller made.
  Client(std::shared_ptr<grpc::Channel> channel, std::string target);

  const std::string& target() const { return target_; }
  const std::shared_ptr<grpc::Channel>& channel() const { return channel_; }
  // The stubs, for calls this class does not wrap.
  v1::DemonstrationService::Stub& demonstrations() { return *demonstrations_; }
  v1::TrainingService::Stub& training() { return *training_; }
  v1::ModelService::Stub& models() { return *models_; }
  v1::AuthService::Stub& auth() { return *auth_; }
  v1::OpsService::Stub& ops() { return *ops_; }

  // Unary calls' deadline. Not thread safe: set it before sharing the Client.
  void set_timeout(absl::Duration timeout) { timeout_ = timeout; }

  // --- Tasks and episodes ---
  absl::StatusOr<v1::Task> CreateTask(const v1::Task& task);
  absl::StatusOr<std::vector<v1::Task>> ListTasks(v1::Split split = v1::SPLIT_UNSPECIFIED);
  absl::StatusOr<std::vector<v1::Episode>> ListEpisodes(const std::string& task);
  absl::StatusOr<v1::GetEpisodeResponse> GetEpisode(const std::string& episode_id, bool include_overrides = false);
  absl::StatusOr<v1::GetStatsResponse> GetStats();

  // --- Jobs: each follows the job to its end and returns its last report ---
  absl::StatusOr<v1::JobProgress> TrainPolicy(const v1::TrainPolicyRequest& request,
                                              const FollowOptions& follow = {});
  absl::StatusOr<v1::JobProgress> Adapt(const v1::AdaptRequest& request, const FollowOptions& follow = {});
  absl::StatusOr<v1::JobProgress> TrainWorldModel(const v1::TrainWorldModelRequest& request,
                                                  const FollowOptions& follow = {});
  absl::StatusOr<v1::JobProgress> WatchJob(const std::string& job_id, const FollowOptions& follow = {});
  absl::StatusOr<v1::Job> CancelJob(const std::string& job_id);

  // --- Models ---
  // A task's policy ("" for the global theta*), version 0: the latest.
  absl::StatusOr<v1::Policy> GetPolicy(const std::string& task, int64_t version = 0, bool metadata_only = false);
  // A test task's importance weights (PAPER.md Eq. 4): the summary, and up
  // to `limit` rows (0: all) into `rows` if given.
  absl::StatusOr<v1::WeightsSummary> GetImportanceWeights(const std::string& test_task, int64_t limit = 0,
                                                          std::vector<v1::ImportanceWeight>* rows = nullptr);
  // The world model `version` (0: the latest), reassembled and checked
  // (models.h, FetchWorldModel); sheet_png receives the reconstruction
  // sheet if given.
  absl::StatusOr<v1::WorldModel> GetWorldModel(int64_t version = 0, std::string* sheet_png = nullptr);

 private:
  // A context with the unary deadline.
  std::unique_ptr<grpc::ClientContext> Context() const;
  // Follows a job's progress stream (`start` opens it on `context`).
  absl::StatusOr<v1::JobProgress> FollowJob(
      const char* method, const FollowOptions& follow,
      const std::function<std::unique_ptr<grpc::ClientReader<v1::JobProgress>>(grpc::ClientContext*)>& start);

  std::shared_ptr<grpc::Channel> channel_;
  std::string target_;
  absl::Duration timeout_ = absl::Seconds(30);
  std::unique_ptr<v1::DemonstrationService::Stub> demonstrations_;
  std::unique_ptr<v1::TrainingService::Stub> training_;
  std::unique_ptr<v1::ModelService::Stub> models_;
  std::unique_ptr<v1::AuthService::Stub> auth_;
  std::unique_ptr<v1::OpsService::Stub> ops_;
};

}  // namespace metaadapt::client

#endif  // METAADAPT_CLIENT_LIB_CLIENT_H_
