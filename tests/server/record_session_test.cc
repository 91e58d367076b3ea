// RecordSession without gRPC: a real Store on a temporary file, a sink that
// collects acks. Covers the validation rules and the ack protocol.
#include "server/service/record_session.h"

#include <filesystem>
#include <future>
#include <chrono>
#include <limits>
#include <thread>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "common/thread_pool.h"
#include "common/sqlite/sqlite.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::service {
namespace {

using ::metaadapt::testing::StatusIs;
using ::testing::AllOf;
using ::testing::HasSubstr;

class CollectingSink : public RecordSession::Sink {
 public:
  void OnAck(const v1::RecordAck& ack) override {
    absl::MutexLock lock(&mu_);
    acks_.push_back(ack);
  }
  void OnFailed(const absl::Status& status) override {
    absl::MutexLock lock(&mu_);
    failure_ = status;
  }
  void OnProgress() override {
    absl::MutexLock lock(&mu_);
    ++idle_;
  }
  std::vector<v1::RecordAck> acks() {
    absl::MutexLock lock(&mu_);
    return acks_;
  }
  absl::Status failure() {
    absl::MutexLock lock(&mu_);
    return failure_;
  }
  v1::RecordAck last() {
    absl::MutexLock lock(&mu_);
    return acks_.empty() ? v1::RecordAck() : acks_.back();
  }

 private:
  absl::Mutex mu_;
  std::vector<v1::RecordAck> acks_;
  absl::Status failure_;
  int idle_ = 0;
};

class RecordSessionTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = metaadapt::testing::MakeTempDir("metaadapt-session");
    storage::StoreOptions options;
    options.path = dir_ + "/db.sqlite";
    store_ = storage::Store::Open(options).value();
    registry_ = std::make_unique<EpisodeRegistry>(store_.get());
    CreateTask("t", v1::SPLIT_TRAIN, 5);
    CreateTask("u", v1::SPLIT_TEST, 3);
    session_ = NewSession(&sink_);
  }
  void TearDown() override {
    for (auto& s : sessions_) {
      s->Close();
      s->SetSink(nullptr);
    }
    sessions_.clear();
    registry_.reset();
    store_.reset();
    std::filesystem::remove_all(dir_);
  }

  std::shared_ptr<RecordSession> NewSession(CollectingSink* sink, ThreadPool* pool = nullptr) {
    auto session = std::make_shared<RecordSession>(store_.get(), registry_.get(), pool, RecordLimits{});
    session->SetSink(sink);
    sessions_.push_back(session);
    return session;
  }

  void CreateTask(const std::string& name, v1::Split split, int actions) {
    v1::Task task;
    task.set_name(name);
    task.set_split(split);
    task.set_action_count(actions);
    std::promise<absl::Status> done;
    store_->CreateTask(task, [&](absl::StatusOr<v1::Task> t) { done.set_value(t.status()); });
    ASSERT_OK(done.get_future().get());
  }

  static v1::RecordRequest Start(const std::string& id, const std::string& task) {
    v1::RecordRequest r;
    r.mutable_start()->set_episode_id(id);
    r.mutable_start()->set_task(task);
    r.mutable_start()->set_source(v1::SOURCE_AGENT);
    return r;
  }
  static v1::RecordRequest Step(const std::string& id, int64_t index, int dim = 4, int action = 1) {
    v1::RecordRequest r;
    v1::Step* s = r.mutable_step();
    s->set_episode_id(id);
    s->set_index(index);
    for (int i = 0; i < dim; ++i) s->mutable_observation()->mutable_features()->add_values(i + index);
    s->set_expert_action(action);
    return r;
  }
  static v1::RecordRequest Override(const std::string& id, int64_t step, v1::OverrideEvent::Kind kind,
                                    const std::string& reason = "on_grass") {
    v1::RecordRequest r;
    r.mutable_override_event()->set_episode_id(id);
    r.mutable_override_event()->set_step_index(step);
    r.mutable_override_event()->set_kind(kind);
    r.mutable_override_event()->set_reason(reason);
    return r;
  }
  static v1::RecordRequest End(const std::string& id, int64_t count) {
    v1::RecordRequest r;
    r.mutable_end()->set_episode_id(id);
    r.mutable_end()->set_step_count(count);
    return r;
  }
  void Drain() { ASSERT_OK(store_->Flush()); }

  // Waits (bounded) until a session has applied every submitted request
  // and every write it queued has completed.
  static bool Settled(const RecordSession& session) {
    for (int i = 0; i < 3000; ++i) {
      if (session.in_flight() == 0 && session.pending() == 0) return true;
      std::this_thread::sleep_for(std::chrono::milliseconds(10));
    }
    return false;
  }

  // A sink for a second session. The fixture owns it: acks of writes still
  // committing when a test body returns reach it until TearDown detaches
  // the sessions (a sink local to the test body would be gone by then).
  CollectingSink& AnotherSink() { return *extra_sinks_.emplace_back(std::make_unique<CollectingSink>()); }

  std::string dir_;
  std::unique_ptr<storage::Store> store_;
  std::unique_ptr<EpisodeRegistry> registry_;
  CollectingSink sink_;
  std::vector<std::unique_ptr<CollectingSink>> extra_sinks_;  // outlive sessions_'s callbacks
  std::shared_ptr<RecordSession> session_;
  std::vector<std::shared_ptr<RecordSession>> sessions_;
};

