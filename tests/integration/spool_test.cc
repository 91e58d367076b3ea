// The Recorder's on-disk spool: what it holds and gives back after a
// reopen, its size bound (a full spool refuses steps and keeps what it
// has), its lock, and a Recorder that records with no server, is
// destroyed, and is taken up by a second Recorder on the same spool that
// finishes the episode against a real server: every step stored once, in
// order, byte for byte, and the spool empty afterwards.
#include <filesystem>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <google/protobuf/util/message_differencer.h>

#include "client/lib/recorder.h"
#include "client/lib/spool.h"
#include "client/lib/synthetic.h"
#include "tests/integration/integration_util.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::testing {
namespace {

using ::google::protobuf::util::MessageDifferencer;
using ::testing::HasSubstr;

v1::RecordRequest StepRequest(const std::string& episode, int64_t index) {
  v1::RecordRequest request;
  *request.mutable_step() = client::SyntheticPngStep(episode, 5, index);
  return request;
}

v1::OverrideEvent Override(const std::string& episode, int64_t step, v1::OverrideEvent::Kind kind,
                           const std::string& reason) {
  v1::OverrideEvent event;
  event.set_episode_id(episode);
  event.set_step_index(step);
  event.set_kind(kind);
  event.set_reason(reason);
  return event;
}

class SpoolTest : public ::testing::Test {
 protected:
  void SetUp() override { dir_ = MakeTempDir("metaadapt-spool"); }
  void TearDown() override { std::filesystem::remove_all(dir_); }
  std::string dir_;
};

TEST_F(SpoolTest, HoldsWhatWasAddedAcrossAReopenAndForgetsWhatWasAcknowledged) {
  const std::string path = dir_ + "/spool.sqlite";
  int64_t first_bytes = 0;
  {
    ASSERT_OK_AND_ASSIGN(auto spool, client::Spool::Open({.path = path}));
    ASSERT_OK(spool->AddEpisode(StartRequest("e1", "t").start()));
    for (int i = 0; i < 10; ++i) {
      const v1::RecordRequest step = StepRequest("e1", i);
      if (i == 0) first_bytes = static_cast<int64_t>(step.ByteSizeLong());
      ASSERT_OK(spool->Add(client::Spool::Kind::kStep, "e1", i, step).status());
    }
    v1::RecordRequest override_event;
    *override_event.mutable_override_event() = Override("e1", 3, v1::OverrideEvent::KIND_START, "operator");
    ASSERT_OK(spool->Add(client::Spool::Kind::kOverride, "e1", 0, override_event).status());
    // Steps 0..3 committed by the server.
    ASSERT_OK(spool->Acknowledge("e1", 4, 0, false));
    // A second client on the same spool is refused while this one holds it.
    EXPECT_THAT(client::Spool::Open({.path = path}).status(), StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("in use")));
  }
  ASSERT_OK_AND_ASSIGN(auto spool, client::Spool::Open({.path = path}));
  std::vector<client::Spool::Episode> episodes;
  std::vector<client::Spool::Message> messages;
  ASSERT_OK(spool->Load(&episodes, &messages));
  ASSERT_EQ(episodes.size(), 1u);
  EXPECT_EQ(episodes[0].start.episode_id(), "e1");
  EXPECT_EQ(episodes[0].steps_added, 10);  // the counters survive the acked rows
  EXPECT_EQ(episodes[0].overrides_added, 1);
  EXPECT_FALSE(episodes[0].end_added);
  ASSERT_EQ(messages.size(), 7u);
  for (int k = 0; k < 6; ++k) {
    EXPECT_EQ(messages[k].kind, client::Spool::Kind::kStep);
    EXPECT_EQ(messages[k].ordinal, 4 + k);
    ASSERT_OK_AND_ASSIGN(v1::RecordRequest back, spool->Read(messages[k].id));
    EXPECT_TRUE(MessageDifferencer::Equals(back, StepRequest("e1", 4 + k)));
  }
  EXPECT_EQ(messages[6].kind, client::Spool::Kind::kOverride);
  EXPECT_GT(spool->bytes(), 6 * first_bytes - 600);
  // The end acknowledged: nothing of the episode is left.
  ASSERT_OK(spool->Acknowledge("e1", 10, 1, true));
  EXPECT_EQ(spool->bytes(), 0);
  episodes.clear();
  messages.clear();
  ASSERT_OK(spool->Load(&episodes, &messages));
  EXPECT_TRUE(episodes.empty());
  EXPECT_TRUE(messages.empty());
}

