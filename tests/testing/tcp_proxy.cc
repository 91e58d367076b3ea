#include "tests/testing/tcp_proxy.h"

#include <arpa/inet.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>

namespace metaadapt::testing {
namespace {

struct Pair {
  int a = -1, b = -1;  // client side, server side
};

void Reset(int fd) {
  // SO_LINGER 0: close sends RST, as a broken link would look.
  linger l{1, 0};
  ::setsockopt(fd, SOL_SOCKET, SO_LINGER, &l, sizeof(l));
  ::close(fd);
}

int ConnectLoopback(int port) {
  const int fd = ::socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_port = htons(static_cast<uint16_t>(port));
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  if (::connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) != 0) {
    ::close(fd);
    return -1;
  }
  int one = 1;
  ::setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof(one));
  return fd;
}

// Relays what is readable on `from` to `to`; false when the pair is done.
bool Relay(int from, int to) {
  char buffer[65536];
  const ssize_t n = ::recv(from, buffer, sizeof(buffer), MSG_DONTWAIT);
  if (n == 0) return false;
  if (n < 0) return errno == EAGAIN || errno == EWOULDBLOCK;
  ssize_t sent = 0;
  while (sent < n) {
    const ssize_t m = ::send(to, buffer + sent, n - sent, MSG_NOSIGNAL);
    if (m < 0) {
      if (errno == EAGAIN || errno == EINTR) continue;
      return false;
    }
    sent += m;
  }
  return true;
}

}  // namespace

absl::StatusOr<std::unique_ptr<TcpProxy>> TcpProxy::Start(int target_port) {
  std::unique_ptr<TcpProxy> proxy(new TcpProxy());
  proxy->target_port_.store(target_port);
  proxy->listen_fd_ = ::socket(AF_INET, SOCK_STREAM, 0);
  int one = 1;
  ::setsockopt(proxy->listen_fd_, SOL_SOCKET, SO_REUSEADDR, &one, sizeof(one));
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_port = 0;
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  if (::bind(proxy->listen_fd_, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) != 0 ||
      ::listen(proxy->listen_fd_, 16) != 0) {
    return absl::InternalError(std::string("proxy bind/listen: ") + std::strerror(errno));
  }
  socklen_t len = sizeof(addr);
  ::getsockname(proxy->listen_fd_, reinterpret_cast<sockaddr*>(&addr), &len);
  proxy->port_ = ntohs(addr.sin_port);
  if (::pipe(proxy->wake_fds_) != 0) return absl::InternalError("pipe");
  proxy->thread_ = std::thread([p = proxy.get()] { p->Loop(); });
  return proxy;
}

TcpProxy::~TcpProxy() {
  stop_.store(true);
  if (wake_fds_[1] >= 0) (void)::write(wake_fds_[1], "x", 1);
  if (thread_.joinable()) thread_.join();
  for (int fd : {listen_fd_, wake_fds_[0], wake_fds_[1]}) {
    if (fd >= 0) ::close(fd);
  }
}

int TcpProxy::CutAll() {
  {
    absl::MutexLock lock(&mu_);
    cut_result_ = -1;
  }
  cut_requests_.fetch_add(1);
  (void)::write(wake_fds_[1], "x", 1);
  absl::MutexLock lock(&mu_);
  mu_.Await(absl::Condition(+[](int* r) { return *r >= 0; }, &cut_result_));
  return cut_result_;
}

void TcpProxy::Loop() {
  std::vector<Pair> pairs;
  int cuts_done = 0;
  while (!stop_.load()) {
    const bool frozen = frozen_.load();
    std::vector<pollfd> fds;
    fds.push_back({listen_fd_, POLLIN, 0});
    fds.push_back({wake_fds_[0], POLLIN, 0});
    for (const Pair& p : frozen ? std::vector<Pair>() : pairs) {
      fds.push_back({p.a, POLLIN, 0});
      fds.push_back({p.b, POLLIN, 0});
    }
    ::poll(fds.data(), fds.size(), 100);
    if (fds[1].revents & POLLIN) {
      char drain[64];
      (void)::read(wake_fds_[0], drain, sizeof(drain));
    }
    const int requested = cut_requests_.load();
    if (requested != cuts_done) {
      cuts_done = requested;
      const int n = static_cast<int>(pairs.size());
      for (const Pair& p : pairs) {
        Reset(p.a);
        Reset(p.b);
      }
      pairs.clear();
      absl::MutexLock lock(&mu_);
      cut_result_ = n;
      continue;
    }
    std::vector<Pair> alive;
    for (size_t i = 0; !frozen && i < pairs.size(); ++i) {
      const pollfd& fa = fds[2 + 2 * i];
      const pollfd& fb = fds[3 + 2 * i];
      bool ok = true;
      if (fa.revents & (POLLIN | POLLHUP | POLLERR)) ok = ok && Relay(pairs[i].a, pairs[i].b);
      if (ok && (fb.revents & (POLLIN | POLLHUP | POLLERR))) ok = Relay(pairs[i].b, pairs[i].a);
      if (ok) {
        alive.push_back(pairs[i]);
      } else {
        Reset(pairs[i].a);
        Reset(pairs[i].b);
      }
    }
    if (!frozen) pairs.swap(alive);
    if (fds[0].revents & POLLIN) {
      const int client = ::accept(listen_fd_, nullptr, nullptr);
      if (client >= 0) {
        const int server = ConnectLoopback(target_port_.load());
        if (server < 0) {
          Reset(client);
        } else {
          int one = 1;
          ::setsockopt(client, IPPROTO_TCP, TCP_NODELAY, &one, sizeof(one));
          pairs.push_back({client, server});
          accepted_.fetch_add(1);
        }
      }
    }
  }
  for (const Pair& p : pairs) {
    Reset(p.a);
    Reset(p.b);
  }
}

}  // namespace metaadapt::testing