TEST_F(RecordSessionTest, AcksCountOnlyCommittedStepsAndArriveInOrder) {
  ASSERT_OK(session_->Handle(Start("e", "t")));
  for (int i = 0; i < 5; ++i) ASSERT_OK(session_->Handle(Step("e", i)));
  ASSERT_OK(session_->Handle(End("e", 5)));
  Drain();
  std::vector<v1::RecordAck> acks = session_ ? sink_.acks() : std::vector<v1::RecordAck>();
  ASSERT_EQ(acks.size(), 7u);  // start, five steps, end
  for (size_t i = 1; i < acks.size(); ++i) {
    EXPECT_GE(acks[i].committed_steps(), acks[i - 1].committed_steps());
  }
  EXPECT_EQ(acks.back().committed_steps(), 5);
  EXPECT_TRUE(acks.back().ended());
  EXPECT_EQ(session_->pending(), 0);
  // What the acks claim is what the file holds.
  auto steps = store_->ReadSteps("e", 0, 100, false);
  ASSERT_OK(steps);
  EXPECT_EQ(steps->size(), 5u);
}

TEST_F(RecordSessionTest, IdenticalResendOnAnotherStreamIsAcceptedAndNotStored) {
  ASSERT_OK(session_->Handle(Start("e", "t")));
  for (int i = 0; i < 3; ++i) ASSERT_OK(session_->Handle(Step("e", i)));
  Drain();
  CollectingSink& other_sink = AnotherSink();
  auto other = NewSession(&other_sink);
  ASSERT_OK(other->Handle(Start("e", "t")));
  Drain();
  EXPECT_EQ(other_sink.last().committed_steps(), 3);  // the resume point
  ASSERT_OK(other->Handle(Step("e", 1)));             // a resend
  ASSERT_OK(other->Handle(Step("e", 3)));
  Drain();
  EXPECT_EQ(other_sink.last().committed_steps(), 4);
  EXPECT_EQ(store_->ReadSteps("e", 0, 100, true)->size(), 4u);
  EXPECT_THAT(other->Handle(Step("e", 2, 4, 3)),
              StatusIs(absl::StatusCode::kAlreadyExists, AllOf(HasSubstr("step 2"), HasSubstr("different content"))));
}

TEST_F(RecordSessionTest, ResendIsRecognisedAfterTheStoreIsReopened) {
  ASSERT_OK(session_->Handle(Start("e", "t")));
  ASSERT_OK(session_->Handle(Step("e", 0)));
  ASSERT_OK(session_->Handle(Step("e", 1)));
  Drain();
  session_->Close();
  session_->SetSink(nullptr);
  sessions_.clear();
  session_.reset();
  registry_.reset();
  store_.reset();
  storage::StoreOptions options;
  options.path = dir_ + "/db.sqlite";
  store_ = storage::Store::Open(options).value();
  registry_ = std::make_unique<EpisodeRegistry>(store_.get());
  CollectingSink& sink = AnotherSink();
  auto session = NewSession(&sink);
  ASSERT_OK(session->Handle(Start("e", "t")));
  ASSERT_OK(session->Handle(Step("e", 1)));  // the content hash survived the reopen
  EXPECT_THAT(session->Handle(Step("e", 0, 4, 4)), StatusIs(absl::StatusCode::kAlreadyExists, HasSubstr("step 0")));
}

TEST_F(RecordSessionTest, GapsAreRefusedWithExpectedAndReceived) {
  ASSERT_OK(session_->Handle(Start("e", "t")));
  ASSERT_OK(session_->Handle(Step("e", 0)));
  EXPECT_THAT(session_->Handle(Step("e", 2)),
              StatusIs(absl::StatusCode::kInvalidArgument, AllOf(HasSubstr("expected step 1"), HasSubstr("received 2"))));
  EXPECT_THAT(session_->Handle(Step("e", -1)),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("negative")));
}

