#include "client/robot/drive.h"

#include <arpa/inet.h>
#include <netdb.h>
#include <sys/socket.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <optional>
#include <thread>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/synchronization/mutex.h"
#include "client/lib/agent.h"
#include "client/lib/models.h"
#include "client/lib/recorder.h"
#include "common/grpc_status.h"
#include "common/status.h"
#include "metaadapt/v1/model.grpc.pb.h"

namespace metaadapt::robot {
namespace {

class Lines : public ActionSink {
 public:
  explicit Lines(std::ostream* out) : out_(out) {}
  absl::Status Write(int64_t timestamp_ns, int action) override {
    *out_ << timestamp_ns << "," << action << "\n";
    out_->flush();
    return out_->good() ? absl::OkStatus() : absl::UnavailableError("--sink: cannot write the action");
  }

 private:
  std::ostream* out_;
};

class Udp : public ActionSink {
 public:
  Udp(int fd, sockaddr_storage to, socklen_t length) : fd_(fd), to_(to), length_(length) {}
  ~Udp() override { ::close(fd_); }
  absl::Status Write(int64_t timestamp_ns, int action) override {
    const std::string line = absl::StrCat(timestamp_ns, ",", action);
    if (::sendto(fd_, line.data(), line.size(), 0, reinterpret_cast<const sockaddr*>(&to_), length_) < 0) {
      return absl::UnavailableError("--sink: sendto failed");
    }
    return absl::OkStatus();
  }

 private:
  int fd_;
  sockaddr_storage to_;
  socklen_t length_;
};

// The newest version WatchPolicy has pushed for one policy key, kept by a
// reader thread.
class PolicyWatch {
 public:
  PolicyWatch(v1::ModelService::Stub& stub, const std::string& task) {
    v1::WatchPolicyRequest request;
    request.set_task(task);
    reader_ = stub.WatchPolicy(&context_, request);
    thread_ = std::thread([this] {
      v1::Policy policy;
      while (reader_->Read(&policy)) {
        absl::MutexLock lock(&mu_);
        latest_ = policy;
      }
    });
  }
  ~PolicyWatch() {
    context_.TryCancel();
    thread_.join();
    (void)reader_->Finish();
  }
  // The newest pushed version above `version`, waiting up to `timeout`.
  std::optional<v1::Policy> Newer(int64_t version, absl::Duration timeout) {
    absl::MutexLock lock(&mu_);
    auto newer = [&]() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_) {
      return latest_.has_value() && latest_->version() > version;
    };
    mu_.AwaitWithTimeout(absl::Condition(&newer), timeout);
    if (!newer()) return std::nullopt;
    return latest_;
  }

 private:
  grpc::ClientContext context_;
  std::unique_ptr<grpc::ClientReader<v1::Policy>> reader_;
  std::thread thread_;
  absl::Mutex mu_;
  std::optional<v1::Policy> latest_ ABSL_GUARDED_BY(mu_);
};

}  // namespace

std::unique_ptr<ActionSink> StreamSink(std::ostream* out) { return std::make_unique<Lines>(out); }

absl::StatusOr<std::unique_ptr<ActionSink>> UdpSink(const std::string& host_port) {
  const size_t colon = host_port.rfind(':');
  if (colon == std::string::npos) return absl::InvalidArgumentError(absl::StrCat("--sink: '", host_port, "' is not udp:HOST:PORT"));
  const std::string host = host_port.substr(0, colon), port = host_port.substr(colon + 1);
  addrinfo hints{};
  hints.ai_socktype = SOCK_DGRAM;
  addrinfo* found = nullptr;
  if (::getaddrinfo(host.c_str(), port.c_str(), &hints, &found) != 0 || found == nullptr) {
    return absl::InvalidArgumentError(absl::StrCat("--sink: cannot resolve '", host_port, "'"));
  }
  const int fd = ::socket(found->ai_family, SOCK_DGRAM, 0);
  sockaddr_storage to{};
  std::memcpy(&to, found->ai_addr, found->ai_addrlen);
  const socklen_t length = found->ai_addrlen;
  ::freeaddrinfo(found);
  if (fd < 0) return absl::UnavailableError("--sink: no UDP socket");
  return std::make_unique<Udp>(fd, to, length);
}

