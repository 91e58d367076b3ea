// TrainingService over gRPC's callback API: thin handlers over the
// JobManager and the job kinds (server/jobs/training_jobs.h,
// world_model_jobs.h). Requests are checked on the RPC thread (cheap lookups
// and counts); the work runs on the job workers. Progress streams are
// written from a reactor that keeps only the newest report while a write is
// in flight, so a slow reader never holds a job up.
//
// Thread safety: called by gRPC from many threads; the state lives in the
// thread-safe JobManager.
#ifndef METAADAPT_SERVER_SERVICE_TRAINING_SERVICE_H_
#define METAADAPT_SERVER_SERVICE_TRAINING_SERVICE_H_

#include "metaadapt/v1/training.grpc.pb.h"
#include "server/jobs/job_manager.h"
#include "server/jobs/training_jobs.h"
#include "server/service/access.h"

namespace metaadapt::service {

class TrainingServiceImpl final : public v1::TrainingService::CallbackService {
 public:
  // Not owned.
  TrainingServiceImpl(jobs::TrainingDeps deps, jobs::JobManager* jobs, const Access* access)
      : deps_(deps), access_(access), jobs_(jobs) {}

  grpc::ServerWriteReactor<v1::JobProgress>* TrainPolicy(grpc::CallbackServerContext* context,
                                                         const v1::TrainPolicyRequest* request) override;
  grpc::ServerWriteReactor<v1::JobProgress>* Adapt(grpc::CallbackServerContext* context,
                                                   const v1::AdaptRequest* request) override;
  grpc::ServerUnaryReactor* GetJob(grpc::CallbackServerContext* context, const v1::GetJobRequest* request,
                                   v1::Job* response) override;
  grpc::ServerUnaryReactor* ListJobs(grpc::CallbackServerContext* context,
                                     const v1::ListJobsRequest* request,
                                     v1::ListJobsResponse* response) override;
  grpc::ServerWriteReactor<v1::JobProgress>* WatchJob(grpc::CallbackServerContext* context,
                                                      const v1::WatchJobRequest* request) override;
  grpc::ServerUnaryReactor* CancelJob(grpc::CallbackServerContext* context,
                                      const v1::CancelJobRequest* request, v1::Job* response) override;
  grpc::ServerWriteReactor<v1::JobProgress>* TrainWorldModel(
      grpc::CallbackServerContext* context, const v1::TrainWorldModelRequest* request) override;

 private:
  grpc::ServerWriteReactor<v1::JobProgress>* StartAndWatch(v1::Job job,
                                                           absl::StatusOr<jobs::JobManager::Run> run);
  const jobs::TrainingDeps deps_;
  const Access* const access_;
  jobs::JobManager* const jobs_;
};

}  // namespace metaadapt::service

#endif  // METAADAPT_SERVER_SERVICE_TRAINING_SERVICE_H_
