// Runs the real metaadapt-server binary for integration tests and
// benchmarks: on 127.0.0.1, port 0 (the server writes the port it bound to
// --port_file), with a database file the caller chooses.
//
// Thread safety: one thread drives a ServerProcess.
#ifndef METAADAPT_TESTS_TESTING_SERVER_PROCESS_H_
#define METAADAPT_TESTS_TESTING_SERVER_PROCESS_H_

#include <sys/types.h>

#include <memory>
#include <string>
#include <vector>

#include <grpcpp/security/credentials.h>

#include "absl/status/statusor.h"

namespace metaadapt::testing {

// A fresh, empty directory under $TMPDIR (or /tmp), removed by the caller.
std::string MakeTempDir(const std::string& prefix);

class ServerProcess {
 public:
  // binary: path of metaadapt-server. extra_args are appended (a flag given
  // again overrides the default, e.g. --listen). The port and log files are
  // db_path + name + ".port" / ".log", so that two servers started on one
  // database (to test that the second is refused) keep their own.
  ServerProcess(std::string binary, std::string db_path, std::vector<std::string> extra_args = {},
                std::string name = "");
  ~ServerProcess();  // kills the process if still running

  // Starts and waits (up to 20 s) until the port is known and the server
  // answers. Without TLS flags in extra_args the server runs with
  // --insecure (plaintext on loopback).
  absl::Status Start();
  // What Start connects with to see the server answer (default plaintext;
  // a TLS server needs credentials that trust it).
  void set_credentials(std::shared_ptr<grpc::ChannelCredentials> credentials) {
    credentials_ = std::move(credentials);
  }
  // Sends a signal (SIGHUP: reload TLS).
  void Signal(int signal_number);
  // SIGTERM and wait; returns the exit code (0 for a clean shutdown).
  absl::StatusOr<int> Stop();
  // SIGKILL and wait: a crash.
  void Kill();
  bool running() const { return pid_ > 0; }
  pid_t pid() const { return pid_; }
  // How the process ended when Start failed because it exited, or when Stop
  // returned: its exit code, or 128 + the signal that killed it; -1 if it
  // has not ended.
  int exit_status() const { return exit_status_; }

  int port() const { return port_; }
  std::string address() const { return "127.0.0.1:" + std::to_string(port_); }
  const std::string& log_path() const { return log_path_; }
  std::string ReadLog() const;

 private:
  std::string binary_, db_path_, port_file_, log_path_;
  std::vector<std::string> extra_args_;
  pid_t pid_ = -1;
  int port_ = 0;
  int exit_status_ = -1;
  std::shared_ptr<grpc::ChannelCredentials> credentials_;
};

}  // namespace metaadapt::testing

#endif  // METAADAPT_TESTS_TESTING_SERVER_PROCESS_H_