// Defect: step keys hold the index in 24 bits, and nothing checked it at
// ingest (an index past it was refused only as a gap, without the limit).
TEST_F(RecordSessionTest, AStepIndexAboveTheKeysLimitIsRefusedNamingTheLimit) {
  ASSERT_OK(session_->Handle(Start("e", "t")));
  EXPECT_THAT(session_->Handle(Step("e", int64_t{1} << 24)),
              StatusIs(absl::StatusCode::kInvalidArgument,
                       AllOf(HasSubstr("step.index"), HasSubstr("limit of 16777215"))));
  ASSERT_OK(session_->Handle(Step("e", 0)));  // the episode is unharmed
}

TEST_F(RecordSessionTest, ActionsAreCheckedAgainstTheirTasksActionCount) {
  ASSERT_OK(session_->Handle(Start("small", "u")));  // 3 actions
  EXPECT_THAT(session_->Handle(Step("small", 0, 4, 3)),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("outside [0, 3)")));
  ASSERT_OK(session_->Handle(Step("small", 0, 4, 2)));
}

TEST_F(RecordSessionTest, FeatureVectorsMustBeFiniteAndKeepTheirDimension) {
  ASSERT_OK(session_->Handle(Start("e", "t")));
  v1::RecordRequest nan = Step("e", 0);
  nan.mutable_step()->mutable_observation()->mutable_features()->set_values(
      2, std::numeric_limits<float>::infinity());
  EXPECT_THAT(session_->Handle(nan), StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("values[2]")));
  ASSERT_OK(session_->Handle(Step("e", 0, 4)));
  EXPECT_THAT(session_->Handle(Step("e", 1, 5)),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("dimension 4")));
}

TEST_F(RecordSessionTest, OverridesAlternateAndResendsAreIdempotent) {
  ASSERT_OK(session_->Handle(Start("e", "t")));
  ASSERT_OK(session_->Handle(Step("e", 0)));
  ASSERT_OK(session_->Handle(Override("e", 1, v1::OverrideEvent::KIND_START)));  // at the next step
  EXPECT_THAT(session_->Handle(Override("e", 1, v1::OverrideEvent::KIND_START, "other")),
              StatusIs(absl::StatusCode::kAlreadyExists, HasSubstr("reason 'on_grass'")));
  ASSERT_OK(session_->Handle(Override("e", 1, v1::OverrideEvent::KIND_START)));  // identical: fine
  EXPECT_THAT(session_->Handle(Override("e", 1, v1::OverrideEvent::KIND_START, "on_grass")), absl::OkStatus());
  ASSERT_OK(session_->Handle(Step("e", 1)));
  EXPECT_THAT(session_->Handle(Override("e", 0, v1::OverrideEvent::KIND_END)),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("precedes its START")));
  ASSERT_OK(session_->Handle(Override("e", 2, v1::OverrideEvent::KIND_END)));
  EXPECT_THAT(session_->Handle(Override("e", 2, v1::OverrideEvent::KIND_END, "x")),
              StatusIs(absl::StatusCode::kAlreadyExists, HasSubstr("KIND_END")));
  Drain();
  EXPECT_EQ(sink_.last().committed_overrides(), 2);
  EXPECT_EQ(store_->GetOverrides("e")->size(), 2u);
}

TEST_F(RecordSessionTest, TheEndFixesTheStepCount) {
  ASSERT_OK(session_->Handle(Start("e", "t")));
  ASSERT_OK(session_->Handle(Step("e", 0)));
  EXPECT_THAT(session_->Handle(End("e", 2)), StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("has 1 steps")));
  ASSERT_OK(session_->Handle(End("e", 1)));
  ASSERT_OK(session_->Handle(End("e", 1)));  // resent end
  EXPECT_THAT(session_->Handle(Step("e", 1)), StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("ended")));
  EXPECT_THAT(session_->Handle(Override("e", 1, v1::OverrideEvent::KIND_START)),
              StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("ended")));
  ASSERT_OK(session_->Handle(Step("e", 0)));  // a resend of a stored step is still fine
}

