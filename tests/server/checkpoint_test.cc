// The Store's checkpoints: on a thread of their own, so that commits (and
// every client's acks) never wait for the database file's flush, with the
// WAL still bounded under continuous writes. A VFS that can hold that flush
// (tests/testing/sync_gate_vfs.h) stands for a disk whose flush takes long.
#include <chrono>
#include <filesystem>
#include <future>
#include <memory>
#include <string>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "absl/strings/str_cat.h"
#include "absl/time/clock.h"
#include "common/observation.h"
#include "server/storage/store.h"
#include "tests/server/store_fixture.h"
#include "tests/testing/status_matchers.h"
#include "tests/testing/sync_gate_vfs.h"

namespace metaadapt::storage {
namespace {

using namespace ::metaadapt::storage::testing;  // NOLINT: the fixture's helpers
using ::metaadapt::testing::SyncGate;

// A 64x64 raw frame: 12 KiB, some six pages of WAL per step with the
// row's overflow pages and the index.
v1::Step FrameStep(const std::string& key, int64_t index) {
  v1::Step step = Step(key, index, static_cast<int32_t>(index % 5), std::nullopt, true);
  *step.mutable_observation()->mutable_image() = MakeRawRgb8(TestRgb(64, 64, static_cast<int>(index)));
  return step;
}

class CheckpointTest : public StoreTest {
 protected:
  void SetUp() override {
    gate_ = &SyncGate::Install();  // before the fixture's first connection
    StoreTest::SetUp();
  }
  void TearDown() override {
    gate_->Release();  // the Store's last checkpoint flushes too
    gate_->SetDelay(absl::ZeroDuration());
    StoreTest::TearDown();
  }

  // Reopens with a small checkpoint threshold, and an episode to write to.
  void Open(bool background, int wal_cap_pages = 16000) {
    options_.checkpoint_wal_pages = 8;
    options_.wal_cap_pages = wal_cap_pages;
    options_.background_checkpoint = background;
    ASSERT_OK(Reopen());
    ASSERT_OK(CreateTask("track", v1::SPLIT_TRAIN));
    ASSERT_OK_AND_ASSIGN(episode_, CreateEpisode("ep-1", "track"));
  }

  // Queues step `index`; the future is its ack.
  std::future<absl::Status> Send(int64_t index) {
    auto promise = std::make_shared<std::promise<absl::Status>>();
    std::future<absl::Status> ack = promise->get_future();
    store_->InsertSteps({RowOf(FrameStep("ep-1", index), episode_, index == 0)},
                        [promise](const absl::Status& s) { promise->set_value(s); });
    return ack;
  }

  static bool Acked(std::future<absl::Status>& ack, std::chrono::seconds within) {
    return ack.wait_for(within) == std::future_status::ready;
  }

  int64_t StoredSteps() {
    absl::StatusOr<std::vector<v1::Step>> steps = store_->ReadSteps("ep-1", 0, 1'000'000, true);
    EXPECT_TRUE(steps.ok()) << steps.status();
    return steps.ok() ? static_cast<int64_t>(steps->size()) : -1;
  }

  int64_t WalBytes() const {
    std::error_code ec;
    const auto size = std::filesystem::file_size(options_.path + "-wal", ec);
    return ec ? 0 : static_cast<int64_t>(size);
  }

