// The Prometheus endpoint: GET /metrics on --metrics_listen answers with
// the text exposition format (ops_service.h renders it), served by
// cpp-httplib on one thread of its own, never a gRPC thread. Anything
// else is 404. No authentication: bind it to loopback or a private
// network, as Prometheus exporters usually are.
//
// Thread safety: Start and the destructor from one thread; `render` is
// called on the HTTP thread and must be thread safe.
#ifndef METAADAPT_SERVER_SERVICE_METRICS_HTTP_H_
#define METAADAPT_SERVER_SERVICE_METRICS_HTTP_H_

#include <functional>
#include <memory>
#include <string>
#include <thread>

#include "absl/status/statusor.h"

namespace httplib {
class Server;
}

namespace metaadapt::service {

class MetricsHttp {
 public:
  // listen: host:port (port 0: any free port). INVALID_ARGUMENT naming
  // --metrics_listen if it does not parse, UNAVAILABLE if it cannot bind.
  static absl::StatusOr<std::unique_ptr<MetricsHttp>> Start(const std::string& listen,
                                                           std::function<std::string()> render);
  ~MetricsHttp();  // stops serving and joins the thread
  MetricsHttp(const MetricsHttp&) = delete;
  MetricsHttp& operator=(const MetricsHttp&) = delete;

  int port() const { return port_; }

 private:
  MetricsHttp() = default;
  std::unique_ptr<httplib::Server> server_;
  std::thread thread_;
  int port_ = 0;
};

}  // namespace metaadapt::service

#endif  // METAADAPT_SERVER_SERVICE_METRICS_HTTP_H_