TEST_F(RecordSessionTest, StartsMustMatchAnExistingEpisode) {
  ASSERT_OK(session_->Handle(Start("e", "t")));
  CollectingSink& other_sink = AnotherSink();
  auto other = NewSession(&other_sink);
  EXPECT_THAT(other->Handle(Start("e", "u")),
              StatusIs(absl::StatusCode::kAlreadyExists, AllOf(HasSubstr("task 't'"), HasSubstr("'u'"))));
  v1::RecordRequest trial = Start("e", "t");
  trial.mutable_start()->set_trial(3);
  EXPECT_THAT(other->Handle(trial), StatusIs(absl::StatusCode::kAlreadyExists, HasSubstr("trial 0")));
  EXPECT_THAT(other->Handle(Start("e", "missing")), StatusIs(absl::StatusCode::kNotFound, HasSubstr("missing")));
}

TEST_F(RecordSessionTest, ASecondStartOnTheSameStreamGetsTheAnswerANewStreamWould) {
  // Only the task was compared on the same stream: another trial, source,
  // policy version or labels were accepted and the stored start kept.
  ASSERT_OK(session_->Handle(Start("e", "t")));
  ASSERT_OK(session_->Handle(Start("e", "t")));  // identical: the resume point, fine
  v1::RecordRequest trial = Start("e", "t");
  trial.mutable_start()->set_trial(3);
  EXPECT_THAT(session_->Handle(trial),
              StatusIs(absl::StatusCode::kAlreadyExists, AllOf(HasSubstr("trial 0"), HasSubstr("says 3"))));
  v1::RecordRequest source = Start("e", "t");
  source.mutable_start()->set_source(v1::SOURCE_HUMAN);
  EXPECT_THAT(session_->Handle(source),
              StatusIs(absl::StatusCode::kAlreadyExists, HasSubstr("source SOURCE_AGENT")));
  v1::RecordRequest policy = Start("e", "t");
  policy.mutable_start()->set_policy_version(7);
  EXPECT_THAT(session_->Handle(policy),
              StatusIs(absl::StatusCode::kAlreadyExists, HasSubstr("policy_version")));
  v1::RecordRequest labels = Start("e", "t");
  (*labels.mutable_start()->mutable_labels())["weather"] = "rain";
  EXPECT_THAT(session_->Handle(labels), StatusIs(absl::StatusCode::kAlreadyExists, HasSubstr("labels")));
  EXPECT_THAT(session_->Handle(Start("e", "u")),
              StatusIs(absl::StatusCode::kAlreadyExists, HasSubstr("task 't'")));
}

TEST_F(RecordSessionTest, StepBatchesBehaveAsSingleSteps) {
  ASSERT_OK(session_->Handle(Start("e", "t")));
  v1::RecordRequest batch;
  for (int i = 0; i < 3; ++i) *batch.mutable_steps()->add_steps() = Step("e", i).step();
  *batch.mutable_steps()->add_steps() = Step("e", 5).step();  // a gap inside the batch
  EXPECT_THAT(session_->Handle(batch), StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("expected step 3")));
  Drain();
  EXPECT_EQ(sink_.last().committed_steps(), 3);  // those before the bad one are kept
  EXPECT_THAT(session_->Handle(v1::RecordRequest()), StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("empty")));
  v1::RecordRequest empty_batch;
  empty_batch.mutable_steps();
  EXPECT_THAT(session_->Handle(empty_batch), StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("StepBatch")));
}

TEST_F(RecordSessionTest, DeleteWaitsUntilNoStreamWritesTheEpisode) {
  ASSERT_OK(session_->Handle(Start("e", "t")));
  ASSERT_OK(session_->Handle(Step("e", 0)));
  Drain();
  std::promise<absl::StatusOr<v1::DeleteEpisodeResponse>> refused;
  registry_->Delete("e", [&](absl::StatusOr<v1::DeleteEpisodeResponse> r) { refused.set_value(r); });
  EXPECT_THAT(refused.get_future().get(), StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("open Record stream")));
  session_->Close();
  std::promise<absl::StatusOr<v1::DeleteEpisodeResponse>> deleted;
  registry_->Delete("e", [&](absl::StatusOr<v1::DeleteEpisodeResponse> r) { deleted.set_value(r); });
  absl::StatusOr<v1::DeleteEpisodeResponse> result = deleted.get_future().get();
  ASSERT_OK(result);
  EXPECT_EQ(result->deleted_steps(), 1);
  EXPECT_THAT(store_->GetEpisode("e"), StatusIs(absl::StatusCode::kNotFound, HasSubstr("'e'")));
}

