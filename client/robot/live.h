// Live inputs of the robot client: frames one after another as a camera
// gives them, and what a person does (takeovers and their commands) as a
// teleoperation link reports it.
//
// Frames: a replayed run (robot_log.h's FrameSource, with its recorded
// times) or a live camera through OpenCV's VideoCapture (a device index
// such as "0", or a stream URL such as rtsp://... or http://...mjpg), each
// frame stamped with the wall clock (ns since the epoch) when it was
// grabbed.
//
// Teleop: from the logs of a run (commands.csv and takeovers.csv, paired in
// time exactly as PairFrames pairs them) or live from stdin or a UDP port,
// one line per event:
//   <action>                  a command, stamped when it arrives
//   <timestamp_ns>,<action>   a command stamped by its sender
//   takeover [reason]         the person takes control
//   handback                  the person gives it back
// When stdin is a terminal, single key presses are the events instead (no
// Enter, no echo): a digit is that action, 't' takes over, 'h' hands back;
// the terminal's mode is restored when the Teleop is destroyed. A joystick
// bridge that writes datagrams drives the UDP form.
//
// Thread safety: a FrameStream belongs to one thread. A Teleop's At is
// called by one thread; a live Teleop's reader thread fills it meanwhile.
#ifndef METAADAPT_CLIENT_ROBOT_LIVE_H_
#define METAADAPT_CLIENT_ROBOT_LIVE_H_

#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "absl/status/statusor.h"
#include "absl/time/time.h"
#include "client/robot/robot_log.h"

namespace metaadapt::robot {

class FrameStream {
 public:
  virtual ~FrameStream() = default;
  // The next frame (RGB, CV_8UC3) and its time; false at the end.
  virtual absl::StatusOr<bool> Next(cv::Mat* rgb, int64_t* timestamp_ns) = 0;
};

// A recorded run, frame by frame, with its recorded times.
std::unique_ptr<FrameStream> ReplayFrames(std::unique_ptr<FrameSource> source);
// A camera: "0", "1", ... (a device index) or a URL or file OpenCV opens.
// Ends after `frames` frames (0: when the stream ends) or `duration`.
// INVALID_ARGUMENT naming --camera if it does not open.
absl::StatusOr<std::unique_ptr<FrameStream>> OpenCamera(const std::string& camera, int64_t frames,
                                                       absl::Duration duration);

// What the person does at a time: whether they have control (and why),
// and their command in force then (none within the tolerance: nullopt).
struct TeleopState {
  bool in_control = false;
  std::string reason;
  std::optional<int32_t> command;
  int64_t command_ns = 0;  // the command's time, when there is one
};

class Teleop {
 public:
  virtual ~Teleop() = default;
  // The state at t; t does not decrease from call to call.
  virtual TeleopState At(int64_t t_ns) = 0;
};

// From a run's logs (commands in time order; takeovers may be empty).
std::unique_ptr<Teleop> LoggedTeleop(std::vector<Command> commands, std::vector<Takeover> takeovers,
                                     int64_t tolerance_ns);
// Live: "stdin" or "udp:PORT" (binds 127.0.0.1:PORT; "udp:0.0.0.0:PORT" for
// every interface). Malformed lines are logged and skipped. *bound_port,
// if given, receives the UDP port bound (for udp:0).
absl::StatusOr<std::unique_ptr<Teleop>> LiveTeleop(const std::string& spec, int64_t tolerance_ns,
                                                   int* bound_port = nullptr);
// Key presses on the terminal `fd` (not owned; stdin's for "stdin" on a
// terminal), which is switched to non-canonical mode without echo until
// the Teleop is destroyed. FAILED_PRECONDITION if fd is not a terminal.
absl::StatusOr<std::unique_ptr<Teleop>> KeyTeleop(int fd, int64_t tolerance_ns);

// One line of the live protocol into the state it changes. `now_ns` stamps
// a command without a timestamp. False for a line that is none of them.
struct TeleopEvent {
  enum Kind { kCommand, kTakeover, kHandback } kind = kCommand;
  int64_t timestamp_ns = 0;
  int32_t action = 0;
  std::string reason;
};
bool ParseTeleopLine(const std::string& line, int64_t now_ns, TeleopEvent* event);

// Wall-clock time, ns since the epoch (the stamps of live frames and
// commands).
int64_t WallNowNs();

}  // namespace metaadapt::robot

#endif  // METAADAPT_CLIENT_ROBOT_LIVE_H_
