// The Store: queued writes applied by one writer thread in batches (group
// commit), reads on pooled reader connections.
#include "server/storage/store.h"

#include <sys/stat.h>
#include <unistd.h>

#include <atomic>
#include <bit>
#include <cstring>
#include <filesystem>
#include <future>
#include <limits>
#include <memory>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include <gmock/gmock.h>
#include <google/protobuf/util/message_differencer.h>
#include <gtest/gtest.h>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "absl/strings/str_cat.h"
#include "absl/synchronization/notification.h"
#include "common/hash.h"
#include "common/observation.h"
#include "common/sqlite/backup.h"
#include "server/storage/schema.h"
#include "common/sqlite/sqlite.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"
#include "tests/server/store_fixture.h"

namespace metaadapt::storage {
namespace {

using namespace ::metaadapt::storage::testing;  // NOLINT: the fixture's helpers
using ::metaadapt::testing::StatusIs;
using ::testing::AllOf;
using ::testing::ElementsAre;
using ::testing::HasSubstr;

// ---- tasks ----

// Demonstrations and token hashes are the owner's alone: the database, its
// -wal and -shm, the lock file and a backup are created 0600 even under a
// umask of 0 (SQLite alone makes them 0644 & ~umask).
TEST_F(StoreTest, TheDatabaseItsWalShmLockAndBackupsAreOwnerOnlyWhateverTheUmask) {
  store_.reset();
  const mode_t old_umask = ::umask(0);
  options_.path = dir_ + "/private.db";
  const absl::Status opened = Reopen();
  const absl::Status created = opened.ok() ? CreateTask("night", v1::SPLIT_TEST).status() : opened;
  absl::StatusOr<BackupResult> backup = BackupDatabase(options_.path, dir_ + "/backup.db");
  ::umask(old_umask);  // before any ASSERT can return
  ASSERT_OK(created);
  ASSERT_OK(backup.status());
  for (const std::string suffix : {"", "-wal", "-shm", ".lock"}) {
    std::error_code ec;
    const auto perms = std::filesystem::status(options_.path + suffix, ec).permissions();
    ASSERT_FALSE(ec) << options_.path << suffix << ": " << ec.message();
    EXPECT_EQ(perms, std::filesystem::perms::owner_read | std::filesystem::perms::owner_write)
        << suffix << ": mode " << std::oct << static_cast<int>(perms);
  }
  EXPECT_EQ(std::filesystem::status(dir_ + "/backup.db").permissions(),
            std::filesystem::perms::owner_read | std::filesystem::perms::owner_write);
}

TEST_F(StoreTest, CreatedTaskIsFoundWithItsFields) {
  ASSERT_OK_AND_ASSIGN(v1::Task created, CreateTask("night-track", v1::SPLIT_TRAIN, 7));
  EXPECT_EQ(created.name(), "night-track");
  EXPECT_GT(created.create_time().seconds(), 0);
  ASSERT_OK_AND_ASSIGN(TaskRecord found, store_->FindTask("night-track"));
  EXPECT_GT(found.id, 0);
  ExpectSameMessage(found.task, created);
  EXPECT_EQ(found.task.split(), v1::SPLIT_TRAIN);
  EXPECT_EQ(found.task.action_count(), 7);
  EXPECT_EQ(found.task.labels().at("theme"), "night-track");
}

TEST_F(StoreTest, UnknownTaskIsNotFound) {
  EXPECT_THAT(store_->FindTask("nope"), StatusIs(absl::StatusCode::kNotFound, HasSubstr("'nope'")));
}

TEST_F(StoreTest, ListTasksFiltersBySplitInNameOrder) {
  ASSERT_OK(CreateTask("b-train", v1::SPLIT_TRAIN));
  ASSERT_OK(CreateTask("c-test", v1::SPLIT_TEST));
  ASSERT_OK(CreateTask("a-train", v1::SPLIT_TRAIN));
  ASSERT_OK(CreateTask("0-test", v1::SPLIT_TEST));
  auto names = [](const std::vector<v1::Task>& tasks) {
    std::vector<std::string> out;
    for (const v1::Task& t : tasks) out.push_back(t.name());
    return out;
  };
  EXPECT_THAT(names(store_->ListTasks(v1::SPLIT_UNSPECIFIED)),
              ElementsAre("0-test", "a-train", "b-train", "c-test"));
  EXPECT_THAT(names(store_->ListTasks(v1::SPLIT_TRAIN)), ElementsAre("a-train", "b-train"));
  EXPECT_THAT(names(store_->ListTasks(v1::SPLIT_TEST)), ElementsAre("0-test", "c-test"));
}

TEST_F(StoreTest, DuplicateTaskNameIsAlreadyExistsAndKeepsTheFirst) {
  ASSERT_OK(CreateTask("track", v1::SPLIT_TRAIN, 5));
  EXPECT_THAT(CreateTask("track", v1::SPLIT_TEST, 9),
              StatusIs(absl::StatusCode::kAlreadyExists, HasSubstr("task.name: a task named 'track'")));
  ASSERT_OK_AND_ASSIGN(TaskRecord found, store_->FindTask("track"));
  EXPECT_EQ(found.task.split(), v1::SPLIT_TRAIN);
  EXPECT_EQ(found.task.action_count(), 5);
  EXPECT_EQ(store_->ListTasks(v1::SPLIT_UNSPECIFIED).size(), 1u);
}

// ---- episodes, steps, overrides ----

TEST_F(StoreTest, AllocatedEpisodeIdsStartAtOneAndIncrease) {
  EXPECT_EQ(store_->AllocateEpisodeId(), 1);
  EXPECT_EQ(store_->AllocateEpisodeId(), 2);
  EXPECT_EQ(store_->AllocateEpisodeId(), 3);
}

TEST_F(StoreTest, UnknownEpisodeLoadsAsNothing) {
  ASSERT_OK_AND_ASSIGN(std::optional<EpisodeSnapshot> snapshot, store_->LoadEpisode("nope"));
  EXPECT_FALSE(snapshot.has_value());
  EXPECT_THAT(store_->GetEpisode("nope"), StatusIs(absl::StatusCode::kNotFound, HasSubstr("'nope'")));
}

TEST_F(StoreTest, LoadEpisodeReturnsShapeHashesOverridesInOrderAndEnded) {
  ASSERT_OK(CreateTask("track", v1::SPLIT_TRAIN));
  ASSERT_OK_AND_ASSIGN(int64_t id, CreateEpisode("ep-1", "track"));
  const std::vector<v1::Step> steps = ImageSteps("ep-1");
  // Hashes over the whole uint64 range: the column is a signed INTEGER.
  const std::vector<uint64_t> hashes = {0xFFFFFFFFFFFFFFFFULL, 0x8000000000000000ULL, 0, 1,
                                        0x7FFFFFFFFFFFFFFFULL};
  for (size_t i = 0; i < steps.size(); ++i) {
    StepRow row = RowOf(steps[i], id, i == 0);
    row.content_hash = hashes[i];
    ASSERT_OK(Await([&](Store::Done done) { store_->InsertSteps({std::move(row)}, std::move(done)); }));
  }
  // Received in this order; deliberately not sorted by step or kind.
  const std::vector<v1::OverrideEvent> events = {
      Override("ep-1", 3, v1::OverrideEvent::KIND_START, "on_grass"),
      Override("ep-1", 4, v1::OverrideEvent::KIND_END, "operator"),
      Override("ep-1", 1, v1::OverrideEvent::KIND_START, "heading_error"),
  };
  for (const v1::OverrideEvent& event : events) ASSERT_OK(WriteOverride(id, event));
  ASSERT_OK_AND_ASSIGN(std::optional<EpisodeSnapshot> open, store_->LoadEpisode("ep-1"));
  ASSERT_TRUE(open.has_value());
  EXPECT_FALSE(open->ended);
  ASSERT_OK(End(id, 5));

  ASSERT_OK_AND_ASSIGN(std::optional<EpisodeSnapshot> snapshot, store_->LoadEpisode("ep-1"));
  ASSERT_TRUE(snapshot.has_value());
  EXPECT_EQ(snapshot->id, id);
  EXPECT_EQ(snapshot->task.task.name(), "track");
  EXPECT_EQ(snapshot->start.episode_id(), "ep-1");
  EXPECT_EQ(snapshot->start.task(), "track");
  EXPECT_EQ(snapshot->start.trial(), 3);
  EXPECT_EQ(snapshot->start.source(), v1::SOURCE_AGENT);
  EXPECT_EQ(snapshot->start.policy_version(), 12);
  EXPECT_EQ(snapshot->start.labels().at("driver"), "dagger");
  ASSERT_TRUE(snapshot->shape.has_value());
  EXPECT_EQ(snapshot->shape->kind, ObsKind::kPng);
  EXPECT_EQ(snapshot->shape->width, 8);
  EXPECT_EQ(snapshot->shape->height, 6);
  EXPECT_EQ(snapshot->shape->channels, 3);
  EXPECT_EQ(snapshot->step_hashes, hashes);
  ASSERT_EQ(snapshot->overrides.size(), events.size());
  for (size_t i = 0; i < events.size(); ++i) ExpectSameMessage(snapshot->overrides[i], events[i]);
  EXPECT_TRUE(snapshot->ended);

  ASSERT_OK_AND_ASSIGN(std::vector<v1::OverrideEvent> overrides, store_->GetOverrides("ep-1"));
  ASSERT_EQ(overrides.size(), events.size());
  for (size_t i = 0; i < events.size(); ++i) ExpectSameMessage(overrides[i], events[i]);
}

TEST_F(StoreTest, EpisodeWithoutStepsHasNoShape) {
  ASSERT_OK(CreateTask("track", v1::SPLIT_TRAIN));
  ASSERT_OK(CreateEpisode("ep-1", "track"));
  ASSERT_OK_AND_ASSIGN(std::optional<EpisodeSnapshot> snapshot, store_->LoadEpisode("ep-1"));
  ASSERT_TRUE(snapshot.has_value());
  EXPECT_FALSE(snapshot->shape.has_value());
  EXPECT_TRUE(snapshot->step_hashes.empty());
  EXPECT_FALSE(snapshot->ended);
}

TEST_F(StoreTest, GetEpisodeCountsStepsLabelsAndOverrides) {
  ASSERT_OK(CreateTask("track", v1::SPLIT_TEST));
  ASSERT_OK_AND_ASSIGN(int64_t id, CreateEpisode("ep-1", "track"));
  ASSERT_OK(WriteSteps(id, ImageSteps("ep-1")));  // 3 of 5 labelled
  ASSERT_OK(WriteOverride(id, Override("ep-1", 1, v1::OverrideEvent::KIND_START, "r")));
  ASSERT_OK_AND_ASSIGN(v1::Episode open, store_->GetEpisode("ep-1"));
  EXPECT_FALSE(open.ended());
  EXPECT_FALSE(open.has_end_time());
  ASSERT_OK(End(id, 5));
  ASSERT_OK_AND_ASSIGN(v1::Episode e, store_->GetEpisode("ep-1"));
  EXPECT_EQ(e.episode_id(), "ep-1");
  EXPECT_EQ(e.task(), "track");
  EXPECT_EQ(e.step_count(), 5);
  EXPECT_EQ(e.labeled_step_count(), 3);
  EXPECT_EQ(e.override_count(), 1);
  EXPECT_TRUE(e.ended());
  EXPECT_TRUE(e.has_end_time());
  EXPECT_EQ(e.observation_kind(), "image");
  EXPECT_EQ(e.width(), 8);
  EXPECT_EQ(e.height(), 6);
  EXPECT_EQ(e.channels(), 3);
  EXPECT_EQ(e.start_time().seconds(), 1'700'000'000);
  EXPECT_EQ(e.start_time().nanos(), 123'456'789);
}

TEST_F(StoreTest, ListEpisodesFiltersByTaskInIdOrder) {
  ASSERT_OK(CreateTask("a", v1::SPLIT_TRAIN));
  ASSERT_OK(CreateTask("b", v1::SPLIT_TRAIN));
  ASSERT_OK(CreateEpisode("a-2", "a", 5));
  ASSERT_OK(CreateEpisode("b-1", "b", 3));
  ASSERT_OK(CreateEpisode("a-1", "a", 4));
  auto keys = [](const std::vector<v1::Episode>& episodes) {
    std::vector<std::string> out;
    for (const v1::Episode& e : episodes) out.push_back(e.episode_id());
    return out;
  };
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Episode> all, store_->ListEpisodes(""));
  EXPECT_THAT(keys(all), ElementsAre("b-1", "a-1", "a-2"));
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Episode> of_a, store_->ListEpisodes("a"));
  EXPECT_THAT(keys(of_a), ElementsAre("a-1", "a-2"));
  EXPECT_THAT(store_->ListEpisodes("zzz"), StatusIs(absl::StatusCode::kNotFound, ::testing::_));
}

TEST_F(StoreTest, ReadStepsReturnsImageStepsExactlyAsWritten) {
  ASSERT_OK(CreateTask("track", v1::SPLIT_TRAIN));
  ASSERT_OK_AND_ASSIGN(int64_t id, CreateEpisode("ep-1", "track"));
  const std::vector<v1::Step> steps = ImageSteps("ep-1");
  ASSERT_OK(WriteSteps(id, steps));
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Step> read, store_->ReadSteps("ep-1", 0, 100, false));
  ExpectSameSteps(read, steps);
  // Presence, not just value: an unset action and an action of 0 differ.
  ASSERT_EQ(read.size(), 5u);
  EXPECT_FALSE(read[1].has_expert_action());
  EXPECT_TRUE(read[4].has_expert_action());
  EXPECT_TRUE(read[4].has_agent_action());
  EXPECT_EQ(read[1].observation().image().width(), 0);  // undeclared stays undeclared
}

