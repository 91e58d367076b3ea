#include "server/service/rpc_metrics.h"

#include <chrono>

#include <grpcpp/server_context.h>

#include "common/log.h"

namespace metaadapt::service {
namespace {

using grpc::experimental::InterceptionHookPoints;

class MetricsInterceptor final : public grpc::experimental::Interceptor {
 public:
  MetricsInterceptor(grpc::experimental::ServerRpcInfo* info, RpcMetrics* metrics)
      : info_(info), metrics_(metrics), method_(info->method() != nullptr ? info->method() : "?"),
        start_(std::chrono::steady_clock::now()) {
    metrics_->Started(method_);
  }
  // A call that ends without sending a status (the client cancelled it)
  // is counted as CANCELLED.
  ~MetricsInterceptor() override {
    if (!ended_) End(grpc::Status(grpc::StatusCode::CANCELLED, "the call ended without a status"));
  }

  void Intercept(grpc::experimental::InterceptorBatchMethods* methods) override {
    // The peer is read while the call is live, never from the destructor
    // (the call's context may be gone by then).
    if (peer_.empty() && info_->server_context() != nullptr) peer_ = info_->server_context()->peer();
    if (methods->QueryInterceptionHookPoint(InterceptionHookPoints::PRE_SEND_STATUS) && !ended_) {
      End(methods->GetSendStatus());
    }
    methods->Proceed();
  }

 private:
  void End(const grpc::Status& status) {
    ended_ = true;
    const double ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - start_).count();
    metrics_->Ended(method_, status.error_code(), ms);
    const std::string& peer = peer_.empty() ? std::string("?") : peer_;
    // Health checks are polled every few seconds by probes: debug, not info.
    const bool health = method_.rfind("/grpc.health.", 0) == 0;
    const LogLevel level = !status.ok() ? LogLevel::kWarning : health ? LogLevel::kDebug : LogLevel::kInfo;
    if (level < GetLogLevel()) return;
    LogMessage line(level, __FILE__, __LINE__);
    line.stream() << "rpc " << method_ << " peer=" << peer << " code=" << StatusCodeName(status.error_code())
                  << " ms=" << static_cast<int64_t>(ms * 1000) / 1000.0;
    if (!status.ok()) line.stream() << " error=\"" << status.error_message() << "\"";
  }

  grpc::experimental::ServerRpcInfo* info_;
  RpcMetrics* metrics_;
  const std::string method_;
  const std::chrono::steady_clock::time_point start_;
  std::string peer_;
  bool ended_ = false;
};

class Factory final : public grpc::experimental::ServerInterceptorFactoryInterface {
 public:
  explicit Factory(RpcMetrics* metrics) : metrics_(metrics) {}
  grpc::experimental::Interceptor* CreateServerInterceptor(grpc::experimental::ServerRpcInfo* info) override {
    return new MetricsInterceptor(info, metrics_);
  }

 private:
  RpcMetrics* metrics_;
};

}  // namespace

const char* StatusCodeName(grpc::StatusCode code) {
  switch (code) {
    case grpc::StatusCode::OK: return "OK";
    case grpc::StatusCode::CANCELLED: return "CANCELLED";
    case grpc::StatusCode::UNKNOWN: return "UNKNOWN";
    case grpc::StatusCode::INVALID_ARGUMENT: return "INVALID_ARGUMENT";
    case grpc::StatusCode::DEADLINE_EXCEEDED: return "DEADLINE_EXCEEDED";
    case grpc::StatusCode::NOT_FOUND: return "NOT_FOUND";
    case grpc::StatusCode::ALREADY_EXISTS: return "ALREADY_EXISTS";
    case grpc::StatusCode::PERMISSION_DENIED: return "PERMISSION_DENIED";
    case grpc::StatusCode::RESOURCE_EXHAUSTED: return "RESOURCE_EXHAUSTED";
    case grpc::StatusCode::FAILED_PRECONDITION: return "FAILED_PRECONDITION";
    case grpc::StatusCode::ABORTED: return "ABORTED";
    case grpc::StatusCode::OUT_OF_RANGE: return "OUT_OF_RANGE";
    case grpc::StatusCode::UNIMPLEMENTED: return "UNIMPLEMENTED";
    case grpc::StatusCode::INTERNAL: return "INTERNAL";
    case grpc::StatusCode::UNAVAILABLE: return "UNAVAILABLE";
    case grpc::StatusCode::DATA_LOSS: return "DATA_LOSS";
    case grpc::StatusCode::UNAUTHENTICATED: return "UNAUTHENTICATED";
    default: return "UNKNOWN";
  }
}

v1::Histogram ToProto(const Histogram& histogram) {
  v1::Histogram out;
  for (double b : histogram.bounds()) out.add_upper_bounds(b);
  for (int64_t c : histogram.counts()) out.add_counts(c);
  out.set_count(histogram.count());
  out.set_sum(histogram.sum());
  out.set_p50(histogram.Quantile(0.5));
  out.set_p99(histogram.Quantile(0.99));
  out.set_max(histogram.max());
  return out;
}

void RpcMetrics::Started(const std::string& method) {
  absl::MutexLock lock(&mu_);
  ++methods_[method].in_flight;
}

void RpcMetrics::Ended(const std::string& method, grpc::StatusCode code, double ms) {
  absl::MutexLock lock(&mu_);
  Method& m = methods_[method];
  --m.in_flight;
  ++m.calls[code];
  m.latency_ms.Observe(ms);
}

int64_t RpcMetrics::InFlight(const std::string& method) const {
  absl::MutexLock lock(&mu_);
  auto it = methods_.find(method);
  return it == methods_.end() ? 0 : it->second.in_flight;
}

std::vector<v1::MethodMetrics> RpcMetrics::Snapshot() const {
  absl::MutexLock lock(&mu_);
  std::vector<v1::MethodMetrics> out;
  for (const auto& [name, m] : methods_) {
    v1::MethodMetrics& metrics = out.emplace_back();
    metrics.set_method(name);
    for (const auto& [code, n] : m.calls) (*metrics.mutable_calls_by_code())[StatusCodeName(code)] = n;
    *metrics.mutable_latency_ms() = ToProto(m.latency_ms);
    metrics.set_in_flight(m.in_flight);
  }
  return out;
}

std::unique_ptr<grpc::experimental::ServerInterceptorFactoryInterface> RpcMetrics::InterceptorFactory() {
  return std::make_unique<Factory>(this);
}

}  // namespace metaadapt::service
