// metaadapt-server as a library: Options (every flag, with its default and
// its checks), and a Server that builds, starts and stops the gRPC server
// and its store. main.cc only parses flags into Options and waits for a
// signal.
#ifndef METAADAPT_SERVER_SERVER_H_
#define METAADAPT_SERVER_SERVER_H_

#include <memory>
#include <string>

#include <grpcpp/server.h>

#include "absl/status/statusor.h"
#include "absl/time/time.h"
#include "server/jobs/dataset.h"
#include "server/jobs/job_manager.h"
#include "server/jobs/policy_store.h"
#include "server/jobs/state_cache.h"
#include "server/jobs/world_model_store.h"
#include "server/security/tls.h"
#include "server/security/tokens.h"
#include "server/service/access.h"
#include "server/service/auth_service.h"
#include "server/service/demonstration_service.h"
#include "server/service/metrics_http.h"
#include "server/service/model_service.h"
#include "server/service/ops_service.h"
#include "server/service/rpc_metrics.h"
#include "server/service/reflection_service.h"
#include "server/service/training_service.h"
#include "server/storage/store.h"

namespace metaadapt {

struct ServerOptions {
  // host:port to listen on; port 0 picks a free port (see Server::port()).
  std::string listen = "127.0.0.1:50051";
  // The SQLite database file (created with its directory if absent).
  std::string db_path = storage::kDefaultDatabasePath;
  // NORMAL survives process crashes; FULL also power loss, at some cost.
  storage::Synchronous sync = storage::Synchronous::kNormal;
  // Largest request accepted; larger ones fail with RESOURCE_EXHAUSTED.
  int max_message_bytes = 16 << 20;
  // If set, the bound port is written here once serving (for scripts and
  // tests that start the server on port 0).
  std::string port_file;
  // How long shutdown waits for open streams to commit and close.
  absl::Duration shutdown_grace = absl::Seconds(10);
  // HTTP/2 keepalive (--keepalive_s, --keepalive_timeout_s): the server
  // pings every connection, busy or idle, this often, and closes one whose
  // ping goes unanswered for the timeout, with its streams. A robot whose
  // link died without a FIN or RST (out of radio range) holds its Record
  // streams, and so its --max_record_streams_per_peer slots, no longer than
  // the sum. Clients may ping as often as keepalive_min_client_interval
  // (--keepalive_min_client_interval_s); faster pings get the connection
  // closed (gRPC's too_many_pings).
  absl::Duration keepalive = absl::Seconds(60);
  absl::Duration keepalive_timeout = absl::Seconds(20);
  absl::Duration keepalive_min_client_interval = absl::Seconds(10);
  service::DemonstrationServiceOptions demonstrations;
  int max_batch_ops = 512;
  // Training and adaptation jobs running at once, and the helper threads
  // each job's kernels use besides its own.
  jobs::JobManagerOptions jobs;
  // TLS on the port (security/tls.h): cert and key, and a client CA for
  // mutual TLS. Without them the server needs `insecure`, and plaintext is
  // then refused on an address other machines can reach unless
  // `insecure_remote` forces it too.
  security::TlsFiles tls;
  bool insecure = false;
  bool insecure_remote = false;
  // Bearer tokens (auth.proto) on every RPC but health and reflection:
  // always with TLS; in plaintext only when set.
  bool require_tokens = false;
  // host:port for the Prometheus endpoint (GET /metrics; empty: none), and
  // a file to write its bound port to (for port 0).
  std::string metrics_listen;
  std::string metrics_port_file;
  // Where OpsService.Backup writes its copies (empty: Backup is refused).
  std::string backup_dir;

  // INVALID_ARGUMENT naming the flag (--listen, --read_ahead_bytes,
  // --job_workers, --job_threads, --max_message_bytes, --db, the TLS
  // flags, --insecure) and the reason.
  absl::Status Validate() const;
};

// --sync: "normal" or "full"; INVALID_ARGUMENT naming --sync otherwise.
absl::StatusOr<storage::Synchronous> ParseSynchronous(absl::string_view sync);

// --listen split into its parts; the host without IPv6 brackets.
struct ListenAddress {
  std::string host;
  int port = 0;
};
// INVALID_ARGUMENT naming "listen" unless `listen` is host:port.
absl::StatusOr<ListenAddress> ParseListenAddress(absl::string_view listen);
// 127.0.0.0/8, ::1 or "localhost": reachable only from this machine.
bool IsLoopbackHost(absl::string_view host);

class Server {
 public:
  // Opens the store, registers the services (with health and reflection),
  // binds and starts serving. On error, whatever was built is torn down and
  // the status names the cause (the flag it comes from, and why).
  static absl::StatusOr<std::unique_ptr<Server>> Start(const ServerOptions& options);
  ~Server();

  int port() const { return port_; }
  // The host of --listen (without brackets), and host:port as bound.
  const std::string& host() const { return host_; }
  std::string address() const;
  // Graceful stop: refuse new streams, end open Record streams with
  // UNAVAILABLE after their queued writes commit, stop gRPC, close the store.
  // Idempotent; thread safe.
  void Shutdown();
  // SIGHUP: reads the TLS certificate and key (and client CA) again; new
  // connections use them within about a second, open streams keep theirs.
  // On a bad file the pair in use stays and the status says why.
  // FAILED_PRECONDITION if the server runs in plaintext.
  absl::Status ReloadTls();
  bool tls() const { return tls_ != nullptr; }

 private:
  Server() = default;
  ServerOptions options_;
  int port_ = 0;
  std::string host_;
  std::unique_ptr<storage::Store> store_;
  // Every service's authorization (service/access.h); destroyed after them.
  std::unique_ptr<service::Access> access_;
  std::unique_ptr<service::DemonstrationServiceImpl> demonstrations_;
  std::unique_ptr<jobs::FeatureStateSource> states_;
  std::unique_ptr<jobs::PolicyStore> policies_;
  std::unique_ptr<jobs::JobManager> jobs_;
  std::unique_ptr<jobs::WorldModelStore> world_models_;
  std::unique_ptr<jobs::StateCache> state_cache_;  // uses world_models_
  std::unique_ptr<service::TrainingServiceImpl> training_;
  std::unique_ptr<service::ModelServiceImpl> models_;
  std::unique_ptr<security::TokenRegistry> tokens_;
  std::unique_ptr<service::AuthServiceImpl> auth_;
  std::unique_ptr<service::ReflectionV1> reflection_v1_;
  std::unique_ptr<service::ReflectionV1Alpha> reflection_v1alpha_;
  // Per-method counts and latencies (the interceptor's), GetMetrics, and
  // the Prometheus endpoint.
  std::unique_ptr<service::RpcMetrics> rpc_metrics_;
  std::unique_ptr<service::OpsServiceImpl> ops_;
  std::unique_ptr<service::MetricsHttp> metrics_http_;
  std::unique_ptr<security::TlsServer> tls_;  // null: plaintext
  std::unique_ptr<grpc::Server> grpc_server_;
  absl::Mutex mu_;
  bool shut_down_ ABSL_GUARDED_BY(mu_) = false;
};

}  // namespace metaadapt

#endif  // METAADAPT_SERVER_SERVER_H_