// A write that fails poisons its episode, and the stream ends with the
// failure. A request that the stream applies before that failure reaches
// it is refused with the same cause and code, so that the stream's status
// names the cause whichever comes first (seen in DiskTest: a full disk
// ended a stream as UNAVAILABLE "deleted or a write failed" instead of
// RESOURCE_EXHAUSTED).
TEST_F(RecordSessionTest, RequestsAfterAFailedWriteAreRefusedWithItsCause) {
  ASSERT_OK(session_->Handle(Start("e", "t")));
  ASSERT_OK(session_->Handle(Step("e", 0)));
  Drain();
  {
    auto db = storage::Database::Open(dir_ + "/db.sqlite", storage::OpenOptions());
    ASSERT_OK(db);
    ASSERT_OK((*db)->Exec("CREATE TRIGGER refuse_step BEFORE INSERT ON steps WHEN NEW.idx = 1 "
                          "BEGIN SELECT RAISE(ABORT, 'refused by the test'); END"));
  }
  ASSERT_OK(session_->Handle(Step("e", 1)));  // accepted; its write fails
  EXPECT_FALSE(store_->Flush().ok());
  const absl::Status failure = sink_.failure();
  ASSERT_THAT(failure, StatusIs(absl::StatusCode::kUnavailable,
                                AllOf(HasSubstr("episode 'e': write failed"), HasSubstr("refused by the test"))));
  EXPECT_THAT(session_->Handle(Step("e", 2)),
              StatusIs(failure.code(), AllOf(HasSubstr("step 2 of episode 'e'"), HasSubstr(failure.message()))));
  EXPECT_THAT(session_->Handle(Override("e", 1, v1::OverrideEvent::KIND_START)),
              StatusIs(failure.code(), HasSubstr(failure.message())));
  EXPECT_THAT(session_->Handle(End("e", 2)), StatusIs(failure.code(), HasSubstr(failure.message())));
  EXPECT_EQ(store_->ReadSteps("e", 0, 10, true)->size(), 1u);
}

// The asynchronous sequencer on a real pool: requests prevalidate on four
// threads in any order and are applied, written and acknowledged in the
// order submitted.
TEST_F(RecordSessionTest, SubmittedRequestsApplyInOrderWhateverThePoolFinishesFirst) {
  ThreadPool pool(4, "session-test");
  CollectingSink& sink = AnotherSink();
  auto session = NewSession(&sink, &pool);
  constexpr int kSteps = 300;
  session->Submit(std::make_unique<v1::RecordRequest>(Start("async", "t")));
  for (int i = 0; i < kSteps; ++i) session->Submit(std::make_unique<v1::RecordRequest>(Step("async", i)));
  session->Submit(std::make_unique<v1::RecordRequest>(End("async", kSteps)));
  session->SubmitClose();
  ASSERT_TRUE(Settled(*session));
  EXPECT_OK(sink.failure());
  const std::vector<v1::RecordAck> acks = sink.acks();
  ASSERT_FALSE(acks.empty());
  int64_t last = -1;
  for (const v1::RecordAck& ack : acks) {
    EXPECT_GE(ack.committed_steps(), last) << "acks in order";
    last = ack.committed_steps();
  }
  EXPECT_EQ(acks.back().committed_steps(), kSteps);
  EXPECT_TRUE(acks.back().ended());
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Step> stored, store_->ReadSteps("async", 0, kSteps + 1, false));
  ASSERT_EQ(stored.size(), static_cast<size_t>(kSteps));
  for (int i = 0; i < kSteps; ++i) {
    ASSERT_EQ(stored[i].index(), i);
    EXPECT_EQ(stored[i].observation().features().values(0), static_cast<float>(i));
  }
}

TEST_F(RecordSessionTest, ASubmittedBadRequestEndsTheSessionAndKeepsWhatCameBefore) {
  ThreadPool pool(4, "session-test");
  CollectingSink& sink = AnotherSink();
  auto session = NewSession(&sink, &pool);
  session->Submit(std::make_unique<v1::RecordRequest>(Start("cut", "t")));
  for (int i = 0; i < 50; ++i) session->Submit(std::make_unique<v1::RecordRequest>(Step("cut", i)));
  session->Submit(std::make_unique<v1::RecordRequest>(Step("cut", 50, 4, 9)));  // action 9 of 5
  for (int i = 51; i < 80; ++i) session->Submit(std::make_unique<v1::RecordRequest>(Step("cut", i)));
  session->SubmitClose();
  ASSERT_TRUE(Settled(*session));
  EXPECT_THAT(sink.failure(), StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("step 50")));
  ASSERT_OK(store_->Flush());
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Step> stored, store_->ReadSteps("cut", 0, 100, true));
  EXPECT_EQ(stored.size(), 50u) << "the steps before the bad one, none after";
}

}  // namespace
}  // namespace metaadapt::service
