// TrainingService and ModelService over gRPC's callback API: thin handlers
// over the JobManager, the job kinds (server/jobs/training_jobs.h) and the
// PolicyStore. Requests are checked on the RPC thread (cheap lookups and
// counts); the work runs on the job workers. Progress and policy streams
// are written from a reactor that keeps only the newest report while a
// write is in flight, so a slow reader never holds a job up.
//
// Thread safety: called by gRPC from many threads; the state lives in the
// thread-safe JobManager and PolicyStore.
#ifndef METAADAPT_SERVER_SERVICE_TRAINING_SERVICE_H_
#define METAADAPT_SERVER_SERVICE_TRAINING_SERVICE_H_

#include "metaadapt/v1/model.grpc.pb.h"
#include "metaadapt/v1/training.grpc.pb.h"
#include "server/jobs/job_manager.h"
#include "server/jobs/training_jobs.h"

namespace metaadapt::service {

class TrainingServiceImpl final : public v1::TrainingService::CallbackService {
 public:
  TrainingServiceImpl(jobs::TrainingDeps deps, jobs::JobManager* jobs) : deps_(deps), jobs_(jobs) {}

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
  jobs::JobManager* const jobs_;
};

class ModelServiceImpl final : public v1::ModelService::CallbackService {
 public:
  explicit ModelServiceImpl(jobs::TrainingDeps deps) : deps_(deps) {}

  grpc::ServerUnaryReactor* GetPolicy(grpc::CallbackServerContext* context,
                                      const v1::GetPolicyRequest* request, v1::Policy* response) override;
  grpc::ServerUnaryReactor* ListPolicies(grpc::CallbackServerContext* context,
                                         const v1::ListPoliciesRequest* request,
                                         v1::ListPoliciesResponse* response) override;
  grpc::ServerWriteReactor<v1::Policy>* WatchPolicy(grpc::CallbackServerContext* context,
                                                    const v1::WatchPolicyRequest* request) override;
  grpc::ServerWriteReactor<v1::ImportanceWeightsChunk>* GetImportanceWeights(
      grpc::CallbackServerContext* context, const v1::GetImportanceWeightsRequest* request) override;
  // Chunks of the serialised model (WorldModelChunk), read on the RPC
  // thread (a SQLite read; no computation).
  grpc::ServerWriteReactor<v1::WorldModelChunk>* GetWorldModel(
      grpc::CallbackServerContext* context, const v1::GetWorldModelRequest* request) override;
  grpc::ServerUnaryReactor* ListWorldModels(grpc::CallbackServerContext* context,
                                            const v1::ListWorldModelsRequest* request,
                                            v1::ListWorldModelsResponse* response) override;
  // Computes missing states on the state cache's worker, then streams.
  grpc::ServerWriteReactor<v1::StatesChunk>* ReadStates(
      grpc::CallbackServerContext* context, const v1::ReadStatesRequest* request) override;

 private:
  const jobs::TrainingDeps deps_;
};

}  // namespace metaadapt::service

#endif  // METAADAPT_SERVER_SERVICE_TRAINING_SERVICE_H_
