// Every bad input named by the Foundation issue, against the real server:
// the stream ends with the right code and a message naming the field (and
// episode and step), the server keeps serving, and everything acknowledged
// before - on this stream and on others - stays stored and readable.
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <filesystem>
#include <limits>

#include <google/protobuf/util/message_differencer.h>

#include <opencv2/imgcodecs.hpp>

#include "client/lib/synthetic.h"
#include "tests/integration/integration_util.h"
#include "tests/testing/image_bytes.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::testing {
namespace {

using ::testing::AllOf;
using ::testing::HasSubstr;

constexpr int kMaxMessageBytes = 256 * 1024;

class BadInputTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new std::string(MakeTempDir("metaadapt-bad-input"));
    server_ = new ServerProcess(METAADAPT_SERVER_BINARY, *dir_ + "/db.sqlite",
                                {"--max_message_bytes=" + std::to_string(kMaxMessageBytes)});
    ASSERT_OK(server_->Start());
    auto stub = MakeStub(server_->address());
    ASSERT_TRUE(CreateTask(*stub, "train-a", v1::SPLIT_TRAIN).ok());
    ASSERT_TRUE(CreateTask(*stub, "train-b", v1::SPLIT_TRAIN).ok());
    // The survivor: an acknowledged episode that no bad input may touch.
    std::vector<v1::RecordRequest> requests = {StartRequest("survivor", "train-a")};
    for (int i = 0; i < 20; ++i) {
      v1::Step step = client::SyntheticPngStep("survivor", 7, i);
      survivor_steps_->push_back(step);
      requests.push_back(AsRequest(step));
    }
    requests.push_back(EndRequest("survivor", 20));
    StreamResult result = RunStream(*stub, requests);
    ASSERT_TRUE(result.status.ok()) << result.status.error_message();
    ASSERT_EQ(CommittedSteps(result.acks, "survivor"), 20);
  }
  static void TearDownTestSuite() {
    delete server_;
    std::filesystem::remove_all(*dir_);
    delete dir_;
  }

  void TearDown() override {
    // After every case: the server still serves, the survivor is intact.
    auto stub = MakeStub(server_->address());
    grpc::Status status;
    std::vector<v1::Step> steps = ReadAll(*stub, "survivor", &status);
    ASSERT_TRUE(status.ok()) << status.error_message();
    ASSERT_EQ(steps.size(), survivor_steps_->size());
    for (size_t i = 0; i < steps.size(); ++i) {
      EXPECT_TRUE(google::protobuf::util::MessageDifferencer::Equals(steps[i], (*survivor_steps_)[i]))
          << "survivor step " << i << " changed";
    }
    // And a new stream on the same server works.
    const std::string id = "healthy-" + std::to_string(counter_++);
    StreamResult ok = RunStream(*stub, {StartRequest(id, "train-b"), AsRequest(FeatureStep(id, 0)),
                                        EndRequest(id, 1)});
    EXPECT_TRUE(ok.status.ok()) << ok.status.error_message();
    EXPECT_EQ(CommittedSteps(ok.acks, id), 1);
  }

  // A fresh episode id per case, so cases do not interact.
  std::string Id() { return "case-" + std::to_string(counter_++); }

  static inline std::string* dir_ = nullptr;
  static inline ServerProcess* server_ = nullptr;
  static inline std::vector<v1::Step>* survivor_steps_ = new std::vector<v1::Step>();
  static inline int counter_ = 0;
};

TEST_F(BadInputTest, UnknownTaskIsNotFound) {
  auto stub = MakeStub(server_->address());
  StreamResult r = RunStream(*stub, {StartRequest(Id(), "no-such-task")});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kNotFound, HasSubstr("no-such-task")));
}

TEST_F(BadInputTest, StepBeforeItsStartIsFailedPrecondition) {
  auto stub = MakeStub(server_->address());
  const std::string id = Id();
  StreamResult r = RunStream(*stub, {AsRequest(FeatureStep(id, 0))});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kFailedPrecondition,
                                 AllOf(HasSubstr(id), HasSubstr("EpisodeStart"))));
}

