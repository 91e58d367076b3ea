// The Record protocol end to end: the real server binary, the client
// library's Recorder, a loopback proxy that cuts connections, restarts and
// crashes of the server, and the read-back of everything, byte for byte.
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <atomic>
#include <filesystem>
#include <mutex>
#include <thread>

#include <google/protobuf/descriptor.pb.h>
#include <google/protobuf/util/message_differencer.h>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/synchronization/mutex.h"
#include "client/lib/recorder.h"
#include "client/lib/synthetic.h"
#include "common/grpc_status.h"
#include "common/observation.h"
#include "grpc/health/v1/health.grpc.pb.h"
#include "grpc/reflection/v1/reflection.grpc.pb.h"
#include "grpc/reflection/v1alpha/reflection.grpc.pb.h"
#include "metaadapt/v1/ops.grpc.pb.h"
#include "tests/integration/integration_util.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"
#include "tests/testing/tcp_proxy.h"

namespace metaadapt::testing {
namespace {

using ::google::protobuf::util::MessageDifferencer;
using ::testing::HasSubstr;

class RecordTest : public LiveServerTest {
 protected:
  RecordTest() : LiveServerTest("metaadapt-record") {}
  void SetUp() override {
    LiveServerTest::SetUp();
    ASSERT_TRUE(CreateTask(*demos_, "train", v1::SPLIT_TRAIN).ok());
    ASSERT_TRUE(CreateTask(*demos_, "test", v1::SPLIT_TEST).ok());
  }

  static v1::EpisodeStart Start(const std::string& id, const std::string& task, int trial = 0) {
    return StartRequest(id, task, trial).start();
  }

  void ExpectStored(const std::string& id, const std::vector<v1::Step>& sent) {
    grpc::Status status;
    std::vector<v1::Step> got = ReadAll(*demos_, id, &status);
    ASSERT_TRUE(status.ok()) << status.error_message();
    ASSERT_EQ(got.size(), sent.size()) << "episode " << id;
    for (size_t i = 0; i < got.size(); ++i) {
      ASSERT_TRUE(MessageDifferencer::Equals(got[i], sent[i]))
          << "episode " << id << " step " << i << " differs:\n" << got[i].ShortDebugString().substr(0, 300);
    }
  }

