// OpsService over gRPC's callback API, and the metrics it reports: the
// same figures, built by BuildMetrics, back GetMetrics and the Prometheus
// endpoint (metrics_http.h), so the two cannot disagree.
//
// Thread safety: called by gRPC from many threads; everything it reads is
// thread safe (RpcMetrics, the store's counters, the job manager).
#ifndef METAADAPT_SERVER_SERVICE_OPS_SERVICE_H_
#define METAADAPT_SERVER_SERVICE_OPS_SERVICE_H_

#include <atomic>
#include <string>

#include "metaadapt/v1/ops.grpc.pb.h"
#include "common/thread_pool.h"
#include "server/jobs/job_manager.h"
#include "server/service/access.h"
#include "server/service/rpc_metrics.h"
#include "server/storage/store.h"

namespace metaadapt::service {

// Everything but prometheus_text; reads no table (cheap enough to scrape
// every few seconds on any database size).
v1::GetMetricsResponse BuildMetrics(storage::Store& store, jobs::JobManager& jobs, const RpcMetrics& rpc);
// The Prometheus text exposition format 0.0.4 of `metrics`.
std::string RenderPrometheus(const v1::GetMetricsResponse& metrics);

class OpsServiceImpl final : public v1::OpsService::CallbackService {
 public:
  // None owned; all outlive the service. backup_dir: where Backup writes
  // (empty: Backup is refused).
  OpsServiceImpl(storage::Store* store, jobs::JobManager* jobs, const RpcMetrics* rpc,
                 const Access* access, std::string backup_dir);
  ~OpsServiceImpl() override;  // waits for a running backup

  grpc::ServerUnaryReactor* GetMetrics(grpc::CallbackServerContext* context, const v1::GetMetricsRequest* request,
                                       v1::GetMetricsResponse* response) override;
  grpc::ServerUnaryReactor* Backup(grpc::CallbackServerContext* context, const v1::BackupRequest* request,
                                   v1::BackupResponse* response) override;

 private:
  storage::Store* const store_;
  jobs::JobManager* const jobs_;
  const RpcMetrics* const rpc_;
  const Access* const access_;
  const std::string backup_dir_;
  std::atomic<bool> backing_up_{false};
  ThreadPool backups_{1, "metaadapt-backup"};  // the copy never runs on an RPC thread
};

}  // namespace metaadapt::service

#endif  // METAADAPT_SERVER_SERVICE_OPS_SERVICE_H_