TEST_F(BadInputTest, StepForAnUnknownEpisodeIsFailedPrecondition) {
  auto stub = MakeStub(server_->address());
  const std::string id = Id();
  // Another episode is open on the stream; this one never was.
  StreamResult r = RunStream(*stub, {StartRequest(id, "train-a"), AsRequest(FeatureStep("ghost", 0))});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("'ghost'")));
}

TEST_F(BadInputTest, IndexGapNamesExpectedAndReceivedAndKeepsThePrefix) {
  auto stub = MakeStub(server_->address());
  const std::string id = Id();
  StreamResult r = RunStream(*stub, {StartRequest(id, "train-a"), AsRequest(FeatureStep(id, 0)),
                                     AsRequest(FeatureStep(id, 1)), AsRequest(FeatureStep(id, 3))});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kInvalidArgument,
                                 AllOf(HasSubstr("step.index"), HasSubstr("expected step 2"),
                                       HasSubstr("received 3"))));
  // The two steps before the error were committed and acked.
  EXPECT_EQ(CommittedSteps(r.acks, id), 2);
  EXPECT_EQ(ReadAll(*stub, id).size(), 2u);
}

TEST_F(BadInputTest, ImageThatDoesNotDecodeNamesTheStep) {
  auto stub = MakeStub(server_->address());
  const std::string id = Id();
  v1::Step bad = client::SyntheticPngStep(id, 1, 1);
  std::string* data = bad.mutable_observation()->mutable_image()->mutable_data();
  data->resize(data->size() / 2);  // truncated PNG
  StreamResult r = RunStream(*stub, {StartRequest(id, "train-a"),
                                     AsRequest(client::SyntheticPngStep(id, 1, 0)), AsRequest(bad)});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kInvalidArgument,
                                 AllOf(HasSubstr("step 1"), HasSubstr("observation.image"))));
  EXPECT_EQ(ReadAll(*stub, id).size(), 1u);
}

TEST_F(BadInputTest, GarbageBytesAreNotAnImage) {
  auto stub = MakeStub(server_->address());
  const std::string id = Id();
  v1::Step bad = client::SyntheticPngStep(id, 1, 0);
  bad.mutable_observation()->mutable_image()->set_data("definitely not a png file");
  StreamResult r = RunStream(*stub, {StartRequest(id, "train-a"), AsRequest(bad)});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kInvalidArgument,
                                 AllOf(HasSubstr("step 0"), HasSubstr("observation.image.data"))));
}

TEST_F(BadInputTest, ACorruptFrameAfterValidFramesIsRefusedNotStoredAsTheirShape) {
  // Valid 16x16 frames first, so that the ingest threads have decoded one;
  // then frames whose headers OpenCV cannot read. They were answered OK and
  // stored as 16x16x3, the previous frame's shape.
  auto stub = MakeStub(server_->address());
  const std::string good = Id();
  std::vector<v1::RecordRequest> requests = {StartRequest(good, "train-a")};
  for (int i = 0; i < 8; ++i) requests.push_back(AsRequest(client::SyntheticPngStep(good, 3, i, 16)));
  requests.push_back(EndRequest(good, 8));
  StreamResult ok = RunStream(*stub, requests);
  ASSERT_TRUE(ok.status.ok()) << ok.status.error_message();
  const std::vector<std::pair<v1::ImageEncoding, std::string>> corrupt = {
      {v1::IMAGE_ENCODING_PNG, PngHeaderClaiming(64, 48) + std::string(64, '\x5a')},
      {v1::IMAGE_ENCODING_PNG, PngHeaderClaiming(16, 16) + std::string(64, '\x5a')},
      {v1::IMAGE_ENCODING_JPEG, JpegHeaderClaiming(640, 480)},
  };
  for (const auto& [encoding, data] : corrupt) {
    const std::string id = Id();
    SCOPED_TRACE(id);
    v1::Step bad = client::SyntheticPngStep(id, 3, 0, 16);
    bad.mutable_observation()->mutable_image()->set_encoding(encoding);
    bad.mutable_observation()->mutable_image()->set_data(data);
    StreamResult r = RunStream(*stub, {StartRequest(id, "train-a"), AsRequest(bad), EndRequest(id, 1)});
    EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kInvalidArgument,
                                   AllOf(HasSubstr("step 0"), HasSubstr("does not decode"))));
    EXPECT_EQ(ReadAll(*stub, id).size(), 0u);
  }
}

