// metaadapt-server: flags -> ServerOptions -> Server::Start, then wait for
// SIGINT or SIGTERM. The first signal shuts down gracefully; a second one
// exits at once.
#include <csignal>
#include <cstdio>
#include <thread>

#include "absl/flags/flag.h"
#include "common/flags.h"
#include "absl/flags/parse.h"
#include "absl/strings/str_cat.h"
#include "absl/synchronization/mutex.h"
#include "common/log.h"
#include "server/server.h"

ABSL_FLAG(std::string, listen, "127.0.0.1:50051", "host:port to serve on (port 0: any free port)");
ABSL_FLAG(std::string, db, metaadapt::storage::kDefaultDatabasePath, "SQLite database file");
ABSL_FLAG(std::string, sync, "normal",
          "SQLite synchronous level: normal (survives crashes) or full (also power loss)");
ABSL_FLAG(int, max_message_bytes, 16 << 20, "largest accepted request, bytes");
ABSL_FLAG(int64_t, read_ahead_bytes, 8 << 20,
          "observation bytes one ReadSteps stream reads ahead of its client (at least one step)");
ABSL_FLAG(std::string, log_level, "info", "debug, info, warning or error");
ABSL_FLAG(int, job_workers, 1, "training/adaptation jobs running at once");
ABSL_FLAG(int, job_threads, 1, "helper threads per job for the learning kernels (plus the job's own)");
ABSL_FLAG(std::string, port_file, "", "write the bound port to this file once serving");
ABSL_FLAG(std::string, tls_cert, "", "PEM certificate chain to serve TLS with (reloaded on SIGHUP)");
ABSL_FLAG(std::string, tls_key, "", "PEM private key of --tls_cert (reloaded on SIGHUP)");
ABSL_FLAG(std::string, tls_client_ca, "",
          "PEM CA bundle: require client certificates it signed (mutual TLS)");
ABSL_FLAG(bool, insecure, false, "serve plaintext, without TLS (loopback addresses only)");
ABSL_FLAG(bool, insecure_allow_remote, false,
          "serve plaintext even on an address other machines can reach (implies --insecure)");

int main(int argc, char** argv) {
  metaadapt::InitFlagsUsage("metaadapt training service: stores demonstrations and serves them");
  absl::ParseCommandLine(argc, argv);
  // Abseil's lock-cycle detection (on by default in debug builds) costs a
  // graph update per lock on every ingested step: the server runs without
  // it, in every build and test. The lock order it would check is written
  // down in service/record_session.h.
  absl::SetMutexDeadlockDetectionMode(absl::OnDeadlockCycle::kIgnore);

  metaadapt::ServerOptions options;
  options.listen = absl::GetFlag(FLAGS_listen);
  options.db_path = absl::GetFlag(FLAGS_db);
  options.max_message_bytes = absl::GetFlag(FLAGS_max_message_bytes);
  options.port_file = absl::GetFlag(FLAGS_port_file);
  options.demonstrations.read_ahead_bytes_per_stream = absl::GetFlag(FLAGS_read_ahead_bytes);
  options.jobs.workers = absl::GetFlag(FLAGS_job_workers);
  options.jobs.compute_threads = absl::GetFlag(FLAGS_job_threads);
  options.tls.cert_path = absl::GetFlag(FLAGS_tls_cert);
  options.tls.key_path = absl::GetFlag(FLAGS_tls_key);
  options.tls.client_ca_path = absl::GetFlag(FLAGS_tls_client_ca);
  options.insecure = absl::GetFlag(FLAGS_insecure);
  options.insecure_remote = absl::GetFlag(FLAGS_insecure_allow_remote);
  absl::StatusOr<metaadapt::storage::Synchronous> sync = metaadapt::ParseSynchronous(absl::GetFlag(FLAGS_sync));
  absl::StatusOr<metaadapt::LogLevel> level = metaadapt::ParseLogLevel(absl::GetFlag(FLAGS_log_level));
  absl::Status valid = options.Validate();
  if (valid.ok() && !sync.ok()) valid = sync.status();
  if (valid.ok() && !level.ok()) valid = absl::InvalidArgumentError(absl::StrCat("--", level.status().message()));
  if (!valid.ok()) {
    std::fprintf(stderr, "metaadapt-server: %s\n", std::string(valid.message()).c_str());
    return 2;
  }
  options.sync = *sync;
  metaadapt::SetLogLevel(*level);

  // Block the signals in every thread (gRPC's and SQLite's inherit the
  // mask); one thread takes them with sigwait.
  sigset_t signals;
  sigemptyset(&signals);
  sigaddset(&signals, SIGINT);
  sigaddset(&signals, SIGTERM);
  sigaddset(&signals, SIGHUP);
  pthread_sigmask(SIG_BLOCK, &signals, nullptr);

  absl::StatusOr<std::unique_ptr<metaadapt::Server>> server = metaadapt::Server::Start(options);
  if (!server.ok()) {
    std::fprintf(stderr, "metaadapt-server: %s\n", std::string(server.status().message()).c_str());
    return 1;
  }
  if (!(*server)->tls() && !metaadapt::IsLoopbackHost((*server)->host())) {
    METAADAPT_LOG(WARNING) << "listening in plaintext on " << (*server)->address()
                           << ", which other machines can reach (--insecure_allow_remote): anyone "
                              "who reaches it can read and delete demonstrations";
  }
  std::printf("metaadapt-server listening on %s (port %d, %s, db %s)\n", (*server)->address().c_str(),
              (*server)->port(),
              (*server)->tls() ? (options.tls.client_ca_path.empty() ? "TLS" : "mutual TLS") : "plaintext",
              options.db_path.c_str());
  std::fflush(stdout);

  int signal_number = 0;
  while (true) {
    sigwait(&signals, &signal_number);
    if (signal_number != SIGHUP) break;
    const absl::Status reloaded = (*server)->ReloadTls();
    if (reloaded.ok()) {
      METAADAPT_LOG(INFO) << "SIGHUP: TLS certificate and key reloaded; new connections use them";
    } else {
      METAADAPT_LOG(ERROR) << "SIGHUP: TLS not reloaded, the certificate in use stays: " << reloaded;
    }
  }
  METAADAPT_LOG(INFO) << "signal " << signal_number << ": graceful shutdown (again to exit now)";
  std::thread second([signals]() mutable {
    int again = SIGHUP;
    while (again == SIGHUP) sigwait(&signals, &again);  // a reload request is no reason to exit
    std::fprintf(stderr, "metaadapt-server: second signal, exiting now\n");
    std::_Exit(130);
  });
  second.detach();
  (*server)->Shutdown();
  server->reset();
  std::printf("metaadapt-server stopped cleanly\n");
  std::fflush(stdout);
  return 0;
}
