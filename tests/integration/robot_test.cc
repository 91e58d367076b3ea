// The robot client against a real server: a synthetic robot log made
// at test time (an MJPEG video written with OpenCV, a CSV of jittered
// commands with a gap, a takeover) replayed through the real
// metaadapt-robot binary to a real TLS server with a robot token. The
// stored episode is compared step by step with what the log should give,
// also after a long run replays through a loopback proxy that cuts the
// connection every 100 ms, and after the client is killed twice and
// restarted from its on-disk spool.
#include <arpa/inet.h>
#include <netinet/in.h>
#include <fcntl.h>
#include <pty.h>
#include <signal.h>
#include <termios.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <atomic>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <functional>
#include <random>
#include <thread>

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>

#include "absl/strings/str_cat.h"
#include "absl/strings/strip.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_split.h"
#include "client/lib/agent.h"
#include "client/lib/models.h"
#include "client/lib/channel.h"
#include "client/lib/spool.h"
#include "client/robot/live.h"
#include "client/robot/robot_log.h"
#include "common/observation.h"
#include "common/world_model/world_model.h"
#include "metaadapt/v1/auth.grpc.pb.h"
#include "metaadapt/v1/demonstration.grpc.pb.h"
#include "metaadapt/v1/training.grpc.pb.h"
#include "metaadapt/v1/world_model.pb.h"
#include "tests/integration/integration_util.h"
#include "tests/integration/test_certs.h"
#include "tests/robot/command_reference.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"
#include "tests/testing/tcp_proxy.h"

namespace metaadapt::testing {
namespace {

using ::metaadapt::robot::Command;
using ::testing::HasSubstr;

// A synthetic run: `frames` frames at 30 fps of a moving scene, 160 x 120,
// as MJPEG AVI in dir/run.avi.
bool WriteRun(const std::string& dir, int frames) {
  cv::VideoWriter writer(dir + "/run.avi", cv::VideoWriter::fourcc('M', 'J', 'P', 'G'), 30.0, cv::Size(160, 120));
  if (!writer.isOpened()) return false;
  for (int i = 0; i < frames; ++i) {
    cv::Mat bgr(120, 160, CV_8UC3, cv::Scalar(40, 90, 40));
    cv::circle(bgr, cv::Point(10 + i, 60), 12, cv::Scalar(20, 20, 200 - i), cv::FILLED);
    cv::rectangle(bgr, cv::Rect(0, 100, 160, 20), cv::Scalar(200, 200, 200), cv::FILLED);
    writer.write(bgr);
  }
  return true;
}

// A synthetic robot log, a TLS server with the task 'corridor', and a
// robot token bound to it; ExpectStoredRun compares the stored episode
// with what the log should give, step by step.
class RobotRunTest : public ::testing::Test {
 protected:
  static constexpr int64_t kStartNs = 1'700'000'000'000'000'000;
  static constexpr int64_t kToleranceNs = 20 * kMs;

  void SetUp() override {
    dir_ = MakeTempDir("metaadapt-robot");
    certs_ = std::make_unique<TestCerts>(dir_);
    ASSERT_TRUE(certs_->MakeCa("ca"));
    ASSERT_TRUE(certs_->MakeLeaf("server", "ca", true));
  }
  void TearDown() override {
    server_.reset();
    std::filesystem::remove_all(dir_);
  }

  // `frames` frames at 30 fps of a moving scene, 160 x 120. Commands at
  // about 30 Hz with jitter, none for frames 40 to 49; a person takes over
  // from 0.7 s to 1.0 s.
  void MakeRun(int frames) {
    frames_ = frames;
    ASSERT_TRUE(WriteRun(dir_, frames)) << "OpenCV cannot write MJPEG AVI";
    std::mt19937 rng(11);
    std::uniform_int_distribution<int64_t> jitter(1 * kMs, 9 * kMs);
    std::ofstream csv(dir_ + "/commands.csv");
    csv << "timestamp_ns,action\n";
    for (int i = 0; i < frames; ++i) {
      if (i >= 40 && i < 50) continue;
      const int64_t t = kStartNs + i * 1'000'000'000LL / 30 - jitter(rng);
      commands_.push_back({t, (i / 7) % 5});
      csv << t << "," << (i / 7) % 5 << "\n";
    }
    std::ofstream(dir_ + "/takeovers.csv") << kStartNs + 700 * kMs << ",START,too close to the wall\n"
                                           << kStartNs + 1000 * kMs << ",END\n";
  }