TEST_F(StoreTest, ReadStepsReturnsFeatureVectorsBitExact) {
  ASSERT_OK(CreateTask("track", v1::SPLIT_TRAIN));
  ASSERT_OK_AND_ASSIGN(int64_t id, CreateEpisode("ep-1", "track"));
  const std::vector<v1::Step> steps = FeatureSteps("ep-1", 4);
  ASSERT_OK(WriteSteps(id, steps));
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Step> read, store_->ReadSteps("ep-1", 0, 100, false));
  ExpectSameSteps(read, steps);
  ASSERT_OK_AND_ASSIGN(std::optional<EpisodeSnapshot> snapshot, store_->LoadEpisode("ep-1"));
  ASSERT_TRUE(snapshot.has_value() && snapshot->shape.has_value());
  EXPECT_EQ(snapshot->shape->kind, ObsKind::kFeatures);
  EXPECT_EQ(snapshot->shape->feature_dim, 5);
}

TEST_F(StoreTest, ReadStepsPagesWithFromAndMaxSteps) {
  ASSERT_OK(CreateTask("track", v1::SPLIT_TRAIN));
  ASSERT_OK_AND_ASSIGN(int64_t id, CreateEpisode("ep-1", "track"));
  const std::vector<v1::Step> steps = FeatureSteps("ep-1", 7);
  ASSERT_OK(WriteSteps(id, steps));
  std::vector<v1::Step> paged;
  for (int64_t from = 0;; from += 3) {
    ASSERT_OK_AND_ASSIGN(std::vector<v1::Step> page, store_->ReadSteps("ep-1", from, 3, false));
    ASSERT_LE(page.size(), 3u);
    if (page.empty()) break;
    EXPECT_EQ(page.front().index(), from);
    paged.insert(paged.end(), page.begin(), page.end());
  }
  ExpectSameSteps(paged, steps);
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Step> middle, store_->ReadSteps("ep-1", 2, 2, false));
  ExpectSameSteps(middle, {steps[2], steps[3]});
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Step> past_end, store_->ReadSteps("ep-1", 7, 10, false));
  EXPECT_TRUE(past_end.empty());
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Step> none, store_->ReadSteps("ep-1", 0, 0, false));
  EXPECT_TRUE(none.empty());
}

