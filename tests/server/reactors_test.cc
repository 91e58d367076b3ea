// The rules of the server streams (service/reactors.h' StreamState), event
// by event, as the reactors apply them.
#include "server/service/reactors.h"

#include <string>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

namespace metaadapt::service {
namespace {

using State = StreamState<std::string>;
using Kind = State::Action::Kind;

std::string Written(const State::Action& action) {
  EXPECT_EQ(action.kind, Kind::kWrite);
  return action.message != nullptr ? *action.message : "";
}

// Defect: PushWriter (WatchPolicy, job streams) ignored a cancel that came
// while a write was in flight if that write then succeeded with nothing
// queued: the stream never finished, and its watcher lingered.
TEST(StreamStateTest, ACancelDuringAWriteThatSucceedsFinishesThePushStream) {
  State push(/*newest_only=*/true, /*hold_until_end=*/false);
  EXPECT_EQ(Written(push.Push("policy v1")), "policy v1");
  EXPECT_EQ(push.Cancel().kind, Kind::kNone);  // a write is in flight
  const State::Action after = push.WriteDone(/*ok=*/true);
  EXPECT_EQ(after.kind, Kind::kFinish);
  EXPECT_EQ(after.status.code(), absl::StatusCode::kCancelled);
  EXPECT_TRUE(push.finished());
  EXPECT_EQ(push.Push("policy v2").kind, Kind::kNone);
}

TEST(StreamStateTest, ACancelDuringAWriteThatSucceedsFinishesTheQueueStream) {
  State queue(/*newest_only=*/false, /*hold_until_end=*/true);
  EXPECT_EQ(Written(queue.Push("a")), "a");
  EXPECT_EQ(queue.Push("b").kind, Kind::kNone);
  EXPECT_EQ(queue.End(absl::OkStatus()).kind, Kind::kNone);
  EXPECT_EQ(queue.Cancel().kind, Kind::kNone);
  const State::Action after = queue.WriteDone(true);
  EXPECT_EQ(after.kind, Kind::kFinish);
  EXPECT_EQ(after.status.code(), absl::StatusCode::kCancelled);
}

TEST(StreamStateTest, AnIdlePushStreamFinishesAtTheCancel) {
  State push(true, false);
  const State::Action cancelled = push.Cancel();
  EXPECT_EQ(cancelled.kind, Kind::kFinish);
  EXPECT_EQ(cancelled.status.code(), absl::StatusCode::kCancelled);
}

TEST(StreamStateTest, AQueueStreamCancelledBeforeItsMessagesWaitsForThemToFinish) {
  // Its producer holds the reactor until End(): finishing earlier would let
  // gRPC delete it under the producer.
  State queue(false, true);
  EXPECT_EQ(queue.Cancel().kind, Kind::kNone);
  EXPECT_EQ(queue.Push("states").kind, Kind::kNone);  // nothing is written after a cancel
  const State::Action end = queue.End(absl::OkStatus());
  EXPECT_EQ(end.kind, Kind::kFinish);
  EXPECT_EQ(end.status.code(), absl::StatusCode::kCancelled);
}

TEST(StreamStateTest, NewestOnlyKeepsTheLastQueuedMessageAndTheEndComesAfterIt) {
  State push(true, false);
  EXPECT_EQ(Written(push.Push("1")), "1");
  EXPECT_EQ(push.Push("2").kind, Kind::kNone);
  EXPECT_EQ(push.Push("3").kind, Kind::kNone);
  EXPECT_EQ(push.End(absl::NotFoundError("job failed")).kind, Kind::kNone);
  EXPECT_EQ(push.Push("after the end").kind, Kind::kNone);
  EXPECT_EQ(Written(push.WriteDone(true)), "3");
  const State::Action end = push.WriteDone(true);
  EXPECT_EQ(end.kind, Kind::kFinish);
  EXPECT_EQ(end.status.code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(end.status.message(), "job failed");
}

TEST(StreamStateTest, EveryMessageModeWritesAllInOrderThenTheStatus) {
  State queue(false, true);
  EXPECT_EQ(Written(queue.Push("a")), "a");
  EXPECT_EQ(queue.Push("b").kind, Kind::kNone);
  EXPECT_EQ(queue.Push("c").kind, Kind::kNone);
  EXPECT_EQ(queue.End(absl::OkStatus()).kind, Kind::kNone);
  EXPECT_EQ(queue.End(absl::InternalError("a second end")).kind, Kind::kNone);
  EXPECT_EQ(Written(queue.WriteDone(true)), "b");
  EXPECT_EQ(Written(queue.WriteDone(true)), "c");
  const State::Action end = queue.WriteDone(true);
  EXPECT_EQ(end.kind, Kind::kFinish);
  EXPECT_TRUE(end.status.ok());
}

TEST(StreamStateTest, AFailedWriteFinishesCancelledAndDropsTheRest) {
  State queue(false, false);
  EXPECT_EQ(Written(queue.Push("a")), "a");
  EXPECT_EQ(queue.Push("b").kind, Kind::kNone);
  const State::Action failed = queue.WriteDone(false);
  EXPECT_EQ(failed.kind, Kind::kFinish);
  EXPECT_EQ(failed.status.code(), absl::StatusCode::kCancelled);
  EXPECT_EQ(queue.End(absl::OkStatus()).kind, Kind::kNone);
}

}  // namespace
}  // namespace metaadapt::service