TEST_F(BadInputTest, SixteenBitPngIsRefusedNamingItsBitDepth) {
  auto stub = MakeStub(server_->address());
  const std::string id = Id();
  v1::Step bad = client::SyntheticPngStep(id, 3, 0, 16);
  std::vector<uchar> png16;
  ASSERT_TRUE(cv::imencode(".png", cv::Mat(64, 64, CV_16UC4, cv::Scalar(1, 2, 3, 4)), png16));
  bad.mutable_observation()->mutable_image()->set_data(std::string(png16.begin(), png16.end()));
  StreamResult r = RunStream(*stub, {StartRequest(id, "train-a"), AsRequest(bad)});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kInvalidArgument,
                                 AllOf(HasSubstr("step 0"), HasSubstr("16-bit samples"))));
}

TEST_F(BadInputTest, AnUnparseableRequestEndsTheStreamWithInvalidArgument) {
  // A raw Record stream, so that bytes that are no RecordRequest can be
  // sent: 0a ff ff 03 opens field 1 (start) with a length of 65535 bytes
  // that never come. It ended the stream with OK, silently dropping the
  // step and the end after it.
  auto channel = grpc::CreateChannel(server_->address(), grpc::InsecureChannelCredentials());
  grpc::ClientContext context;
  context.set_deadline(In(30));
  std::unique_ptr<grpc::ClientReaderWriter<grpc::ByteBuffer, grpc::ByteBuffer>> stream(
      grpc::internal::ClientReaderWriterFactory<grpc::ByteBuffer, grpc::ByteBuffer>::Create(
          channel.get(),
          grpc::internal::RpcMethod("/metaadapt.v1.DemonstrationService/Record",
                                    grpc::internal::RpcMethod::BIDI_STREAMING),
          &context));
  const std::string id = Id();
  auto bytes_of = [](const v1::RecordRequest& request) {
    grpc::ByteBuffer buffer;
    bool own = false;
    EXPECT_TRUE(grpc::SerializationTraits<v1::RecordRequest>::Serialize(request, &buffer, &own).ok());
    return buffer;
  };
  const std::string junk("\x0a\xff\xff\x03", 4);
  grpc::Slice slice(junk);
  const std::vector<grpc::ByteBuffer> messages = {
      bytes_of(StartRequest(id, "train-a")), bytes_of(AsRequest(FeatureStep(id, 0))),
      grpc::ByteBuffer(&slice, 1), bytes_of(AsRequest(FeatureStep(id, 1))), bytes_of(EndRequest(id, 2))};
  for (const grpc::ByteBuffer& message : messages) {
    if (!stream->Write(message)) break;
  }
  stream->WritesDone();
  grpc::ByteBuffer ack;
  while (stream->Read(&ack)) {
  }
  const grpc::Status status = stream->Finish();
  EXPECT_THAT(status, StatusIs(absl::StatusCode::kInvalidArgument,
                               AllOf(HasSubstr("request 3"), HasSubstr("does not parse"))));
  // What came before it is stored; nothing after it.
  auto stub = MakeStub(server_->address());
  EXPECT_EQ(ReadAll(*stub, id).size(), 1u);
  grpc::ClientContext get_context;
  v1::GetEpisodeRequest get;
  get.set_episode_id(id);
  v1::GetEpisodeResponse episode;
  ASSERT_TRUE(stub->GetEpisode(&get_context, get, &episode).ok());
  EXPECT_FALSE(episode.episode().ended());
}

TEST_F(BadInputTest, ASecondStartOnTheSameStreamWithAnotherTrialIsAlreadyExists) {
  auto stub = MakeStub(server_->address());
  const std::string id = Id();
  StreamResult r = RunStream(*stub, {StartRequest(id, "train-a", 0), AsRequest(FeatureStep(id, 0)),
                                     StartRequest(id, "train-a", 2)});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kAlreadyExists,
                                 AllOf(HasSubstr(id), HasSubstr("trial 0"), HasSubstr("says 2"))));
  // The same answer as on a new stream, and the stored start is unchanged.
  StreamResult other = RunStream(*stub, {StartRequest(id, "train-a", 2)});
  EXPECT_EQ(other.status.error_code(), r.status.error_code());
  EXPECT_EQ(other.status.error_message(), r.status.error_message());
  grpc::ClientContext context;
  v1::GetEpisodeRequest get;
  get.set_episode_id(id);
  v1::GetEpisodeResponse episode;
  ASSERT_TRUE(stub->GetEpisode(&context, get, &episode).ok());
  EXPECT_EQ(episode.episode().trial(), 0);
}