TEST_F(StoreTest, ReadStepsCanSkipObservations) {
  ASSERT_OK(CreateTask("track", v1::SPLIT_TRAIN));
  ASSERT_OK_AND_ASSIGN(int64_t id, CreateEpisode("ep-1", "track"));
  const std::vector<v1::Step> steps = ImageSteps("ep-1");
  ASSERT_OK(WriteSteps(id, steps));
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Step> read, store_->ReadSteps("ep-1", 1, 3, true));
  ExpectSameSteps(read, WithoutObservations({steps[1], steps[2], steps[3]}));
  for (const v1::Step& step : read) EXPECT_FALSE(step.has_observation());
  // And the statement cache did not carry the flag over to the next read.
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Step> full, store_->ReadSteps("ep-1", 1, 1, false));
  ExpectSameSteps(full, {steps[1]});
}

TEST_F(StoreTest, ReadStepsKeepsEpisodesApart) {
  ASSERT_OK(CreateTask("track", v1::SPLIT_TRAIN));
  ASSERT_OK_AND_ASSIGN(int64_t one, CreateEpisode("ep-1", "track"));
  ASSERT_OK_AND_ASSIGN(int64_t two, CreateEpisode("ep-2", "track"));
  ASSERT_OK(WriteSteps(one, FeatureSteps("ep-1", 2)));
  ASSERT_OK(WriteSteps(two, FeatureSteps("ep-2", 3)));
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Step> read, store_->ReadSteps("ep-2", 0, 100, false));
  ExpectSameSteps(read, FeatureSteps("ep-2", 3));
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Step> unknown, store_->ReadSteps("nope", 0, 100, false));
  EXPECT_TRUE(unknown.empty());
}

