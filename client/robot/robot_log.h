// A robot's recorded run turned into a metaadapt episode: timestamped
// camera frames (a video file or a folder of images named by their
// timestamps), the commands that drove the robot (a CSV log), and the
// moments a person took over (a CSV log).
//
// Time sync pairs each frame with the command in force at its timestamp:
// the latest command at or before it, if that is at most `tolerance` older
// (as ROS message_filters' ApproximateTime pairs two streams). Frames with
// none are dropped and counted; the pairing statistics (pairs, drops, the
// offsets' p50 and p99) are reported.
//
// Files:
//   commands.csv   timestamp_ns,action            (header line optional)
//   takeovers.csv  timestamp_ns,START|END[,reason] (a person takes over / hands back)
//   images/        <timestamp_ns>.png|.jpg, one per frame
//   video          any file OpenCV reads; frame i at start_ns + its position
//
// Thread safety: plain functions over values.
#ifndef METAADAPT_CLIENT_ROBOT_ROBOT_LOG_H_
#define METAADAPT_CLIENT_ROBOT_ROBOT_LOG_H_

#include <cstdint>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "absl/status/statusor.h"
#include "metaadapt/v1/demonstration.pb.h"

namespace metaadapt::robot {

struct Command {
  int64_t timestamp_ns = 0;
  int32_t action = 0;
};

struct Takeover {
  int64_t timestamp_ns = 0;
  bool start = true;  // START: the person takes over; END: hands back
  std::string reason;
};

// INVALID_ARGUMENT naming the file and line for a malformed row. Rows are
// returned in time order.
absl::StatusOr<std::vector<Command>> ReadCommands(const std::string& path);
absl::StatusOr<std::vector<Takeover>> ReadTakeovers(const std::string& path);

// The frames' timestamps, in order; frames are read lazily by index.
class FrameSource {
 public:
  virtual ~FrameSource() = default;
  virtual const std::vector<int64_t>& timestamps() const = 0;
  // Frame i as RGB (CV_8UC3). Frames are read in increasing i.
  virtual absl::StatusOr<cv::Mat> Frame(size_t i) = 0;
};
// A folder of <timestamp_ns>.<ext> images.
absl::StatusOr<std::unique_ptr<FrameSource>> OpenImageFolder(const std::string& dir);
// A video file; frame i's time is start_ns plus its position (ms) in the file.
absl::StatusOr<std::unique_ptr<FrameSource>> OpenVideo(const std::string& path, int64_t start_ns);

struct Pairing {
  // For each kept frame: its index among the frames and its command's.
  std::vector<size_t> frame;
  std::vector<size_t> command;
  int64_t dropped = 0;  // frames with no command in force within tolerance
  double offset_p50_ms = 0.0;  // frame time - command time, over the pairs
  double offset_p99_ms = 0.0;
};
// frame_ns and commands in time order.
Pairing PairFrames(const std::vector<int64_t>& frame_ns, const std::vector<Command>& commands,
                   int64_t tolerance_ns);

// The q-quantile (0 < q <= 1) of values by the nearest-rank method; 0 for
// none. Shared by the pairing offsets and drive mode's latencies.
double Percentile(std::vector<double> values, double q);

// "pairs 118, dropped 4 (no command within 50 ms), offset p50 16.2 ms, p99 33.1 ms"
std::string Describe(const Pairing& pairing, int64_t tolerance_ns);

struct EpisodeOptions {
  std::string episode_id;
  std::string task;
  // HUMAN: a person drove the whole run (every command is an expert label).
  // AGENT: the policy drove; during takeovers the person's commands are the
  // expert labels and the steps are marked expert_in_control.
  v1::Source source = v1::SOURCE_AGENT;
  int64_t policy_version = 0;
  int trial = 0;
  int64_t tolerance_ns = 50'000'000;
};

// The episode's requests, in order, to `emit` (one frame in memory at a
// time): start, one step per kept frame (the frame preprocessed as the
// world model takes it, PNG), the overrides where takeovers begin and end
// (AGENT runs), and the end. *pairing is filled first. Stops at the first
// error of emit or of a frame.
absl::Status BuildEpisode(FrameSource& frames, const std::vector<Command>& commands,
                          const std::vector<Takeover>& takeovers, const EpisodeOptions& options,
                          const std::function<absl::Status(v1::RecordRequest)>& emit, Pairing* pairing);

// The frame as the server's world model preprocessing leaves it
// (world_model::Preprocess with DefaultPreprocessing for its size, into
// 64 x 64), back as RGB.
absl::StatusOr<cv::Mat> PreprocessForWorldModel(const cv::Mat& rgb);

// A step of `episode_id` at `index` and time `timestamp_ns` whose
// observation is `small` (PreprocessForWorldModel's output) as PNG; the
// caller sets the actions and control.
absl::StatusOr<v1::Step> FrameStep(const std::string& episode_id, int64_t index, int64_t timestamp_ns,
                                   const cv::Mat& small);

}  // namespace metaadapt::robot

#endif  // METAADAPT_CLIENT_ROBOT_ROBOT_LOG_H_
