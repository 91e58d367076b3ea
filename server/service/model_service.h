// ModelService over gRPC's callback API: thin handlers over the PolicyStore,
// the importance-weights report (server/jobs/weights_report.h), the
// WorldModelStore and the StateCache. Reads run on the RPC thread (SQLite
// reads, no computation); missing states are computed on the state cache's
// worker. WatchPolicy streams keep only the newest policy while a write is
// in flight.
//
// Thread safety: called by gRPC from many threads; the state lives in the
// thread-safe stores.
#ifndef METAADAPT_SERVER_SERVICE_MODEL_SERVICE_H_
#define METAADAPT_SERVER_SERVICE_MODEL_SERVICE_H_

#include "metaadapt/v1/model.grpc.pb.h"
#include "server/jobs/training_jobs.h"
#include "server/service/access.h"

namespace metaadapt::service {

class ModelServiceImpl final : public v1::ModelService::CallbackService {
 public:
  // Not owned.
  ModelServiceImpl(jobs::TrainingDeps deps, const Access* access) : deps_(deps), access_(access) {}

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
  const Access* const access_;
};

}  // namespace metaadapt::service

#endif  // METAADAPT_SERVER_SERVICE_MODEL_SERVICE_H_
