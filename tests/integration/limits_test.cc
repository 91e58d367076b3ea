// The server's limits, each against a real server started with a small
// value: steps per episode, frame side (checked from the header, before
// decoding), Record streams in all and per client address, jobs queued or
// running, episodes open on one stream, how long a ReadSteps stream lasts.
// Exceeding one
// gets RESOURCE_EXHAUSTED or INVALID_ARGUMENT naming the flag and its value,
// and what was stored before stays; a bad limit stops the server at start,
// naming the flag.
#include <filesystem>
#include <future>
#include <thread>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "absl/strings/str_cat.h"
#include "client/lib/recorder.h"
#include "client/lib/synthetic.h"
#include "metaadapt/v1/ops.grpc.pb.h"
#include "metaadapt/v1/training.grpc.pb.h"
#include "tests/integration/integration_util.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"
#include "tests/testing/tcp_proxy.h"

namespace metaadapt::testing {
namespace {

using ::testing::HasSubstr;

// Calls of DemonstrationService/`method` open on the server now (its
// metrics, read over `channel`).
int64_t InFlight(const std::shared_ptr<grpc::Channel>& channel, const std::string& method) {
  auto ops = v1::OpsService::NewStub(channel);
  grpc::ClientContext context;
  v1::GetMetricsResponse metrics;
  EXPECT_TRUE(ops->GetMetrics(&context, v1::GetMetricsRequest(), &metrics).ok());
  for (const v1::MethodMetrics& m : metrics.methods()) {
    if (m.method() == "/metaadapt.v1.DemonstrationService/" + method) return m.in_flight();
  }
  return 0;
}

class LimitsTest : public LiveServerTest {
 protected:
  LimitsTest()
      : LiveServerTest("metaadapt-limits", {"--max_episode_steps=5", "--max_frame_side=32",
                                            "--max_record_streams_per_peer=2", "--max_open_episodes_per_stream=2"}) {}
  void SetUp() override {
    LiveServerTest::SetUp();
    ASSERT_TRUE(CreateTask(*demos_, "train", v1::SPLIT_TRAIN).ok());
  }
  int64_t Stored(const std::string& id) {
    grpc::Status status;
    return static_cast<int64_t>(ReadAll(*demos_, id, &status).size());
  }
};

TEST_F(LimitsTest, AStepBeyondMaxEpisodeStepsIsRefusedAndTheFiveBeforeItStay) {
  std::vector<v1::RecordRequest> requests = {StartRequest("long", "train")};
  for (int i = 0; i < 6; ++i) requests.push_back(AsRequest(FeatureStep("long", i)));
  const StreamResult result = RunStream(*demos_, requests);
  EXPECT_EQ(result.status.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED);
  EXPECT_THAT(result.status.error_message(), HasSubstr("--max_episode_steps=5"));
  EXPECT_THAT(result.status.error_message(), HasSubstr("step 5 of episode 'long'"));
  EXPECT_EQ(Stored("long"), 5);
  // The episode can still be ended with what it has.
  EXPECT_TRUE(RunStream(*demos_, {StartRequest("long", "train"), EndRequest("long", 5)}).status.ok());
}

TEST_F(LimitsTest, AFrameWiderThanMaxFrameSideIsRefusedBeforeDecoding) {
  const StreamResult result = RunStream(
      *demos_, {StartRequest("wide", "train"), AsRequest(client::SyntheticPngStep("wide", 1, 0, 16)),
                AsRequest(client::SyntheticPngStep("wide", 1, 1, 64))});
  EXPECT_EQ(result.status.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_THAT(result.status.error_message(), HasSubstr("64x64 pixels; each side must be 1 to 32 (--max_frame_side)"));
  EXPECT_EQ(Stored("wide"), 1);
}

TEST_F(LimitsTest, AThirdStreamFromOnePeerIsRefusedUntilOneCloses) {
  // Two streams held open, each with an acknowledged start.
  grpc::ClientContext a_context, b_context;
  auto a = demos_->Record(&a_context);
  auto b = demos_->Record(&b_context);
  v1::RecordAck ack;
  ASSERT_TRUE(a->Write(StartRequest("a", "train")) && a->Read(&ack));
  ASSERT_TRUE(b->Write(StartRequest("b", "train")) && b->Read(&ack));
  const StreamResult third = RunStream(*demos_, {StartRequest("c", "train")});
  EXPECT_EQ(third.status.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED);
  EXPECT_THAT(third.status.error_message(), HasSubstr("--max_record_streams_per_peer=2"));
  b->WritesDone();
  while (b->Read(&ack)) {
  }
  ASSERT_TRUE(b->Finish().ok());
  // Bounded: the closed stream leaves the count once its reactor is done.
  grpc::Status status;
  for (int i = 0; i < 100; ++i) {
    status = RunStream(*demos_, {StartRequest("c", "train")}).status;
    if (status.ok()) break;
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  EXPECT_TRUE(status.ok()) << status.error_message();
  a->WritesDone();
  while (a->Read(&ack)) {
  }
  EXPECT_TRUE(a->Finish().ok());
}

TEST_F(LimitsTest, AThirdEpisodeOpenOnOneStreamIsRefusedAndAnEndMakesRoom) {
  const StreamResult refused = RunStream(
      *demos_, {StartRequest("o1", "train"), AsRequest(FeatureStep("o1", 0)), StartRequest("o2", "train"),
                AsRequest(FeatureStep("o2", 0)), StartRequest("o3", "train")});
  EXPECT_EQ(refused.status.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED);
  EXPECT_THAT(refused.status.error_message(),
              HasSubstr("start of episode 'o3': this stream already has 2 episodes started and not ended "
                        "(--max_open_episodes_per_stream=2)"));
  EXPECT_EQ(Stored("o1"), 1);
  EXPECT_EQ(Stored("o2"), 1);
  // Ending one makes room on the same stream; so does a start of an episode
  // that is already ended (a client asking where it stands).
  const StreamResult ok = RunStream(
      *demos_, {StartRequest("o1", "train"), StartRequest("o2", "train"), EndRequest("o1", 1),
                StartRequest("o3", "train"), AsRequest(FeatureStep("o3", 0)), EndRequest("o3", 1),
                StartRequest("o1", "train"), StartRequest("o4", "train"), EndRequest("o4", 0)});
  EXPECT_TRUE(ok.status.ok()) << ok.status.error_message();
  EXPECT_EQ(Stored("o3"), 1);
}

// --max_read_seconds=1: a reader still reading is told where to read on;
// one that stopped reading is cancelled, so its stream does not stay open.
class ReadDeadlineTest : public LiveServerTest {
 protected:
  ReadDeadlineTest() : LiveServerTest("metaadapt-read-deadline", {"--max_read_seconds=1"}) {}
  void SetUp() override {
    LiveServerTest::SetUp();
    ASSERT_TRUE(CreateTask(*demos_, "train", v1::SPLIT_TRAIN).ok());
    std::vector<v1::RecordRequest> requests = {StartRequest("big", "train")};
    for (int i = 0; i < kSteps; ++i) requests.push_back(AsRequest(FeatureStep("big", i, 8192)));  // 32 KiB each
    requests.push_back(EndRequest("big", kSteps));
    ASSERT_TRUE(RunStream(*demos_, requests, 60).status.ok());
  }
  int64_t InFlightReads() { return InFlight(channel_, "ReadSteps"); }
  // No BDP probing: the flow-control window stays at 64 KiB, so the server
  // is at most a few steps ahead of what the test has read (otherwise the
  // whole episode would sit in the client's buffers within the second).
  std::unique_ptr<v1::DemonstrationService::Stub> SmallWindowStub() {
    grpc::ChannelArguments args;
    args.SetInt(GRPC_ARG_HTTP2_BDP_PROBE, 0);
    return v1::DemonstrationService::NewStub(
        grpc::CreateCustomChannel(server_->address(), grpc::InsecureChannelCredentials(), args));
  }
  static constexpr int kSteps = 200;
};

TEST_F(ReadDeadlineTest, ASlowReaderGetsDeadlineExceededWithTheIndexToReadOnFrom) {
  auto stub = SmallWindowStub();
  grpc::ClientContext context;
  v1::ReadStepsRequest request;
  request.set_episode_id("big");
  auto reader = stub->ReadSteps(&context, request);
  v1::Step step;
  int64_t received = 0;
  for (; received < kSteps && reader->Read(&step); ++received) {
    ASSERT_EQ(step.index(), received);
    std::this_thread::sleep_for(std::chrono::milliseconds(20));  // 200 steps: 4 s
  }
  const grpc::Status status = reader->Finish();
  EXPECT_EQ(status.error_code(), grpc::StatusCode::DEADLINE_EXCEEDED) << status.error_message();
  EXPECT_THAT(status.error_message(), HasSubstr("lasted longer than --max_read_seconds=1"));
  EXPECT_THAT(status.error_message(), HasSubstr(absl::StrCat("read on with start_index=", received)));
  ASSERT_GT(received, 10);
  ASSERT_LT(received, kSteps);
  // Reading on from there gives the rest.
  grpc::ClientContext rest_context;
  request.set_start_index(received);
  auto rest = demos_->ReadSteps(&rest_context, request);
  int64_t next = received;
  while (rest->Read(&step)) EXPECT_EQ(step.index(), next++);
  EXPECT_TRUE(rest->Finish().ok());
  EXPECT_EQ(next, kSteps);
}

TEST_F(ReadDeadlineTest, AReaderThatStopsReadingIsCancelledAtTheDeadline) {
  auto stub = SmallWindowStub();
  grpc::ClientContext context;
  v1::ReadStepsRequest request;
  request.set_episode_id("big");
  auto reader = stub->ReadSteps(&context, request);
  v1::Step step;
  ASSERT_TRUE(reader->Read(&step));
  EXPECT_EQ(InFlightReads(), 1);
  // Bounded: the alarm fires after 1 s.
  int64_t in_flight = 1;
  for (int i = 0; i < 100 && in_flight != 0; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
    in_flight = InFlightReads();
  }
  EXPECT_EQ(in_flight, 0);
  int64_t received = 1;
  while (reader->Read(&step)) ++received;
  EXPECT_FALSE(reader->Finish().ok());
  EXPECT_LT(received, kSteps);
}

// Keepalive through a proxy that stops relaying without closing anything
// (a link out of radio range). With the server pinging every second, it
// closes the dead client's stream; with the server at its default (60 s)
// and the Recorder pinging every second, the Recorder gives up the dead
// connection and reconnects. Each side is tested with the other's pings
// out of the way.
class KeepaliveTest : public LiveServerTest {
 protected:
  explicit KeepaliveTest(std::vector<std::string> flags) : LiveServerTest("metaadapt-keepalive", std::move(flags)) {}
  void SetUp() override {
    LiveServerTest::SetUp();
    ASSERT_TRUE(CreateTask(*demos_, "train", v1::SPLIT_TRAIN).ok());
    ASSERT_OK_AND_ASSIGN(proxy_, TcpProxy::Start(server_->port()));
  }
  // Record streams open on the server (read over a direct connection).
  int64_t OpenRecordStreams() { return InFlight(channel_, "Record"); }
  int64_t Stored(const std::string& id) { return static_cast<int64_t>(ReadAll(*demos_, id).size()); }
  std::unique_ptr<TcpProxy> proxy_;
};

class ServerKeepaliveTest : public KeepaliveTest {
 protected:
  ServerKeepaliveTest() : KeepaliveTest({"--keepalive_s=1", "--keepalive_timeout_s=1"}) {}
};
class ClientKeepaliveTest : public KeepaliveTest {
 protected:
  ClientKeepaliveTest() : KeepaliveTest({"--keepalive_min_client_interval_s=1"}) {}
};

TEST_F(ServerKeepaliveTest, TheServerClosesTheStreamOfAClientWhoseLinkDiedSilently) {
  // A plain channel, without client keepalive: only the server's pings can
  // find the dead link.
  auto stub = MakeStub(proxy_->address());
  grpc::ClientContext context;
  auto stream = stub->Record(&context);
  v1::RecordAck ack;
  ASSERT_TRUE(stream->Write(StartRequest("silent", "train")) && stream->Read(&ack));
  ASSERT_EQ(OpenRecordStreams(), 1);
  proxy_->Freeze(true);
  // Bounded: a ping every second, unanswered for one.
  int64_t open = 1;
  for (int i = 0; i < 100 && open != 0; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
    open = OpenRecordStreams();
  }
  EXPECT_EQ(open, 0);
  context.TryCancel();
  (void)stream->Finish();
}

TEST_F(ClientKeepaliveTest, ARecorderGivesUpADeadConnectionAndReconnects) {
  client::RecorderOptions options;
  options.target = proxy_->address();
  options.keepalive = absl::Seconds(1);
  options.keepalive_timeout = absl::Seconds(1);
  ASSERT_OK_AND_ASSIGN(std::unique_ptr<client::Recorder> recorder, client::Recorder::Create(options));
  ASSERT_OK(recorder->StartEpisode(StartRequest("resumed", "train").start()));
  for (int i = 0; i < 20; ++i) ASSERT_OK(recorder->AddStep(FeatureStep("resumed", i)));
  ASSERT_OK(recorder->Flush(absl::Seconds(20)));
  proxy_->Freeze(true);
  for (int i = 20; i < 40; ++i) ASSERT_OK(recorder->AddStep(FeatureStep("resumed", i)));
  // Long enough for a ping and its timeout (2 s), and for the server's own.
  std::this_thread::sleep_for(std::chrono::seconds(3));
  proxy_->Freeze(false);
  ASSERT_OK(recorder->EndEpisode("resumed"));
  ASSERT_OK(recorder->Flush(absl::Seconds(20)));
  // The frozen connection was given up, not resumed when relaying went on.
  EXPECT_GE(recorder->reconnects(), 1);
  EXPECT_EQ(Stored("resumed"), 40);
  ASSERT_OK(recorder->Close());
}

// Everything acked, then the link goes silent before the server's status
// arrives (no keepalive to notice): Close returns at its timeout instead of
// waiting for a status that cannot come. Found by load_bench, where a
// Close waited for minutes.
TEST_F(ClientKeepaliveTest, CloseReturnsAtItsTimeoutWhenTheStreamsEndNeverComes) {
  client::RecorderOptions options;
  options.target = proxy_->address();
  options.keepalive = absl::ZeroDuration();
  ASSERT_OK_AND_ASSIGN(std::unique_ptr<client::Recorder> recorder, client::Recorder::Create(options));
  ASSERT_OK(recorder->StartEpisode(StartRequest("quiet", "train").start()));
  for (int i = 0; i < 10; ++i) ASSERT_OK(recorder->AddStep(FeatureStep("quiet", i)));
  ASSERT_OK(recorder->EndEpisode("quiet"));
  ASSERT_OK(recorder->Flush(absl::Seconds(20)));
  proxy_->Freeze(true);
  std::future<absl::Status> closed =
      std::async(std::launch::async, [&] { return recorder->Close(absl::Seconds(1)); });
  const bool returned = closed.wait_for(std::chrono::seconds(10)) == std::future_status::ready;
  proxy_->Freeze(false);  // lets a Close that hung finish, so that the test ends either way
  EXPECT_TRUE(returned) << "Close(1 s) did not return within 10 s";
  EXPECT_OK(closed.get());  // everything was acked
  EXPECT_EQ(Stored("quiet"), 10);
}

TEST(LimitsTotalTest, StreamsBeyondMaxRecordStreamsAreRefused) {
  const std::string dir = MakeTempDir("metaadapt-limits-total");
  ServerProcess server(METAADAPT_SERVER_BINARY, dir + "/db.sqlite", {"--max_record_streams=1"});
  ASSERT_OK(server.Start());
  auto demos = MakeStub(server.address());
  ASSERT_TRUE(CreateTask(*demos, "train", v1::SPLIT_TRAIN).ok());
  grpc::ClientContext context;
  auto open = demos->Record(&context);
  v1::RecordAck ack;
  ASSERT_TRUE(open->Write(StartRequest("a", "train")) && open->Read(&ack));
  const StreamResult refused = RunStream(*demos, {StartRequest("b", "train")});
  EXPECT_EQ(refused.status.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED);
  EXPECT_THAT(refused.status.error_message(), HasSubstr("--max_record_streams=1"));
  open->WritesDone();
  while (open->Read(&ack)) {
  }
  EXPECT_TRUE(open->Finish().ok());
  std::filesystem::remove_all(dir);
}

// With one worker and --max_jobs=2, a running Adapt and a queued one fill
// the server: a third job is refused until one ends.
TEST(LimitsJobsTest, AJobBeyondMaxJobsIsRefusedUntilOneEnds) {
  const std::string dir = MakeTempDir("metaadapt-limits-jobs");
  ServerProcess server(METAADAPT_SERVER_BINARY, dir + "/db.sqlite", {"--job_workers=1", "--max_jobs=2"});
  ASSERT_OK(server.Start());
  auto channel = grpc::CreateChannel(server.address(), grpc::InsecureChannelCredentials());
  auto demos = v1::DemonstrationService::NewStub(channel);
  auto training = v1::TrainingService::NewStub(channel);
  ASSERT_TRUE(CreateTask(*demos, "train", v1::SPLIT_TRAIN).ok());
  std::vector<v1::RecordRequest> train = {StartRequest("tr", "train")};
  for (int i = 0; i < 40; ++i) train.push_back(AsRequest(FeatureStep("tr", i)));
  train.push_back(EndRequest("tr", 40));
  ASSERT_TRUE(RunStream(*demos, train).status.ok());
  for (const std::string task : {"t1", "t2", "t3"}) {
    ASSERT_TRUE(CreateTask(*demos, task, v1::SPLIT_TEST).ok());
    std::vector<v1::RecordRequest> test = {StartRequest(task + "-e", task)};
    for (int i = 0; i < 8; ++i) test.push_back(AsRequest(FeatureStep(task + "-e", i)));
    test.push_back(EndRequest(task + "-e", 8));
    ASSERT_TRUE(RunStream(*demos, test).status.ok());
  }
  {
    grpc::ClientContext context;
    v1::TrainPolicyRequest request;
    request.mutable_parameters()->set_steps(20);
    auto reader = training->TrainPolicy(&context, request);
    ASSERT_TRUE(Drain(reader).status.ok());
  }
  // Starts a long Adapt and returns its id (the stream is left).
  auto start = [&](const std::string& task, grpc::Status* refused) {
    grpc::ClientContext context;
    v1::AdaptRequest request;
    request.set_test_task(task);
    request.mutable_parameters()->set_iterations(10'000'000);
    auto reader = training->Adapt(&context, request);
    v1::JobProgress progress;
    std::string id = reader->Read(&progress) ? progress.job_id() : "";
    if (!id.empty()) context.TryCancel();  // leave the job running; a refusal keeps its status
    *refused = reader->Finish();
    return id;
  };
  grpc::Status status;
  const std::string first = start("t1", &status);
  ASSERT_FALSE(first.empty()) << status.error_message();
  ASSERT_FALSE(start("t2", &status).empty()) << status.error_message();
  EXPECT_TRUE(start("t3", &status).empty());
  EXPECT_EQ(status.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED);
  EXPECT_THAT(status.error_message(), HasSubstr("--max_jobs=2"));
  {
    grpc::ClientContext context;
    v1::CancelJobRequest request;
    request.set_job_id(first);
    v1::Job job;
    ASSERT_TRUE(training->CancelJob(&context, request, &job).ok());
  }
  // Bounded: once the cancelled job has ended there is room again.
  std::string third;
  for (int i = 0; i < 100 && third.empty(); ++i) {
    third = start("t3", &status);
    if (third.empty()) std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  EXPECT_FALSE(third.empty()) << status.error_message();
  std::filesystem::remove_all(dir);
}

TEST(LimitsTotalTest, ABadLimitStopsTheServerAtStartNamingTheFlag) {
  const std::string dir = MakeTempDir("metaadapt-limits-bad");
  for (const auto& [flag, expected] : std::vector<std::pair<std::string, std::string>>{
           {"--max_episode_steps=0", "--max_episode_steps: 0 is outside 1..16777216"},
           {"--max_frame_side=0", "--max_frame_side: 0 must be >= 1"},
           {"--max_record_streams=0", "--max_record_streams: 0 must be >= 1"},
           {"--max_record_streams_per_peer=-1", "--max_record_streams_per_peer: -1 must be >= 1"},
           {"--max_jobs=0", "--max_jobs: 0 must be >= 1"},
           {"--max_open_episodes_per_stream=0", "--max_open_episodes_per_stream: 0 must be >= 1"},
           {"--max_read_seconds=0", "--max_read_seconds: 0 must be >= 1"},
           {"--keepalive_s=0", "--keepalive_s: 0 must be >= 1"},
           {"--keepalive_timeout_s=0", "--keepalive_timeout_s: 0 must be >= 1"}}) {
    ServerProcess server(METAADAPT_SERVER_BINARY, dir + "/db.sqlite", {flag});
    EXPECT_FALSE(server.Start().ok()) << flag;
    EXPECT_THAT(server.ReadLog(), HasSubstr(expected)) << flag;
  }
  std::filesystem::remove_all(dir);
}

}  // namespace
}  // namespace metaadapt::testing