TEST_F(BadInputTest, ImageOfAnotherSizeThanTheFirstFrameNamesBothSizes) {
  auto stub = MakeStub(server_->address());
  const std::string id = Id();
  StreamResult r = RunStream(*stub, {StartRequest(id, "train-a"),
                                     AsRequest(client::SyntheticPngStep(id, 1, 0, 64)),
                                     AsRequest(client::SyntheticPngStep(id, 1, 1, 32))});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kInvalidArgument,
                                 AllOf(HasSubstr("step 1"), HasSubstr("32x32x3"), HasSubstr("64x64x3"))));
}

TEST_F(BadInputTest, RawImageWithWrongByteCountIsRefused) {
  auto stub = MakeStub(server_->address());
  const std::string id = Id();
  v1::Step bad = FeatureStep(id, 0);
  v1::EncodedImage* image = bad.mutable_observation()->mutable_image();
  image->set_encoding(v1::IMAGE_ENCODING_RAW_RGB8);
  image->set_width(8);
  image->set_height(8);
  image->set_data(std::string(100, 'x'));
  StreamResult r = RunStream(*stub, {StartRequest(id, "train-a"), AsRequest(bad)});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kInvalidArgument,
                                 AllOf(HasSubstr("step 0"), HasSubstr("192 bytes"))));
}

TEST_F(BadInputTest, ExpertActionOutsideTheTasksActionCount) {
  auto stub = MakeStub(server_->address());
  const std::string id = Id();
  v1::Step bad = FeatureStep(id, 0);
  bad.set_expert_action(5);
  StreamResult r = RunStream(*stub, {StartRequest(id, "train-a"), AsRequest(bad)});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kInvalidArgument,
                                 AllOf(HasSubstr("step.expert_action 5"), HasSubstr("[0, 5)"))));
}

TEST_F(BadInputTest, NegativeAgentActionIsRefused) {
  auto stub = MakeStub(server_->address());
  const std::string id = Id();
  v1::Step bad = FeatureStep(id, 0);
  bad.set_agent_action(-1);
  StreamResult r = RunStream(*stub, {StartRequest(id, "train-a"), AsRequest(bad)});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("step.agent_action -1")));
}

TEST_F(BadInputTest, EmptyRequestIsRefused) {
  auto stub = MakeStub(server_->address());
  StreamResult r = RunStream(*stub, {v1::RecordRequest()});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("empty RecordRequest")));
}

TEST_F(BadInputTest, StepWithoutObservationIsRefused) {
  auto stub = MakeStub(server_->address());
  const std::string id = Id();
  v1::Step bad = FeatureStep(id, 0);
  bad.clear_observation();
  StreamResult r = RunStream(*stub, {StartRequest(id, "train-a"), AsRequest(bad)});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kInvalidArgument,
                                 AllOf(HasSubstr("step 0"), HasSubstr("observation: empty"))));
}

TEST_F(BadInputTest, OversizedMessageIsResourceExhaustedAndEarlierStepsStay) {
  auto stub = MakeStub(server_->address());
  const std::string id = Id();
  v1::Step big = FeatureStep(id, 1);
  v1::EncodedImage* image = big.mutable_observation()->mutable_image();
  image->set_encoding(v1::IMAGE_ENCODING_RAW_RGB8);
  image->set_width(300);
  image->set_height(300);
  image->set_data(std::string(300 * 300 * 3, 'x'));  // 270 KB > 256 KiB limit
  grpc::ClientContext context;
  context.set_deadline(In(30));
  auto stream = stub->Record(&context);
  ASSERT_TRUE(stream->Write(StartRequest(id, "train-a")));
  ASSERT_TRUE(stream->Write(AsRequest(FeatureStep(id, 0))));
  // Wait for the ack of step 0 before sending the oversized message.
  v1::RecordAck ack;
  int64_t committed = 0;
  for (int i = 0; i < 10 && committed < 1 && stream->Read(&ack); ++i) committed = ack.committed_steps();
  ASSERT_EQ(committed, 1);
  stream->Write(AsRequest(big));
  stream->WritesDone();
  while (stream->Read(&ack)) {
  }
  grpc::Status status = stream->Finish();
  // The refusal names the request, its size, the limit and the flag.
  EXPECT_THAT(status, StatusIs(absl::StatusCode::kResourceExhausted,
                               AllOf(HasSubstr("request 3"),
                                     HasSubstr(std::to_string(AsRequest(big).ByteSizeLong())),
                                     HasSubstr(std::to_string(kMaxMessageBytes)),
                                     HasSubstr("--max_message_bytes"))));
  EXPECT_EQ(ReadAll(*stub, id).size(), 1u);
}

