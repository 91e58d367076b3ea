// metaadapt-server: flags -> ServerOptions -> Server::Start, then wait for
// SIGINT or SIGTERM. The first signal shuts down gracefully; a second one
// exits at once.
#include <csignal>
#include <cstdio>
#include <thread>
#include <vector>

#include "absl/flags/flag.h"
#include "common/flags.h"
#include "absl/flags/parse.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "absl/synchronization/mutex.h"
#include "common/log.h"
#include "server/security/tokens.h"
#include "server/server.h"
#include "common/sqlite/backup.h"

namespace {

// Every flag's default is the options' own (server.h and the structs it
// holds), so that a default is written once.
const metaadapt::ServerOptions& Defaults() {
  static const auto* defaults = new metaadapt::ServerOptions();
  return *defaults;
}
int Seconds(absl::Duration d) { return static_cast<int>(absl::ToInt64Seconds(d)); }

}  // namespace

ABSL_FLAG(std::string, listen, Defaults().listen, "host:port to serve on (port 0: any free port)");
ABSL_FLAG(std::string, db, Defaults().db_path, "SQLite database file");
ABSL_FLAG(std::string, sync, "normal",
          "SQLite synchronous level: normal (survives crashes) or full (also power loss)");
ABSL_FLAG(int, max_message_bytes, Defaults().max_message_bytes, "largest accepted request, bytes");
ABSL_FLAG(int64_t, read_ahead_bytes, Defaults().demonstrations.read_ahead_bytes_per_stream,
          "observation bytes one ReadSteps stream reads ahead of its client (at least one step)");
ABSL_FLAG(std::string, log_level, "info", "debug, info, warning or error");
ABSL_FLAG(int, job_workers, Defaults().jobs.workers, "training/adaptation jobs running at once");
ABSL_FLAG(int, job_threads, Defaults().jobs.compute_threads, "helper threads per job for the learning kernels (plus the job's own)");
ABSL_FLAG(std::string, port_file, "", "write the bound port to this file once serving");
ABSL_FLAG(std::string, metrics_listen, "",
          "host:port for Prometheus (GET /metrics, no authentication: bind loopback or a private network); "
          "empty: off");
ABSL_FLAG(int64_t, max_episode_steps, Defaults().demonstrations.limits.max_episode_steps, "steps one episode may hold (at most 16777216)");
ABSL_FLAG(int, max_frame_side, Defaults().demonstrations.limits.image.max_side, "largest frame width or height accepted, checked from the header before decoding");
ABSL_FLAG(int, max_record_streams, Defaults().demonstrations.max_record_streams, "Record streams open at once");
ABSL_FLAG(int, job_nice, Defaults().jobs.nice,
          "scheduling niceness of the job threads (0 to 19): batch work yields to ingest and acks");
ABSL_FLAG(int, max_jobs, Defaults().jobs.max_jobs, "training, adaptation and world-model jobs queued or running at once");
ABSL_FLAG(int, max_record_streams_per_peer, Defaults().demonstrations.max_record_streams_per_peer, "Record streams open at once from one client address");
ABSL_FLAG(bool, release_memory_after_streams, Defaults().demonstrations.release_memory_after_streams,
          "once the last Record stream closes, return the allocator's free memory to the system");
ABSL_FLAG(int, max_open_episodes_per_stream, Defaults().demonstrations.limits.max_open_episodes_per_stream,
          "episodes one Record stream may have started and not yet ended at once");
ABSL_FLAG(int, keepalive_s, Seconds(Defaults().keepalive), "ping every connection this often (HTTP/2 keepalive)");
ABSL_FLAG(int, keepalive_timeout_s, Seconds(Defaults().keepalive_timeout), "close a connection whose ping is unanswered this long, with its streams");
ABSL_FLAG(int, keepalive_min_client_interval_s, Seconds(Defaults().keepalive_min_client_interval),
          "the shortest interval between a client's pings the server accepts (more often: too_many_pings)");
ABSL_FLAG(int, max_read_seconds, Seconds(Defaults().demonstrations.max_read_duration),
          "how long one ReadSteps stream may last; past it, DEADLINE_EXCEEDED with the start_index to read on from");
