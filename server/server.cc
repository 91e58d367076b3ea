#include "server/server.h"

#include <arpa/inet.h>
#include <netdb.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>

#include <grpcpp/health_check_service_interface.h>
#include <grpcpp/security/server_credentials.h>
#include <grpcpp/server_builder.h>

#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "common/log.h"
#include "common/status.h"

namespace metaadapt {

namespace {

constexpr int kTransportHeadroomBytes = 1 << 20;

// Why a listening address could not be bound, found by binding it once
// more by hand: gRPC reports only that it failed.
std::string DiagnoseBind(const ListenAddress& listen) {
  addrinfo hints{};
  hints.ai_family = AF_UNSPEC;
  hints.ai_socktype = SOCK_STREAM;
  hints.ai_flags = AI_PASSIVE;
  addrinfo* found = nullptr;
  const int rc =
      ::getaddrinfo(listen.host.c_str(), std::to_string(listen.port).c_str(), &hints, &found);
  if (rc != 0) return absl::StrCat("host '", listen.host, "' does not resolve (", gai_strerror(rc), ")");
  std::string reason = "gRPC could not bind it";
  for (addrinfo* a = found; a != nullptr; a = a->ai_next) {
    const int fd = ::socket(a->ai_family, a->ai_socktype | SOCK_CLOEXEC, a->ai_protocol);
    if (fd < 0) continue;
    const int one = 1;
    ::setsockopt(fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof(one));
    const int bound = ::bind(fd, a->ai_addr, a->ai_addrlen);
    const int error = errno;
    ::close(fd);
    if (bound != 0) {
      reason = error == EADDRINUSE
                   ? absl::StrCat("port ", listen.port, " is already in use (another server?)")
                   : std::string(std::strerror(error));
      break;
    }
  }
  ::freeaddrinfo(found);
  return reason;
}

}  // namespace

absl::StatusOr<ListenAddress> ParseListenAddress(absl::string_view listen) {
  const size_t colon = listen.rfind(':');
  int port = -1;
  if (colon == absl::string_view::npos || !absl::SimpleAtoi(listen.substr(colon + 1), &port) ||
      port < 0 || port > 65535) {
    return absl::InvalidArgumentError(
        absl::StrCat("listen: '", listen, "' is not host:port (port 0 to 65535)"));
  }
  ListenAddress address;
  address.host = std::string(listen.substr(0, colon));
  address.port = port;
  if (address.host.size() >= 2 && address.host.front() == '[' && address.host.back() == ']') {
    address.host = address.host.substr(1, address.host.size() - 2);
  }
  if (address.host.empty()) {
    return absl::InvalidArgumentError(absl::StrCat("listen: '", listen, "' names no host"));
  }
  return address;
}

bool IsLoopbackHost(absl::string_view host) {
  if (host == "localhost" || host == "::1") return true;
  in_addr v4{};
  if (::inet_pton(AF_INET, std::string(host).c_str(), &v4) == 1) {
    return (ntohl(v4.s_addr) >> 24) == 127;
  }
  return false;
}

absl::Status ServerOptions::Validate() const {
  RETURN_IF_ERROR(ParseListenAddress(listen).status());
  if (demonstrations.read_ahead_bytes_per_stream < 1) {
    return absl::InvalidArgumentError(absl::StrCat("--read_ahead_bytes: ",
                                                   demonstrations.read_ahead_bytes_per_stream,
                                                   " must be >= 1"));
  }
  if (demonstrations.limits.max_episode_steps < 1 ||
      demonstrations.limits.max_episode_steps > storage::kMaxStepIndex + 1) {
    return absl::InvalidArgumentError(absl::StrCat("--max_episode_steps: ", demonstrations.limits.max_episode_steps,
                                                   " is outside 1..", storage::kMaxStepIndex + 1));
  }
  for (const auto& [flag, value] : {std::pair<const char*, absl::Duration>{"--keepalive_s", keepalive},
                                    {"--keepalive_timeout_s", keepalive_timeout},
                                    {"--keepalive_min_client_interval_s", keepalive_min_client_interval}}) {
    if (value < absl::Seconds(1)) {
      return absl::InvalidArgumentError(absl::StrCat(flag, ": ", absl::ToInt64Seconds(value), " must be >= 1"));
    }
  }
  if (demonstrations.max_read_duration < absl::Seconds(1)) {
    return absl::InvalidArgumentError(absl::StrCat("--max_read_seconds: ",
                                                   absl::ToInt64Seconds(demonstrations.max_read_duration),
                                                   " must be >= 1"));
  }
  if (demonstrations.limits.max_open_episodes_per_stream < 1) {
    return absl::InvalidArgumentError(absl::StrCat("--max_open_episodes_per_stream: ",
                                                   demonstrations.limits.max_open_episodes_per_stream,
                                                   " must be >= 1"));
  }
  if (demonstrations.limits.image.max_side < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("--max_frame_side: ", demonstrations.limits.image.max_side, " must be >= 1"));
  }
  if (demonstrations.max_record_streams < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("--max_record_streams: ", demonstrations.max_record_streams, " must be >= 1"));
  }
  if (demonstrations.max_record_streams_per_peer < 1) {
    return absl::InvalidArgumentError(absl::StrCat("--max_record_streams_per_peer: ",
                                                   demonstrations.max_record_streams_per_peer, " must be >= 1"));
  }
  if (jobs.max_jobs < 1) {
    return absl::InvalidArgumentError(absl::StrCat("--max_jobs: ", jobs.max_jobs, " must be >= 1"));
  }
  if (jobs.workers < 1) {
    return absl::InvalidArgumentError(absl::StrCat("--job_workers: ", jobs.workers, " must be >= 1"));
  }
  if (jobs.compute_threads < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("--job_threads: ", jobs.compute_threads, " must be >= 0"));
  }
  if (jobs.nice < 0 || jobs.nice > 19) {
    return absl::InvalidArgumentError(absl::StrCat("--job_nice: ", jobs.nice, " is outside 0..19"));
  }
  if (max_message_bytes < 1024) {
    return absl::InvalidArgumentError(
        absl::StrCat("--max_message_bytes: ", max_message_bytes, " is below the minimum of 1024"));
  }
  if (db_path.empty()) return absl::InvalidArgumentError("--db: empty");
  const bool has_tls = !tls.cert_path.empty() || !tls.key_path.empty();
  if (tls.cert_path.empty() != tls.key_path.empty()) {
    return absl::InvalidArgumentError(absl::StrCat(tls.cert_path.empty() ? "--tls_cert" : "--tls_key",
                                                   ": --tls_cert and --tls_key go together"));
  }
  if (!tls.client_ca_path.empty() && !has_tls) {
    return absl::InvalidArgumentError("--tls_client_ca: mutual TLS needs --tls_cert and --tls_key");
  }
  if (has_tls && (insecure || insecure_remote)) {
    return absl::InvalidArgumentError("--insecure: contradicts --tls_cert and --tls_key");
  }
  if (!has_tls && !insecure && !insecure_remote) {
    return absl::InvalidArgumentError(
        "--tls_cert: no TLS certificate given; give --tls_cert and --tls_key, or --insecure for "
        "plaintext on a loopback address");
  }
  if (!has_tls && !insecure_remote) {
    ASSIGN_OR_RETURN(const ListenAddress address, ParseListenAddress(listen));
    if (!IsLoopbackHost(address.host)) {
      return absl::InvalidArgumentError(absl::StrCat(
          "--insecure: plaintext only on a loopback address, not '", address.host,
          "' (anyone who reaches it could read and delete demonstrations); use TLS, or "
          "--insecure_allow_remote to force it"));
    }
  }
  return absl::OkStatus();
}

