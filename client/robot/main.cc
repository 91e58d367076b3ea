// metaadapt-robot: a robot's run to the server.
//
//   metaadapt-robot record --server=HOST:PORT --task=T --episode_id=ID
//       (--video=run.avi --video_start_ns=N | --images=DIR)
//       --commands=commands.csv [--takeovers=takeovers.csv]
//       [--source=agent|human --policy_version=V --trial=K --tolerance_ms=50]
//       [--tls_ca=... --tls_cert=... --tls_key=... --token=... | --token_file=...]
//
//   metaadapt-robot record --server=... --task=T --episode_id=ID
//       --camera=0|URL --teleop=stdin|udp:PORT [--episode_s=60 --camera_frames=N]
//
// Pairs each frame with the command in force at its time (robot_log.h, or
// live from the teleop link: live.h), preprocesses it as the world model
// takes it and records the episode through the Recorder (acks, reconnects,
// resends; with --spool=FILE on disk, so that a rerun goes on where a
// killed one stopped). A live recording is a person's drive (HUMAN).
// Prints the pairing statistics, progress, and what the server
// acknowledged.
//
//   metaadapt-robot drive --server=... --task=T (--camera=... | --video=... | --images=...)
//       [--teleop=stdin|udp:PORT | --commands=F --takeovers=F]
//       [--episodes=N --await_new_policy --sink=stdout|udp:HOST:PORT --record --spool=FILE]
//
// Acts on each frame with the newest world model and the task's policy
// (drive.h), writes "timestamp_ns,action" lines to the sink (the person's
// command while they have taken over), records the episodes with their
// overrides, and takes a new policy version at episode boundaries.
#include <cstdio>
#include <iostream>
#include <string>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/strings/str_cat.h"
#include "absl/time/clock.h"
#include "client/lib/channel.h"
#include "client/lib/channel_flags.h"
#include "client/lib/recorder.h"
#include "client/robot/drive.h"
#include "client/robot/live.h"
#include "client/robot/robot_log.h"
#include "common/flags.h"
#include "common/status.h"

ABSL_FLAG(std::string, server, "127.0.0.1:50051", "metaadapt-server address");
ABSL_FLAG(std::string, task, "", "the task the run belongs to");
ABSL_FLAG(std::string, episode_id, "", "the episode's id (unique per run)");
ABSL_FLAG(std::string, video, "", "frames: a video file");
ABSL_FLAG(int64_t, video_start_ns, 0, "--video: the first frame's time, ns since the epoch");
ABSL_FLAG(std::string, images, "", "frames: a folder of <timestamp_ns>.png|.jpg");
ABSL_FLAG(std::string, camera, "",
          "frames, live: a camera's device index (0, 1, ...) or a stream URL OpenCV opens (rtsp://, http://...)");
ABSL_FLAG(int64_t, camera_frames, 0, "--camera: frames per episode (0: until --episode_s or the stream ends)");
ABSL_FLAG(double, episode_s, 60, "--camera: seconds per episode");
ABSL_FLAG(std::string, teleop, "",
          "a person's takeovers and commands, live: stdin or udp:PORT (lines: <action> | <timestamp_ns>,<action> | "
          "takeover [reason] | handback). Replays take them from --commands and --takeovers");
ABSL_FLAG(std::string, commands, "", "CSV: timestamp_ns,action");
ABSL_FLAG(std::string, takeovers, "", "CSV: timestamp_ns,START|END[,reason] (optional)");
ABSL_FLAG(std::string, source, "agent", "agent (the policy drove; takeovers label) or human (a person drove)");
ABSL_FLAG(int64_t, policy_version, 0, "the policy version that drove (agent runs)");
ABSL_FLAG(int, trial, 0, "the trial index");
ABSL_FLAG(double, tolerance_ms, 50, "a frame pairs with a command at most this much older");
ABSL_FLAG(int, episodes, 1, "drive: episodes (trials) to drive, the run replayed for each");
ABSL_FLAG(std::string, episode_prefix, "drive", "drive: episode ids are <prefix>-<n>");
ABSL_FLAG(bool, await_new_policy, false,
          "drive: before each episode after the first, wait for a policy version newer than the last one's");