// ---- the writer: batches, failures, barriers ----

TEST_F(StoreTest, WritesQueuedTogetherCommitInOneTransaction) {
  ASSERT_OK(CreateTask("track", v1::SPLIT_TRAIN));
  ASSERT_OK_AND_ASSIGN(int64_t id, CreateEpisode("ep-1", "track"));
  const std::vector<v1::Step> steps = FeatureSteps("ep-1", 20);
  std::shared_ptr<absl::Notification> release = BlockWriter();
  const WriterStats before = store_->writer_stats();
  std::atomic<int> ok{0};
  for (const v1::Step& step : steps) {
    store_->InsertSteps({RowOf(step, id, step.index() == 0)},
                       [&ok](const absl::Status& s) { ok += s.ok() ? 1 : 0; });
  }
  absl::Notification all_done;
  store_->AfterQueuedWrites([&all_done](const absl::Status&) { all_done.Notify(); });
  release->Notify();
  all_done.WaitForNotification();
  const WriterStats after = store_->writer_stats();
  EXPECT_EQ(ok.load(), 20);
  EXPECT_EQ(after.transactions - before.transactions, 1) << "20 steps and a barrier, one commit";
  EXPECT_EQ(after.committed_steps - before.committed_steps, 20);
}

TEST_F(StoreTest, DuplicateStepFailsAloneWhileTheRestOfItsBatchCommits) {
  ASSERT_OK(CreateTask("track", v1::SPLIT_TRAIN));
  ASSERT_OK_AND_ASSIGN(int64_t id, CreateEpisode("ep-1", "track"));
  const std::vector<v1::Step> steps = FeatureSteps("ep-1", 3);
  // The same (episode, index) as step 1 with other content, and claiming to
  // fix another shape: its UPDATE of the episode must be undone with it.
  v1::Step duplicate = FeatureStep("ep-1", 1, {9, 9, 9});
  StepRow duplicate_row = RowOf(duplicate, id, true);

  std::shared_ptr<absl::Notification> release = BlockWriter();
  const WriterStats before = store_->writer_stats();
  std::vector<std::promise<absl::Status>> results(5);
  auto report = [&results](int i) {
    return [&results, i](const absl::Status& s) { results[i].set_value(s); };
  };
  store_->InsertSteps({RowOf(steps[0], id, true)}, report(0));
  store_->InsertSteps({RowOf(steps[1], id, false)}, report(1));
  store_->InsertSteps({std::move(duplicate_row)}, report(2));
  store_->InsertSteps({RowOf(steps[2], id, false)}, report(3));
  store_->InsertOverride(id, Override("ep-1", 2, v1::OverrideEvent::KIND_START, "operator"), report(4));
  absl::Notification all_done;
  store_->AfterQueuedWrites([&all_done](const absl::Status&) { all_done.Notify(); });
  release->Notify();
  all_done.WaitForNotification();

  EXPECT_OK(results[0].get_future().get());
  EXPECT_OK(results[1].get_future().get());
  EXPECT_THAT(results[2].get_future().get(), StatusIs(absl::StatusCode::kAlreadyExists, ::testing::_));
  EXPECT_OK(results[3].get_future().get());
  EXPECT_OK(results[4].get_future().get());
  // The batch failed as a whole and was replayed op by op: one commit for
  // each good op and for the barrier.
  const WriterStats after = store_->writer_stats();
  EXPECT_EQ(after.transactions - before.transactions, 5);
  EXPECT_EQ(after.committed_steps - before.committed_steps, 3);

  ASSERT_OK_AND_ASSIGN(std::vector<v1::Step> read, store_->ReadSteps("ep-1", 0, 100, false));
  ExpectSameSteps(read, steps);  // the original step 1, not the duplicate
  ASSERT_OK_AND_ASSIGN(std::optional<EpisodeSnapshot> snapshot, store_->LoadEpisode("ep-1"));
  ASSERT_TRUE(snapshot.has_value() && snapshot->shape.has_value());
  EXPECT_EQ(snapshot->shape->feature_dim, 5) << "the failed step's shape update was kept";
  EXPECT_EQ(snapshot->overrides.size(), 1u);
}