TEST_F(SpoolTest, AFullSpoolRefusesStepsKeepsItsDataAndStillTakesTheEnd) {
  const std::string path = dir_ + "/spool.sqlite";
  const int64_t step_bytes = static_cast<int64_t>(StepRequest("e1", 0).ByteSizeLong());
  // Room for three steps of this size, not four.
  ASSERT_OK_AND_ASSIGN(auto spool, client::Spool::Open({.path = path, .max_bytes = 3 * step_bytes + step_bytes / 2}));
  ASSERT_OK(spool->AddEpisode(StartRequest("e1", "t").start()));
  for (int i = 0; i < 3; ++i) ASSERT_OK(spool->Add(client::Spool::Kind::kStep, "e1", i, StepRequest("e1", i)).status());
  const absl::StatusOr<int64_t> refused = spool->Add(client::Spool::Kind::kStep, "e1", 3, StepRequest("e1", 3));
  EXPECT_THAT(refused.status(), StatusIs(absl::StatusCode::kResourceExhausted, HasSubstr(path)));
  EXPECT_THAT(refused.status().message(), HasSubstr(absl::StrCat("of ", spool->max_bytes(), " bytes")));
  EXPECT_EQ(spool->refused(), 1);
  v1::RecordRequest end;
  end.mutable_end()->set_episode_id("e1");
  end.mutable_end()->set_step_count(3);
  ASSERT_OK(spool->Add(client::Spool::Kind::kEnd, "e1", 0, end).status());
  std::vector<client::Spool::Episode> episodes;
  std::vector<client::Spool::Message> messages;
  ASSERT_OK(spool->Load(&episodes, &messages));
  ASSERT_EQ(messages.size(), 4u);  // the three oldest steps and the end
  EXPECT_EQ(episodes[0].steps_added, 3);
  EXPECT_TRUE(episodes[0].end_added);
  // Room again once the server has acknowledged some.
  ASSERT_OK(spool->Acknowledge("e1", 2, 0, false));
  ASSERT_OK(spool->AddEpisode(StartRequest("e2", "t").start()));
  EXPECT_OK(spool->Add(client::Spool::Kind::kStep, "e2", 0, StepRequest("e2", 0)).status());
}

class SpooledRecorderTest : public LiveServerTest {
 protected:
  SpooledRecorderTest() : LiveServerTest("metaadapt-spooled") {}
  void SetUp() override {
    LiveServerTest::SetUp();
    ASSERT_TRUE(CreateTask(*demos_, "train", v1::SPLIT_TRAIN).ok());
  }
};

