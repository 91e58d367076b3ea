// The server's limits, each against a real server started with a small
// value: steps per episode, frame side (checked from the header, before
// decoding), Record streams in all and per client address, jobs queued or
// running. Exceeding one
// gets RESOURCE_EXHAUSTED or INVALID_ARGUMENT naming the flag and its value,
// and what was stored before stays; a bad limit stops the server at start,
// naming the flag.
#include <filesystem>
#include <thread>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "absl/strings/str_cat.h"
#include "client/lib/synthetic.h"
#include "metaadapt/v1/training.grpc.pb.h"
#include "tests/integration/integration_util.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::testing {
namespace {

using ::testing::HasSubstr;

class LimitsTest : public LiveServerTest {
 protected:
  LimitsTest()
      : LiveServerTest("metaadapt-limits", {"--max_episode_steps=5", "--max_frame_side=32",
                                            "--max_record_streams_per_peer=2"}) {}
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
           {"--max_jobs=0", "--max_jobs: 0 must be >= 1"}}) {
    ServerProcess server(METAADAPT_SERVER_BINARY, dir + "/db.sqlite", {flag});
    EXPECT_FALSE(server.Start().ok()) << flag;
    EXPECT_THAT(server.ReadLog(), HasSubstr(expected)) << flag;
  }
  std::filesystem::remove_all(dir);
}

}  // namespace
}  // namespace metaadapt::testing
