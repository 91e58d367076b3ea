// A loopback TCP proxy for tests: clients connect to port(), traffic is
// relayed to 127.0.0.1:target_port, and CutAll() resets every relayed
// connection at once, as a dropped network link would. New connections are
// accepted afterwards, so a client can reconnect. Freeze(true) stops
// relaying without closing anything, as a link that drops every packet
// would (only keepalive pings can tell).
//
// Thread safety: CutAll and the accessors may be called from any thread;
// one internal thread relays (poll loop).
#ifndef METAADAPT_TESTS_TESTING_TCP_PROXY_H_
#define METAADAPT_TESTS_TESTING_TCP_PROXY_H_

#include <atomic>
#include <thread>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/synchronization/mutex.h"

namespace metaadapt::testing {

class TcpProxy {
 public:
  static absl::StatusOr<std::unique_ptr<TcpProxy>> Start(int target_port);
  ~TcpProxy();

  int port() const { return port_; }
  std::string address() const { return "127.0.0.1:" + std::to_string(port_); }
  // Resets all relayed connections; returns how many were cut.
  int CutAll();
  // Also change where new connections go (after a server restart).
  void SetTarget(int target_port) { target_port_.store(target_port); }
  int connections_accepted() const { return accepted_.load(); }
  // While frozen, no byte is relayed either way (connections are still
  // accepted, and held); unfrozen, relaying goes on where it stopped.
  void Freeze(bool frozen) { frozen_.store(frozen); }

 private:
  TcpProxy() = default;
  void Loop();

  int listen_fd_ = -1;
  int port_ = 0;
  std::atomic<int> target_port_{0};
  std::atomic<bool> stop_{false};
  std::atomic<bool> frozen_{false};
  std::atomic<int> accepted_{0};
  std::atomic<int> cut_requests_{0};
  int wake_fds_[2] = {-1, -1};
  std::thread thread_;
  absl::Mutex mu_;
  int cut_result_ ABSL_GUARDED_BY(mu_) = -1;
};

}  // namespace metaadapt::testing

#endif  // METAADAPT_TESTS_TESTING_TCP_PROXY_H_