absl::Status Server::ReloadTls() {
  if (tls_ == nullptr) return absl::FailedPreconditionError("the server runs without TLS");
  return tls_->Reload();
}

absl::StatusOr<storage::Synchronous> ParseSynchronous(absl::string_view sync) {
  if (sync == "normal") return storage::Synchronous::kNormal;
  if (sync == "full") return storage::Synchronous::kFull;
  return absl::InvalidArgumentError(absl::StrCat("--sync: '", sync, "' is not normal or full"));
}

absl::StatusOr<std::unique_ptr<Server>> Server::Start(const ServerOptions& options) {
  RETURN_IF_ERROR(options.Validate());
  ASSIGN_OR_RETURN(const ListenAddress listen, ParseListenAddress(options.listen));
  std::unique_ptr<Server> server(new Server());
  server->options_ = options;
  storage::StoreOptions store_options;
  store_options.path = options.db_path;
  store_options.synchronous = options.sync;
  store_options.max_batch_ops = options.max_batch_ops;
  ASSIGN_OR_RETURN(server->store_, storage::Store::Open(store_options));
  // Tokens are required with TLS (robots on untrusted networks) and on
  // request in plaintext on loopback (tests, local try-outs).
  ASSIGN_OR_RETURN(server->tokens_, security::TokenRegistry::Load(
                                        server->store_.get(), !options.tls.cert_path.empty() || options.require_tokens));
  server->states_ = std::make_unique<jobs::FeatureStateSource>(server->store_.get());
  server->policies_ = std::make_unique<jobs::PolicyStore>(server->store_.get());
  server->jobs_ = std::make_unique<jobs::JobManager>(server->store_.get(), options.jobs);
  RETURN_IF_ERROR(server->jobs_->Init());
  server->world_models_ =
      std::make_unique<jobs::WorldModelStore>(server->store_.get(), server->jobs_->compute());
  server->state_cache_ =
      std::make_unique<jobs::StateCache>(server->store_.get(), server->world_models_.get());
  // Episodes recorded after a world model get their states in the
  // background, as soon as they end.
  service::DemonstrationServiceOptions demonstrations = options.demonstrations;
  demonstrations.max_message_bytes = options.max_message_bytes;
  jobs::StateCache* cache = server->state_cache_.get();
  demonstrations.on_episode_ended = [cache](int64_t episode_id) { cache->OnEpisodeEnded(episode_id); };
  server->access_ = std::make_unique<service::Access>(server->tokens_.get(), server->store_.get(),
                                                      server->jobs_.get());
  demonstrations.access = server->access_.get();
  server->demonstrations_ =
      std::make_unique<service::DemonstrationServiceImpl>(server->store_.get(), demonstrations);
  jobs::TrainingDeps deps{server->store_.get(),        server->states_.get(),
                          server->policies_.get(),     server->world_models_.get(),
                          server->state_cache_.get()};
  server->training_ =
      std::make_unique<service::TrainingServiceImpl>(deps, server->jobs_.get(), server->access_.get());
  server->models_ = std::make_unique<service::ModelServiceImpl>(deps, server->access_.get());
  server->auth_ = std::make_unique<service::AuthServiceImpl>(server->store_.get(), server->tokens_.get(),
                                                             server->access_.get());

  grpc::EnableDefaultHealthCheckService(true);
  // Reflection from the build's descriptor set (json_name and comments
  // kept), in both versions clients ask for.
  ASSIGN_OR_RETURN(std::shared_ptr<const service::DescriptorIndex> descriptors,
                   service::EmbeddedDescriptors({v1::DemonstrationService::service_full_name(),
                                                 v1::TrainingService::service_full_name(),
                                                 v1::ModelService::service_full_name(),
                                                 v1::AuthService::service_full_name(),
                                                 v1::OpsService::service_full_name(), "grpc.health.v1.Health",
                                                 grpc::reflection::v1::ServerReflection::service_full_name(),
                                                 grpc::reflection::v1alpha::ServerReflection::service_full_name()}));
  server->rpc_metrics_ = std::make_unique<service::RpcMetrics>();
  server->ops_ = std::make_unique<service::OpsServiceImpl>(server->store_.get(), server->jobs_.get(),
                                                           server->rpc_metrics_.get(), server->access_.get(),
                                                           options.backup_dir);
  server->reflection_v1_ = std::make_unique<service::ReflectionV1>(descriptors);
  server->reflection_v1alpha_ = std::make_unique<service::ReflectionV1Alpha>(descriptors);

  // Every method runs on the callback API; one missing from
  // DemonstrationCallbackBase would silently answer UNIMPLEMENTED.
  for (grpc::Service* service : std::initializer_list<grpc::Service*>{
           server->demonstrations_.get(), server->training_.get(), server->models_.get(),
           server->auth_.get(), server->ops_.get(), server->reflection_v1_.get(),
           server->reflection_v1alpha_.get()}) {
    if (service->has_synchronous_methods()) {
      return absl::InternalError(
          "a service method is not wired to the callback API (see DemonstrationCallbackBase)");
    }
  }
  grpc::ServerBuilder builder;
  std::shared_ptr<grpc::ServerCredentials> credentials = grpc::InsecureServerCredentials();
  if (!options.tls.cert_path.empty()) {
    ASSIGN_OR_RETURN(server->tls_, security::TlsServer::Create(options.tls, options.db_path + ".tls"));
    credentials = server->tls_->credentials();
  }
  builder.AddListeningPort(options.listen, credentials, &server->port_);
  // gRPC sets SO_REUSEPORT by default, which lets a second server bind the
  // same port and take half of the new connections to another database.
  builder.AddChannelArgument(GRPC_ARG_ALLOW_REUSEPORT, 0);
  // The transport's limit is a little above --max_message_bytes so that
  // Record can refuse a large request itself, naming its size and the flag
  // (gRPC's own refusal names neither); the headroom bounds what a hostile
  // message costs. Unary requests are small by design.
  builder.SetMaxReceiveMessageSize(static_cast<int>(std::min<int64_t>(
      std::numeric_limits<int>::max(), int64_t{options.max_message_bytes} + kTransportHeadroomBytes)));
  // A Record stream carries megabytes per second: let HTTP/2 flow control
  // run far enough ahead that a sender is not stalled waiting for window
  // updates between two batches.
  builder.AddChannelArgument(GRPC_ARG_HTTP2_STREAM_LOOKAHEAD_BYTES, 8 << 20);
  builder.SetMaxSendMessageSize(options.max_message_bytes);
  builder.AddChannelArgument(GRPC_ARG_KEEPALIVE_TIME_MS, static_cast<int>(absl::ToInt64Milliseconds(options.keepalive)));
  builder.AddChannelArgument(GRPC_ARG_KEEPALIVE_TIMEOUT_MS,
                             static_cast<int>(absl::ToInt64Milliseconds(options.keepalive_timeout)));
  builder.AddChannelArgument(GRPC_ARG_KEEPALIVE_PERMIT_WITHOUT_CALLS, 1);
  // gRPC stops pinging after two pings without data by default: a link that
  // dies during a quiet spell would never be found.
  builder.AddChannelArgument(GRPC_ARG_HTTP2_MAX_PINGS_WITHOUT_DATA, 0);
  builder.AddChannelArgument(GRPC_ARG_HTTP2_MIN_RECV_PING_INTERVAL_WITHOUT_DATA_MS,
                             static_cast<int>(absl::ToInt64Milliseconds(options.keepalive_min_client_interval)));
  builder.RegisterService(server->demonstrations_.get());
  builder.RegisterService(server->training_.get());
  builder.RegisterService(server->models_.get());
  builder.RegisterService(server->auth_.get());
  builder.RegisterService(server->ops_.get());
  builder.RegisterService(server->reflection_v1_.get());
  {
    std::vector<std::unique_ptr<grpc::experimental::ServerInterceptorFactoryInterface>> interceptors;
    interceptors.push_back(server->rpc_metrics_->InterceptorFactory());
    builder.experimental().SetInterceptorCreators(std::move(interceptors));
  }
  builder.RegisterService(server->reflection_v1alpha_.get());
  server->grpc_server_ = builder.BuildAndStart();
  if (server->grpc_server_ == nullptr || server->port_ == 0) {
    return absl::UnavailableError(absl::StrCat("listen: cannot serve on '", options.listen,
                                               "': ", DiagnoseBind(listen)));
  }
  server->host_ = listen.host;
  // Each service by name, so that a health check naming one answers
  // SERVING (and NOT_SERVING once shutdown begins), not NOT_FOUND.
  if (grpc::HealthCheckServiceInterface* health = server->grpc_server_->GetHealthCheckService()) {
    for (const char* name : {v1::DemonstrationService::service_full_name(),
                             v1::TrainingService::service_full_name(),
                             v1::AuthService::service_full_name(),
                             v1::ModelService::service_full_name(),
                             v1::OpsService::service_full_name()}) {
      health->SetServingStatus(name, true);
    }
  }
  if (!options.backup_dir.empty()) {
    std::error_code ec;
    std::filesystem::create_directories(options.backup_dir, ec);
    if (ec || !std::filesystem::is_directory(options.backup_dir)) {
      return absl::InvalidArgumentError(
          absl::StrCat("--backup_dir: cannot use '", options.backup_dir, "' as a folder: ", ec.message()));
    }
  }
  if (!options.metrics_listen.empty()) {
    Server* s = server.get();
    ASSIGN_OR_RETURN(server->metrics_http_, service::MetricsHttp::Start(options.metrics_listen, [s] {
                       return service::RenderPrometheus(service::BuildMetrics(*s->store_, *s->jobs_, *s->rpc_metrics_));
                     }));
    METAADAPT_LOG(INFO) << "metrics on http://" << options.metrics_listen.substr(0, options.metrics_listen.rfind(':'))
                        << ":" << server->metrics_http_->port() << "/metrics";
    if (!options.metrics_port_file.empty()) {
      std::ofstream out(options.metrics_port_file);
      out << server->metrics_http_->port() << "\n";
      if (!out) {
        return absl::FailedPreconditionError(
            absl::StrCat("metrics_port_file: cannot write '", options.metrics_port_file, "'"));
      }
    }
  }
  if (!options.port_file.empty()) {
    // Write then rename, so a reader never sees a half-written port.
    const std::string tmp = options.port_file + ".tmp";
    {
      std::ofstream out(tmp);
      out << server->port_ << "\n";
      if (!out) return absl::FailedPreconditionError(absl::StrCat("port_file: cannot write '", tmp, "'"));
    }
    if (std::rename(tmp.c_str(), options.port_file.c_str()) != 0) {
      return absl::FailedPreconditionError(
          absl::StrCat("port_file: cannot rename to '", options.port_file, "'"));
    }
  }
  return server;
}

