// Per-method RPC metrics and the request log, from one server interceptor:
// calls by status code, handling time (a histogram, in milliseconds: for a
// stream, its whole life) and calls in flight. Every call that ends logs one
// line: method, peer, status code, duration, and the status message of a
// failure. What a request carried is never logged: no metadata (where the
// bearer token travels) and no message bodies.
//
// Thread safety: RpcMetrics is thread safe; an interceptor belongs to its
// call.
#ifndef METAADAPT_SERVER_SERVICE_RPC_METRICS_H_
#define METAADAPT_SERVER_SERVICE_RPC_METRICS_H_

#include <map>
#include <memory>
#include <string>
#include <vector>

#include <grpcpp/support/server_interceptor.h>

#include "absl/base/thread_annotations.h"
#include "absl/synchronization/mutex.h"
#include "common/histogram.h"
#include "metaadapt/v1/ops.pb.h"

namespace metaadapt::service {

class RpcMetrics {
 public:
  RpcMetrics() = default;

  void Started(const std::string& method) ABSL_LOCKS_EXCLUDED(mu_);
  void Ended(const std::string& method, grpc::StatusCode code, double ms) ABSL_LOCKS_EXCLUDED(mu_);
  // Calls of `method` open now.
  int64_t InFlight(const std::string& method) const ABSL_LOCKS_EXCLUDED(mu_);
  // Every method called at least once, in name order.
  std::vector<v1::MethodMetrics> Snapshot() const ABSL_LOCKS_EXCLUDED(mu_);

  // The factory ServerBuilder takes (it keeps a pointer to this, which
  // must outlive the server).
  std::unique_ptr<grpc::experimental::ServerInterceptorFactoryInterface> InterceptorFactory();

 private:
  struct Method {
    std::map<grpc::StatusCode, int64_t> calls;
    Histogram latency_ms{Histogram::LatencyMsBounds()};
    int64_t in_flight = 0;
  };
  mutable absl::Mutex mu_;
  std::map<std::string, Method> methods_ ABSL_GUARDED_BY(mu_);
};

// "OK", "NOT_FOUND", ... (the canonical names).
const char* StatusCodeName(grpc::StatusCode code);
// A histogram as the v1 message, with its p50, p99 and max.
v1::Histogram ToProto(const Histogram& histogram);

}  // namespace metaadapt::service

#endif  // METAADAPT_SERVER_SERVICE_RPC_METRICS_H_