  // A TLS server; an admin creates the task and a robot token bound to it.
  void StartServer() {
    const std::string db = dir_ + "/db.sqlite";
    const std::string admin = MakeAdminToken(db);
    ASSERT_TRUE(absl::StartsWith(admin, "mta_")) << admin;
    server_ = std::make_unique<ServerProcess>(
        METAADAPT_SERVER_BINARY, db,
        std::vector<std::string>{"--tls_cert=" + certs_->Path("server.pem"), "--tls_key=" + certs_->Path("server.key")});
    server_->set_credentials(certs_->Trusting("ca"));
    ASSERT_OK(server_->Start());
    client::ChannelOptions admin_options;
    admin_options.credentials = certs_->Trusting("ca");
    admin_options.token = admin;
    channel_ = client::MakeChannel(server_->address(), admin_options);
    demos_ = v1::DemonstrationService::NewStub(channel_);
    ASSERT_TRUE(CreateTask(*demos_, "corridor", v1::SPLIT_TEST).ok());
    grpc::ClientContext context;
    v1::CreateTokenRequest request;
    request.set_name("robot-1");
    request.set_role(v1::ROLE_ROBOT);
    request.add_tasks("corridor");
    v1::CreateTokenResponse response;
    ASSERT_TRUE(v1::AuthService::NewStub(channel_)->CreateToken(&context, request, &response).ok());
    std::ofstream(dir_ + "/robot.token") << response.bearer() << "\n";
  }

  // metaadapt-robot record of the run as episode `id`, to `server`.
  std::string RecordCommand(const std::string& server, const std::string& id, const std::string& extra = "") const {
    return absl::StrCat(METAADAPT_ROBOT_BINARY, " record --server=", server, " --task=corridor --episode_id=", id,
                        " --video=", dir_, "/run.avi --video_start_ns=", kStartNs, " --commands=", dir_,
                        "/commands.csv --takeovers=", dir_, "/takeovers.csv --source=agent --policy_version=3",
                        " --tolerance_ms=20 --tls_ca=", certs_->Path("ca.pem"), " --token_file=", dir_, "/robot.token ",
                        extra);
  }

  // What the log should give: frame f at start + f / 30 s, paired by the
  // reference search.
  std::vector<int> ExpectedFrames(std::vector<int>* command) const {
    std::vector<int> frame;
    for (int f = 0; f < frames_; ++f) {
      const int64_t t = kStartNs + static_cast<int64_t>(std::llround(f * 1e9 / 30.0));
      const int c = Expected(commands_, t, kToleranceNs);
      if (c < 0) continue;
      frame.push_back(f);
      command->push_back(c);
    }
    return frame;
  }

  // The stored episode, step by step and with its overrides; in control of
  // the person from 0.7 s to 1.0 s.
  void ExpectStoredRun(const std::string& id) {
    std::vector<int> expected_command;
    const std::vector<int> expected_frame = ExpectedFrames(&expected_command);
    grpc::Status status;
    const std::vector<v1::Step> stored = ReadAll(*demos_, id, &status);
    ASSERT_TRUE(status.ok()) << status.error_message();
    ASSERT_EQ(stored.size(), expected_frame.size());
    cv::VideoCapture video(dir_ + "/run.avi");
    int next = 0;
    cv::Mat bgr;
    int64_t first_person = -1, last_person = -1;
    std::vector<uint8_t> chw(3 * 64 * 64);
    for (size_t k = 0; k < stored.size(); ++k) {
      SCOPED_TRACE(absl::StrCat("step ", k, " (frame ", expected_frame[k], ")"));
      const v1::Step& step = stored[k];
      ASSERT_EQ(step.index(), static_cast<int64_t>(k));
      const int64_t t = kStartNs + static_cast<int64_t>(std::llround(expected_frame[k] * 1e9 / 30.0));
      EXPECT_EQ(step.timestamp_ns(), t);
      const bool person = t >= kStartNs + 700 * kMs && t < kStartNs + 1000 * kMs;
      EXPECT_EQ(step.expert_in_control(), person);
      const int32_t action = commands_[expected_command[k]].action;
      if (person) {
        EXPECT_EQ(step.expert_action(), action);
        if (first_person < 0) first_person = static_cast<int64_t>(k);
        last_person = static_cast<int64_t>(k);
      } else {
        EXPECT_EQ(step.agent_action(), action);
        EXPECT_FALSE(step.has_expert_action());
      }
      // The frame, preprocessed with the server's own code.
      while (next <= expected_frame[k]) {
        ASSERT_TRUE(video.read(bgr));
        ++next;
      }
      cv::Mat rgb;
      cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
      ASSERT_OK(world_model::Preprocess(world_model::DefaultPreprocessing(160, 120), {3, 64, 64}, rgb, chw.data()));
      ASSERT_OK_AND_ASSIGN(cv::Mat stored_rgb, DecodeImageRgb(step.observation().image()));
      ASSERT_EQ(stored_rgb.cols, 64);
      for (int y = 0; y < 64; ++y) {
        for (int x = 0; x < 64; ++x) {
          for (int ch = 0; ch < 3; ++ch) {
            ASSERT_EQ(stored_rgb.at<cv::Vec3b>(y, x)[ch], chw[(ch * 64 + y) * 64 + x]) << x << "," << y;
          }
        }
      }
    }
    ASSERT_GE(first_person, 0);
    // The takeover as overrides at the steps it began and ended.
    grpc::ClientContext context;
    v1::GetEpisodeRequest get;
    get.set_episode_id(id);
    get.set_include_overrides(true);
    v1::GetEpisodeResponse episode;
    ASSERT_TRUE(demos_->GetEpisode(&context, get, &episode).ok());
    EXPECT_EQ(episode.episode().source(), v1::SOURCE_AGENT);
    EXPECT_EQ(episode.episode().policy_version(), 3);
    EXPECT_TRUE(episode.episode().ended());
    ASSERT_EQ(episode.overrides_size(), 2);
    EXPECT_EQ(episode.overrides(0).kind(), v1::OverrideEvent::KIND_START);
    EXPECT_EQ(episode.overrides(0).step_index(), first_person);
    EXPECT_EQ(episode.overrides(0).reason(), "too close to the wall");
    EXPECT_EQ(episode.overrides(1).kind(), v1::OverrideEvent::KIND_END);
    EXPECT_EQ(episode.overrides(1).step_index(), last_person + 1);
  }