TEST_F(BadInputTest, FeatureVectorWithNaNNamesTheValue) {
  auto stub = MakeStub(server_->address());
  const std::string id = Id();
  v1::Step bad = FeatureStep(id, 0);
  bad.mutable_observation()->mutable_features()->set_values(3, std::numeric_limits<float>::quiet_NaN());
  StreamResult r = RunStream(*stub, {StartRequest(id, "train-a"), AsRequest(bad)});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kInvalidArgument,
                                 AllOf(HasSubstr("step 0"), HasSubstr("values[3]"), HasSubstr("not finite"))));
}

TEST_F(BadInputTest, FeatureVectorWithInfinityIsRefused) {
  auto stub = MakeStub(server_->address());
  const std::string id = Id();
  v1::Step bad = FeatureStep(id, 1);
  bad.mutable_observation()->mutable_features()->set_values(0, -std::numeric_limits<float>::infinity());
  StreamResult r = RunStream(*stub, {StartRequest(id, "train-a"), AsRequest(FeatureStep(id, 0)),
                                     AsRequest(bad)});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kInvalidArgument,
                                 AllOf(HasSubstr("step 1"), HasSubstr("values[0]"))));
  EXPECT_EQ(ReadAll(*stub, id).size(), 1u);
}

TEST_F(BadInputTest, FeatureDimensionDifferentFromTheFirstStep) {
  auto stub = MakeStub(server_->address());
  const std::string id = Id();
  StreamResult r = RunStream(*stub, {StartRequest(id, "train-a"), AsRequest(FeatureStep(id, 0, 8)),
                                     AsRequest(FeatureStep(id, 1, 9))});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kInvalidArgument,
                                 AllOf(HasSubstr("step 1"), HasSubstr("dimension 9"), HasSubstr("dimension 8"))));
}

TEST_F(BadInputTest, ImageAfterFeatureStepsIsRefused) {
  auto stub = MakeStub(server_->address());
  const std::string id = Id();
  StreamResult r = RunStream(*stub, {StartRequest(id, "train-a"), AsRequest(FeatureStep(id, 0)),
                                     AsRequest(client::SyntheticPngStep(id, 1, 1))});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("first step fixed")));
}

TEST_F(BadInputTest, DuplicateTaskNameIsAlreadyExists) {
  auto stub = MakeStub(server_->address());
  grpc::Status status = CreateTask(*stub, "train-a", v1::SPLIT_TEST);
  EXPECT_THAT(status, StatusIs(absl::StatusCode::kAlreadyExists, HasSubstr("'train-a'")));
  // The original task is unchanged.
  grpc::ClientContext context;
  v1::GetTaskRequest request;
  request.set_name("train-a");
  v1::Task task;
  ASSERT_TRUE(stub->GetTask(&context, request, &task).ok());
  EXPECT_EQ(task.split(), v1::SPLIT_TRAIN);
}

TEST_F(BadInputTest, InvalidTaskFieldsNameTheField) {
  auto stub = MakeStub(server_->address());
  EXPECT_THAT(CreateTask(*stub, "bad name!", v1::SPLIT_TRAIN),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("task.name")));
  EXPECT_THAT(CreateTask(*stub, "fine", v1::SPLIT_UNSPECIFIED),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("task.split")));
  EXPECT_THAT(CreateTask(*stub, "fine", v1::SPLIT_TRAIN, 1),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("task.action_count")));
}

