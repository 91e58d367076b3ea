#include "server/server.h"

#include <fstream>

#include <grpcpp/ext/proto_server_reflection_plugin.h>
#include <grpcpp/health_check_service_interface.h>
#include <grpcpp/security/server_credentials.h>
#include <grpcpp/server_builder.h>

#include "absl/strings/str_cat.h"
#include "common/log.h"
#include "common/status.h"
#include "grpc/health/v1/health.pb.h"

namespace metaadapt {

absl::StatusOr<std::unique_ptr<Server>> Server::Start(const ServerOptions& options) {
  std::unique_ptr<Server> server(new Server());
  server->options_ = options;
  storage::StoreOptions store_options;
  store_options.path = options.db_path;
  store_options.synchronous = options.sync;
  store_options.max_batch_ops = options.max_batch_ops;
  ASSIGN_OR_RETURN(server->store_, storage::Store::Open(store_options));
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
  jobs::StateCache* cache = server->state_cache_.get();
  demonstrations.on_episode_ended = [cache](int64_t episode_id) { cache->OnEpisodeEnded(episode_id); };
  server->demonstrations_ =
      std::make_unique<service::DemonstrationServiceImpl>(server->store_.get(), demonstrations);
  jobs::TrainingDeps deps{server->store_.get(), server->states_.get(), server->policies_.get(),
                          server->world_models_.get(), server->state_cache_.get()};
  server->training_ = std::make_unique<service::TrainingServiceImpl>(deps, server->jobs_.get());
  server->models_ = std::make_unique<service::ModelServiceImpl>(deps);

  // Referencing the generated health descriptor links it in, so reflection
  // can describe grpc.health.v1.Health to grpcurl.
  (void)grpc::health::v1::HealthCheckRequest::descriptor();
  grpc::EnableDefaultHealthCheckService(true);
  grpc::reflection::InitProtoReflectionServerBuilderPlugin();

  grpc::ServerBuilder builder;
  builder.AddListeningPort(options.listen, grpc::InsecureServerCredentials(), &server->port_);
  builder.SetMaxReceiveMessageSize(options.max_message_bytes);
  // A Record stream carries megabytes per second: let HTTP/2 flow control
  // run far enough ahead that a sender is not stalled waiting for window
  // updates between two batches.
  builder.AddChannelArgument(GRPC_ARG_HTTP2_STREAM_LOOKAHEAD_BYTES, 8 << 20);
  builder.SetMaxSendMessageSize(options.max_message_bytes);
  builder.RegisterService(server->demonstrations_.get());
  builder.RegisterService(server->training_.get());
  builder.RegisterService(server->models_.get());
  server->grpc_server_ = builder.BuildAndStart();
  if (server->grpc_server_ == nullptr || server->port_ == 0) {
    return absl::UnavailableError(absl::StrCat("listen: cannot bind '", options.listen, "'"));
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
  METAADAPT_LOG(INFO) << "shutting down: closing Record streams";
  if (grpc::HealthCheckServiceInterface* health = grpc_server_->GetHealthCheckService()) {
    health->SetServingStatus(false);
  }
  demonstrations_->BeginShutdown(options_.shutdown_grace);
  state_cache_->Stop();
  // Running jobs end as FAILED ("interrupted"); they publish nothing.
  jobs_->Shutdown();
  grpc_server_->Shutdown(std::chrono::system_clock::now() + std::chrono::seconds(2));
  grpc_server_->Wait();
  absl::Status flushed = store_->Flush();
  if (!flushed.ok()) {
    METAADAPT_LOG(ERROR) << "a write failed since the server started: " << flushed;
  }
  training_.reset();
  models_.reset();
  jobs_.reset();
  state_cache_.reset();
  world_models_.reset();
  policies_.reset();
  states_.reset();
  demonstrations_.reset();
  store_.reset();  // joins the writer, checkpoints the WAL, closes the file
  METAADAPT_LOG(INFO) << "database closed";
}

Server::~Server() { Shutdown(); }

}  // namespace metaadapt