void Server::Shutdown() {
  {
    absl::MutexLock lock(&mu_);
    if (shut_down_) return;
    shut_down_ = true;
  }
  // A server whose Start failed part way has only some of its parts: each
  // step below runs only if its part was built.
  metrics_http_.reset();  // it reads the store and the jobs
  if (grpc_server_ != nullptr) {
    METAADAPT_LOG(INFO) << "shutting down: closing Record streams";
    if (grpc::HealthCheckServiceInterface* health = grpc_server_->GetHealthCheckService()) {
      health->SetServingStatus(false);
    }
  }
  if (demonstrations_ != nullptr) demonstrations_->BeginShutdown(options_.shutdown_grace);
  if (state_cache_ != nullptr) state_cache_->Stop();
  // Running jobs end as FAILED ("interrupted"); they publish nothing.
  if (jobs_ != nullptr) jobs_->Shutdown();
  if (grpc_server_ != nullptr) {
    grpc_server_->Shutdown(std::chrono::system_clock::now() + std::chrono::seconds(2));
    grpc_server_->Wait();
  }
  if (store_ != nullptr) {
    absl::Status flushed = store_->Flush();
    if (!flushed.ok()) {
      METAADAPT_LOG(ERROR) << "a write failed since the server started: " << flushed;
    }
  }
  const bool was_serving = grpc_server_ != nullptr;
  grpc_server_.reset();
  ops_.reset();  // after Wait: a backup has finished its call
  training_.reset();
  models_.reset();
  jobs_.reset();
  state_cache_.reset();
  world_models_.reset();
  policies_.reset();
  states_.reset();
  demonstrations_.reset();
  store_.reset();  // joins the writer, checkpoints the WAL, closes the file
  if (was_serving) METAADAPT_LOG(INFO) << "database closed";
}

std::string Server::address() const {
  return absl::StrContains(host_, ':') ? absl::StrCat("[", host_, "]:", port_)
                                       : absl::StrCat(host_, ":", port_);
}

Server::~Server() { Shutdown(); }

}  // namespace metaadapt