ABSL_FLAG(int, await_timeout_s, 1800, "drive: how long --await_new_policy waits");
ABSL_FLAG(std::string, sink, "stdout", "drive: where actions go: stdout, or udp:HOST:PORT");
ABSL_FLAG(bool, record, true, "drive: record the driven episodes");
ABSL_FLAG(std::string, spool, "",
          "an on-disk spool (SQLite) for what the server has not acknowledged: it survives a dropped network and "
          "a restart, and a rerun with the same spool goes on where the last one stopped. Empty: memory only");
ABSL_FLAG(int64_t, spool_max_mb, 1024, "--spool: unacknowledged payload it holds at most; beyond it steps are refused");
ABSL_FLAG(bool, spool_sync, false, "--spool: fsync every message (survives power loss, not only a crash)");
ABSL_FLAG(int, reconnect_deadline_s, 60,
          "give up after this long without a working stream (what is spooled stays for the next run)");

namespace metaadapt::robot {
namespace {

absl::StatusOr<client::RecorderOptions> RecorderFromFlags() {
  client::RecorderOptions recorder;
  recorder.target = absl::GetFlag(FLAGS_server);
  ASSIGN_OR_RETURN(const client::ChannelOptions channel, client::ChannelOptionsFromFlags());
  recorder.credentials = channel.credentials;
  recorder.token = channel.token;
  if (absl::GetFlag(FLAGS_reconnect_deadline_s) <= 0) {
    return absl::InvalidArgumentError("--reconnect_deadline_s: must be positive");
  }
  recorder.reconnect_deadline = absl::Seconds(absl::GetFlag(FLAGS_reconnect_deadline_s));
  recorder.spool.path = absl::GetFlag(FLAGS_spool);
  if (absl::GetFlag(FLAGS_spool_max_mb) <= 0) return absl::InvalidArgumentError("--spool_max_mb: must be positive");
  recorder.spool.max_bytes = absl::GetFlag(FLAGS_spool_max_mb) << 20;
  recorder.spool.sync_every_message = absl::GetFlag(FLAGS_spool_sync);
  return recorder;
}

// What an earlier run left in the spool, uploaded by this one.
void PrintRecovered(const client::Recorder& recorder) {
  for (const std::string& id : recorder.recovered()) {
    const client::EpisodeAdded added = recorder.Added(id).value_or(client::EpisodeAdded{});
    std::printf("spool: episode '%s' taken up (%lld steps, %lld overrides added%s; %lld bytes unacknowledged)\n",
                id.c_str(), static_cast<long long>(added.steps), static_cast<long long>(added.overrides),
                added.ended ? ", ended" : "", static_cast<long long>(recorder.spooled_bytes()));
  }
  std::fflush(stdout);
}

absl::StatusOr<std::unique_ptr<FrameStream>> CameraFromFlags() {
  const double seconds = absl::GetFlag(FLAGS_episode_s);
  if (!(seconds > 0)) return absl::InvalidArgumentError("--episode_s: must be positive");
  if (absl::GetFlag(FLAGS_camera_frames) < 0) return absl::InvalidArgumentError("--camera_frames: must be >= 0");
  return OpenCamera(absl::GetFlag(FLAGS_camera), absl::GetFlag(FLAGS_camera_frames), absl::Seconds(seconds));
}

int64_t ToleranceFromFlags() { return static_cast<int64_t>(absl::GetFlag(FLAGS_tolerance_ms) * 1e6); }

absl::StatusOr<std::unique_ptr<FrameSource>> FramesFromFlags() {
  if (absl::GetFlag(FLAGS_video).empty() == absl::GetFlag(FLAGS_images).empty()) {
    return absl::InvalidArgumentError("--video: give --camera, --video or --images, one of them");
  }
  if (!absl::GetFlag(FLAGS_video).empty()) return OpenVideo(absl::GetFlag(FLAGS_video), absl::GetFlag(FLAGS_video_start_ns));
  return OpenImageFolder(absl::GetFlag(FLAGS_images));
}

absl::Status DriveCommand() {
  DriveOptions options;
  options.server = absl::GetFlag(FLAGS_server);
  ASSIGN_OR_RETURN(options.channel, client::ChannelOptionsFromFlags());
  options.task = absl::GetFlag(FLAGS_task);
  options.episodes = absl::GetFlag(FLAGS_episodes);
  options.episode_prefix = absl::GetFlag(FLAGS_episode_prefix);
  options.first_trial = absl::GetFlag(FLAGS_trial);
  options.record = absl::GetFlag(FLAGS_record);
  options.await_new_policy = absl::GetFlag(FLAGS_await_new_policy);
  options.await_timeout = absl::Seconds(absl::GetFlag(FLAGS_await_timeout_s));
  ASSIGN_OR_RETURN(const client::RecorderOptions recorder, RecorderFromFlags());
  options.spool = recorder.spool;
  options.reconnect_deadline = recorder.reconnect_deadline;
  if (!(absl::GetFlag(FLAGS_tolerance_ms) >= 0)) return absl::InvalidArgumentError("--tolerance_ms: must be >= 0");
  const bool camera = !absl::GetFlag(FLAGS_camera).empty();
  if (camera && !(absl::GetFlag(FLAGS_video).empty() && absl::GetFlag(FLAGS_images).empty())) {
    return absl::InvalidArgumentError("--camera: give --camera, --video or --images, one of them");
  }
  // The inputs are checked before connecting.
  if (camera) {
    RETURN_IF_ERROR(CameraFromFlags().status());
  } else {
    RETURN_IF_ERROR(FramesFromFlags().status());
  }
  std::unique_ptr<Teleop> teleop;
  if (!absl::GetFlag(FLAGS_teleop).empty()) {
    ASSIGN_OR_RETURN(teleop, LiveTeleop(absl::GetFlag(FLAGS_teleop), ToleranceFromFlags()));
  } else if (!absl::GetFlag(FLAGS_commands).empty() || !absl::GetFlag(FLAGS_takeovers).empty()) {
    std::vector<Command> commands;
    std::vector<Takeover> takeovers;
    if (!absl::GetFlag(FLAGS_commands).empty()) {
      ASSIGN_OR_RETURN(commands, ReadCommands(absl::GetFlag(FLAGS_commands)));
    }
    if (!absl::GetFlag(FLAGS_takeovers).empty()) {
      ASSIGN_OR_RETURN(takeovers, ReadTakeovers(absl::GetFlag(FLAGS_takeovers)));
    }
    teleop = LoggedTeleop(std::move(commands), std::move(takeovers), ToleranceFromFlags());
  }
  const FrameFactory frames = [camera]() -> absl::StatusOr<std::unique_ptr<FrameStream>> {
    if (camera) return CameraFromFlags();
    ASSIGN_OR_RETURN(std::unique_ptr<FrameSource> source, FramesFromFlags());
    return ReplayFrames(std::move(source));
  };
  std::unique_ptr<ActionSink> sink;
  const std::string where = absl::GetFlag(FLAGS_sink);
  if (where == "stdout") {
    sink = StreamSink(&std::cout);
  } else if (where.rfind("udp:", 0) == 0) {
    ASSIGN_OR_RETURN(sink, UdpSink(where.substr(4)));
  } else {
    return absl::InvalidArgumentError(absl::StrCat("--sink: '", where, "' is not stdout or udp:HOST:PORT"));
  }
  return Drive(options, frames, teleop.get(), *sink, std::cerr).status();
}

// A person drives with a live camera: each frame paired with their command
// in force at its time (the teleop link's), recorded as a HUMAN episode.
absl::Status RecordLive(const EpisodeOptions& options) {
  if (absl::GetFlag(FLAGS_teleop).empty()) {
    return absl::InvalidArgumentError("--teleop: required with --camera (the person's commands label the frames)");
  }
  ASSIGN_OR_RETURN(std::unique_ptr<FrameStream> frames, CameraFromFlags());
  ASSIGN_OR_RETURN(std::unique_ptr<Teleop> teleop, LiveTeleop(absl::GetFlag(FLAGS_teleop), options.tolerance_ns));
  ASSIGN_OR_RETURN(const client::RecorderOptions recorder_options, RecorderFromFlags());
  ASSIGN_OR_RETURN(std::unique_ptr<client::Recorder> recorder, client::Recorder::Create(recorder_options));
  PrintRecovered(*recorder);
  v1::EpisodeStart start;
  start.set_episode_id(options.episode_id);
  start.set_task(options.task);
  start.set_trial(options.trial);
  start.set_source(v1::SOURCE_HUMAN);
  RETURN_IF_ERROR(recorder->StartEpisode(start));
  Pairing pairing;
  std::vector<double> offsets_ms;
  cv::Mat rgb;
  int64_t t = 0, frame = 0;
  auto summary = [&] {
    pairing.offset_p50_ms = Percentile(offsets_ms, 0.5);
    pairing.offset_p99_ms = Percentile(offsets_ms, 0.99);
    return Describe(pairing, options.tolerance_ns);
  };
  while (true) {
    ASSIGN_OR_RETURN(const bool more, frames->Next(&rgb, &t));
    if (!more) break;
    const TeleopState person = teleop->At(t);
    if (++frame % 300 == 0) {
      std::printf("  %lld frames: %s\n", static_cast<long long>(frame), summary().c_str());
      std::fflush(stdout);
    }
    if (!person.command.has_value()) {
      ++pairing.dropped;
      continue;
    }
    offsets_ms.push_back(static_cast<double>(t - person.command_ns) / 1e6);
    ASSIGN_OR_RETURN(const cv::Mat small, PreprocessForWorldModel(rgb));
    ASSIGN_OR_RETURN(v1::Step step,
                     FrameStep(options.episode_id, static_cast<int64_t>(pairing.frame.size()), t, small));
    step.set_expert_action(*person.command);
    step.set_expert_in_control(true);
    RETURN_IF_ERROR(recorder->AddStep(std::move(step)));
    pairing.frame.push_back(static_cast<size_t>(frame - 1));
    pairing.command.push_back(0);
  }
  RETURN_IF_ERROR(recorder->EndEpisode(options.episode_id));
  std::printf("%s\n", summary().c_str());
  RETURN_IF_ERROR(recorder->Close(absl::Seconds(absl::GetFlag(FLAGS_reconnect_deadline_s) + 60)));
  std::printf("episode '%s' on task '%s': %zu steps acknowledged (%d reconnects)\n", options.episode_id.c_str(),
              options.task.c_str(), pairing.frame.size(), recorder->reconnects());
  return absl::OkStatus();
}

absl::Status Record() {
  EpisodeOptions options;
  options.task = absl::GetFlag(FLAGS_task);
  options.episode_id = absl::GetFlag(FLAGS_episode_id);
  if (options.task.empty()) return absl::InvalidArgumentError("--task: required");
  if (options.episode_id.empty()) return absl::InvalidArgumentError("--episode_id: required");
  const std::string source = absl::GetFlag(FLAGS_source);
  if (source != "agent" && source != "human") {
    return absl::InvalidArgumentError(absl::StrCat("--source: '", source, "' is not agent or human"));
  }
  options.source = source == "human" ? v1::SOURCE_HUMAN : v1::SOURCE_AGENT;
  options.policy_version = absl::GetFlag(FLAGS_policy_version);
  options.trial = absl::GetFlag(FLAGS_trial);
  const double tolerance_ms = absl::GetFlag(FLAGS_tolerance_ms);
  if (!(tolerance_ms >= 0)) return absl::InvalidArgumentError("--tolerance_ms: must be >= 0");
  options.tolerance_ns = static_cast<int64_t>(tolerance_ms * 1e6);
  if (!absl::GetFlag(FLAGS_camera).empty()) {
    if (!absl::GetFlag(FLAGS_video).empty() || !absl::GetFlag(FLAGS_images).empty()) {
      return absl::InvalidArgumentError("--camera: give --camera, --video or --images, one of them");
    }
    return RecordLive(options);
  }
  if (absl::GetFlag(FLAGS_video).empty() == absl::GetFlag(FLAGS_images).empty()) {
    return absl::InvalidArgumentError("--video: give --video or --images, one of them");
  }
  if (absl::GetFlag(FLAGS_commands).empty()) return absl::InvalidArgumentError("--commands: required");
  std::unique_ptr<FrameSource> frames;
  if (!absl::GetFlag(FLAGS_video).empty()) {
    ASSIGN_OR_RETURN(frames, OpenVideo(absl::GetFlag(FLAGS_video), absl::GetFlag(FLAGS_video_start_ns)));
  } else {
    ASSIGN_OR_RETURN(frames, OpenImageFolder(absl::GetFlag(FLAGS_images)));
  }
  ASSIGN_OR_RETURN(const std::vector<Command> commands, ReadCommands(absl::GetFlag(FLAGS_commands)));
  std::vector<Takeover> takeovers;
  if (!absl::GetFlag(FLAGS_takeovers).empty()) {
    ASSIGN_OR_RETURN(takeovers, ReadTakeovers(absl::GetFlag(FLAGS_takeovers)));
  }

  ASSIGN_OR_RETURN(const client::RecorderOptions recorder_options, RecorderFromFlags());
  ASSIGN_OR_RETURN(std::unique_ptr<client::Recorder> recorder, client::Recorder::Create(recorder_options));
  PrintRecovered(*recorder);
  // A rerun on the same spool goes on where the last run stopped: what it
  // already added (and so holds or has uploaded) is skipped, the rest added.
  const client::EpisodeAdded already = recorder->Added(options.episode_id).value_or(client::EpisodeAdded{});
  const bool resumed = recorder->Added(options.episode_id).has_value();
  const absl::Time start = absl::Now();
  int64_t steps = 0, overrides = 0;
  Pairing pairing;
  RETURN_IF_ERROR(BuildEpisode(
      *frames, commands, takeovers, options,
      [&](v1::RecordRequest request) -> absl::Status {
        if (request.has_start()) {
          std::printf("%s\n", Describe(pairing, options.tolerance_ns).c_str());
          std::fflush(stdout);
          if (resumed) {
            std::printf("resuming episode '%s' from the spool: %lld steps and %lld overrides added before\n",
                        options.episode_id.c_str(), static_cast<long long>(already.steps),
                        static_cast<long long>(already.overrides));
            std::fflush(stdout);
            return absl::OkStatus();
          }
          return recorder->StartEpisode(request.start());
        }
        if (request.has_override_event()) {
          if (overrides++ < already.overrides) return absl::OkStatus();
          return recorder->AddOverride(request.override_event());
        }
        if (request.has_end()) {
          if (already.ended) return absl::OkStatus();
          return recorder->EndEpisode(request.end().episode_id());
        }
        // The line comes after the step is queued (in the spool, with one):
        // "500 of" means 500 are held.
        if (request.step().index() >= already.steps) RETURN_IF_ERROR(recorder->AddStep(request.step()));
        if (++steps % 500 == 0) {
          std::printf("  %lld of %zu steps queued, %lld acknowledged\n", static_cast<long long>(steps),
                      pairing.frame.size(),
                      static_cast<long long>(recorder->Progress(options.episode_id).committed_steps));
          std::fflush(stdout);
        }
        return absl::OkStatus();
      },
      &pairing));
  RETURN_IF_ERROR(recorder->Close(absl::Seconds(absl::GetFlag(FLAGS_reconnect_deadline_s) + 60)));
  std::printf("episode '%s' on task '%s': %lld steps acknowledged in %.1f s (%d reconnects)\n",
              options.episode_id.c_str(), options.task.c_str(), static_cast<long long>(steps),
              absl::ToDoubleSeconds(absl::Now() - start), recorder->reconnects());
  return absl::OkStatus();
}

}  // namespace
}  // namespace metaadapt::robot

int main(int argc, char** argv) {
  metaadapt::InitFlagsUsage("metaadapt-robot record --server=HOST:PORT --task=T --episode_id=ID "
                            "(--video=F | --images=DIR) --commands=F [--takeovers=F]");
  const std::vector<char*> args = absl::ParseCommandLine(argc, argv);
  const std::string command = args.size() == 2 ? args[1] : "";
  if (command != "record" && command != "drive") {
    std::fprintf(stderr, "usage: metaadapt-robot record|drive ... (see --help)\n");
    return 2;
  }
  const absl::Status status = command == "record" ? metaadapt::robot::Record() : metaadapt::robot::DriveCommand();
  if (!status.ok()) {
    std::fprintf(stderr, "metaadapt-robot %s: %s\n", command.c_str(), status.ToString().c_str());
    return absl::IsInvalidArgument(status) ? 2 : 1;
  }
  return 0;
}