  v1::Episode GetEpisode(const std::string& id, std::vector<v1::OverrideEvent>* overrides = nullptr) {
    grpc::ClientContext context;
    v1::GetEpisodeRequest request;
    request.set_episode_id(id);
    request.set_include_overrides(true);
    v1::GetEpisodeResponse response;
    grpc::Status status = demos_->GetEpisode(&context, request, &response);
    EXPECT_TRUE(status.ok()) << status.error_message();
    if (overrides != nullptr) overrides->assign(response.overrides().begin(), response.overrides().end());
    return response.episode();
  }

};

// Every observation kind, with and without labels, read back identical.
TEST_F(RecordTest, RecorderEpisodesReadBackByteIdenticalAfterRestart) {
  client::RecorderOptions options;
  options.target = server_->address();
  ASSERT_OK_AND_ASSIGN(auto recorder, client::Recorder::Create(options));
  std::map<std::string, std::vector<v1::Step>> sent;
  // PNG frames.
  ASSERT_OK(recorder->StartEpisode(Start("png", "train")));
  for (int i = 0; i < 50; ++i) {
    v1::Step step = client::SyntheticPngStep("png", 3, i);
    if (i % 7 == 0) step.clear_expert_action();  // unlabeled steps are allowed
    if (i % 5 == 0) step.set_expert_in_control(true);
    sent["png"].push_back(step);
    ASSERT_OK(recorder->AddStep(step));
  }
  ASSERT_OK(recorder->EndEpisode("png"));
  // JPEG and raw frames.
  ASSERT_OK(recorder->StartEpisode(Start("jpeg", "test")));
  ASSERT_OK(recorder->StartEpisode(Start("raw", "test", 1)));
  for (int i = 0; i < 20; ++i) {
    client::SyntheticScene scene = client::RenderSyntheticScene(4, i, 48);
    cv::Mat bgr;
    cv::cvtColor(scene.rgb, bgr, cv::COLOR_RGB2BGR);
    std::vector<unsigned char> jpeg;
    ASSERT_TRUE(cv::imencode(".jpg", bgr, jpeg));
    v1::Step j;
    j.set_episode_id("jpeg");
    j.set_index(i);
    j.set_timestamp_ns(i * 20'000'000);
    j.mutable_observation()->mutable_image()->set_encoding(v1::IMAGE_ENCODING_JPEG);
    j.mutable_observation()->mutable_image()->set_data(std::string(jpeg.begin(), jpeg.end()));
    j.mutable_observation()->mutable_image()->set_width(48);
    j.set_agent_action(i % 5);
    v1::Step r;
    r.set_episode_id("raw");
    r.set_index(i);
    *r.mutable_observation()->mutable_image() = MakeRawRgb8(scene.rgb);
    r.set_expert_action(scene.expert_action);
    sent["jpeg"].push_back(j);
    sent["raw"].push_back(r);
    ASSERT_OK(recorder->AddStep(j));  // two episodes interleaved on one stream
    ASSERT_OK(recorder->AddStep(r));
  }
  ASSERT_OK(recorder->EndEpisode("jpeg"));
  ASSERT_OK(recorder->EndEpisode("raw"));
  // Feature vectors with overrides.
  ASSERT_OK(recorder->StartEpisode(Start("features", "train", 2)));
  for (int i = 0; i < 30; ++i) {
    v1::Step step = FeatureStep("features", i, 16);
    sent["features"].push_back(step);
    ASSERT_OK(recorder->AddStep(step));
    if (i == 10 || i == 20) {
      v1::OverrideEvent event;
      event.set_episode_id("features");
      event.set_step_index(i);
      event.set_kind(i == 10 ? v1::OverrideEvent::KIND_START : v1::OverrideEvent::KIND_END);
      event.set_reason("off_centreline");
      ASSERT_OK(recorder->AddOverride(event));
    }
  }
  ASSERT_OK(recorder->EndEpisode("features"));
  ASSERT_OK(recorder->Close(absl::Seconds(30)));
  EXPECT_EQ(recorder->Progress("features").committed_steps, 30);
  EXPECT_TRUE(recorder->Progress("features").ended);

  for (const auto& [id, steps] : sent) ExpectStored(id, steps);
  Restart();
  for (const auto& [id, steps] : sent) ExpectStored(id, steps);

  std::vector<v1::OverrideEvent> overrides;
  v1::Episode features = GetEpisode("features", &overrides);
  EXPECT_EQ(features.step_count(), 30);
  EXPECT_EQ(features.override_count(), 2);
  EXPECT_EQ(features.observation_kind(), "features");
  EXPECT_EQ(features.feature_dim(), 16);
  EXPECT_TRUE(features.ended());
  ASSERT_EQ(overrides.size(), 2u);
  EXPECT_EQ(overrides[0].kind(), v1::OverrideEvent::KIND_START);
  EXPECT_EQ(overrides[1].step_index(), 20);
  v1::Episode png = GetEpisode("png");
  EXPECT_EQ(png.width(), 64);
  EXPECT_EQ(png.channels(), 3);
  EXPECT_EQ(png.labeled_step_count(), 50 - 8);  // indices 0, 7, ..., 49 unlabeled

  grpc::ClientContext context;
  v1::GetStatsResponse stats;
  ASSERT_TRUE(demos_->GetStats(&context, v1::GetStatsRequest(), &stats).ok());
  EXPECT_EQ(stats.train_steps(), 80);
  EXPECT_EQ(stats.test_steps(), 40);
  EXPECT_GT(stats.database_bytes(), 0);
}

TEST_F(RecordTest, ResentStepsAreAcceptedAndNotStoredTwice) {
  std::vector<v1::RecordRequest> first = {StartRequest("e", "train")};
  for (int i = 0; i < 10; ++i) first.push_back(AsRequest(FeatureStep("e", i)));
  StreamResult r1 = RunStream(*demos_, first);
  ASSERT_TRUE(r1.status.ok()) << r1.status.error_message();
  ASSERT_EQ(CommittedSteps(r1.acks, "e"), 10);

  // A reconnecting client: the ack of its start says where to resume; it
  // resends an overlap anyway.
  std::vector<v1::RecordRequest> second = {StartRequest("e", "train")};
  for (int i = 5; i < 15; ++i) second.push_back(AsRequest(FeatureStep("e", i)));
  second.push_back(EndRequest("e", 15));
  StreamResult r2 = RunStream(*demos_, second);
  ASSERT_TRUE(r2.status.ok()) << r2.status.error_message();
  ASSERT_FALSE(r2.acks.empty());
  EXPECT_EQ(r2.acks.front().committed_steps(), 10);  // the resume point
  EXPECT_EQ(CommittedSteps(r2.acks, "e"), 15);
  EXPECT_TRUE(r2.acks.back().ended());
  std::vector<v1::Step> expected;
  for (int i = 0; i < 15; ++i) expected.push_back(FeatureStep("e", i));
  ExpectStored("e", expected);
}

TEST_F(RecordTest, ResumeQueryReportsProgressAndUnknownEpisodes) {
  StreamResult r1 = RunStream(*demos_, {StartRequest("q", "train"), AsRequest(FeatureStep("q", 0)),
                                       AsRequest(FeatureStep("q", 1))});
  ASSERT_TRUE(r1.status.ok());
  v1::RecordRequest known, unknown;
  known.mutable_query()->set_episode_id("q");
  unknown.mutable_query()->set_episode_id("never-seen");
  StreamResult r2 = RunStream(*demos_, {known, unknown});
  ASSERT_TRUE(r2.status.ok()) << r2.status.error_message();
  ASSERT_EQ(r2.acks.size(), 2u);
  EXPECT_TRUE(r2.acks[0].known());
  EXPECT_EQ(r2.acks[0].committed_steps(), 2);
  EXPECT_FALSE(r2.acks[1].known());
  EXPECT_EQ(r2.acks[1].episode_id(), "never-seen");
}

TEST_F(RecordTest, RecorderResumesAcrossConnectionCutsWithoutLossOrDuplication) {
  ASSERT_OK_AND_ASSIGN(auto proxy, TcpProxy::Start(server_->port()));
  client::RecorderOptions options;
  options.target = proxy->address();
  options.max_unacked = 256;
  ASSERT_OK_AND_ASSIGN(auto recorder, client::Recorder::Create(options));
  std::vector<v1::Step> sent;
  constexpr int kSteps = 1500;
  ASSERT_OK(recorder->StartEpisode(Start("cut", "train")));
  int cuts = 0;
  for (int i = 0; i < kSteps; ++i) {
    v1::Step step = client::SyntheticPngStep("cut", 9, i);
    sent.push_back(step);
    ASSERT_OK(recorder->AddStep(step));
    if (i % 400 == 399) cuts += proxy->CutAll() > 0 ? 1 : 0;  // mid-stream
  }
  ASSERT_OK(recorder->EndEpisode("cut"));
  ASSERT_OK(recorder->Flush(absl::Seconds(60)));
  EXPECT_GE(cuts, 1);
  EXPECT_GE(recorder->reconnects(), cuts);
  EXPECT_GE(proxy->connections_accepted(), 2);
  ExpectStored("cut", sent);
  EXPECT_TRUE(GetEpisode("cut").ended());
}

// A link that drops every 300 ms but carries data between the drops is not
// a dead one: the reconnect deadline (here 2 s) counts from the last ack
// that moved an episode on, not from the last stream that lasted a second.
// Before that, this recording gave up with UNAVAILABLE after 2 s.
TEST_F(RecordTest, RecorderKeepsGoingOnALinkThatDropsOftenButCarriesData) {
  ASSERT_OK_AND_ASSIGN(auto proxy, TcpProxy::Start(server_->port()));
  client::RecorderOptions options;
  options.target = proxy->address();
  options.reconnect_deadline = absl::Seconds(2);
  options.max_backoff = absl::Milliseconds(100);
  ASSERT_OK_AND_ASSIGN(auto recorder, client::Recorder::Create(options));
  ASSERT_OK(recorder->StartEpisode(Start("flaky", "train")));
  std::vector<v1::Step> sent;
  const absl::Time end = absl::Now() + absl::Seconds(5);
  absl::Time next_cut = absl::Now() + absl::Milliseconds(300);
  int cuts = 0;
  for (int i = 0; absl::Now() < end && i < 100000; ++i) {
    sent.push_back(FeatureStep("flaky", i));
    ASSERT_OK(recorder->AddStep(sent.back()));
    std::this_thread::sleep_for(std::chrono::milliseconds(2));
    if (absl::Now() >= next_cut) {
      cuts += proxy->CutAll() > 0 ? 1 : 0;
      next_cut = absl::Now() + absl::Milliseconds(300);
    }
  }
  ASSERT_OK(recorder->EndEpisode("flaky"));
  ASSERT_OK(recorder->Flush(absl::Seconds(30)));
  EXPECT_GE(cuts, 10);
  ExpectStored("flaky", sent);
}

TEST_F(RecordTest, RecorderRidesThroughAServerRestart) {
  ASSERT_OK_AND_ASSIGN(auto proxy, TcpProxy::Start(server_->port()));
  client::RecorderOptions options;
  options.target = proxy->address();
  ASSERT_OK_AND_ASSIGN(auto recorder, client::Recorder::Create(options));
  std::vector<v1::Step> sent;
  ASSERT_OK(recorder->StartEpisode(Start("restart", "train")));
  for (int i = 0; i < 300; ++i) {
    sent.push_back(FeatureStep("restart", i));
    ASSERT_OK(recorder->AddStep(sent.back()));
    if (i == 150) {
      ASSERT_OK(recorder->Flush(absl::Seconds(30)));
      Restart();  // graceful: open streams end with UNAVAILABLE
      proxy->SetTarget(server_->port());
    }
  }
  ASSERT_OK(recorder->EndEpisode("restart"));
  ASSERT_OK(recorder->Flush(absl::Seconds(60)));
  EXPECT_GE(recorder->reconnects(), 1);
  ExpectStored("restart", sent);
}

TEST_F(RecordTest, GracefulShutdownEndsOpenStreamsWithUnavailableAndKeepsAckedSteps) {
  grpc::ClientContext context;
  auto stream = demos_->Record(&context);
  ASSERT_TRUE(stream->Write(StartRequest("open", "train")));
  for (int i = 0; i < 5; ++i) ASSERT_TRUE(stream->Write(AsRequest(FeatureStep("open", i))));
  v1::RecordAck ack;
  int64_t committed = 0;
  for (int i = 0; i < 50 && committed < 5 && stream->Read(&ack); ++i) committed = ack.committed_steps();
  ASSERT_EQ(committed, 5);
  std::thread stopper([&] {
    absl::StatusOr<int> code = server_->Stop();
    EXPECT_TRUE(code.ok() && *code == 0) << server_->ReadLog();
  });
  while (stream->Read(&ack)) {
  }
  grpc::Status status = stream->Finish();
  stopper.join();
  EXPECT_EQ(status.error_code(), grpc::StatusCode::UNAVAILABLE) << status.error_message();
  EXPECT_THAT(status.error_message(), HasSubstr("shutting down"));
  EXPECT_THAT(server_->ReadLog(), HasSubstr("stopped cleanly"));
  ASSERT_OK(server_->Start());
  demos_ = MakeStub(server_->address());
  EXPECT_EQ(ReadAll(*demos_, "open").size(), 5u);
}

TEST_F(RecordTest, AcknowledgedStepsSurviveACrash) {
  grpc::ClientContext context;
  auto stream = demos_->Record(&context);
  ASSERT_TRUE(stream->Write(StartRequest("crash", "train")));
  std::vector<v1::Step> sent;
  for (int i = 0; i < 200; ++i) {
    sent.push_back(client::SyntheticPngStep("crash", 5, i));
    ASSERT_TRUE(stream->Write(AsRequest(sent.back())));
  }
  v1::RecordAck ack;
  int64_t acked = 0;
  for (int i = 0; i < 1000 && acked < 100 && stream->Read(&ack); ++i) acked = ack.committed_steps();
  ASSERT_GE(acked, 100);
  server_->Kill();  // SIGKILL: no shutdown, no checkpoint
  context.TryCancel();
  (void)stream->Finish();
  ASSERT_OK(server_->Start());
  demos_ = MakeStub(server_->address());
  std::vector<v1::Step> stored = ReadAll(*demos_, "crash");
  ASSERT_GE(static_cast<int64_t>(stored.size()), acked);
  for (size_t i = 0; i < stored.size(); ++i) ASSERT_TRUE(MessageDifferencer::Equals(stored[i], sent[i]));
  // The client resumes from what the server says it has.
  v1::RecordRequest query;
  query.mutable_query()->set_episode_id("crash");
  StreamResult resumed = RunStream(*demos_, {query});
  ASSERT_EQ(resumed.acks.size(), 1u);
  EXPECT_EQ(resumed.acks[0].committed_steps(), static_cast<int64_t>(stored.size()));
  std::vector<v1::RecordRequest> rest = {StartRequest("crash", "train")};
  for (size_t i = stored.size(); i < sent.size(); ++i) rest.push_back(AsRequest(sent[i]));
  rest.push_back(EndRequest("crash", 200));
  ASSERT_TRUE(RunStream(*demos_, rest).status.ok());
  ExpectStored("crash", sent);
}

TEST_F(RecordTest, DeleteEpisodeWaitsForItsEndAndRemovesEverything) {
  grpc::ClientContext record_context;
  auto stream = demos_->Record(&record_context);
  ASSERT_TRUE(stream->Write(StartRequest("del", "train")));
  ASSERT_TRUE(stream->Write(AsRequest(FeatureStep("del", 0))));
  v1::RecordAck ack;
  ASSERT_TRUE(stream->Read(&ack));
  while (ack.committed_steps() < 1) ASSERT_TRUE(stream->Read(&ack));
  {
    grpc::ClientContext context;
    v1::DeleteEpisodeRequest request;
    request.set_episode_id("del");
    v1::DeleteEpisodeResponse response;
    EXPECT_THAT(demos_->DeleteEpisode(&context, request, &response),
                StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("open Record stream")));
  }
  stream->WritesDone();
  while (stream->Read(&ack)) {
  }
  ASSERT_TRUE(stream->Finish().ok());
  grpc::ClientContext context;
  v1::DeleteEpisodeRequest request;
  request.set_episode_id("del");
  v1::DeleteEpisodeResponse response;
  ASSERT_TRUE(demos_->DeleteEpisode(&context, request, &response).ok());
  EXPECT_EQ(response.deleted_steps(), 1);
  grpc::ClientContext get_context;
  v1::GetEpisodeRequest get;
  get.set_episode_id("del");
  v1::GetEpisodeResponse got;
  EXPECT_THAT(demos_->GetEpisode(&get_context, get, &got), StatusIs(absl::StatusCode::kNotFound, HasSubstr("del")));
  // The id is free again.
  ASSERT_TRUE(RunStream(*demos_, {StartRequest("del", "test")}).status.ok());
}

TEST_F(RecordTest, HealthServesAndReflectionDescribesEveryService) {
  auto channel = grpc::CreateChannel(server_->address(), grpc::InsecureChannelCredentials());
  {
    auto health = grpc::health::v1::Health::NewStub(channel);
    grpc::ClientContext context;
    grpc::health::v1::HealthCheckRequest request;
    grpc::health::v1::HealthCheckResponse response;
    ASSERT_TRUE(health->Check(&context, request, &response).ok());
    EXPECT_EQ(response.status(), grpc::health::v1::HealthCheckResponse::SERVING);
  }
  // What grpcurl does for `list` and `describe`.
  auto reflection = grpc::reflection::v1alpha::ServerReflection::NewStub(channel);
  grpc::ClientContext context;
  auto stream = reflection->ServerReflectionInfo(&context);
  grpc::reflection::v1alpha::ServerReflectionRequest list;
  list.set_list_services("");
  ASSERT_TRUE(stream->Write(list));
  grpc::reflection::v1alpha::ServerReflectionResponse response;
  ASSERT_TRUE(stream->Read(&response));
  std::set<std::string> services;
  for (const auto& s : response.list_services_response().service()) services.insert(s.name());
  EXPECT_TRUE(services.contains("metaadapt.v1.DemonstrationService"));
  EXPECT_TRUE(services.contains("grpc.health.v1.Health"));
  EXPECT_TRUE(services.contains("grpc.reflection.v1.ServerReflection"));
  for (const std::string symbol : {"grpc.health.v1.Health", "metaadapt.v1.DemonstrationService"}) {
    grpc::reflection::v1alpha::ServerReflectionRequest describe;
    describe.set_file_containing_symbol(symbol);
    ASSERT_TRUE(stream->Write(describe));
    ASSERT_TRUE(stream->Read(&response));
    EXPECT_FALSE(response.has_error_response()) << symbol << ": " << response.error_response().error_message();
    EXPECT_GT(response.file_descriptor_response().file_descriptor_proto_size(), 0) << symbol;
  }
  // The descriptors carry json_name (grpcurl prints lowerCamelCase) and the
  // comments (grpcurl describe shows them); imports already sent on this
  // stream are not sent again.
  grpc::reflection::v1alpha::ServerReflectionRequest by_name;
  by_name.set_file_by_filename("metaadapt/v1/demonstration.proto");
  ASSERT_TRUE(stream->Write(by_name));
  ASSERT_TRUE(stream->Read(&response));
  ASSERT_EQ(response.file_descriptor_response().file_descriptor_proto_size(), 0)
      << "sent once per stream, with the DemonstrationService above";
  grpc::reflection::v1alpha::ServerReflectionRequest unknown;
  unknown.set_file_containing_symbol("metaadapt.v1.NoSuchThing");
  ASSERT_TRUE(stream->Write(unknown));
  ASSERT_TRUE(stream->Read(&response));
  EXPECT_EQ(response.error_response().error_code(), static_cast<int>(grpc::StatusCode::NOT_FOUND));
  EXPECT_THAT(response.error_response().error_message(), HasSubstr("metaadapt.v1.NoSuchThing"));
  stream->WritesDone();
  EXPECT_TRUE(stream->Finish().ok());

  // A fresh stream on v1, which grpcurl asks first.
  auto v1_reflection = grpc::reflection::v1::ServerReflection::NewStub(channel);
  grpc::ClientContext v1_context;
  auto v1_stream = v1_reflection->ServerReflectionInfo(&v1_context);
  grpc::reflection::v1::ServerReflectionRequest file;
  file.set_file_containing_symbol("metaadapt.v1.Task");
  ASSERT_TRUE(v1_stream->Write(file));
  grpc::reflection::v1::ServerReflectionResponse v1_response;
  ASSERT_TRUE(v1_stream->Read(&v1_response));
  google::protobuf::FileDescriptorProto demonstration;
  bool found = false;
  for (const std::string& bytes : v1_response.file_descriptor_response().file_descriptor_proto()) {
    google::protobuf::FileDescriptorProto proto;
    ASSERT_TRUE(proto.ParseFromString(bytes));
    if (proto.name() == "metaadapt/v1/demonstration.proto") {
      demonstration = proto;
      found = true;
    }
  }
  ASSERT_TRUE(found);
  bool saw_action_count = false;
  for (const auto& message : demonstration.message_type()) {
    for (const auto& field : message.field()) {
      EXPECT_FALSE(field.json_name().empty()) << message.name() << "." << field.name();
      if (message.name() == "Task" && field.name() == "action_count") {
        EXPECT_EQ(field.json_name(), "actionCount");
        saw_action_count = true;
      }
    }
  }
  EXPECT_TRUE(saw_action_count);
  bool commented = false;
  for (const auto& location : demonstration.source_code_info().location()) {
    commented = commented || absl::StrContains(location.leading_comments(), "Creates a task.");
  }
  EXPECT_TRUE(commented) << "CreateTask's comment is in the served descriptor";
  v1_stream->WritesDone();
  EXPECT_TRUE(v1_stream->Finish().ok());
}

TEST_F(RecordTest, ListEpisodesFiltersByTaskAndCounts) {
  ASSERT_TRUE(RunStream(*demos_, {StartRequest("a1", "train"), AsRequest(FeatureStep("a1", 0)),
                                 AsRequest(FeatureStep("a1", 1)), EndRequest("a1", 2)})
                  .status.ok());
  ASSERT_TRUE(RunStream(*demos_, {StartRequest("b1", "test"), AsRequest(FeatureStep("b1", 0))}).status.ok());
  grpc::ClientContext context;
  v1::ListEpisodesRequest request;
  request.set_task("train");
  v1::ListEpisodesResponse response;
  ASSERT_TRUE(demos_->ListEpisodes(&context, request, &response).ok());
  ASSERT_EQ(response.episodes_size(), 1);
  EXPECT_EQ(response.episodes(0).episode_id(), "a1");
  EXPECT_EQ(response.episodes(0).step_count(), 2);
  EXPECT_TRUE(response.episodes(0).ended());
  grpc::ClientContext unknown_context;
  request.set_task("nope");
  EXPECT_THAT(demos_->ListEpisodes(&unknown_context, request, &response),
              StatusIs(absl::StatusCode::kNotFound, HasSubstr("nope")));
}

// Many streams at once, each on its own connection, each ending with the
// client's half-close: every one must get its status, and the server must
// count none open afterwards. Two ways to close: at once after the last
// write (the half-close arrives while requests are still in flight and the
// server's read may be paused), and after every ack (as the Recorder does).
// Once under load a stream was seen that the server never finished after
// the half-close; this is the bounded, in-suite form of that load.
TEST_F(RecordTest, ConcurrentStreamsAllFinishAfterTheClientsHalfClose) {
  constexpr int kClients = 16;
  constexpr int kRounds = 12;
  constexpr int kSteps = 24;
  std::atomic<int> finished_ok{0};
  std::mutex failures_mu;
  std::vector<std::string> failures;
  std::vector<std::thread> clients;
  for (int c = 0; c < kClients; ++c) {
    clients.emplace_back([&, c] {
      grpc::ChannelArguments args;
      args.SetInt("metaadapt.test.connection", c);  // a connection of its own
      auto stub = v1::DemonstrationService::NewStub(
          grpc::CreateCustomChannel(server_->address(), grpc::InsecureChannelCredentials(), args));
      for (int round = 0; round < kRounds; ++round) {
        const std::string id = absl::StrCat("c", c, "-r", round);
        std::vector<v1::RecordRequest> requests = {StartRequest(id, "train")};
        for (int i = 0; i < kSteps; ++i) requests.push_back(AsRequest(FeatureStep(id, i)));
        requests.push_back(EndRequest(id, kSteps));
        grpc::ClientContext context;
        context.set_deadline(In(30));
        auto stream = stub->Record(&context);
        std::vector<v1::RecordAck> acks;
        std::string failure;
        if (round % 2 == 0) {
          for (const v1::RecordRequest& r : requests) {
            if (!stream->Write(r)) break;
          }
          stream->WritesDone();
          v1::RecordAck ack;
          while (stream->Read(&ack)) acks.push_back(ack);
        } else {
          // Half-close only once the end is acked, reading on another thread.
          absl::Mutex mu;
          bool ended = false;
          std::thread reader([&] {
            v1::RecordAck ack;
            while (stream->Read(&ack)) {
              absl::MutexLock lock(&mu);
              acks.push_back(ack);
              if (ack.ended()) ended = true;
            }
          });
          for (const v1::RecordRequest& r : requests) {
            if (!stream->Write(r)) break;
          }
          {
            absl::MutexLock lock(&mu);
            mu.AwaitWithTimeout(absl::Condition(+[](bool* b) { return *b; }, &ended), absl::Seconds(20));
            if (!ended) failure = "the end was not acked within 20 s";
          }
          stream->WritesDone();
          reader.join();
        }
        const grpc::Status status = stream->Finish();
        if (!status.ok()) {
          failure = absl::StrCat("status ", static_cast<int>(status.error_code()), ": ", status.error_message());
        } else if (CommittedSteps(acks, id) != kSteps || acks.empty() || !acks.back().ended()) {
          failure = absl::StrCat("acks say ", CommittedSteps(acks, id), " steps committed");
        }
        if (failure.empty()) {
          finished_ok.fetch_add(1);
        } else {
          std::lock_guard<std::mutex> lock(failures_mu);
          failures.push_back(absl::StrCat(id, ": ", failure));
        }
      }
    });
  }
  for (std::thread& t : clients) t.join();
  EXPECT_THAT(failures, ::testing::IsEmpty());
  EXPECT_EQ(finished_ok.load(), kClients * kRounds);

  // The server unregisters a stream just after its status goes out.
  auto ops = v1::OpsService::NewStub(channel_);
  int64_t open = -1;
  for (int attempt = 0; attempt < 100 && open != 0; ++attempt) {
    grpc::ClientContext context;
    context.set_deadline(In(10));
    v1::GetMetricsResponse metrics;
    ASSERT_OK(FromGrpcStatus(ops->GetMetrics(&context, v1::GetMetricsRequest(), &metrics)));
    open = metrics.open_record_streams();
    if (open != 0) std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  EXPECT_EQ(open, 0) << "streams the server still counts open";
}

}  // namespace
}  // namespace metaadapt::testing
