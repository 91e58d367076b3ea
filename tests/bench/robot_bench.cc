// Robot client benchmark.
//
// 1. Frame-to-action latency in drive mode, one core (the process pinned to
//    CPU 0): a 640 x 480 camera frame through robot::ActOnFrame (crop and
//    resize to the world model's 64 x 64, V encode, M step, C) and the UDP
//    sink's write: the work drive mode does between a frame and its action.
//    The world model is the full default architecture, randomly
//    initialised. Baseline in the same run, interleaved in blocks: the
//    Agent alone on a frame already 64 x 64 (the model's arithmetic, the
//    floor). Target: p99 under 10 ms (a 30 fps camera gives 33 ms).
//
// 2. Sustained upload: N robots, each a Recorder on its own TLS channel
//    with a robot token, each sending one 64 x 64 PNG step every 1/30 s (a
//    phase of its own), to one real metaadapt-server (TLS, tokens
//    required) on a fresh SQLite file; the figure per N is the ack latency
//    (AddStep to the ack that covers it) p50 / p99 / max and whether the
//    server kept up: every step acked, and when the last was sent, at most
//    100 ms of frames (3 per robot) still waiting for their acks.
//    Baseline in the same run: one client streaming the same frames as
//    fast as it can over TLS (the server's unpaced capacity), against which
//    each N's offered rate is a fraction. Target: at least 50 robots with
//    p99 ack under 50 ms. The robots run in this process, on the same 2
//    cores as the server: what the server is left with is less than a
//    machine of its own.
//
//   robot_bench [--frames=3000] [--robots=10,25,50,75,100] [--seconds=10] [--smoke]
#include <sched.h>
#include <sys/socket.h>
#include <unistd.h>
#include <netinet/in.h>
#include <arpa/inet.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <memory>
#include <queue>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "client/lib/agent.h"
#include "client/lib/channel.h"
#include "client/lib/recorder.h"
#include "client/lib/synthetic.h"
#include "client/robot/drive.h"
#include "common/world_model/architecture.h"
#include "common/world_model/world_model.h"
#include "metaadapt/v1/auth.grpc.pb.h"
#include "metaadapt/v1/demonstration.grpc.pb.h"
#include "tests/bench/bench_util.h"
#include "tests/integration/test_certs.h"
#include "tests/testing/server_process.h"

