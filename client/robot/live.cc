#include "client/robot/live.h"

#include <arpa/inet.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/socket.h>
#include <termios.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <chrono>
#include <cstring>
#include <deque>
#include <thread>

#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>

#include "absl/base/thread_annotations.h"
#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "absl/synchronization/mutex.h"
#include "common/log.h"

namespace metaadapt::robot {
namespace {

class Replay : public FrameStream {
 public:
  explicit Replay(std::unique_ptr<FrameSource> source) : source_(std::move(source)) {}
  absl::StatusOr<bool> Next(cv::Mat* rgb, int64_t* timestamp_ns) override {
    if (next_ >= source_->timestamps().size()) return false;
    absl::StatusOr<cv::Mat> frame = source_->Frame(next_);
    if (!frame.ok()) return frame.status();
    *rgb = *std::move(frame);
    *timestamp_ns = source_->timestamps()[next_++];
    return true;
  }

 private:
  std::unique_ptr<FrameSource> source_;
  size_t next_ = 0;
};

class Camera : public FrameStream {
 public:
  Camera(cv::VideoCapture capture, std::string name, int64_t frames, absl::Duration duration)
      : capture_(std::move(capture)), name_(std::move(name)), frames_(frames), end_(absl::Now() + duration) {}
  absl::StatusOr<bool> Next(cv::Mat* rgb, int64_t* timestamp_ns) override {
    if ((frames_ > 0 && count_ >= frames_) || absl::Now() >= end_) return false;
    // grab() returns when the frame is there: its time is now, before the
    // decode that retrieve() does.
    if (!capture_.grab()) return false;
    *timestamp_ns = WallNowNs();
    if (!capture_.retrieve(bgr_) || bgr_.empty()) {
      return absl::UnavailableError(absl::StrCat("--camera: '", name_, "': a frame could not be decoded"));
    }
    cv::cvtColor(bgr_, *rgb, cv::COLOR_BGR2RGB);
    ++count_;
    return true;
  }

 private:
  cv::VideoCapture capture_;
  std::string name_;
  int64_t frames_;
  absl::Time end_;
  int64_t count_ = 0;
  cv::Mat bgr_;
};

// Commands and takeovers in time order, applied as time passes: the same
// rule as PairFrames (the latest command at or before t, at most tolerance
// older) and BuildEpisode (in control from a START up to its END).
class Timeline {
 public:
  explicit Timeline(int64_t tolerance_ns) : tolerance_ns_(tolerance_ns) {}
  void AddCommand(int64_t t, int32_t action) { commands_.push_back({t, action}); }
  void AddTakeover(Takeover t) { takeovers_.push_back(std::move(t)); }
  TeleopState At(int64_t t) {
    while (!takeovers_.empty() && takeovers_.front().timestamp_ns <= t) {
      state_.in_control = takeovers_.front().start;
      state_.reason = takeovers_.front().start ? takeovers_.front().reason : "";
      takeovers_.pop_front();
    }
    while (!commands_.empty() && commands_.front().timestamp_ns <= t) {
      last_ = commands_.front();
      commands_.pop_front();
    }
    TeleopState out = state_;
    if (last_.has_value() && t - last_->timestamp_ns <= tolerance_ns_) {
      out.command = last_->action;
      out.command_ns = last_->timestamp_ns;
    }
    return out;
  }

 private:
  const int64_t tolerance_ns_;
  std::deque<Command> commands_;
  std::deque<Takeover> takeovers_;
  std::optional<Command> last_;
  TeleopState state_;
};

class Logged : public Teleop {
 public:
  Logged(std::vector<Command> commands, std::vector<Takeover> takeovers, int64_t tolerance_ns)
      : timeline_(tolerance_ns) {
    for (const Command& c : commands) timeline_.AddCommand(c.timestamp_ns, c.action);
    std::stable_sort(takeovers.begin(), takeovers.end(),
                     [](const Takeover& a, const Takeover& b) { return a.timestamp_ns < b.timestamp_ns; });
    for (Takeover& t : takeovers) timeline_.AddTakeover(std::move(t));
  }
  TeleopState At(int64_t t_ns) override { return timeline_.At(t_ns); }