ABSL_FLAG(std::string, backup_dir, "", "where OpsService.Backup writes its copies (empty: Backup is refused)");
ABSL_FLAG(std::string, out, "", "backup: the copy's path (never overwritten)");
ABSL_FLAG(std::string, metrics_port_file, "", "write the metrics port to this file once serving (for port 0)");
ABSL_FLAG(std::string, tls_cert, "", "PEM certificate chain to serve TLS with (reloaded on SIGHUP)");
ABSL_FLAG(std::string, tls_key, "", "PEM private key of --tls_cert (reloaded on SIGHUP)");
ABSL_FLAG(std::string, tls_client_ca, "",
          "PEM CA bundle: require client certificates it signed (mutual TLS)");
ABSL_FLAG(bool, require_tokens, Defaults().require_tokens,
          "require bearer tokens in plaintext too (always required with TLS)");
ABSL_FLAG(std::string, role, "", "token create: robot, operator or admin");
ABSL_FLAG(std::string, name, "", "token create: the token's label");
ABSL_FLAG(std::string, tasks, "", "token create: comma-separated tasks to bind it to (empty: every task)");
ABSL_FLAG(std::string, token_id, "", "token revoke: the token's id");
ABSL_FLAG(bool, insecure, false, "serve plaintext, without TLS (loopback addresses only)");
ABSL_FLAG(bool, insecure_allow_remote, false,
          "serve plaintext even on an address other machines can reach (implies --insecure)");

