#include "tests/testing/server_process.h"

#include <fcntl.h>
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <thread>

#include <grpcpp/grpcpp.h>

#include "absl/strings/str_cat.h"

namespace metaadapt::testing {

std::string MakeTempDir(const std::string& prefix) {
  const char* base = std::getenv("TMPDIR");
  std::string pattern = absl::StrCat(base != nullptr ? base : "/tmp", "/", prefix, "-XXXXXX");
  std::vector<char> buffer(pattern.begin(), pattern.end());
  buffer.push_back('\0');
  char* dir = ::mkdtemp(buffer.data());
  return dir != nullptr ? std::string(dir) : std::string();
}

namespace {

int ExitStatus(int status) { return WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status); }

}  // namespace

ServerProcess::ServerProcess(std::string binary, std::string db_path,
                             std::vector<std::string> extra_args, std::string name)
    : binary_(std::move(binary)), db_path_(std::move(db_path)), extra_args_(std::move(extra_args)) {
  port_file_ = db_path_ + name + ".port";
  log_path_ = db_path_ + name + ".log";
}

ServerProcess::~ServerProcess() { Kill(); }

absl::Status ServerProcess::Start() {
  if (pid_ > 0) return absl::FailedPreconditionError("already running");
  exit_status_ = -1;
  std::filesystem::remove(port_file_);
  std::vector<std::string> args = {binary_, "--listen=127.0.0.1:0", "--db=" + db_path_,
                                   "--port_file=" + port_file_};
  args.insert(args.end(), extra_args_.begin(), extra_args_.end());
  // Plaintext on loopback unless the test serves TLS (or sets the mode).
  bool mode_given = false;
  for (const std::string& a : extra_args_) {
    mode_given |= a.rfind("--tls_", 0) == 0 || a.rfind("--insecure", 0) == 0;
  }
  if (!mode_given) args.push_back("--insecure");
  std::vector<char*> argv;
  for (std::string& a : args) argv.push_back(a.data());
  argv.push_back(nullptr);
  const pid_t pid = ::fork();
  if (pid < 0) return absl::InternalError("fork failed");
  if (pid == 0) {
    const int log = ::open(log_path_.c_str(), O_WRONLY | O_CREAT | O_APPEND, 0644);
    if (log >= 0) {
      ::dup2(log, STDOUT_FILENO);
      ::dup2(log, STDERR_FILENO);
    }
    // The test may block signals in its threads; the server must not inherit that.
    sigset_t none;
    sigemptyset(&none);
    ::sigprocmask(SIG_SETMASK, &none, nullptr);
    ::execv(argv[0], argv.data());
    ::_exit(127);
  }
  pid_ = pid;
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(20);
  while (std::chrono::steady_clock::now() < deadline) {
    int status = 0;
    if (::waitpid(pid_, &status, WNOHANG) == pid_) {
      pid_ = -1;
      exit_status_ = ExitStatus(status);
      return absl::InternalError(absl::StrCat("metaadapt-server exited at start (status ",
                                              exit_status_, "): ", ReadLog()));
    }
    std::ifstream in(port_file_);
    int port = 0;
    if (in >> port && port > 0) {
      port_ = port;
      auto channel = grpc::CreateChannel(address(), credentials_ ? credentials_ : grpc::InsecureChannelCredentials());
      if (channel->WaitForConnected(std::chrono::system_clock::now() + std::chrono::seconds(10))) {
        return absl::OkStatus();
      }
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  Kill();
  return absl::DeadlineExceededError(absl::StrCat("metaadapt-server did not start: ", ReadLog()));
}

absl::StatusOr<int> ServerProcess::Stop() {
  if (pid_ <= 0) return absl::FailedPreconditionError("not running");
  ::kill(pid_, SIGTERM);
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(30);
  int status = 0;
  while (std::chrono::steady_clock::now() < deadline) {
    if (::waitpid(pid_, &status, WNOHANG) == pid_) {
      pid_ = -1;
      exit_status_ = ExitStatus(status);
      return exit_status_;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
  Kill();
  return absl::DeadlineExceededError("metaadapt-server did not stop within 30 s of SIGTERM");
}

void ServerProcess::Signal(int signal_number) {
  if (pid_ > 0) ::kill(pid_, signal_number);
}

void ServerProcess::Kill() {
  if (pid_ <= 0) return;
  ::kill(pid_, SIGKILL);
  int status = 0;
  ::waitpid(pid_, &status, 0);
  pid_ = -1;
}

std::string ServerProcess::ReadLog() const {
  std::ifstream in(log_path_);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

}  // namespace metaadapt::testing