 private:
  Timeline timeline_;
};

// Lines from a descriptor (stdin, or a bound UDP socket: one or more lines
// per datagram), read by a thread that polls so that it can stop.
class Live : public Teleop {
 public:
  enum class Input { kLines, kDatagrams, kKeys };
  Live(int fd, Input input, bool owned, int64_t tolerance_ns)
      : fd_(fd), datagrams_(input == Input::kDatagrams), keys_(input == Input::kKeys), owned_(owned),
        timeline_(tolerance_ns) {
    thread_ = std::thread([this] { Read(); });
  }
  ~Live() override {
    stop_ = true;
    thread_.join();
    if (owned_) ::close(fd_);
  }
  TeleopState At(int64_t t_ns) override {
    absl::MutexLock lock(&mu_);
    return timeline_.At(t_ns);
  }

 private:
  void Read() {
    std::string pending;
    char buffer[4096];
    while (!stop_) {
      pollfd p{fd_, POLLIN, 0};
      const int ready = ::poll(&p, 1, 100);
      if (ready <= 0) continue;
      const ssize_t n = datagrams_ ? ::recv(fd_, buffer, sizeof(buffer), 0) : ::read(fd_, buffer, sizeof(buffer));
      if (n == 0 && !datagrams_) return;  // stdin closed: no more events
      if (n <= 0) continue;
      if (keys_) {
        // One key, one event: a digit, 't' or 'h'.
        for (ssize_t i = 0; i < n; ++i) {
          const char key = static_cast<char>(absl::ascii_tolower(static_cast<unsigned char>(buffer[i])));
          absl::MutexLock lock(&mu_);
          if (absl::ascii_isdigit(static_cast<unsigned char>(key))) {
            timeline_.AddCommand(WallNowNs(), key - '0');
          } else if (key == 't') {
            timeline_.AddTakeover({WallNowNs(), true, "operator (key)"});
          } else if (key == 'h') {
            timeline_.AddTakeover({WallNowNs(), false, ""});
          }
        }
        continue;
      }
      pending.append(buffer, static_cast<size_t>(n));
      if (datagrams_) pending.push_back('\n');  // a datagram ends its line
      size_t newline;
      while ((newline = pending.find('\n')) != std::string::npos) {
        const std::string line = pending.substr(0, newline);
        pending.erase(0, newline + 1);
        if (absl::StripAsciiWhitespace(line).empty()) continue;
        TeleopEvent event;
        if (!ParseTeleopLine(line, WallNowNs(), &event)) {
          METAADAPT_LOG(WARNING) << "--teleop: skipping '" << line
                                 << "': not <action>, <timestamp_ns>,<action>, takeover [reason] or handback";
          continue;
        }
        absl::MutexLock lock(&mu_);
        switch (event.kind) {
          case TeleopEvent::kCommand: timeline_.AddCommand(event.timestamp_ns, event.action); break;
          case TeleopEvent::kTakeover: timeline_.AddTakeover({event.timestamp_ns, true, event.reason}); break;
          case TeleopEvent::kHandback: timeline_.AddTakeover({event.timestamp_ns, false, ""}); break;
        }
      }
    }
  }

  const int fd_;
  const bool datagrams_, keys_, owned_;
  std::atomic<bool> stop_{false};
  std::thread thread_;
  absl::Mutex mu_;
  Timeline timeline_ ABSL_GUARDED_BY(mu_);
};

}  // namespace

int64_t WallNowNs() {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(std::chrono::system_clock::now().time_since_epoch())
      .count();
}

std::unique_ptr<FrameStream> ReplayFrames(std::unique_ptr<FrameSource> source) {
  return std::make_unique<Replay>(std::move(source));
}

absl::StatusOr<std::unique_ptr<FrameStream>> OpenCamera(const std::string& camera, int64_t frames,
                                                       absl::Duration duration) {
  int index = -1;
  cv::VideoCapture capture;
  if (absl::SimpleAtoi(camera, &index) && index >= 0) {
    capture.open(index);
  } else {
    capture.open(camera);
  }
  if (!capture.isOpened()) {
    return absl::InvalidArgumentError(absl::StrCat("--camera: '", camera, "': OpenCV cannot open it"));
  }
  return std::make_unique<Camera>(std::move(capture), camera, frames, duration);
}

std::unique_ptr<Teleop> LoggedTeleop(std::vector<Command> commands, std::vector<Takeover> takeovers,
                                     int64_t tolerance_ns) {
  return std::make_unique<Logged>(std::move(commands), std::move(takeovers), tolerance_ns);
}

// Key presses on a terminal: the Live reader over it, with the terminal's
// mode restored after the reader has stopped.
class Keys : public Teleop {
 public:
  Keys(int fd, termios saved, int64_t tolerance_ns)
      : fd_(fd), saved_(saved), live_(std::make_unique<Live>(fd, Live::Input::kKeys, false, tolerance_ns)) {}
  ~Keys() override {
    live_.reset();
    ::tcsetattr(fd_, TCSANOW, &saved_);
  }
  TeleopState At(int64_t t_ns) override { return live_->At(t_ns); }