TEST_F(StoreTest, StepOfAMissingEpisodeFailsWithoutHarmingOthers) {
  ASSERT_OK(CreateTask("track", v1::SPLIT_TRAIN));
  ASSERT_OK_AND_ASSIGN(int64_t id, CreateEpisode("ep-1", "track"));
  std::shared_ptr<absl::Notification> release = BlockWriter();
  std::promise<absl::Status> orphan, good;
  store_->InsertSteps({RowOf(FeatureStep("ghost", 0, {1}), 999, true)},
                     [&orphan](const absl::Status& s) { orphan.set_value(s); });
  store_->InsertSteps({RowOf(FeatureStep("ep-1", 0, {1}), id, true)},
                     [&good](const absl::Status& s) { good.set_value(s); });
  release->Notify();
  EXPECT_FALSE(orphan.get_future().get().ok()) << "a step of no episode was stored";
  EXPECT_OK(good.get_future().get());
  std::unique_ptr<Database> db = RawDatabase();
  ASSERT_NE(db, nullptr);
  ASSERT_OK_AND_ASSIGN(int64_t orphans, db->QueryInt("SELECT COUNT(*) FROM steps WHERE episode_id = 999"));
  EXPECT_EQ(orphans, 0);
}

TEST_F(StoreTest, FlushWaitsUntilQueuedWritesAreVisibleToReaders) {
  ASSERT_OK(CreateTask("track", v1::SPLIT_TRAIN));
  ASSERT_OK_AND_ASSIGN(int64_t id, CreateEpisode("ep-1", "track"));
  const std::vector<v1::Step> steps = FeatureSteps("ep-1", 300);
  std::shared_ptr<absl::Notification> release = BlockWriter();
  std::atomic<int> committed{0};
  for (const v1::Step& step : steps) {
    store_->InsertSteps({RowOf(step, id, step.index() == 0)},
                       [&committed](const absl::Status& s) { committed += s.ok() ? 1 : 0; });
  }
  std::atomic<bool> flushed{false};
  absl::Status flush_status;
  std::thread flusher([&] {
    flush_status = store_->Flush();
    flushed = true;
  });
  std::this_thread::sleep_for(std::chrono::milliseconds(50));
  EXPECT_FALSE(flushed.load()) << "Flush returned while writes were still queued";
  release->Notify();
  flusher.join();
  EXPECT_OK(flush_status);
  EXPECT_EQ(committed.load(), 300);
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Step> read, store_->ReadSteps("ep-1", 0, 1000, true));
  EXPECT_EQ(read.size(), 300u);
  ASSERT_OK_AND_ASSIGN(v1::Episode episode, store_->GetEpisode("ep-1"));
  EXPECT_EQ(episode.step_count(), 300);
}

TEST_F(StoreTest, FlushReportsTheFailureOfAnEarlierWrite) {
  // store.h: Flush "Returns the first error of those writes, if any."
  ASSERT_OK(CreateTask("track", v1::SPLIT_TRAIN));
  ASSERT_OK_AND_ASSIGN(int64_t id, CreateEpisode("ep-1", "track"));
  EXPECT_OK(store_->Flush());
  store_->InsertSteps({RowOf(FeatureStep("ep-1", 0, {1}), id, true)}, [](const absl::Status&) {});
  store_->InsertSteps({RowOf(FeatureStep("ep-1", 0, {2}), id, false)}, [](const absl::Status&) {});
  EXPECT_THAT(store_->Flush(), StatusIs(absl::StatusCode::kAlreadyExists, ::testing::_));
}

TEST_F(StoreTest, ConcurrentWritersAndReadersSeeContiguousSteps) {
  ASSERT_OK(CreateTask("track", v1::SPLIT_TRAIN));
  constexpr int kWriters = 4, kSteps = 150;
  std::vector<int64_t> ids;
  for (int w = 0; w < kWriters; ++w) {
    ASSERT_OK_AND_ASSIGN(int64_t id, CreateEpisode(absl::StrCat("ep-", w), "track"));
    ids.push_back(id);
  }
  std::atomic<int> failures{0};
  std::atomic<bool> done{false};
  std::vector<std::thread> threads;
  for (int w = 0; w < kWriters; ++w) {
    threads.emplace_back([&, w] {
      for (const v1::Step& step : FeatureSteps(absl::StrCat("ep-", w), kSteps)) {
        store_->InsertSteps({RowOf(step, ids[w], step.index() == 0)},
                           [&failures](const absl::Status& s) { failures += s.ok() ? 0 : 1; });
      }
    });
  }
  std::atomic<int> bad_reads{0};
  std::thread reader([&] {
    while (!done.load()) {
      for (int w = 0; w < kWriters; ++w) {
        absl::StatusOr<std::optional<EpisodeSnapshot>> snapshot =
            store_->LoadEpisode(absl::StrCat("ep-", w));  // DATA_LOSS on a gap
        if (!snapshot.ok() || !snapshot->has_value()) ++bad_reads;
      }
    }
  });
  for (std::thread& t : threads) t.join();
  ASSERT_OK(store_->Flush());
  done = true;
  reader.join();
  EXPECT_EQ(failures.load(), 0);
  EXPECT_EQ(bad_reads.load(), 0);
  for (int w = 0; w < kWriters; ++w) {
    ASSERT_OK_AND_ASSIGN(std::vector<v1::Step> read,
                         store_->ReadSteps(absl::StrCat("ep-", w), 0, 1000, false));
    ExpectSameSteps(read, FeatureSteps(absl::StrCat("ep-", w), kSteps));
  }
}