namespace metaadapt::bench {
namespace {

using Clock = std::chrono::steady_clock;

double Ms(Clock::duration d) { return std::chrono::duration<double, std::milli>(d).count(); }

double Pct(const std::vector<double>& values, double q) { return Percentile(values, q); }

// ------------------------------------------------ 1. frame-to-action

std::unique_ptr<client::Agent> MakeAgent() {
  auto created = world_model::WorldModel::Create(world_model::VaeArchitecture{}, world_model::MdnRnnArchitecture{},
                                                 world_model::DefaultPreprocessing(64, 64));
  if (!created.ok()) {
    std::fprintf(stderr, "WorldModel::Create: %s\n", created.status().ToString().c_str());
    std::abort();
  }
  std::mt19937 rng(7);
  created->Initialize(rng);
  v1::WorldModel message;
  created->ToProto(&message);
  message.set_version(1);
  v1::Policy policy;
  policy.set_version(1);
  policy.set_action_count(5);
  policy.set_state_dim(created->state_dim());
  std::normal_distribution<float> normal(0.0f, 0.05f);
  for (int i = 0; i < 5 * (created->state_dim() + 1); ++i) policy.add_parameters(normal(rng));
  policy.mutable_provenance()->set_world_model_version(1);
  auto agent = client::Agent::Create(message, policy);
  if (!agent.ok()) {
    std::fprintf(stderr, "Agent::Create: %s\n", agent.status().ToString().c_str());
    std::abort();
  }
  return *std::move(agent);
}

// A UDP sink to a socket of our own on loopback, drained by nobody: the
// write is the robot's (a datagram to its motor controller).
struct LoopbackSink {
  int receiver = -1;
  std::unique_ptr<robot::ActionSink> sink;
  LoopbackSink() {
    receiver = ::socket(AF_INET, SOCK_DGRAM, 0);
    sockaddr_in address{};
    address.sin_family = AF_INET;
    address.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    ::bind(receiver, reinterpret_cast<sockaddr*>(&address), sizeof(address));
    socklen_t length = sizeof(address);
    ::getsockname(receiver, reinterpret_cast<sockaddr*>(&address), &length);
    sink = robot::UdpSink(absl::StrCat("127.0.0.1:", ntohs(address.sin_port))).value();
  }
  ~LoopbackSink() { ::close(receiver); }
};

void FrameToAction(int frames) {
  cpu_set_t one;
  CPU_ZERO(&one);
  CPU_SET(0, &one);
  const bool pinned = sched_setaffinity(0, sizeof(one), &one) == 0;
  std::printf("1. Frame-to-action latency in drive mode (%s)\n", pinned ? "pinned to CPU 0" : "NOT pinned");
  std::unique_ptr<client::Agent> agent = MakeAgent();
  std::unique_ptr<client::Agent> floor = MakeAgent();
  LoopbackSink sink;
  // 32 camera frames of a moving scene, 640 x 480, and the same frames
  // already preprocessed for the baseline.
  constexpr int kCamera = 32;
  std::vector<cv::Mat> camera(kCamera), small(kCamera);
  cv::RNG rng(3);
  for (int i = 0; i < kCamera; ++i) {
    camera[i].create(480, 640, CV_8UC3);
    rng.fill(camera[i], cv::RNG::UNIFORM, 0, 256);
    cv::circle(camera[i], cv::Point(40 + 15 * i, 240), 60, cv::Scalar(200, 30, 30), cv::FILLED);
    small[i] = robot::PreprocessForWorldModel(camera[i]).value();
  }
  cv::Mat scratch;
  int64_t t = 0;
  auto drive = [&](int i) {
    const Clock::time_point t0 = Clock::now();
    const int action = robot::ActOnFrame(*agent, camera[i % kCamera], &scratch).value();
    if (!sink.sink->Write(++t, action).ok()) std::abort();
    return Ms(Clock::now() - t0);
  };
  auto model_only = [&](int i) {
    const Clock::time_point t0 = Clock::now();
    (void)floor->Act(small[i % kCamera]).value();
    return Ms(Clock::now() - t0);
  };
  for (int i = 0; i < 100; ++i) {
    drive(i);
    model_only(i);
  }
  std::vector<double> drive_ms, model_ms;
  for (int done = 0; done < frames;) {
    const int n = std::min(100, frames - done);
    for (int i = 0; i < n; ++i) drive_ms.push_back(drive(done + i));
    for (int i = 0; i < n; ++i) model_ms.push_back(model_only(done + i));
    done += n;
  }
  const double p50 = Pct(drive_ms, 0.5), p99 = Pct(drive_ms, 0.99);
  const double b50 = Pct(model_ms, 0.5), b99 = Pct(model_ms, 0.99);
  std::printf("   %d frames of 640x480 after 100 warm-up, state_dim %d\n", frames, agent->state_dim());
  std::printf("   %-48s p50 %7.3f  p99 %7.3f  max %7.3f ms\n", "drive: ActOnFrame (640x480) + UDP sink", p50, p99,
              Pct(drive_ms, 1.0));
  std::printf("   %-48s p50 %7.3f  p99 %7.3f  max %7.3f ms\n", "baseline: Agent::Act alone (64x64 frame)", b50, b99,
              Pct(model_ms, 1.0));
  std::printf("   ratio drive / baseline: p50 %.2fx, p99 %.2fx; target p99 < 10 ms: %s\n", p50 / b50, p99 / b99,
              p99 < 10.0 ? "met" : "NOT met");
  // Back to every core for the rest.
  cpu_set_t all;
  CPU_ZERO(&all);
  for (unsigned c = 0; c < std::thread::hardware_concurrency(); ++c) CPU_SET(c, &all);
  sched_setaffinity(0, sizeof(all), &all);
}

// ------------------------------------------------------- 2. upload

struct TlsServer {
  std::string dir;
  std::unique_ptr<testing::TestCerts> certs;
  std::unique_ptr<testing::ServerProcess> server;
  std::string robot_token;
  std::shared_ptr<grpc::ChannelCredentials> credentials;
};

TlsServer StartServer(const std::string& root, int run) {
  TlsServer s;
  s.dir = absl::StrCat(root, "/run", run);
  std::filesystem::create_directories(s.dir);
  s.certs = std::make_unique<testing::TestCerts>(s.dir);
  if (!s.certs->MakeCa("ca") || !s.certs->MakeLeaf("server", "ca", true)) std::abort();
  const std::string db = s.dir + "/db.sqlite";
  const std::string admin = testing::MakeAdminToken(db);
  s.server = std::make_unique<testing::ServerProcess>(
      METAADAPT_SERVER_BINARY, db,
      std::vector<std::string>{"--tls_cert=" + s.certs->Path("server.pem"), "--tls_key=" + s.certs->Path("server.key"),
                               "--require_tokens", "--log_level=warning",
                               // Every robot here connects from 127.0.0.1: lift the per-address cap.
                               "--max_record_streams=1000", "--max_record_streams_per_peer=1000"});
  s.credentials = s.certs->Trusting("ca");
  s.server->set_credentials(s.credentials);
  if (!s.server->Start().ok()) {
    std::fprintf(stderr, "server did not start: %s\n", s.server->ReadLog().c_str());
    std::abort();
  }
  client::ChannelOptions options;
  options.credentials = s.credentials;
  options.token = admin;
  auto channel = client::MakeChannel(s.server->address(), options);
  {
    grpc::ClientContext context;
    v1::CreateTaskRequest request;
    request.mutable_task()->set_name("floor");
    request.mutable_task()->set_split(v1::SPLIT_TEST);
    request.mutable_task()->set_action_count(5);
    v1::Task task;
    if (!v1::DemonstrationService::NewStub(channel)->CreateTask(&context, request, &task).ok()) std::abort();
  }
  grpc::ClientContext context;
  v1::CreateTokenRequest request;
  request.set_name("robots");
  request.set_role(v1::ROLE_ROBOT);
  v1::CreateTokenResponse response;
  if (!v1::AuthService::NewStub(channel)->CreateToken(&context, request, &response).ok()) std::abort();
  s.robot_token = response.bearer();
  return s;
}

client::RecorderOptions RobotOptions(const TlsServer& s) {
  client::RecorderOptions options;
  options.target = s.server->address();
  options.credentials = s.credentials;
  options.token = s.robot_token;
  return options;
}

std::vector<v1::Step> Frames() {
  std::vector<v1::Step> frames;
  for (int i = 0; i < 90; ++i) frames.push_back(client::SyntheticPngStep("x", 13, i));
  return frames;
}

// One client, unpaced: frames committed per second.
double Capacity(const std::string& root, const std::vector<v1::Step>& frames, int total) {
  TlsServer s = StartServer(root, 0);
  auto recorder = client::Recorder::Create(RobotOptions(s)).value();
  v1::EpisodeStart start;
  start.set_episode_id("capacity");
  start.set_task("floor");
  start.set_source(v1::SOURCE_HUMAN);
  const Clock::time_point t0 = Clock::now();
  if (!recorder->StartEpisode(start).ok()) std::abort();
  for (int i = 0; i < total; ++i) {
    v1::Step step = frames[i % frames.size()];
    step.set_episode_id("capacity");
    step.set_index(i);
    if (!recorder->AddStep(std::move(step)).ok()) std::abort();
  }
  if (!recorder->EndEpisode("capacity").ok() || !recorder->Flush(absl::Seconds(300)).ok()) std::abort();
  const double seconds = std::chrono::duration<double>(Clock::now() - t0).count();
  recorder.reset();
  (void)s.server->Stop();
  return total / seconds;
}

struct Robot {
  std::unique_ptr<client::Recorder> recorder;
  std::string episode;
  std::vector<Clock::time_point> sent;  // preallocated: one per step
  std::atomic<int64_t> added{0};
  std::atomic<int64_t> acked{0};  // written by the ack thread
  std::vector<double> latency_ms;  // the ack thread's
};

struct Level {
  int robots = 0;
  double offered = 0, committed = 0;
  double p50 = 0, p99 = 0, max = 0;
  int64_t backlog = 0;  // steps unacked when the last was sent
  bool kept_up = false;
};

Level Robots(const std::string& root, const std::vector<v1::Step>& frames, int n, double seconds, int run) {
  TlsServer s = StartServer(root, run);
  const int per_robot = static_cast<int>(std::lround(30.0 * seconds));
  std::vector<std::unique_ptr<Robot>> robots;
  for (int r = 0; r < n; ++r) {
    auto robot = std::make_unique<Robot>();
    Robot* self = robot.get();
    robot->episode = absl::StrCat("robot-", r);
    robot->sent.resize(per_robot);
    robot->latency_ms.reserve(per_robot);
    client::RecorderOptions options = RobotOptions(s);
    options.on_ack = [self](const std::string&, const client::EpisodeProgress& progress) {
      const Clock::time_point now = Clock::now();
      const int64_t committed = std::min<int64_t>(progress.committed_steps, self->added.load());
      int64_t k = self->acked.load();
      for (; k < committed; ++k) self->latency_ms.push_back(Ms(now - self->sent[k]));
      self->acked.store(k);
    };
    robot->recorder = client::Recorder::Create(options).value();
    v1::EpisodeStart start;
    start.set_episode_id(robot->episode);
    start.set_task("floor");
    start.set_source(v1::SOURCE_HUMAN);
    if (!robot->recorder->StartEpisode(start).ok()) std::abort();
    if (!robot->recorder->Flush(absl::Seconds(30)).ok()) std::abort();  // connected before the clock starts
    robots.push_back(std::move(robot));
  }
  // One pacing thread: robot r's step k is due at t0 + phase_r + k / 30 s.
  const auto period = std::chrono::nanoseconds(1'000'000'000 / 30);
  std::mt19937 rng(5);
  std::uniform_int_distribution<int64_t> phase(0, period.count() - 1);
  using Due = std::pair<Clock::time_point, int>;
  std::priority_queue<Due, std::vector<Due>, std::greater<>> due;
  const Clock::time_point t0 = Clock::now() + std::chrono::milliseconds(50);
  std::vector<int> next(n, 0);
  for (int r = 0; r < n; ++r) due.push({t0 + std::chrono::nanoseconds(phase(rng)), r});
  while (!due.empty()) {
    auto [when, r] = due.top();
    due.pop();
    std::this_thread::sleep_until(when);
    Robot& robot = *robots[r];
    const int k = next[r]++;
    v1::Step step = frames[(r * 7 + k) % frames.size()];
    step.set_episode_id(robot.episode);
    step.set_index(k);
    robot.sent[k] = Clock::now();
    robot.added.store(k + 1);
    if (!robot.recorder->AddStep(std::move(step)).ok()) std::abort();
    if (next[r] < per_robot) due.push({when + period, r});
  }
  const Clock::time_point sent_all = Clock::now();
  // Kept up: when the last step is sent, what waits for its ack is at most
  // 100 ms of frames (a backlog that does not grow).
  int64_t backlog = 0;
  for (auto& robot : robots) backlog += robot->added.load() - robot->acked.load();
  bool all_acked = true;
  for (auto& robot : robots) {
    all_acked = robot->recorder->Flush(absl::Seconds(5)).ok() && all_acked;
  }
  Level level;
  level.robots = n;
  level.offered = 30.0 * n;
  std::vector<double> latencies;
  int64_t acked = 0;
  for (auto& robot : robots) {
    (void)robot->recorder->EndEpisode(robot->episode);
    (void)robot->recorder->Close(absl::Seconds(10));
    latencies.insert(latencies.end(), robot->latency_ms.begin(), robot->latency_ms.end());
    acked += robot->acked.load();
  }
  const double window = std::chrono::duration<double>(sent_all - t0).count();
  level.committed = acked / std::max(window, 1e-9);
  level.p50 = Pct(latencies, 0.5);
  level.p99 = Pct(latencies, 0.99);
  level.max = Pct(latencies, 1.0);
  level.backlog = backlog;
  level.kept_up = all_acked && acked == static_cast<int64_t>(n) * per_robot && backlog <= 3 * n;
  robots.clear();
  (void)s.server->Stop();
  return level;
}

}  // namespace
}  // namespace metaadapt::bench

int main(int argc, char** argv) {
  using namespace metaadapt::bench;
  int frames = 3000, capacity_frames = 6000;
  double seconds = 10;
  std::vector<int> levels = {10, 25, 50, 75, 100};
  for (int i = 1; i < argc; ++i) {
    const std::string arg = argv[i];
    if (arg == "--smoke") {
      frames = 200;
      capacity_frames = 300;
      seconds = 1;
      levels = {2};
    } else if (arg.rfind("--frames=", 0) == 0) {
      frames = std::atoi(arg.c_str() + 9);
    } else if (arg.rfind("--seconds=", 0) == 0) {
      seconds = std::atof(arg.c_str() + 10);
    } else if (arg.rfind("--robots=", 0) == 0) {
      levels.clear();
      for (absl::string_view v : absl::StrSplit(arg.substr(9), ',')) {
        int n = 0;
        if (absl::SimpleAtoi(v, &n) && n > 0) levels.push_back(n);
      }
    } else {
      std::fprintf(stderr, "usage: robot_bench [--frames=N] [--robots=10,25,50] [--seconds=S] [--smoke]\n");
      return 2;
    }
  }
  std::printf("robot_bench: %u hardware threads\n\n", std::thread::hardware_concurrency());
  FrameToAction(frames);

  const std::string root = metaadapt::testing::MakeTempDir("metaadapt-robot-bench");
  const std::vector<metaadapt::v1::Step> steps = Frames();
  double bytes = 0;
  for (const auto& s : steps) bytes += s.observation().image().data().size();
  std::printf("\n2. Sustained upload over TLS with robot tokens: 64x64 PNG steps (mean %.0f bytes), %.0f s per level\n",
              bytes / steps.size(), seconds);
  const double capacity = Capacity(root, steps, capacity_frames);
  std::printf("   baseline: one client unpaced, %d frames: %.0f frames/s (= %.0f robots at 30 fps)\n", capacity_frames,
              capacity, capacity / 30);
  std::printf("   %7s %12s %12s %9s %9s %9s %9s %8s %8s\n", "robots", "offered/s", "committed/s", "of cap.",
              "p50 ms", "p99 ms", "max ms", "backlog", "kept up");
  int best = 0;
  int run = 1;
  for (int n : levels) {
    const Level l = Robots(root, steps, n, seconds, run++);
    std::printf("   %7d %12.0f %12.0f %8.0f%% %9.2f %9.2f %9.2f %8lld %8s\n", l.robots, l.offered, l.committed,
                100 * l.offered / capacity, l.p50, l.p99, l.max, static_cast<long long>(l.backlog),
                l.kept_up ? "yes" : "NO");
    std::fflush(stdout);
    if (l.kept_up && l.p99 < 50.0) best = std::max(best, n);
  }
  std::printf("   most robots kept up with p99 ack < 50 ms: %d; target >= 50: %s\n", best,
              best >= 50 ? "met" : "NOT met");
  std::filesystem::remove_all(root);
  return 0;
}