 private:
  int fd_;
  termios saved_;
  std::unique_ptr<Live> live_;
};

absl::StatusOr<std::unique_ptr<Teleop>> KeyTeleop(int fd, int64_t tolerance_ns) {
  termios saved{};
  if (!::isatty(fd) || ::tcgetattr(fd, &saved) != 0) {
    return absl::FailedPreconditionError("--teleop: key presses need a terminal");
  }
  termios raw = saved;
  raw.c_lflag &= ~static_cast<tcflag_t>(ICANON | ECHO);
  raw.c_cc[VMIN] = 1;
  raw.c_cc[VTIME] = 0;
  if (::tcsetattr(fd, TCSANOW, &raw) != 0) return absl::UnavailableError("--teleop: cannot set the terminal's mode");
  return std::make_unique<Keys>(fd, saved, tolerance_ns);
}

absl::StatusOr<std::unique_ptr<Teleop>> LiveTeleop(const std::string& spec, int64_t tolerance_ns, int* bound_port) {
  if (spec == "stdin") {
    if (::isatty(0)) {
      METAADAPT_LOG(INFO) << "--teleop=stdin on a terminal: keys 0-9 are actions, t takes over, h hands back";
      return KeyTeleop(0, tolerance_ns);
    }
    return std::make_unique<Live>(0, Live::Input::kLines, false, tolerance_ns);
  }
  if (!absl::StartsWith(spec, "udp:")) {
    return absl::InvalidArgumentError(absl::StrCat("--teleop: '", spec, "' is not stdin, udp:PORT or udp:HOST:PORT"));
  }
  std::string host = "127.0.0.1", port_text = spec.substr(4);
  if (const size_t colon = port_text.rfind(':'); colon != std::string::npos) {
    host = port_text.substr(0, colon);
    port_text = port_text.substr(colon + 1);
  }
  int port = -1;
  sockaddr_in address{};
  address.sin_family = AF_INET;
  if (!absl::SimpleAtoi(port_text, &port) || port < 0 || port > 65535 ||
      ::inet_pton(AF_INET, host.c_str(), &address.sin_addr) != 1) {
    return absl::InvalidArgumentError(absl::StrCat("--teleop: '", spec, "': expected udp:PORT or udp:IPV4:PORT"));
  }
  address.sin_port = htons(static_cast<uint16_t>(port));
  const int fd = ::socket(AF_INET, SOCK_DGRAM, 0);
  if (fd < 0) return absl::UnavailableError("--teleop: no UDP socket");
  if (::bind(fd, reinterpret_cast<const sockaddr*>(&address), sizeof(address)) != 0) {
    const int error = errno;
    ::close(fd);
    return absl::UnavailableError(absl::StrCat("--teleop: cannot bind ", host, ":", port, ": ", std::strerror(error)));
  }
  if (bound_port != nullptr) {
    socklen_t length = sizeof(address);
    ::getsockname(fd, reinterpret_cast<sockaddr*>(&address), &length);
    *bound_port = ntohs(address.sin_port);
  }
  return std::make_unique<Live>(fd, Live::Input::kDatagrams, true, tolerance_ns);
}

bool ParseTeleopLine(const std::string& line, int64_t now_ns, TeleopEvent* event) {
  const std::string text(absl::StripAsciiWhitespace(line));
  const std::string lower = absl::AsciiStrToLower(text);
  if (lower == "handback") {
    event->kind = TeleopEvent::kHandback;
    event->timestamp_ns = now_ns;
    return true;
  }
  if (lower == "takeover" || absl::StartsWith(lower, "takeover ")) {
    event->kind = TeleopEvent::kTakeover;
    event->timestamp_ns = now_ns;
    const std::string reason(absl::StripAsciiWhitespace(text.substr(8)));
    event->reason = reason.empty() ? "operator" : reason;
    return true;
  }
  const std::vector<std::string> fields = absl::StrSplit(text, ',');
  event->kind = TeleopEvent::kCommand;
  if (fields.size() == 1) {
    event->timestamp_ns = now_ns;
    return absl::SimpleAtoi(fields[0], &event->action) && event->action >= 0;
  }
  return fields.size() == 2 && absl::SimpleAtoi(absl::StripAsciiWhitespace(fields[0]), &event->timestamp_ns) &&
         absl::SimpleAtoi(absl::StripAsciiWhitespace(fields[1]), &event->action) && event->action >= 0;
}

}  // namespace metaadapt::robot