namespace {

// metaadapt-server token create|list|revoke --db=...: tokens on a database
// no server has open (the first admin token; a running server has
// AuthService). The bearer string is printed once, on stdout.
int TokenCommand(const std::string& verb) {
  metaadapt::storage::StoreOptions store_options;
  store_options.path = absl::GetFlag(FLAGS_db);
  absl::StatusOr<std::unique_ptr<metaadapt::storage::Store>> store = metaadapt::storage::Store::Open(store_options);
  if (!store.ok()) {
    std::fprintf(stderr, "metaadapt-server token: %s (a running server creates tokens with AuthService)\n",
                 std::string(store.status().message()).c_str());
    return 1;
  }
  absl::StatusOr<std::unique_ptr<metaadapt::security::TokenRegistry>> tokens =
      metaadapt::security::TokenRegistry::Load(store->get(), true);
  if (!tokens.ok()) {
    std::fprintf(stderr, "metaadapt-server token: %s\n", std::string(tokens.status().message()).c_str());
    return 1;
  }
  auto fail = [](const absl::Status& status) {
    std::fprintf(stderr, "metaadapt-server token: %s\n", std::string(status.message()).c_str());
    return absl::IsInvalidArgument(status) ? 2 : 1;
  };
  if (verb == "create") {
    const std::string role = absl::GetFlag(FLAGS_role);
    const metaadapt::v1::Role parsed = role == "robot"      ? metaadapt::v1::ROLE_ROBOT
                                       : role == "operator" ? metaadapt::v1::ROLE_OPERATOR
                                       : role == "admin"    ? metaadapt::v1::ROLE_ADMIN
                                                            : metaadapt::v1::ROLE_UNSPECIFIED;
    if (parsed == metaadapt::v1::ROLE_UNSPECIFIED) {
      return fail(absl::InvalidArgumentError(absl::StrCat("--role: '", role, "' is not robot, operator or admin")));
    }
    std::vector<std::string> tasks = absl::StrSplit(absl::GetFlag(FLAGS_tasks), ',', absl::SkipEmpty());
    for (const std::string& t : tasks) {
      if (!(*store)->FindTask(t).ok()) return fail(absl::NotFoundError(absl::StrCat("--tasks: no task '", t, "'")));
    }
    absl::StatusOr<metaadapt::v1::CreateTokenResponse> created = (*tokens)->Create(absl::GetFlag(FLAGS_name), parsed, tasks);
    if (!created.ok()) return fail(created.status());
    std::fprintf(stderr, "token %s (%s, %s): shown once, keep it safe\n", created->token().token_id().c_str(),
                 created->token().name().c_str(), role.c_str());
    std::printf("%s\n", created->bearer().c_str());
    return 0;
  }
  if (verb == "list") {
    for (const metaadapt::v1::Token& t : (*tokens)->List()) {
      std::printf("%s %s %s%s\n", t.token_id().c_str(), t.name().c_str(),
                  metaadapt::v1::Role_Name(t.role()).c_str(), t.has_revoke_time() ? " revoked" : "");
    }
    return 0;
  }
  if (verb == "revoke") {
    absl::StatusOr<metaadapt::v1::Token> revoked = (*tokens)->Revoke(absl::GetFlag(FLAGS_token_id));
    if (!revoked.ok()) return fail(revoked.status());
    std::printf("revoked %s\n", revoked->token_id().c_str());
    return 0;
  }
  return fail(absl::InvalidArgumentError(absl::StrCat("token: '", verb, "' is not create, list or revoke")));
}

// metaadapt-server backup --db=... --out=...: the same online backup as
// OpsService.Backup, from another process (SQLite lets a reader in while
// the server writes), so it works whether or not a server has the file.
int BackupCommand() {
  const std::string db = absl::GetFlag(FLAGS_db), out = absl::GetFlag(FLAGS_out);
  if (out.empty()) {
    std::fprintf(stderr, "metaadapt-server backup: --out: required (the copy's path)\n");
    return 2;
  }
  absl::StatusOr<metaadapt::storage::BackupResult> result = metaadapt::storage::BackupDatabase(db, out);
  if (!result.ok()) {
    std::fprintf(stderr, "metaadapt-server backup: %s\n", result.status().ToString().c_str());
    return absl::IsInvalidArgument(result.status()) || absl::IsFailedPrecondition(result.status()) ? 2 : 1;
  }
  std::printf("backup: %s (%lld bytes, %lld pages, %lld steps, %.2f s)\n", out.c_str(),
              static_cast<long long>(result->bytes), static_cast<long long>(result->pages),
              static_cast<long long>(result->steps), result->seconds);
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  metaadapt::InitFlagsUsage(
      "metaadapt training service: stores demonstrations and serves them\n"
      "  metaadapt-server [--tls_cert=... --tls_key=... | --insecure] [--db=...]\n"
      "  metaadapt-server token create --role=admin --name=NAME --db=...   (list, revoke --token_id=ID)\n"
      "  metaadapt-server backup --db=... --out=copy.db   (online: the server may be running)");
  const std::vector<char*> positional = absl::ParseCommandLine(argc, argv);
  if (positional.size() == 2 && std::string(positional[1]) == "backup") return BackupCommand();
  if (positional.size() >= 2) {
    if (std::string(positional[1]) != "token" || positional.size() != 3) {
      std::fprintf(stderr, "metaadapt-server: unexpected arguments; see --help\n");
      return 2;
    }
    return TokenCommand(positional[2]);
  }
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
  options.metrics_listen = absl::GetFlag(FLAGS_metrics_listen);
  options.metrics_port_file = absl::GetFlag(FLAGS_metrics_port_file);
  options.backup_dir = absl::GetFlag(FLAGS_backup_dir);
  options.demonstrations.limits.max_episode_steps = absl::GetFlag(FLAGS_max_episode_steps);
  options.demonstrations.limits.image.max_side = absl::GetFlag(FLAGS_max_frame_side);
  options.demonstrations.max_record_streams = absl::GetFlag(FLAGS_max_record_streams);
  options.jobs.max_jobs = absl::GetFlag(FLAGS_max_jobs);
  options.jobs.nice = absl::GetFlag(FLAGS_job_nice);
  options.keepalive = absl::Seconds(absl::GetFlag(FLAGS_keepalive_s));
  options.keepalive_timeout = absl::Seconds(absl::GetFlag(FLAGS_keepalive_timeout_s));
  options.keepalive_min_client_interval = absl::Seconds(absl::GetFlag(FLAGS_keepalive_min_client_interval_s));
  options.demonstrations.max_record_streams_per_peer = absl::GetFlag(FLAGS_max_record_streams_per_peer);
  options.demonstrations.release_memory_after_streams = absl::GetFlag(FLAGS_release_memory_after_streams);
  options.demonstrations.read_ahead_bytes_per_stream = absl::GetFlag(FLAGS_read_ahead_bytes);
  options.demonstrations.max_read_duration = absl::Seconds(absl::GetFlag(FLAGS_max_read_seconds));
  options.demonstrations.limits.max_open_episodes_per_stream = absl::GetFlag(FLAGS_max_open_episodes_per_stream);
  options.jobs.workers = absl::GetFlag(FLAGS_job_workers);
  options.jobs.compute_threads = absl::GetFlag(FLAGS_job_threads);
  options.tls.cert_path = absl::GetFlag(FLAGS_tls_cert);
  options.tls.key_path = absl::GetFlag(FLAGS_tls_key);
  options.tls.client_ca_path = absl::GetFlag(FLAGS_tls_client_ca);
  options.insecure = absl::GetFlag(FLAGS_insecure);
  options.insecure_remote = absl::GetFlag(FLAGS_insecure_allow_remote);
  options.require_tokens = absl::GetFlag(FLAGS_require_tokens);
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