  // Steps the server has committed for the episode (0 if unknown).
  int64_t StoredSteps(const std::string& id) {
    grpc::ClientContext context;
    v1::GetEpisodeRequest get;
    get.set_episode_id(id);
    v1::GetEpisodeResponse episode;
    if (!demos_->GetEpisode(&context, get, &episode).ok()) return 0;
    return episode.episode().step_count();
  }

  std::string dir_;
  std::unique_ptr<TestCerts> certs_;
  std::unique_ptr<ServerProcess> server_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::DemonstrationService::Stub> demos_;
  std::vector<Command> commands_;
  int frames_ = 0;
};

TEST_F(RobotRunTest, ASyntheticRunReplaysToATlsServerStepByStep) {
  MakeRun(90);
  StartServer();
  const std::string out = CommandOutput("{ " + RecordCommand(server_->address(), "run-1") + " 2>&1; echo exit=$?; }");
  ASSERT_THAT(out, HasSubstr("exit=0")) << out;
  std::vector<int> commands;
  const size_t pairs = ExpectedFrames(&commands).size();
  EXPECT_THAT(out, HasSubstr(absl::StrCat("pairs ", pairs, ", dropped ", 90 - static_cast<int>(pairs))));
  ExpectStoredRun("run-1");

  // The robot's token records only its task.
  const std::string refused = CommandOutput(absl::StrCat(
      "{ ", METAADAPT_ROBOT_BINARY, " record --server=", server_->address(), " --task=elsewhere --episode_id=run-2",
      " --video=", dir_, "/run.avi --commands=", dir_, "/commands.csv --tls_ca=", certs_->Path("ca.pem"),
      " --token_file=", dir_, "/robot.token 2>&1; echo exit=$?; }"));
  EXPECT_THAT(refused, HasSubstr("PERMISSION_DENIED"));
}

// A long run replays through a loopback proxy that cuts every connection
// every 100 ms: the client reconnects from its spool, and the stored
// episode is exactly the log's, nothing lost and nothing twice.
TEST_F(RobotRunTest, ALongRunSurvivesRepeatedConnectionCutsWithoutLossOrDuplication) {
  MakeRun(1500);
  StartServer();
  ASSERT_OK_AND_ASSIGN(auto proxy, TcpProxy::Start(server_->port()));
  std::atomic<bool> done{false};
  std::string out;
  std::thread robot([&] {
    out = CommandOutput("{ " + RecordCommand(proxy->address(), "long", "--spool=" + dir_ + "/spool.sqlite") +
                        " 2>&1; echo exit=$?; }");
    done = true;
  });
  // Cuts every 100 ms for at most 30 s: well inside the robot's 60 s
  // reconnect deadline, so that on a slow machine, where a TLS handshake
  // may not fit between two cuts, the run still ends on the link that
  // stays up, instead of giving up while the test is still cutting.
  int cuts = 0;
  for (int i = 0; i < 300 && !done; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
    cuts += proxy->CutAll() > 0 ? 1 : 0;
  }
  robot.join();
  ASSERT_THAT(out, HasSubstr("exit=0")) << out;
  EXPECT_GE(cuts, 3) << out;
  EXPECT_THAT(out, ::testing::Not(HasSubstr("(0 reconnects)"))) << out;
  ExpectStoredRun("long");
}

// The client is SIGKILLed twice: once while it is spooling with no server
// to reach, once mid-upload; each rerun on the same spool takes up where
// the last stopped, and the third finishes. The stored episode is exactly
// the log's.
TEST_F(RobotRunTest, AKilledClientRestartsFromItsSpool) {
  MakeRun(1500);
  StartServer();
  const std::string spool = "--spool=" + dir_ + "/spool.sqlite";
  // Starts the client as a child of this process (so that it can be
  // killed and reaped), its output in `log`.
  auto spawn = [&](const std::string& server, const std::string& log) {
    const std::string command = "exec " + RecordCommand(server, "killed", spool) + " > " + log + " 2>&1";
    const pid_t pid = fork();
    if (pid == 0) {
      execl("/bin/sh", "sh", "-c", command.c_str(), static_cast<char*>(nullptr));
      _exit(127);
    }
    return pid;
  };
  auto read = [](const std::string& path) {
    std::ifstream in(path);
    return std::string(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
  };
  auto kill_when = [&](pid_t pid, const std::function<bool()>& ready) {
    bool seen = false;
    for (int i = 0; i < 6000 && !(seen = ready()); ++i) {  // bounded: 30 s
      std::this_thread::sleep_for(std::chrono::milliseconds(5));
    }
    ::kill(pid, SIGKILL);
    int status = 0;
    ::waitpid(pid, &status, 0);
    return seen && WIFSIGNALED(status);
  };

  // 1. No server: steps only reach the spool. Killed once 500 are queued.
  const pid_t first = spawn("127.0.0.1:1", dir_ + "/first.log");
  ASSERT_TRUE(kill_when(first, [&] { return read(dir_ + "/first.log").find("500 of") != std::string::npos; }))
      << read(dir_ + "/first.log");
  EXPECT_EQ(StoredSteps("killed"), 0);
  // What the killed client queued is in its spool (its lock died with it).
  auto spooled = [&](int64_t* steps, size_t* messages) {
    ASSERT_OK_AND_ASSIGN(auto held, client::Spool::Open({.path = dir_ + "/spool.sqlite"}));
    std::vector<client::Spool::Episode> episodes;
    std::vector<client::Spool::Message> rows;
    ASSERT_OK(held->Load(&episodes, &rows));
    *steps = episodes.empty() ? 0 : episodes[0].steps_added;
    *messages = rows.size();
  };
  int64_t steps = 0;
  size_t messages = 0;
  spooled(&steps, &messages);
  EXPECT_GE(steps, 500);
  EXPECT_GE(messages, static_cast<size_t>(steps));  // all of them, and the takeover's overrides

  // 2. The server is there: killed once it has committed some, not all.
  const pid_t second = spawn(server_->address(), dir_ + "/second.log");
  ASSERT_TRUE(kill_when(second, [&] { return StoredSteps("killed") >= 100; })) << read(dir_ + "/second.log");
  const std::string second_log = read(dir_ + "/second.log");
  EXPECT_THAT(second_log, HasSubstr("resuming episode 'killed' from the spool")) << second_log;
  std::vector<int> commands;
  const auto total = static_cast<int64_t>(ExpectedFrames(&commands).size());
  EXPECT_LT(StoredSteps("killed"), total) << "the upload finished before the kill";

  // 3. To the end.
  const std::string out =
      CommandOutput("{ " + RecordCommand(server_->address(), "killed", spool) + " 2>&1; echo exit=$?; }");
  ASSERT_THAT(out, HasSubstr("exit=0")) << out;
  EXPECT_THAT(out, HasSubstr("resuming episode 'killed' from the spool")) << out;
  ExpectStoredRun("killed");
  spooled(&steps, &messages);
  EXPECT_EQ(messages, 0u) << "everything acknowledged leaves the spool";
}

// The online loop: a robot drives a trial with theta* v1, the operator
// trains v2 meanwhile, and the robot's next trial runs on v2, picked up from
// WatchPolicy at the episode boundary. Every action the robot wrote and
// recorded equals what an Agent computes from the same frames with the
// version that drove.
TEST(RobotDriveTest, TheNextTrialRunsOnTheVersionPublishedDuringThisOne) {
  const std::string dir = MakeTempDir("metaadapt-drive");
  constexpr int kFrames = 60;
  const int64_t start_ns = 1'700'000'000'000'000'000;
  ASSERT_TRUE(WriteRun(dir, kFrames));
  {
    std::ofstream csv(dir + "/commands.csv");
    for (int i = 0; i < kFrames; ++i) csv << start_ns + i * 1'000'000'000LL / 30 - 2 * kMs << "," << (i / 10) % 5 << "\n";
  }
  ServerProcess server(METAADAPT_SERVER_BINARY, dir + "/db.sqlite", {"--job_threads=1"});
  ASSERT_OK(server.Start());
  auto channel = grpc::CreateChannel(server.address(), grpc::InsecureChannelCredentials());
  auto demos = v1::DemonstrationService::NewStub(channel);
  auto training = v1::TrainingService::NewStub(channel);
  auto models = v1::ModelService::NewStub(channel);
  ASSERT_TRUE(CreateTask(*demos, "corridor", v1::SPLIT_TRAIN).ok());
  // Two runs a person drove: the demonstrations.
  for (int e = 0; e < 2; ++e) {
    const std::string out = CommandOutput(absl::StrCat(
        "{ ", METAADAPT_ROBOT_BINARY, " record --server=", server.address(), " --task=corridor --episode_id=human-", e,
        " --video=", dir, "/run.avi --video_start_ns=", start_ns, " --commands=", dir,
        "/commands.csv --source=human --tolerance_ms=20 2>&1; echo exit=$?; }"));
    ASSERT_THAT(out, HasSubstr("exit=0")) << out;
  }
  auto train_policy = [&](int64_t initial) {
    grpc::ClientContext context;
    v1::TrainPolicyRequest request;
    request.mutable_parameters()->set_steps(50);
    request.mutable_parameters()->set_alpha(0.5f);
    request.set_initial_version(initial);
    auto reader = training->TrainPolicy(&context, request);
    return Drain(reader);
  };
  {
    grpc::ClientContext context;
    v1::TrainWorldModelRequest request;
    request.add_tasks("corridor");
    request.add_sources(v1::SOURCE_HUMAN);
    *request.mutable_parameters() = TinyWorldModelParameters();
    auto reader = training->TrainWorldModel(&context, request);
    const JobStream job = Drain(reader);
    ASSERT_TRUE(job.status.ok()) << job.status.error_message();
  }
  const JobStream v1 = train_policy(0);
  ASSERT_TRUE(v1.status.ok()) << v1.status.error_message();
  ASSERT_EQ(v1.last().policy_version(), 1);

  std::string drive_out;
  std::thread robot([&] {
    drive_out = CommandOutput(absl::StrCat(
        "{ ", METAADAPT_ROBOT_BINARY, " drive --server=", server.address(), " --task=corridor --video=", dir,
        "/run.avi --video_start_ns=", start_ns, " --episodes=2 --await_new_policy --await_timeout_s=60 2>", dir,
        "/drive.log; echo exit=$?; }"));
  });
  // Once the first trial is in, the operator publishes version 2.
  bool first_done = false;
  for (int i = 0; i < 600 && !first_done; ++i) {  // bounded: 60 s
    grpc::ClientContext context;
    v1::GetEpisodeRequest get;
    get.set_episode_id("drive-0");
    v1::GetEpisodeResponse episode;
    first_done = demos->GetEpisode(&context, get, &episode).ok() && episode.episode().ended();
    if (!first_done) std::this_thread::sleep_for(std::chrono::milliseconds(100));
  }
  EXPECT_TRUE(first_done);
  const JobStream v2 = train_policy(1);
  ASSERT_TRUE(v2.status.ok()) << v2.status.error_message();
  ASSERT_EQ(v2.last().policy_version(), 2);
  robot.join();
  std::ifstream log_file(dir + "/drive.log");
  const std::string log((std::istreambuf_iterator<char>(log_file)), std::istreambuf_iterator<char>());
  ASSERT_THAT(drive_out, HasSubstr("exit=0")) << drive_out << log;
  EXPECT_THAT(log, HasSubstr("episode 1: policy version 2 (pushed by WatchPolicy)"));
  EXPECT_THAT(log, HasSubstr("frame-to-action p50"));
  std::printf("%s", log.c_str());

  // The actions written, episode after episode.
  std::vector<int> written;
  for (absl::string_view line : absl::StrSplit(drive_out, '\n')) {
    const std::vector<std::string> fields = absl::StrSplit(line, ',');
    int action = 0;
    if (fields.size() == 2 && absl::SimpleAtoi(fields[1], &action)) written.push_back(action);
  }
  ASSERT_EQ(written.size(), 2u * kFrames);
  ASSERT_OK_AND_ASSIGN(v1::WorldModel world_model, client::FetchWorldModel(*models, 0));
  for (int e = 0; e < 2; ++e) {
    SCOPED_TRACE(absl::StrCat("episode drive-", e));
    grpc::ClientContext context;
    v1::GetEpisodeRequest get;
    get.set_episode_id(absl::StrCat("drive-", e));
    v1::GetEpisodeResponse episode;
    ASSERT_TRUE(demos->GetEpisode(&context, get, &episode).ok());
    EXPECT_EQ(episode.episode().source(), v1::SOURCE_AGENT);
    EXPECT_EQ(episode.episode().policy_version(), e + 1);
    grpc::Status status;
    const std::vector<v1::Step> steps = ReadAll(*demos, absl::StrCat("drive-", e), &status);
    ASSERT_EQ(steps.size(), static_cast<size_t>(kFrames));
    ASSERT_OK_AND_ASSIGN(v1::Policy policy, client::FetchPolicy(*models, "", e + 1));
    ASSERT_OK_AND_ASSIGN(std::unique_ptr<client::Agent> agent, client::Agent::Create(world_model, policy));
    agent->Reset();
    cv::VideoCapture video(dir + "/run.avi");
    cv::Mat bgr, rgb;
    for (int f = 0; f < kFrames; ++f) {
      ASSERT_TRUE(video.read(bgr));
      cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
      ASSERT_OK_AND_ASSIGN(const cv::Mat small, robot::PreprocessForWorldModel(rgb));
      ASSERT_OK_AND_ASSIGN(const int expected, agent->Act(small));
      EXPECT_EQ(written[e * kFrames + f], expected) << "frame " << f;
      EXPECT_EQ(steps[f].agent_action(), expected) << "frame " << f;
      EXPECT_FALSE(steps[f].expert_in_control());
    }
  }

  // A person takes over from 0.5 s to 1.0 s (the run's logs replayed as the
  // teleop link): the sink gets their command then, M advances with it, and
  // the episode records their steps and the two overrides.
  std::ofstream(dir + "/takeovers.csv") << start_ns + 500 * kMs << ",START,drifting left\n"
                                        << start_ns + 1000 * kMs << ",END\n";
  const std::string taken = CommandOutput(absl::StrCat(
      "{ ", METAADAPT_ROBOT_BINARY, " drive --server=", server.address(), " --task=corridor --video=", dir,
      "/run.avi --video_start_ns=", start_ns, " --episodes=1 --episode_prefix=takeover --commands=", dir,
      "/commands.csv --takeovers=", dir, "/takeovers.csv --tolerance_ms=20 2>", dir, "/takeover.log; echo exit=$?; }"));
  std::ifstream takeover_file(dir + "/takeover.log");
  const std::string takeover_log((std::istreambuf_iterator<char>(takeover_file)), std::istreambuf_iterator<char>());
  ASSERT_THAT(taken, HasSubstr("exit=0")) << taken << takeover_log;
  EXPECT_THAT(takeover_log, HasSubstr("1 overrides")) << takeover_log;
  std::vector<int> driven;
  for (absl::string_view line : absl::StrSplit(taken, '\n')) {
    const std::vector<std::string> fields = absl::StrSplit(line, ',');
    int action = 0;
    if (fields.size() == 2 && absl::SimpleAtoi(fields[1], &action)) driven.push_back(action);
  }
  ASSERT_EQ(driven.size(), static_cast<size_t>(kFrames));
  grpc::Status status;
  const std::vector<v1::Step> steps = ReadAll(*demos, "takeover-0", &status);
  ASSERT_EQ(steps.size(), static_cast<size_t>(kFrames)) << status.error_message();
  ASSERT_OK_AND_ASSIGN(v1::Policy policy, client::FetchPolicy(*models, "", 2));
  ASSERT_OK_AND_ASSIGN(std::unique_ptr<client::Agent> agent, client::Agent::Create(world_model, policy));
  agent->Reset();
  cv::VideoCapture video(dir + "/run.avi");
  cv::Mat bgr, rgb;
  int first_person = -1, last_person = -1;
  for (int f = 0; f < kFrames; ++f) {
    ASSERT_TRUE(video.read(bgr));
    cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
    ASSERT_OK_AND_ASSIGN(const cv::Mat small, robot::PreprocessForWorldModel(rgb));
    ASSERT_OK_AND_ASSIGN(const int policy_action, agent->Act(small));
    const int64_t t = start_ns + static_cast<int64_t>(std::llround(f * 1e9 / 30.0));
    const bool person = t >= start_ns + 500 * kMs && t < start_ns + 1000 * kMs;
    const int command = (f / 10) % 5;  // the command in force at frame f (2 ms before it)
    EXPECT_EQ(steps[f].agent_action(), policy_action) << "frame " << f;
    EXPECT_EQ(steps[f].expert_in_control(), person) << "frame " << f;
    if (person) {
      agent->Observe(command);
      EXPECT_EQ(driven[f], command) << "frame " << f;
      EXPECT_EQ(steps[f].expert_action(), command) << "frame " << f;
      if (first_person < 0) first_person = f;
      last_person = f;
    } else {
      EXPECT_EQ(driven[f], policy_action) << "frame " << f;
      EXPECT_FALSE(steps[f].has_expert_action()) << "frame " << f;
    }
  }
  ASSERT_GT(first_person, 0);
  grpc::ClientContext context;
  v1::GetEpisodeRequest get;
  get.set_episode_id("takeover-0");
  get.set_include_overrides(true);
  v1::GetEpisodeResponse episode;
  ASSERT_TRUE(demos->GetEpisode(&context, get, &episode).ok());
  ASSERT_EQ(episode.overrides_size(), 2);
  EXPECT_EQ(episode.overrides(0).kind(), v1::OverrideEvent::KIND_START);
  EXPECT_EQ(episode.overrides(0).step_index(), first_person);
  EXPECT_EQ(episode.overrides(0).reason(), "drifting left");
  EXPECT_EQ(episode.overrides(1).kind(), v1::OverrideEvent::KIND_END);
  EXPECT_EQ(episode.overrides(1).step_index(), last_person + 1);
  std::filesystem::remove_all(dir);
}

// The live protocol's lines, and a live link over UDP: a takeover, the
// person's commands (stamped by the sender, and on arrival), the handback.
TEST(TeleopTest, LinesParseAndALiveUdpLinkReportsTheStateAtEachTime) {
  robot::TeleopEvent event;
  ASSERT_TRUE(robot::ParseTeleopLine(" 3 ", 77, &event));
  EXPECT_EQ(event.kind, robot::TeleopEvent::kCommand);
  EXPECT_EQ(event.action, 3);
  EXPECT_EQ(event.timestamp_ns, 77);
  ASSERT_TRUE(robot::ParseTeleopLine("1700000000000000000,4", 77, &event));
  EXPECT_EQ(event.timestamp_ns, 1700000000000000000);
  EXPECT_EQ(event.action, 4);
  ASSERT_TRUE(robot::ParseTeleopLine("TAKEOVER too close", 5, &event));
  EXPECT_EQ(event.kind, robot::TeleopEvent::kTakeover);
  EXPECT_EQ(event.reason, "too close");
  ASSERT_TRUE(robot::ParseTeleopLine("takeover", 5, &event));
  EXPECT_EQ(event.reason, "operator");
  ASSERT_TRUE(robot::ParseTeleopLine("handback", 5, &event));
  EXPECT_EQ(event.kind, robot::TeleopEvent::kHandback);
  for (const char* bad : {"", "x", "-1", "1,2,3", "takeoverx", "12,a"}) {
    EXPECT_FALSE(robot::ParseTeleopLine(bad, 5, &event)) << bad;
  }

  int port = 0;
  ASSERT_OK_AND_ASSIGN(std::unique_ptr<robot::Teleop> teleop, robot::LiveTeleop("udp:0", 50 * kMs, &port));
  ASSERT_GT(port, 0);
  const int fd = ::socket(AF_INET, SOCK_DGRAM, 0);
  sockaddr_in to{};
  to.sin_family = AF_INET;
  to.sin_port = htons(static_cast<uint16_t>(port));
  ::inet_pton(AF_INET, "127.0.0.1", &to.sin_addr);
  auto send = [&](const std::string& line) {
    ::sendto(fd, line.data(), line.size(), 0, reinterpret_cast<const sockaddr*>(&to), sizeof(to));
  };
  // Waits (bounded) until the state at now satisfies `done`.
  auto await = [&](const std::function<bool(const robot::TeleopState&)>& done) {
    for (int i = 0; i < 200; ++i) {  // 2 s
      if (done(teleop->At(robot::WallNowNs()))) return true;
      std::this_thread::sleep_for(std::chrono::milliseconds(10));
    }
    return false;
  };
  EXPECT_FALSE(teleop->At(robot::WallNowNs()).in_control);
  send("takeover wall ahead");
  ASSERT_TRUE(await([](const robot::TeleopState& s) { return s.in_control; }));
  EXPECT_EQ(teleop->At(robot::WallNowNs()).reason, "wall ahead");
  send(absl::StrCat(robot::WallNowNs(), ",2"));
  ASSERT_TRUE(await([](const robot::TeleopState& s) { return s.command == 2; }));
  send("4\n1");  // two lines in one datagram: the later one is in force
  ASSERT_TRUE(await([](const robot::TeleopState& s) { return s.command == 1; }));
  // A command older than the tolerance is not in force.
  std::this_thread::sleep_for(std::chrono::milliseconds(80));
  EXPECT_FALSE(teleop->At(robot::WallNowNs()).command.has_value());
  send("handback");
  ASSERT_TRUE(await([](const robot::TeleopState& s) { return !s.in_control; }));
  ::close(fd);
}

// Key presses on a terminal (a pseudo-terminal here): no Enter, no echo,
// and the terminal's mode is given back afterwards.
TEST(TeleopTest, KeyPressesOnATerminalTakeOverCommandAndHandBack) {
  int master = -1, slave = -1;
  ASSERT_EQ(::openpty(&master, &slave, nullptr, nullptr, nullptr), 0);
  termios before{};
  ASSERT_EQ(::tcgetattr(slave, &before), 0);
  ASSERT_TRUE(before.c_lflag & ICANON);
  const int not_a_terminal = ::open("/dev/null", O_RDONLY);
  EXPECT_THAT(robot::KeyTeleop(not_a_terminal, kMs).status(),
              StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("terminal")));
  ::close(not_a_terminal);
  {
    ASSERT_OK_AND_ASSIGN(std::unique_ptr<robot::Teleop> keys, robot::KeyTeleop(slave, 1000 * kMs));
    termios raw{};
    ASSERT_EQ(::tcgetattr(slave, &raw), 0);
    EXPECT_FALSE(raw.c_lflag & ICANON);
    EXPECT_FALSE(raw.c_lflag & ECHO);
    auto await = [&](const std::function<bool(const robot::TeleopState&)>& done) {
      for (int i = 0; i < 200; ++i) {  // 2 s
        if (done(keys->At(robot::WallNowNs()))) return true;
        std::this_thread::sleep_for(std::chrono::milliseconds(10));
      }
      return false;
    };
    ASSERT_EQ(::write(master, "t2", 2), 2);
    ASSERT_TRUE(await([](const robot::TeleopState& s) { return s.in_control && s.command == 2; }));
    EXPECT_EQ(keys->At(robot::WallNowNs()).reason, "operator (key)");
    ASSERT_EQ(::write(master, "x4h", 3), 3);  // 'x' means nothing
    ASSERT_TRUE(await([](const robot::TeleopState& s) { return !s.in_control && s.command == 4; }));
  }
  termios after{};
  ASSERT_EQ(::tcgetattr(slave, &after), 0);
  EXPECT_TRUE(after.c_lflag & ICANON);
  EXPECT_TRUE(after.c_lflag & ECHO);
  ::close(master);
  ::close(slave);
}

// A live camera (here a stream OpenCV opens by name, the run's file, at
// the pace it decodes) with the person's commands on stdin: every frame
// with a command in force within the tolerance is recorded as a HUMAN step
// labelled with it, stamped with the wall clock when it was grabbed.
TEST(RobotLiveTest, ALiveCameraAndStdinCommandsRecordAPersonsDrive) {
  const std::string dir = MakeTempDir("metaadapt-live");
  // A file read as a camera is not paced: frames grabbed before the teleop
  // thread has read the command are dropped, so the run is long enough that
  // a loaded machine (the suite runs two tests at once) still pairs some.
  constexpr int kFrames = 300;
  ASSERT_TRUE(WriteRun(dir, kFrames));
  ServerProcess server(METAADAPT_SERVER_BINARY, dir + "/db.sqlite");
  ASSERT_OK(server.Start());
  auto demos = MakeStub(server.address());
  ASSERT_TRUE(CreateTask(*demos, "corridor", v1::SPLIT_TRAIN).ok());
  const int64_t before = robot::WallNowNs();
  const std::string out = CommandOutput(absl::StrCat(
      "{ echo ", before, ",3 | ", METAADAPT_ROBOT_BINARY, " record --server=", server.address(),
      " --task=corridor --episode_id=live-1 --camera=", dir, "/run.avi --teleop=stdin --tolerance_ms=60000",
      " --episode_s=30 2>&1; echo exit=$?; }"));
  ASSERT_THAT(out, HasSubstr("exit=0")) << out;
  grpc::Status status;
  const std::vector<v1::Step> steps = ReadAll(*demos, "live-1", &status);
  ASSERT_TRUE(status.ok()) << status.error_message();
  // Frames grabbed before the line was read have no command and are
  // dropped; the rest are recorded.
  ASSERT_GE(steps.size(), 1u) << out;
  EXPECT_THAT(out, HasSubstr(absl::StrCat("pairs ", steps.size(), ", dropped ", kFrames - steps.size()))) << out;
  const int64_t after = robot::WallNowNs();
  for (size_t k = 0; k < steps.size(); ++k) {
    EXPECT_EQ(steps[k].expert_action(), 3);
    EXPECT_TRUE(steps[k].expert_in_control());
    EXPECT_GE(steps[k].timestamp_ns(), before);
    EXPECT_LE(steps[k].timestamp_ns(), after);
    if (k > 0) {
      EXPECT_GT(steps[k].timestamp_ns(), steps[k - 1].timestamp_ns());
    }
  }
  grpc::ClientContext context;
  v1::GetEpisodeRequest get;
  get.set_episode_id("live-1");
  v1::GetEpisodeResponse episode;
  ASSERT_TRUE(demos->GetEpisode(&context, get, &episode).ok());
  EXPECT_EQ(episode.episode().source(), v1::SOURCE_HUMAN);
  EXPECT_TRUE(episode.episode().ended());
  std::filesystem::remove_all(dir);
}

}  // namespace
}  // namespace metaadapt::testing