  SyncGate* gate_ = nullptr;
  int64_t episode_ = 0;
};

TEST_F(CheckpointTest, CommitsGoOnWhileACheckpointWaitsForTheDisk) {
  Open(/*background=*/true);
  gate_->Hold();
  // Write until a checkpoint reaches the database file's flush and waits
  // there; every step before it is acked as it goes.
  int64_t sent = 0;
  while (sent < 200 && !gate_->AwaitWaiting(absl::ZeroDuration())) {
    std::future<absl::Status> ack = Send(sent++);
    ASSERT_TRUE(Acked(ack, std::chrono::seconds(30))) << "step " << sent - 1;
    ASSERT_OK(ack.get());
  }
  ASSERT_TRUE(gate_->AwaitWaiting(absl::Seconds(30))) << "no checkpoint reached the flush after " << sent
                                                      << " steps";
  // With that checkpoint held in its flush, 100 more steps commit, each
  // acked (bounded, so that a stall fails rather than hangs).
  for (int k = 0; k < 100; ++k) {
    std::future<absl::Status> ack = Send(sent++);
    ASSERT_TRUE(Acked(ack, std::chrono::seconds(30)))
        << "step " << sent - 1 << " waited for the held checkpoint";
    ASSERT_OK(ack.get());
  }
  EXPECT_TRUE(gate_->AwaitWaiting(absl::ZeroDuration())) << "the checkpoint is still held";
  EXPECT_EQ(StoredSteps(), sent);
  gate_->Release();
  ASSERT_OK(store_->Flush());
  // The held checkpoint finishes once released, and is counted.
  for (int i = 0; i < 300 && store_->writer_stats().checkpoint_ms.count() == 0; ++i) {
    absl::SleepFor(absl::Milliseconds(100));
  }
  const WriterStats stats = store_->writer_stats();
  EXPECT_GE(stats.checkpoint_ms.count(), 1);
  EXPECT_EQ(stats.checkpoint_failures, 0);
}

// The baseline, and the stall the test above rules out: with SQLite's own
// automatic checkpoint, the commit that crosses the threshold runs the
// checkpoint, and its ack waits for the flush.
TEST_F(CheckpointTest, TheAutomaticCheckpointHoldsTheCommitThatRunsIt) {
  Open(/*background=*/false);
  gate_->Hold();
  int64_t sent = 0;
  std::future<absl::Status> stuck;
  while (sent < 200) {
    std::future<absl::Status> ack = Send(sent++);
    if (!Acked(ack, std::chrono::seconds(2))) {
      stuck = std::move(ack);
      break;
    }
    ASSERT_OK(ack.get());
  }
  ASSERT_TRUE(stuck.valid()) << "no commit waited in " << sent << " steps";
  EXPECT_TRUE(gate_->AwaitWaiting(absl::ZeroDuration())) << "the waiting commit is in the flush";
  gate_->Release();
  ASSERT_TRUE(Acked(stuck, std::chrono::seconds(30)));
  EXPECT_OK(stuck.get());
  EXPECT_EQ(StoredSteps(), sent);
  EXPECT_EQ(store_->writer_stats().checkpoint_ms.count(), 0) << "no checkpointer thread";
}

// Under writes that never pause, checkpoints beside the writer alone would
// never let the WAL start over: it would grow with everything written. The
// RESTART checkpoints at the cap keep it near the cap.
TEST_F(CheckpointTest, TheWalStaysBoundedUnderContinuousWrites) {
  options_.max_batch_ops = 64;  // about 200 pages per transaction
  Open(/*background=*/true, /*wal_cap_pages=*/128);
  // A slow flush, so that each checkpoint overlaps many commits.
  gate_->SetDelay(absl::Milliseconds(5));
  constexpr int kSteps = 3000;  // about 37 MB of frames
  std::vector<std::future<absl::Status>> acks;
  acks.reserve(kSteps);
  for (int i = 0; i < kSteps; ++i) acks.push_back(Send(i));
  for (int i = 0; i < kSteps; ++i) {
    ASSERT_TRUE(Acked(acks[i], std::chrono::seconds(120))) << "step " << i;
    ASSERT_OK(acks[i].get());
  }
  const int64_t written = kSteps * 64 * 64 * 3;
  // The WAL file keeps its largest size: its high-water mark. It passes
  // the cap (0.5 MB) by what the writer commits while the checkpointer is
  // busy with a checkpoint beside it: some MB here, at the writer's full
  // speed, and more when both run under ThreadSanitizer (9.7 MB of 36.9 MB
  // written was seen there). Without the restarts it would be more than
  // everything written, so half of it tells bounded from unbounded.
  EXPECT_LT(WalBytes(), written / 2) << "written " << written;
  // Each transaction takes the WAL past this small cap, so most
  // checkpoints here are restarts.
  EXPECT_GE(store_->writer_stats().restart_checkpoint_ms.count(), 1);
  EXPECT_EQ(StoredSteps(), kSteps);
}

// A reader that stays in the WAL (a training job's long read) makes the
// RESTART at the cap give up after its short wait, and ingest goes on past
// the cap; once the reader has left, a later RESTART starts the WAL over.
TEST_F(CheckpointTest, ALongReadDefersTheRestartAndIngestGoesOn) {
  Open(/*background=*/true, /*wal_cap_pages=*/128);
  std::unique_ptr<Database> reader = RawDatabase();
  ASSERT_NE(reader, nullptr);
  {
    ASSERT_OK_AND_ASSIGN(ReadTransaction snapshot, ReadTransaction::Begin(*reader));
    ASSERT_OK(reader->QueryInt("SELECT COUNT(*) FROM steps"));  // takes the snapshot
    for (int64_t i = 0; i < 100; ++i) {
      std::future<absl::Status> ack = Send(i);
      ASSERT_TRUE(Acked(ack, std::chrono::seconds(30))) << "step " << i;
      ASSERT_OK(ack.get());
    }
    EXPECT_GT(WalBytes(), 32 + 128 * (4096 + 24)) << "past the cap";
    EXPECT_EQ(store_->writer_stats().restart_checkpoint_ms.count(), 0) << "no restart while the read stays";
  }
  // The read is over: within the backoff and a few commits, the WAL starts
  // over (bounded: 20 s).
  int64_t next = 100;
  for (int i = 0; i < 400 && store_->writer_stats().restart_checkpoint_ms.count() == 0; ++i) {
    std::future<absl::Status> ack = Send(next++);
    ASSERT_OK(ack.get());
    absl::SleepFor(absl::Milliseconds(50));
  }
  EXPECT_GE(store_->writer_stats().restart_checkpoint_ms.count(), 1);
  EXPECT_EQ(StoredSteps(), next);
}

// What is committed reads back whole after the Store closes (its last
// checkpoint folds the WAL in) and opens again, with checkpoints having run
// on both threads meanwhile.
TEST_F(CheckpointTest, EverythingCommittedReadsBackAfterReopening) {
  Open(/*background=*/true);
  constexpr int kSteps = 600;
  std::vector<std::future<absl::Status>> acks;
  for (int i = 0; i < kSteps; ++i) acks.push_back(Send(i));
  for (auto& ack : acks) ASSERT_OK(ack.get());
  store_.reset();
  EXPECT_EQ(WalBytes(), 0) << "the close folded the WAL in";
  ASSERT_OK(Reopen());
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Step> steps, store_->ReadSteps("ep-1", 0, kSteps, false));
  ASSERT_EQ(steps.size(), static_cast<size_t>(kSteps));
  for (int i = 0; i < kSteps; i += 97) {
    SCOPED_TRACE(i);
    ExpectSameMessage(steps[i], FrameStep("ep-1", i));
  }
  std::unique_ptr<Database> raw = RawDatabase();
  ASSERT_NE(raw, nullptr);
  ASSERT_OK_AND_ASSIGN(StatementLease check, raw->Prepare("PRAGMA integrity_check"));
  ASSERT_OK_AND_ASSIGN(bool row, check->Step());
  ASSERT_TRUE(row);
  EXPECT_EQ(check->ColumnText(0), "ok");
}

}  // namespace
}  // namespace metaadapt::storage
