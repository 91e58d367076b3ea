// Drive mode: the robot acts with the newest policy, trial after trial.
//
// Fetches the newest world model and the task's policy (theta*, the global
// policy, while the task has none), computes each frame's action with the
// Agent (V, one M step, C: the server's own arithmetic), writes it to a
// sink as "timestamp_ns,action", and records the episode (source AGENT,
// with the policy version that drove it). A WatchPolicy stream follows the
// policy; a new version is taken at the next episode boundary, never
// mid-episode. With await_new_policy each episode after the first waits
// for a version newer than the last one's: the loop trial, Adapt, next
// trial on the new version.
//
// The camera is a FrameStream (live.h): a live camera, or a replayed run
// opened again for each episode. A person may take over (a Teleop: live
// from stdin or UDP, or from a run's logs): while they have control the
// sink gets their command instead of the policy's, M advances with it, the
// steps are recorded as theirs (expert_in_control, their command the
// expert label, the policy's choice as agent_action), and the moments they
// take over and hand back are recorded as overrides. A frame in their
// control with no command of theirs in force writes nothing to the sink.
//
// Thread safety: Drive runs on the caller's thread (plus the watch stream's).
#ifndef METAADAPT_CLIENT_ROBOT_DRIVE_H_
#define METAADAPT_CLIENT_ROBOT_DRIVE_H_

#include <cstdint>
#include <functional>
#include <memory>
#include <ostream>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/time/time.h"
#include "client/lib/agent.h"
#include "client/lib/channel.h"
#include "client/lib/spool.h"
#include "client/robot/live.h"
#include "client/robot/robot_log.h"

namespace metaadapt::robot {

// Where the actions go: one line per frame.
class ActionSink {
 public:
  virtual ~ActionSink() = default;
  virtual absl::Status Write(int64_t timestamp_ns, int action) = 0;
};
// Lines on `out` (not owned).
std::unique_ptr<ActionSink> StreamSink(std::ostream* out);
// Datagrams "timestamp_ns,action" to host:port. INVALID_ARGUMENT naming
// --sink for an address that does not parse or resolve.
absl::StatusOr<std::unique_ptr<ActionSink>> UdpSink(const std::string& host_port);

struct DriveOptions {
  std::string server;
  client::ChannelOptions channel;
  std::string task;
  int episodes = 1;
  std::string episode_prefix = "drive";
  int first_trial = 0;
  bool record = true;
  bool await_new_policy = false;
  absl::Duration await_timeout = absl::Minutes(30);
  // The recording's spool (empty path: memory only) and how long it keeps
  // reconnecting. With a spool, an episode boundary does not wait for the
  // server: what it has not acknowledged is on disk, and uploads while the
  // robot drives on. Episodes an earlier run left open in the spool are
  // ended where they stopped (their frames are gone with that run).
  client::SpoolOptions spool;
  absl::Duration reconnect_deadline = absl::Seconds(60);
};

struct DrivenEpisode {
  std::string episode_id;
  int64_t policy_version = 0;
  int64_t steps = 0;
  int64_t overrides = 0;       // takeovers during the episode
  int64_t person_steps = 0;    // steps in the person's control
  double latency_p50_ms = 0.0;  // frame decoded -> action written
  double latency_p99_ms = 0.0;
};

// The frames of one episode (called once per episode).
using FrameFactory = std::function<absl::StatusOr<std::unique_ptr<FrameStream>>()>;

// teleop: nullable, not owned; outlives the call.
absl::StatusOr<std::vector<DrivenEpisode>> Drive(const DriveOptions& options, const FrameFactory& frames,
                                                 Teleop* teleop, ActionSink& sink, std::ostream& log);

// One frame of drive mode: the frame as the world model takes it (into
// *small) and the policy's action for it. What Drive calls per frame, and
// what its logged latency (and robot_bench) measures.
absl::StatusOr<int> ActOnFrame(client::Agent& agent, const cv::Mat& rgb, cv::Mat* small);

}  // namespace metaadapt::robot

#endif  // METAADAPT_CLIENT_ROBOT_DRIVE_H_