absl::StatusOr<int> ActOnFrame(client::Agent& agent, const cv::Mat& rgb, cv::Mat* small) {
  ASSIGN_OR_RETURN(*small, PreprocessForWorldModel(rgb));
  return agent.Act(*small);
}

absl::StatusOr<std::vector<DrivenEpisode>> Drive(const DriveOptions& options, const FrameFactory& frames,
                                                 Teleop* teleop, ActionSink& sink, std::ostream& log) {
  if (options.task.empty()) return absl::InvalidArgumentError("--task: required");
  if (options.episodes < 1) return absl::InvalidArgumentError("--episodes: at least 1");
  ASSIGN_OR_RETURN(std::shared_ptr<grpc::Channel> channel, client::ConnectToServer(options.server, options.channel));
  auto models = v1::ModelService::NewStub(channel);
  ASSIGN_OR_RETURN(const v1::WorldModel world_model, client::FetchWorldModel(*models, 0));
  // The task's policy once it has one; theta* until then.
  std::string key = options.task;
  absl::StatusOr<v1::Policy> policy = client::FetchPolicy(*models, key, 0);
  if (absl::IsNotFound(policy.status())) {
    key = "";
    policy = client::FetchPolicy(*models, key, 0);
  }
  if (!policy.ok()) return Annotate(policy.status(), "policy");
  PolicyWatch watch(*models, key);
  ASSIGN_OR_RETURN(std::unique_ptr<client::Agent> agent, client::Agent::Create(world_model, *policy));
  log << "driving task '" << options.task << "' with " << (key.empty() ? "theta* (the global policy)" : "its policy")
      << " version " << policy->version() << " on world model version " << world_model.version() << "\n";

  std::unique_ptr<client::Recorder> recorder;
  if (options.record) {
    client::RecorderOptions recorder_options;
    recorder_options.target = options.server;
    recorder_options.credentials = options.channel.credentials;
    recorder_options.token = options.channel.token;
    recorder_options.spool = options.spool;
    recorder_options.reconnect_deadline = options.reconnect_deadline;
    ASSIGN_OR_RETURN(recorder, client::Recorder::Create(recorder_options));
    for (const std::string& id : recorder->recovered()) {
      const client::EpisodeAdded added = recorder->Added(id).value_or(client::EpisodeAdded{});
      log << "spool: episode '" << id << "' taken up with " << added.steps << " steps";
      if (!added.ended) {
        RETURN_IF_ERROR(recorder->EndEpisode(id));
        log << ", ended there";
      }
      log << "; uploading " << recorder->spooled_bytes() << " bytes\n";
    }
  }
  std::vector<DrivenEpisode> driven;
  for (int e = 0; e < options.episodes; ++e) {
    // Between episodes: the newest version, or (await) wait for one.
    const absl::Duration wait = e > 0 && options.await_new_policy ? options.await_timeout : absl::ZeroDuration();
    if (std::optional<v1::Policy> newer = watch.Newer(policy->version(), wait); newer.has_value()) {
      ASSIGN_OR_RETURN(v1::Policy full, client::FetchPolicy(*models, key, newer->version()));
      ASSIGN_OR_RETURN(agent, client::Agent::Create(world_model, full));
      policy = std::move(full);
      log << "episode " << e << ": policy version " << policy->version() << " (pushed by WatchPolicy)\n";
    } else if (e > 0 && options.await_new_policy) {
      return absl::DeadlineExceededError(absl::StrCat("no policy version newer than ", policy->version(), " within ",
                                                      absl::FormatDuration(options.await_timeout)));
    }
    DrivenEpisode episode;
    episode.episode_id = absl::StrCat(options.episode_prefix, "-", e);
    episode.policy_version = policy->version();
    if (recorder != nullptr) {
      v1::EpisodeStart start;
      start.set_episode_id(episode.episode_id);
      start.set_task(options.task);
      start.set_trial(options.first_trial + e);
      start.set_source(v1::SOURCE_AGENT);
      start.set_policy_version(policy->version());
      RETURN_IF_ERROR(recorder->StartEpisode(start));
    }
    ASSIGN_OR_RETURN(std::unique_ptr<FrameStream> source, frames());
    agent->Reset();
    std::vector<double> latency_ms;
    latency_ms.reserve(4096);
    bool recording = recorder != nullptr;
    bool in_control = false;
    cv::Mat rgb, small;
    int64_t t = 0;
    auto add_override = [&](v1::OverrideEvent::Kind kind, const std::string& reason) -> absl::Status {
      if (!recording) return absl::OkStatus();
      v1::OverrideEvent event;
      event.set_episode_id(episode.episode_id);
      event.set_step_index(episode.steps);
      event.set_kind(kind);
      event.set_reason(reason);
      return recorder->AddOverride(std::move(event));
    };
    while (true) {
      ASSIGN_OR_RETURN(const bool more, source->Next(&rgb, &t));
      if (!more) break;
      const auto t0 = std::chrono::steady_clock::now();
      ASSIGN_OR_RETURN(const int action, ActOnFrame(*agent, rgb, &small));
      const TeleopState person = teleop != nullptr ? teleop->At(t) : TeleopState{};
      if (person.in_control && person.command.has_value()) {
        RETURN_IF_ERROR(sink.Write(t, *person.command));
        if (*person.command != action) agent->Observe(*person.command);
      } else if (!person.in_control) {
        RETURN_IF_ERROR(sink.Write(t, action));
      }
      latency_ms.push_back(std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
      if (person.in_control != in_control) {
        if (person.in_control) {
          ++episode.overrides;
          log << "episode " << episode.episode_id << ": takeover at step " << episode.steps << " (" << person.reason
              << ")\n";
        }
        RETURN_IF_ERROR(add_override(person.in_control ? v1::OverrideEvent::KIND_START : v1::OverrideEvent::KIND_END,
                                     person.reason));
        in_control = person.in_control;
      }
      if (person.in_control) ++episode.person_steps;
      if (recording) {
        ASSIGN_OR_RETURN(v1::Step step, FrameStep(episode.episode_id, episode.steps, t, small));
        step.set_agent_action(action);
        if (person.in_control) {
          step.set_expert_in_control(true);
          if (person.command.has_value()) step.set_expert_action(*person.command);
        }
        const absl::Status added = recorder->AddStep(std::move(step));
        if (absl::IsResourceExhausted(added)) {
          // The spool is full: the robot drives on, this episode is
          // recorded up to here (the spool has logged why).
          log << "episode " << episode.episode_id << ": recording stops at step " << episode.steps << ": "
              << added.message() << "\n";
          recording = false;
        } else {
          RETURN_IF_ERROR(added);
        }
      }
      ++episode.steps;
    }
    if (in_control) RETURN_IF_ERROR(add_override(v1::OverrideEvent::KIND_END, ""));
    if (recorder != nullptr) {
      RETURN_IF_ERROR(recorder->EndEpisode(episode.episode_id));
      if (options.spool.path.empty()) RETURN_IF_ERROR(recorder->Flush(absl::Minutes(2)));
    }
    episode.latency_p50_ms = Percentile(latency_ms, 0.5);
    episode.latency_p99_ms = Percentile(latency_ms, 0.99);
    log << absl::StrFormat(
        "episode %s: %d steps on policy version %d, %d overrides (%d steps in a person's control), "
        "frame-to-action p50 %.2f ms, p99 %.2f ms\n",
        episode.episode_id, episode.steps, episode.policy_version, episode.overrides, episode.person_steps,
        episode.latency_p50_ms, episode.latency_p99_ms);
    log.flush();
    driven.push_back(episode);
  }
  if (recorder != nullptr) RETURN_IF_ERROR(recorder->Close(absl::Minutes(2)));
  return driven;
}

}  // namespace metaadapt::robot
