#include "server/service/training_service.h"

#include <algorithm>
#include <deque>
#include <numeric>
#include <optional>

#include "absl/container/flat_hash_map.h"
#include "absl/strings/str_cat.h"
#include "absl/synchronization/mutex.h"
#include "common/status.h"
#include "server/service/access.h"
#include "server/service/reactors.h"
#include "server/jobs/dataset.h"
#include "server/jobs/world_model_jobs.h"

namespace metaadapt::service {
namespace {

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
  absl::StatusOr<security::Caller> caller = access_->Check(context, "/metaadapt.v1.TrainingService/TrainPolicy", *request);
  if (!caller.ok()) return Refuse<v1::JobProgress>(caller.status());
  v1::Job job;
  job.set_kind(v1::JOB_KIND_TRAIN_POLICY);
  job.set_task("");
  *job.mutable_train_request() = *request;
  return StartAndWatch(std::move(job), jobs::PrepareTrainPolicy(deps_, *request));
}

grpc::ServerWriteReactor<v1::JobProgress>* TrainingServiceImpl::Adapt(grpc::CallbackServerContext* context,
                                                                      const v1::AdaptRequest* request) {
  absl::StatusOr<security::Caller> caller = access_->Check(context, "/metaadapt.v1.TrainingService/Adapt", *request);
  if (!caller.ok()) return Refuse<v1::JobProgress>(caller.status());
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
  absl::StatusOr<security::Caller> caller = access_->Check(context, "/metaadapt.v1.TrainingService/TrainWorldModel", *request);
  if (!caller.ok()) return Refuse<v1::JobProgress>(caller.status());
  v1::Job job;
  job.set_kind(v1::JOB_KIND_TRAIN_WORLD_MODEL);
  job.set_task("");
  *job.mutable_train_world_model_request() = *request;
  return StartAndWatch(std::move(job), jobs::PrepareTrainWorldModel(deps_, *request));
}

grpc::ServerUnaryReactor* TrainingServiceImpl::GetJob(grpc::CallbackServerContext* context,
                                                      const v1::GetJobRequest* request, v1::Job* response) {
  absl::StatusOr<security::Caller> caller = access_->Check(context, "/metaadapt.v1.TrainingService/GetJob", *request);
  if (!caller.ok()) return FinishNow(context, caller.status());
  absl::StatusOr<v1::Job> job = jobs_->Get(request->job_id());
  if (job.ok()) *response = *std::move(job);
  return FinishNow(context, job.status());
}

grpc::ServerUnaryReactor* TrainingServiceImpl::ListJobs(grpc::CallbackServerContext* context,
                                                        const v1::ListJobsRequest* request,
                                                        v1::ListJobsResponse* response) {
  absl::StatusOr<security::Caller> caller = access_->Check(context, "/metaadapt.v1.TrainingService/ListJobs", *request);
  if (!caller.ok()) return FinishNow(context, caller.status());
  for (v1::Job& job : jobs_->List(request->task())) {
    if (Access::ReachesJob(*caller, job)) *response->add_jobs() = std::move(job);
  }
  return FinishNow(context, absl::OkStatus());
}

grpc::ServerWriteReactor<v1::JobProgress>* TrainingServiceImpl::WatchJob(
    grpc::CallbackServerContext* context, const v1::WatchJobRequest* request) {
  absl::StatusOr<security::Caller> caller = access_->Check(context, "/metaadapt.v1.TrainingService/WatchJob", *request);
  if (!caller.ok()) return Refuse<v1::JobProgress>(caller.status());
  return WatchUntilEnd(jobs_, request->job_id());
}

grpc::ServerUnaryReactor* TrainingServiceImpl::CancelJob(grpc::CallbackServerContext* context,
                                                         const v1::CancelJobRequest* request,
                                                         v1::Job* response) {
  absl::StatusOr<security::Caller> caller = access_->Check(context, "/metaadapt.v1.TrainingService/CancelJob", *request);
  if (!caller.ok()) return FinishNow(context, caller.status());
  absl::StatusOr<v1::Job> job = jobs_->Cancel(request->job_id());
  if (job.ok()) *response = *std::move(job);
  return FinishNow(context, job.status());
}

}  // namespace metaadapt::service