TEST_F(SpooledRecorderTest, ASecondRecorderTakesUpTheSpoolAndFinishesTheEpisode) {
  const std::string spool = dir_ + "/robot-spool.sqlite";
  std::vector<v1::Step> sent;
  {
    // No server at this address: everything stays in the spool. The memory
    // bound (8) is far below what is added: spooled steps do not count.
    client::RecorderOptions options;
    options.target = "127.0.0.1:1";
    options.max_unacked = 8;
    options.spool.path = spool;
    ASSERT_OK_AND_ASSIGN(auto recorder, client::Recorder::Create(options));
    ASSERT_OK(recorder->StartEpisode(StartRequest("robot-1", "train").start()));
    for (int i = 0; i < 200; ++i) {
      sent.push_back(client::SyntheticPngStep("robot-1", 5, i));
      ASSERT_OK(recorder->AddStep(sent.back()));
    }
    ASSERT_OK(recorder->AddOverride(Override("robot-1", 120, v1::OverrideEvent::KIND_START, "operator")));
    EXPECT_GT(recorder->spooled_bytes(), 0);
    EXPECT_THAT(recorder->Close(absl::Milliseconds(200)), StatusIs(absl::StatusCode::kDeadlineExceeded, ::testing::_));
  }
  client::RecorderOptions options;
  options.target = server_->address();
  options.spool.path = spool;
  ASSERT_OK_AND_ASSIGN(auto recorder, client::Recorder::Create(options));
  ASSERT_THAT(recorder->recovered(), ::testing::ElementsAre("robot-1"));
  const std::optional<client::EpisodeAdded> added = recorder->Added("robot-1");
  ASSERT_TRUE(added.has_value());
  EXPECT_EQ(added->steps, 200);
  EXPECT_EQ(added->overrides, 1);
  EXPECT_FALSE(added->ended);
  // The episode goes on where the first recorder stopped.
  EXPECT_THAT(recorder->AddStep(client::SyntheticPngStep("robot-1", 5, 0)),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("step.index: expected 200")));
  for (int i = 200; i < 300; ++i) {
    sent.push_back(client::SyntheticPngStep("robot-1", 5, i));
    ASSERT_OK(recorder->AddStep(sent.back()));
  }
  ASSERT_OK(recorder->AddOverride(Override("robot-1", 150, v1::OverrideEvent::KIND_END, "")));
  ASSERT_OK(recorder->EndEpisode("robot-1"));
  ASSERT_OK(recorder->Close(absl::Seconds(60)));

  grpc::Status status;
  const std::vector<v1::Step> got = ReadAll(*demos_, "robot-1", &status);
  ASSERT_TRUE(status.ok()) << status.error_message();
  ASSERT_EQ(got.size(), sent.size());
  for (size_t i = 0; i < got.size(); ++i) {
    ASSERT_TRUE(MessageDifferencer::Equals(got[i], sent[i])) << "step " << i;
  }
  grpc::ClientContext context;
  v1::GetEpisodeRequest request;
  request.set_episode_id("robot-1");
  request.set_include_overrides(true);
  v1::GetEpisodeResponse response;
  ASSERT_TRUE(demos_->GetEpisode(&context, request, &response).ok());
  EXPECT_TRUE(response.episode().ended());
  ASSERT_EQ(response.overrides_size(), 2);
  EXPECT_EQ(response.overrides(0).step_index(), 120);
  EXPECT_EQ(response.overrides(1).step_index(), 150);
  // Everything acknowledged: the spool is empty.
  recorder.reset();
  ASSERT_OK_AND_ASSIGN(auto left, client::Spool::Open({.path = spool}));
  std::vector<client::Spool::Episode> episodes;
  std::vector<client::Spool::Message> messages;
  ASSERT_OK(left->Load(&episodes, &messages));
  EXPECT_TRUE(episodes.empty());
  EXPECT_TRUE(messages.empty());
  EXPECT_EQ(left->bytes(), 0);
}

TEST_F(SpooledRecorderTest, AStepRefusedByAFullSpoolLeavesTheRecordingGoing) {
  client::RecorderOptions options;
  options.target = "127.0.0.1:1";
  options.spool.path = dir_ + "/robot-spool.sqlite";
  options.spool.max_bytes = 2 * static_cast<int64_t>(client::SyntheticPngStep("e", 5, 0).ByteSizeLong()) + 64;
  ASSERT_OK_AND_ASSIGN(auto recorder, client::Recorder::Create(options));
  ASSERT_OK(recorder->StartEpisode(StartRequest("e", "train").start()));
  ASSERT_OK(recorder->AddStep(client::SyntheticPngStep("e", 5, 0)));
  ASSERT_OK(recorder->AddStep(client::SyntheticPngStep("e", 5, 1)));
  EXPECT_THAT(recorder->AddStep(client::SyntheticPngStep("e", 5, 2)),
              StatusIs(absl::StatusCode::kResourceExhausted, HasSubstr("full")));
  // Nothing was counted for the refused step; the episode ends at two.
  EXPECT_EQ(recorder->Added("e")->steps, 2);
  EXPECT_OK(recorder->status());
  EXPECT_OK(recorder->EndEpisode("e"));
  EXPECT_EQ(recorder->Added("e")->ended, true);
  // No server: the close gives up on the upload, the spool keeps it.
  EXPECT_THAT(recorder->Close(absl::Milliseconds(100)), StatusIs(absl::StatusCode::kDeadlineExceeded, ::testing::_));
}

}  // namespace
}  // namespace metaadapt::testing