// ---- deletion and statistics ----

TEST_F(StoreTest, DeleteEpisodeRemovesItsStepsAndOverridesAndReportsTheCounts) {
  ASSERT_OK(CreateTask("track", v1::SPLIT_TRAIN));
  ASSERT_OK_AND_ASSIGN(int64_t doomed, CreateEpisode("doomed", "track"));
  ASSERT_OK_AND_ASSIGN(int64_t kept, CreateEpisode("kept", "track"));
  ASSERT_OK(WriteSteps(doomed, FeatureSteps("doomed", 3)));
  ASSERT_OK(WriteSteps(kept, FeatureSteps("kept", 2)));
  ASSERT_OK(WriteOverride(doomed, Override("doomed", 0, v1::OverrideEvent::KIND_START, "a")));
  ASSERT_OK(WriteOverride(doomed, Override("doomed", 2, v1::OverrideEvent::KIND_END, "b")));
  ASSERT_OK(WriteOverride(kept, Override("kept", 1, v1::OverrideEvent::KIND_START, "c")));

  ASSERT_OK_AND_ASSIGN(auto counts, Delete(doomed));
  EXPECT_EQ(counts.first, 3);   // steps
  EXPECT_EQ(counts.second, 2);  // overrides

  ASSERT_OK_AND_ASSIGN(std::optional<EpisodeSnapshot> gone, store_->LoadEpisode("doomed"));
  EXPECT_FALSE(gone.has_value());
  std::unique_ptr<Database> db = RawDatabase();
  ASSERT_NE(db, nullptr);
  auto count = [&](const std::string& sql) { return db->QueryInt(sql).value_or(-1); };
  EXPECT_EQ(count(absl::StrCat("SELECT COUNT(*) FROM steps WHERE episode_id = ", doomed)), 0);
  EXPECT_EQ(count(absl::StrCat("SELECT COUNT(*) FROM overrides WHERE episode_id = ", doomed)), 0);
  EXPECT_EQ(count(absl::StrCat("SELECT COUNT(*) FROM steps WHERE episode_id = ", kept)), 2);
  EXPECT_EQ(count(absl::StrCat("SELECT COUNT(*) FROM overrides WHERE episode_id = ", kept)), 1);
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Step> read, store_->ReadSteps("kept", 0, 100, false));
  ExpectSameSteps(read, FeatureSteps("kept", 2));

  EXPECT_THAT(Delete(doomed), StatusIs(absl::StatusCode::kNotFound, ::testing::_));
}

TEST_F(StoreTest, StatsCountPerTaskAndSplitWithTotals) {
  ASSERT_OK(CreateTask("train-a", v1::SPLIT_TRAIN));
  ASSERT_OK(CreateTask("train-b", v1::SPLIT_TRAIN));
  ASSERT_OK(CreateTask("test-c", v1::SPLIT_TEST));
  ASSERT_OK(CreateTask("empty-d", v1::SPLIT_TRAIN));
  // FeatureSteps labels the even steps.
  ASSERT_OK_AND_ASSIGN(int64_t a1, CreateEpisode("a1", "train-a"));
  ASSERT_OK_AND_ASSIGN(int64_t a2, CreateEpisode("a2", "train-a"));
  ASSERT_OK_AND_ASSIGN(int64_t b1, CreateEpisode("b1", "train-b"));
  ASSERT_OK_AND_ASSIGN(int64_t c1, CreateEpisode("c1", "test-c"));
  ASSERT_OK(WriteSteps(a1, FeatureSteps("a1", 3)));  // 2 labelled
  ASSERT_OK(WriteSteps(a2, FeatureSteps("a2", 2)));  // 1
  ASSERT_OK(WriteSteps(b1, FeatureSteps("b1", 4)));  // 2
  ASSERT_OK(WriteSteps(c1, FeatureSteps("c1", 1)));  // 1
  ASSERT_OK(WriteOverride(a2, Override("a2", 0, v1::OverrideEvent::KIND_START, "x")));
  for (int i = 0; i < 3; ++i) {
    ASSERT_OK(WriteOverride(c1, Override("c1", i, v1::OverrideEvent::KIND_START, "y")));
  }

  ASSERT_OK_AND_ASSIGN(v1::GetStatsResponse stats, store_->Stats());
  ASSERT_EQ(stats.tasks_size(), 4);
  auto expect_task = [&](int i, const std::string& name, v1::Split split, int64_t episodes,
                         int64_t steps, int64_t labeled, int64_t overrides) {
    SCOPED_TRACE(name);
    const v1::TaskStats& t = stats.tasks(i);
    EXPECT_EQ(t.task(), name);
    EXPECT_EQ(t.split(), split);
    EXPECT_EQ(t.episodes(), episodes);
    EXPECT_EQ(t.steps(), steps);
    EXPECT_EQ(t.labeled_steps(), labeled);
    EXPECT_EQ(t.overrides(), overrides);
  };
  expect_task(0, "empty-d", v1::SPLIT_TRAIN, 0, 0, 0, 0);
  expect_task(1, "test-c", v1::SPLIT_TEST, 1, 1, 1, 3);
  expect_task(2, "train-a", v1::SPLIT_TRAIN, 2, 5, 3, 1);
  expect_task(3, "train-b", v1::SPLIT_TRAIN, 1, 4, 2, 0);
  EXPECT_EQ(stats.train_steps(), 9);
  EXPECT_EQ(stats.test_steps(), 1);
  EXPECT_EQ(stats.committed_steps_since_start(), 10);
  // Each step was awaited alone: ten transactions of one step each. The
  // tasks, episodes and overrides are transactions too, but write no step:
  // the batching figure must not count them (it read 0.42 when it did).
  EXPECT_EQ(stats.step_transactions_since_start(), 10);
  EXPECT_GT(stats.write_transactions_since_start(), 10);
  EXPECT_DOUBLE_EQ(stats.mean_steps_per_transaction(), 1.0);
  EXPECT_GT(stats.database_bytes(), 0);
  EXPECT_GT(stats.server_start_time().seconds(), 0);

  ASSERT_OK(Delete(a1));
  ASSERT_OK_AND_ASSIGN(v1::GetStatsResponse after, store_->Stats());
  EXPECT_EQ(after.tasks(2).episodes(), 1);
  EXPECT_EQ(after.tasks(2).steps(), 2);
  EXPECT_EQ(after.train_steps(), 6);
}