TEST_F(BadInputTest, EpisodeIdReusedForAnotherTaskIsAlreadyExists) {
  auto stub = MakeStub(server_->address());
  StreamResult r = RunStream(*stub, {StartRequest("survivor", "train-b")});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kAlreadyExists,
                                 AllOf(HasSubstr("start.episode_id"), HasSubstr("'train-a'"))));
}

TEST_F(BadInputTest, SameIndexWithOtherContentIsAlreadyExists) {
  auto stub = MakeStub(server_->address());
  v1::Step changed = (*survivor_steps_)[3];
  changed.set_expert_action((changed.expert_action() + 1) % 5);
  StreamResult r = RunStream(*stub, {StartRequest("survivor", "train-a"), AsRequest(changed)});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kAlreadyExists,
                                 AllOf(HasSubstr("step 3"), HasSubstr("different content"))));
}

TEST_F(BadInputTest, StepAfterTheEndIsFailedPrecondition) {
  auto stub = MakeStub(server_->address());
  StreamResult r = RunStream(*stub, {StartRequest("survivor", "train-a"),
                                     AsRequest(client::SyntheticPngStep("survivor", 7, 20))});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("has ended")));
}

TEST_F(BadInputTest, EndWithWrongStepCount) {
  auto stub = MakeStub(server_->address());
  const std::string id = Id();
  StreamResult r = RunStream(*stub, {StartRequest(id, "train-a"), AsRequest(FeatureStep(id, 0)),
                                     EndRequest(id, 5)});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kInvalidArgument,
                                 AllOf(HasSubstr("end.step_count"), HasSubstr("has 1 steps"))));
}

TEST_F(BadInputTest, OverrideEndWithoutStart) {
  auto stub = MakeStub(server_->address());
  const std::string id = Id();
  v1::RecordRequest end;
  end.mutable_override_event()->set_episode_id(id);
  end.mutable_override_event()->set_step_index(0);
  end.mutable_override_event()->set_kind(v1::OverrideEvent::KIND_END);
  StreamResult r = RunStream(*stub, {StartRequest(id, "train-a"), AsRequest(FeatureStep(id, 0)), end});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("without an open START")));
}

TEST_F(BadInputTest, OverrideAtAFutureStep) {
  auto stub = MakeStub(server_->address());
  const std::string id = Id();
  v1::RecordRequest start;
  start.mutable_override_event()->set_episode_id(id);
  start.mutable_override_event()->set_step_index(7);
  start.mutable_override_event()->set_kind(v1::OverrideEvent::KIND_START);
  StreamResult r = RunStream(*stub, {StartRequest(id, "train-a"), AsRequest(FeatureStep(id, 0)), start});
  EXPECT_THAT(r.status, StatusIs(absl::StatusCode::kInvalidArgument,
                                 HasSubstr("override_event.step_index: 7")));
}

TEST_F(BadInputTest, MalformedEpisodeIdAndSource) {
  auto stub = MakeStub(server_->address());
  EXPECT_THAT(RunStream(*stub, {StartRequest("has space", "train-a")}).status,
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("start.episode_id")));
  v1::RecordRequest no_source = StartRequest(Id(), "train-a");
  no_source.mutable_start()->set_source(v1::SOURCE_UNSPECIFIED);
  EXPECT_THAT(RunStream(*stub, {no_source}).status,
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("start.source")));
}

}  // namespace
}  // namespace metaadapt::testing

namespace metaadapt::testing {
namespace {

// The stream half-closes right after the bad request, so the refusal races
// the end of the stream: it must still be the stream's status, every time.
TEST_F(BadInputTest, ARefusalIsNeverReportedAsOkWhenTheClientHalfClosesAtOnce) {
  auto stub = MakeStub(server_->address());
  for (int i = 0; i < 100; ++i) {
    const std::string id = Id();
    v1::Step bad = FeatureStep(id, 0);
    bad.set_agent_action(-1);
    StreamResult r = RunStream(*stub, {StartRequest(id, "train-a"), AsRequest(bad)});
    ASSERT_EQ(r.status.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << "iteration " << i;
  }
}

}  // namespace
}  // namespace metaadapt::testing
