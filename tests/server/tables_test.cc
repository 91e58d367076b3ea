// The store's tables (storage/*_table.h, labelled_steps.h): what each keeps
// and reads back, the read scans that must not block the writer, and the
// statement cache that must not grow with the task lists asked for.
#include <chrono>
#include <thread>

#include "server/jobs/dataset.h"
#include "server/storage/job_table.h"
#include "server/storage/labelled_steps.h"
#include "server/storage/policy_table.h"
#include "server/storage/step_state_table.h"
#include "server/storage/world_model_table.h"
#include "tests/server/store_fixture.h"

namespace metaadapt::storage {
namespace {

using namespace ::metaadapt::storage::testing;  // NOLINT: the fixture's helpers
using ::metaadapt::testing::StatusIs;
using ::testing::ElementsAre;
using ::testing::HasSubstr;

class TablesTest : public StoreTest {
 protected:
  // A world-model version row (the step states refer to it).
  int64_t PublishWorldModel(int state_dim) {
    auto message = std::make_shared<v1::WorldModel>();
    message->set_state_dim(state_dim);
    message->mutable_provenance()->set_job_id("wm-job");
    WorldModelTable table(store_.get());
    EXPECT_OK(Await([&](Store::Done done) {
      table.Insert(message, std::make_shared<const std::string>("png"), 1'000, std::move(done));
    }));
    return message->version();
  }

  // An image episode of `steps` labelled steps on `task`.
  int64_t RecordImageEpisode(const std::string& key, const std::string& task, int steps) {
    const int64_t id = CreateEpisode(key, task).value();
    std::vector<v1::Step> rows;
    for (int i = 0; i < steps; ++i) {
      rows.push_back(Step(key, i, i % 5, std::nullopt, true));
      *rows.back().mutable_observation()->mutable_image() = PngImage(8, 6, i, true);
    }
    EXPECT_OK(WriteSteps(id, rows));
    return id;
  }

  // Caches states value(t, k) = 100 * t + k + offset for the episode.
  void CacheStates(int64_t version, int64_t episode, int steps, int dim, float offset) {
    auto states = std::make_shared<std::vector<float>>(static_cast<size_t>(steps * dim));
    for (int t = 0; t < steps; ++t) {
      for (int k = 0; k < dim; ++k) (*states)[t * dim + k] = 100.0f * t + k + offset;
    }
    StepStateTable table(store_.get());
    ASSERT_OK(table.Insert(version, episode, std::shared_ptr<const float>(states, states->data()), steps, dim));
  }
};

// ---- jobs ----

TEST_F(TablesTest, JobsAreUpdatedInPlaceAndLoadInCreateOrder) {
  JobTable jobs(store_.get());
  v1::Job a, b;
  a.set_job_id("a");
  a.set_state(v1::JOB_STATE_RUNNING);
  a.mutable_create_time()->set_seconds(20);
  b.set_job_id("b");
  b.set_state(v1::JOB_STATE_QUEUED);
  b.mutable_create_time()->set_seconds(10);
  ASSERT_OK(Await([&](Store::Done done) { jobs.Put(a, std::move(done)); }));
  ASSERT_OK(Await([&](Store::Done done) { jobs.Put(b, std::move(done)); }));
  a.set_state(v1::JOB_STATE_SUCCEEDED);
  ASSERT_OK(Await([&](Store::Done done) { jobs.Put(a, std::move(done)); }));
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Job> loaded, jobs.LoadAll());
  ASSERT_EQ(loaded.size(), 2u);
  EXPECT_EQ(loaded[0].job_id(), "b");
  EXPECT_EQ(loaded[1].job_id(), "a");
  EXPECT_EQ(loaded[1].state(), v1::JOB_STATE_SUCCEEDED);
}

TEST_F(TablesTest, AJobRowThatDoesNotParseIsDataLoss) {
  std::unique_ptr<Database> db = RawDatabase();
  ASSERT_OK(db->Exec("INSERT INTO jobs(id, task, state, job, create_time_ns) VALUES('x', '', 1, x'ffff', 1)"));
  JobTable jobs(store_.get());
  EXPECT_THAT(jobs.LoadAll().status(), StatusIs(absl::StatusCode::kDataLoss, HasSubstr("jobs table")));
}

// ---- policies and importance weights ----

TEST_F(TablesTest, PolicyVersionsCountPerTaskAndWeightsCarryTheirVersion) {
  PolicyTable policies(store_.get());
  auto insert = [&](const std::string& task, std::shared_ptr<ImportanceWeightsRecord> weights) {
    auto policy = std::make_shared<v1::Policy>();
    policy->set_task(task);
    policy->set_action_count(2);
    policy->set_state_dim(1);
    policy->add_parameters(0.5f);
    policy->add_parameters(-1.5f);
    policy->add_parameters(2.0f);
    policy->add_parameters(4.0f);
    EXPECT_OK(Await([&](Store::Done done) { policies.Insert(policy, weights, 7'000'000'123, std::move(done)); }));
    return policy->version();
  };
  EXPECT_EQ(insert("", nullptr), 1);
  EXPECT_EQ(insert("night", nullptr), 1);
  EXPECT_EQ(insert("", nullptr), 2);
  auto weights = std::make_shared<ImportanceWeightsRecord>();
  weights->task = "night";
  weights->job_id = "adapt-1";
  weights->sharing = v1::WEIGHT_SHARING_PER_SAMPLE;
  weights->logit_keys = {jobs::StepKey(3, 0), jobs::StepKey(3, 1)};
  weights->logits = {0.25f, -0.25f};
  weights->row_keys = weights->logit_keys;
  weights->row_logits = weights->logits;
  weights->row_weights = {0.6f, 0.4f};
  EXPECT_EQ(insert("night", weights), 2);

  ASSERT_OK_AND_ASSIGN(std::optional<v1::Policy> latest, policies.Get("night", 0, true));
  ASSERT_TRUE(latest.has_value());
  EXPECT_EQ(latest->version(), 2);
  EXPECT_THAT(latest->parameters(), ElementsAre(0.5f, -1.5f, 2.0f, 4.0f));
  EXPECT_EQ(latest->create_time().seconds(), 7);
  EXPECT_EQ(latest->create_time().nanos(), 123);
  ASSERT_OK_AND_ASSIGN(std::optional<v1::Policy> first, policies.Get("night", 1, false));
  ASSERT_TRUE(first.has_value());
  EXPECT_EQ(first->parameters_size(), 0);
  ASSERT_OK_AND_ASSIGN(std::optional<v1::Policy> none, policies.Get("night", 3, false));
  EXPECT_FALSE(none.has_value());
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Policy> all, policies.List("", true));
  ASSERT_EQ(all.size(), 4u);
  EXPECT_EQ(all[0].task(), "");
  EXPECT_EQ(all[0].version(), 2);

  ASSERT_OK_AND_ASSIGN(std::optional<ImportanceWeightsRecord> stored, policies.GetWeights("night"));
  ASSERT_TRUE(stored.has_value());
  EXPECT_EQ(stored->policy_version, 2);
  EXPECT_EQ(stored->job_id, "adapt-1");
  EXPECT_EQ(stored->row_keys, weights->row_keys);
  EXPECT_EQ(stored->row_weights, weights->row_weights);
  ASSERT_OK_AND_ASSIGN(std::optional<ImportanceWeightsRecord> absent, policies.GetWeights("snow"));
  EXPECT_FALSE(absent.has_value());
}

// ---- world models ----

TEST_F(TablesTest, WorldModelVersionsReadBackWithAndWithoutTheModel) {
  EXPECT_EQ(PublishWorldModel(32), 1);
  EXPECT_EQ(PublishWorldModel(48), 2);
  WorldModelTable table(store_.get());
  ASSERT_OK_AND_ASSIGN(int64_t latest, table.LatestVersion());
  EXPECT_EQ(latest, 2);
  ASSERT_OK_AND_ASSIGN(std::optional<StoredWorldModel> header, table.Get(1, false));
  ASSERT_TRUE(header.has_value());
  EXPECT_TRUE(header->model.empty());
  v1::WorldModel parsed;
  ASSERT_TRUE(parsed.ParseFromString(header->header));
  EXPECT_EQ(parsed.version(), 1);
  EXPECT_EQ(parsed.state_dim(), 32);
  ASSERT_OK_AND_ASSIGN(std::optional<StoredWorldModel> full, table.Get(0, true));
  ASSERT_TRUE(full.has_value());
  EXPECT_EQ(full->xxh64, Hash64(full->model));
  ASSERT_TRUE(parsed.ParseFromString(full->model));
  EXPECT_EQ(parsed.version(), 2);
  ASSERT_OK_AND_ASSIGN(std::optional<std::string> sheet, table.GetSheet(2));
  EXPECT_EQ(sheet, std::optional<std::string>("png"));
  ASSERT_OK_AND_ASSIGN(std::optional<std::string> missing, table.GetSheet(3));
  EXPECT_FALSE(missing.has_value());
  ASSERT_OK_AND_ASSIGN(std::vector<std::string> headers, table.ListHeaders());
  EXPECT_EQ(headers.size(), 2u);
}

// ---- step states ----

TEST_F(TablesTest, CachedStatesAreAddedNeverChangedAndCountedPerVersion) {
  ASSERT_OK(CreateTask("classic", v1::SPLIT_TRAIN).status());
  const int64_t version = PublishWorldModel(3);
  const int64_t episode = RecordImageEpisode("e1", "classic", 5);
  StepStateTable table(store_.get());
  ASSERT_OK_AND_ASSIGN(std::optional<EpisodeStateStatus> before, table.Status(version, episode));
  ASSERT_TRUE(before.has_value());
  EXPECT_EQ(before->key, "e1");
  EXPECT_EQ(before->obs_kind, ObsKind::kPng);
  EXPECT_EQ(before->width, 8);
  EXPECT_EQ(before->steps, 5);
  EXPECT_EQ(before->cached, 0);

  CacheStates(version, episode, 3, 3, 0.0f);
  // The episode's whole states again, with other values: the first three
  // keep theirs, the last two are added.
  CacheStates(version, episode, 5, 3, 0.5f);
  ASSERT_OK_AND_ASSIGN(std::vector<CachedState> rows, table.Read(version, episode, 1, 0));
  ASSERT_EQ(rows.size(), 4u);
  EXPECT_EQ(rows[0].index, 1);
  EXPECT_THAT(rows[0].state, ElementsAre(100.0f, 101.0f, 102.0f));
  EXPECT_THAT(rows[3].state, ElementsAre(400.5f, 401.5f, 402.5f));
  ASSERT_OK_AND_ASSIGN(std::vector<CachedState> two, table.Read(version, episode, 0, 2));
  EXPECT_EQ(two.size(), 2u);
  ASSERT_OK_AND_ASSIGN(std::optional<EpisodeStateStatus> after, table.Status(version, episode));
  EXPECT_EQ(after->cached, 5);
  ASSERT_OK_AND_ASSIGN(std::optional<EpisodeStateStatus> gone, table.Status(version, episode + 100));
  EXPECT_FALSE(gone.has_value());
}

// Defect: the scan of a dataset's cached states ran in BEGIN IMMEDIATE on a
// reader connection, holding SQLite's write lock for the whole read; the
// writer then waited up to the busy timeout and past it every write of the
// batch failed. A write queued while a scan is open must commit at once.
TEST_F(TablesTest, AScanOfCachedStatesDoesNotKeepTheWriterWaiting) {
  ASSERT_OK(CreateTask("classic", v1::SPLIT_TRAIN).status());
  const int64_t version = PublishWorldModel(3);
  const int64_t episode = RecordImageEpisode("e1", "classic", 4);
  CacheStates(version, episode, 4, 3, 0.0f);
  const TaskRecord task = store_->FindTask("classic").value();

  LabelledSteps steps(store_.get());
  absl::Notification scanning, release;
  int64_t rows = 0;
  std::thread scan([&] {
    EXPECT_OK(steps.ScanCachedStates(
        version, 3, {task.id}, [](const ScanSize& size) { EXPECT_EQ(size.rows, 4); },
        [&](const LabelledStep& step) {
          if (rows++ == 0) {
            scanning.Notify();
            // Bounded: the test thread releases the scan after its write.
            release.WaitForNotificationWithTimeout(absl::Seconds(20));
          }
          return absl::OkStatus();
        }));
  });
  ASSERT_TRUE(scanning.WaitForNotificationWithTimeout(absl::Seconds(10)));
  const auto start = std::chrono::steady_clock::now();
  const absl::Status written = CreateTask("written-during-the-scan", v1::SPLIT_TRAIN).status();
  const double seconds =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  release.Notify();
  scan.join();
  EXPECT_OK(written);
  EXPECT_LT(seconds, 2.0) << "the write waited for the scan";
  EXPECT_EQ(rows, 4);
}

// ---- labelled steps and the statement cache ----

// Defect: SQL built from task-id lists made a statement per distinct list
// on every connection, and the cache never shrinks. Lists are bound now.
TEST_F(TablesTest, TheStatementCacheDoesNotGrowWithTheTaskListsAskedFor) {
  std::vector<TaskRecord> tasks;
  for (int t = 0; t < 8; ++t) {
    const std::string name = absl::StrCat("task-", t);
    ASSERT_OK(CreateTask(name, v1::SPLIT_TRAIN).status());
    tasks.push_back(store_->FindTask(name).value());
    const int64_t id = CreateEpisode(absl::StrCat("features-", t), name).value();
    ASSERT_OK(WriteSteps(id, FeatureSteps(absl::StrCat("features-", t), 4)));
  }
  jobs::FeatureStateSource source(store_.get());
  auto query = [&](int subset) -> absl::Status {
    std::vector<TaskRecord> chosen;
    for (int t = 0; t < 8; ++t) {
      if (subset & (1 << t)) chosen.push_back(tasks[t]);
    }
    absl::StatusOr<int64_t> count = source.Count(chosen);
    if (!count.ok()) return count.status();
    absl::StatusOr<jobs::Dataset> data = source.Load(chosen);
    if (!data.ok()) return data.status();
    // Labelled steps: indices 0 and 2 of each task's episode.
    EXPECT_EQ(*count, 2 * static_cast<int64_t>(chosen.size()));
    EXPECT_EQ(data->size(), *count);
    const std::vector<int64_t> ids = jobs::TaskIds(chosen);
    absl::StatusOr<std::vector<int64_t>> episodes = store_->EpisodeIds(&ids);
    if (!episodes.ok()) return episodes.status();
    EXPECT_EQ(episodes->size(), chosen.size());
    return absl::OkStatus();
  };
  ASSERT_OK(query(1));
  const int64_t after_first = store_->MaxCachedStatements();
  EXPECT_GT(after_first, 0);
  for (int subset = 2; subset < 40; ++subset) ASSERT_OK(query(subset));
  EXPECT_EQ(store_->MaxCachedStatements(), after_first);
}

TEST_F(TablesTest, FeatureScansRefuseStatesOfDisagreeingDimensionsNamingTheEpisode) {
  ASSERT_OK(CreateTask("classic", v1::SPLIT_TRAIN).status());
  const int64_t a = CreateEpisode("wide", "classic").value();
  ASSERT_OK(WriteSteps(a, {FeatureStep("wide", 0, {1, 2, 3}, 1)}));
  const int64_t b = CreateEpisode("narrow", "classic").value();
  ASSERT_OK(WriteSteps(b, {FeatureStep("narrow", 0, {1, 2}, 1)}));
  jobs::FeatureStateSource source(store_.get());
  EXPECT_THAT(source.Load({store_->FindTask("classic").value()}).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("episode 'narrow'")));
}

TEST_F(TablesTest, EpisodeNamesLeaveOutDeletedEpisodesAndImageListsSkipFeatures) {
  ASSERT_OK(CreateTask("classic", v1::SPLIT_TRAIN).status());
  const int64_t image = RecordImageEpisode("image", "classic", 2);
  const int64_t features = CreateEpisode("features", "classic").value();
  ASSERT_OK(WriteSteps(features, FeatureSteps("features", 2)));
  const int64_t empty = CreateEpisode("empty", "classic").value();
  ASSERT_OK(Delete(features).status());
  ASSERT_OK_AND_ASSIGN(auto names, store_->EpisodeNames({image, features, empty}));
  EXPECT_EQ(names.size(), 2u);
  EXPECT_EQ(names.at(image).key, "image");
  EXPECT_EQ(names.at(image).task, "classic");
  EXPECT_FALSE(names.contains(features));

  ImageEpisodeFilter by_task;
  by_task.task_ids = {store_->FindTask("classic").value().id};
  by_task.sources = {v1::SOURCE_AGENT};  // CreateEpisode records agent episodes
  ASSERT_OK_AND_ASSIGN(std::vector<ImageEpisode> listed, store_->ListImageEpisodes(by_task));
  ASSERT_EQ(listed.size(), 1u);
  EXPECT_EQ(listed[0].key, "image");
  EXPECT_EQ(listed[0].steps, 2);
  EXPECT_EQ(listed[0].width, 8);
  by_task.sources = {v1::SOURCE_EXPERT};
  ASSERT_OK_AND_ASSIGN(std::vector<ImageEpisode> experts, store_->ListImageEpisodes(by_task));
  EXPECT_TRUE(experts.empty());
  ImageEpisodeFilter by_id;
  by_id.episode_ids = {image, empty};
  ASSERT_OK_AND_ASSIGN(std::vector<ImageEpisode> chosen, store_->ListImageEpisodes(by_id));
  ASSERT_EQ(chosen.size(), 1u);
  EXPECT_EQ(chosen[0].id, image);
}

}  // namespace
}  // namespace metaadapt::storage