// ---- the file across restarts ----

TEST_F(StoreTest, EverythingReadsBackIdenticallyAfterReopening) {
  ASSERT_OK(CreateTask("train-a", v1::SPLIT_TRAIN));
  ASSERT_OK(CreateTask("test-b", v1::SPLIT_TEST, 3));
  ASSERT_OK_AND_ASSIGN(int64_t e1, CreateEpisode("e1", "train-a"));
  ASSERT_OK_AND_ASSIGN(int64_t e2, CreateEpisode("e2", "test-b"));
  ASSERT_OK_AND_ASSIGN(int64_t e3, CreateEpisode("e3", "test-b", 10));  // ids need not be dense
  ASSERT_EQ(e1, 1);
  ASSERT_EQ(e2, 2);
  ASSERT_OK(WriteSteps(e1, ImageSteps("e1")));
  ASSERT_OK(WriteSteps(e2, FeatureSteps("e2", 6)));
  ASSERT_OK(WriteSteps(e3, FeatureSteps("e3", 1)));
  ASSERT_OK(WriteOverride(e1, Override("e1", 2, v1::OverrideEvent::KIND_START, "off_centreline")));
  ASSERT_OK(WriteOverride(e1, Override("e1", 3, v1::OverrideEvent::KIND_END, "operator")));
  ASSERT_OK(End(e1, 5));

  const std::vector<std::string> keys = {"e1", "e2", "e3"};
  auto capture = [&](Store& store) {
    struct Seen {
      std::vector<v1::Task> tasks;
      std::vector<TaskRecord> records;
      std::vector<v1::Episode> episodes;
      std::vector<EpisodeSnapshot> snapshots;
      std::vector<std::vector<v1::Step>> steps;
    } seen;
    seen.tasks = store.ListTasks(v1::SPLIT_UNSPECIFIED);
    for (const v1::Task& t : seen.tasks) seen.records.push_back(store.FindTask(t.name()).value());
    seen.episodes = store.ListEpisodes("").value();
    for (const std::string& key : keys) {
      seen.snapshots.push_back(store.LoadEpisode(key).value().value());
      seen.steps.push_back(store.ReadSteps(key, 0, 1000, false).value());
    }
    return seen;
  };
  const auto before = capture(*store_);

  store_.reset();
  // The destructor folds the WAL into the main file.
  EXPECT_EQ(std::filesystem::exists(options_.path + "-wal") ? std::filesystem::file_size(options_.path + "-wal") : 0u, 0u);
  ASSERT_OK(Reopen());
  const auto after = capture(*store_);

  ASSERT_EQ(after.tasks.size(), before.tasks.size());
  for (size_t i = 0; i < before.tasks.size(); ++i) {
    ExpectSameMessage(after.tasks[i], before.tasks[i]);
    EXPECT_EQ(after.records[i].id, before.records[i].id);
  }
  ASSERT_EQ(after.episodes.size(), before.episodes.size());
  for (size_t i = 0; i < before.episodes.size(); ++i) ExpectSameMessage(after.episodes[i], before.episodes[i]);
  for (size_t i = 0; i < keys.size(); ++i) {
    SCOPED_TRACE(keys[i]);
    const EpisodeSnapshot& a = after.snapshots[i];
    const EpisodeSnapshot& b = before.snapshots[i];
    EXPECT_EQ(a.id, b.id);
    EXPECT_EQ(a.task.id, b.task.id);
    ExpectSameMessage(a.task.task, b.task.task);
    ExpectSameMessage(a.start, b.start);
    ASSERT_EQ(a.shape.has_value(), b.shape.has_value());
    EXPECT_EQ(a.shape->kind, b.shape->kind);
    EXPECT_EQ(a.shape->width, b.shape->width);
    EXPECT_EQ(a.shape->height, b.shape->height);
    EXPECT_EQ(a.shape->channels, b.shape->channels);
    EXPECT_EQ(a.shape->feature_dim, b.shape->feature_dim);
    EXPECT_EQ(a.step_hashes, b.step_hashes);
    ASSERT_EQ(a.overrides.size(), b.overrides.size());
    for (size_t k = 0; k < a.overrides.size(); ++k) ExpectSameMessage(a.overrides[k], b.overrides[k]);
    EXPECT_EQ(a.ended, b.ended);
    ExpectSameSteps(after.steps[i], before.steps[i]);
  }
  // And against what was written, not only against the first read.
  ExpectSameSteps(after.steps[0], ImageSteps("e1"));
  ExpectSameSteps(after.steps[1], FeatureSteps("e2", 6));
  EXPECT_TRUE(after.snapshots[0].ended);

  std::unique_ptr<Database> db = RawDatabase();
  ASSERT_NE(db, nullptr);
  ASSERT_OK_AND_ASSIGN(StatementLease check, db->Prepare("PRAGMA integrity_check"));
  ASSERT_OK_AND_ASSIGN(bool row, check->Step());
  ASSERT_TRUE(row);
  EXPECT_EQ(check->ColumnText(0), "ok");
  ASSERT_OK_AND_ASSIGN(StatementLease fk, db->Prepare("PRAGMA foreign_key_check"));
  ASSERT_OK_AND_ASSIGN(bool violation, fk->Step());
  EXPECT_FALSE(violation);

  EXPECT_EQ(store_->AllocateEpisodeId(), 11);
  ASSERT_OK(CreateTask("after-restart", v1::SPLIT_TRAIN));  // the writer works too
  ASSERT_OK_AND_ASSIGN(TaskRecord fresh, store_->FindTask("after-restart"));
  EXPECT_GT(fresh.id, before.records.back().id);
}

TEST_F(StoreTest, DestroyingTheStoreCommitsEverythingQueued) {
  ASSERT_OK(CreateTask("track", v1::SPLIT_TRAIN));
  ASSERT_OK_AND_ASSIGN(int64_t id, CreateEpisode("ep-1", "track"));
  const std::vector<v1::Step> steps = FeatureSteps("ep-1", 200);
  std::atomic<int> committed{0};
  for (const v1::Step& step : steps) {
    store_->InsertSteps({RowOf(step, id, step.index() == 0)},
                       [&committed](const absl::Status& s) { committed += s.ok() ? 1 : 0; });
  }
  store_.reset();
  EXPECT_EQ(committed.load(), 200);
  // The main file alone holds everything: copy it without its WAL.
  const std::string copy = dir_ + "/copy.db";
  std::filesystem::copy_file(options_.path, copy);
  options_.path = copy;
  ASSERT_OK(Reopen());
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Step> read, store_->ReadSteps("ep-1", 0, 1000, false));
  ExpectSameSteps(read, steps);
}

TEST_F(StoreTest, ReadStepsStopsAtTheByteBoundButAlwaysReturnsOneStep) {
  ASSERT_OK(CreateTask("train-a", v1::SPLIT_TRAIN));
  ASSERT_OK_AND_ASSIGN(int64_t e1, CreateEpisode("e1", "train-a"));
  std::vector<v1::Step> steps;
  for (int i = 0; i < 10; ++i) {
    v1::Step step = Step("e1", i, 1, std::nullopt, true);
    v1::EncodedImage* image = step.mutable_observation()->mutable_image();
    image->set_encoding(v1::IMAGE_ENCODING_RAW_RGB8);
    image->set_width(10);
    image->set_height(10);
    image->set_data(std::string(300, static_cast<char>('a' + i)));  // 300 bytes a frame
    steps.push_back(step);
  }
  ASSERT_OK(WriteSteps(e1, steps));
  // 1,000 bytes hold three 300-byte frames, not four.
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Step> three, store_->ReadSteps("e1", 2, 64, false, 1000));
  ASSERT_EQ(three.size(), 3u);
  EXPECT_EQ(three.front().index(), 2);
  ExpectSameSteps(three, {steps[2], steps[3], steps[4]});
  // A bound below one frame still returns that frame.
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Step> one, store_->ReadSteps("e1", 9, 64, false, 1));
  ASSERT_EQ(one.size(), 1u);
  EXPECT_EQ(one[0].index(), 9);
  // Without observations there are no bytes to bound.
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Step> all, store_->ReadSteps("e1", 0, 64, true, 1));
  EXPECT_EQ(all.size(), 10u);
}

TEST_F(StoreTest, ASecondStoreOnTheSameFileIsRefusedUntilTheFirstCloses) {
  // store_ holds the lock.
  absl::StatusOr<std::unique_ptr<Store>> second = Store::Open(options_);
  EXPECT_THAT(second.status(),
              StatusIs(absl::StatusCode::kFailedPrecondition,
                       AllOf(HasSubstr("in use by another metaadapt server"),
                             HasSubstr(absl::StrCat("pid ", ::getpid())),
                             HasSubstr(options_.path + ".lock"))));
  // Refused before touching the file: the first store still writes.
  ASSERT_OK(CreateTask("train-a", v1::SPLIT_TRAIN));
  store_.reset();
  ASSERT_OK(Reopen());
  EXPECT_TRUE(store_->FindTask("train-a").ok());
}

TEST_F(StoreTest, FileFromANewerServerIsRefused) {
  store_.reset();
  {
    std::unique_ptr<Database> db = RawDatabase();
    ASSERT_NE(db, nullptr);
    ASSERT_OK(db->Exec(absl::StrCat("PRAGMA user_version=", LatestSchemaVersion() + 1)));
  }
  EXPECT_THAT(Store::Open(options_), StatusIs(absl::StatusCode::kFailedPrecondition,
                                              HasSubstr("upgrade metaadapt-server")));
}

}  // namespace
}  // namespace metaadapt::storage
