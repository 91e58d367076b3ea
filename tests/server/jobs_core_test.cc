// The jobs core without gRPC, on a real Store: the JobManager's lifecycle
// (start, watch, cancel, one job per target, an interrupted job after a
// restart), the PolicyStore's atomic publish, and the StateCache's
// incremental updates.
#include <atomic>
#include <chrono>
#include <thread>

#include "absl/synchronization/notification.h"
#include "server/jobs/job_manager.h"
#include "server/jobs/policy_store.h"
#include "server/jobs/state_cache.h"
#include "server/jobs/world_model_store.h"
#include "server/storage/job_table.h"
#include "tests/server/store_fixture.h"
#include "tests/world_model/model_testing.h"

namespace metaadapt::jobs {
namespace {

using namespace ::metaadapt::storage::testing;  // NOLINT: the fixture's helpers
using ::metaadapt::testing::StatusIs;
using ::testing::HasSubstr;

v1::Job AdaptJob(const std::string& task) {
  v1::Job job;
  job.set_kind(v1::JOB_KIND_ADAPT);
  job.set_task(task);
  return job;
}

// Collects a job's reports (on the job's worker thread).
class Reports {
 public:
  JobManager::Watcher watcher() {
    return [this](const v1::JobProgress& p) {
      absl::MutexLock lock(&mu_);
      all_.push_back(p);
    };
  }
  // Waits (bounded) for a report in a final state.
  std::optional<v1::JobProgress> Final() {
    for (int i = 0; i < 2000; ++i) {
      {
        absl::MutexLock lock(&mu_);
        if (!all_.empty() && IsFinal(all_.back().state())) return all_.back();
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(5));
    }
    return std::nullopt;
  }
  size_t size() {
    absl::MutexLock lock(&mu_);
    return all_.size();
  }

 private:
  absl::Mutex mu_;
  std::vector<v1::JobProgress> all_;
};

class JobsCoreTest : public StoreTest {};

TEST_F(JobsCoreTest, AJobRunsReportsAndEndsWithItsVersion) {
  JobManager jobs(store_.get(), {});
  ASSERT_OK(jobs.Init());
  absl::Notification go;
  ASSERT_OK_AND_ASSIGN(v1::Job started, jobs.Start(AdaptJob("night"), [&](JobContext& c) -> absl::StatusOr<int64_t> {
    go.WaitForNotificationWithTimeout(absl::Seconds(20));
    for (int i = 1; i <= 3; ++i) {
      learning::Progress p;
      p.iteration = i;
      p.iterations = 3;
      c.Report(p);
    }
    return 7;
  }));
  Reports reports;
  ASSERT_OK(jobs.Watch(started.job_id(), reports.watcher()).status());
  go.Notify();
  const std::optional<v1::JobProgress> last = reports.Final();
  ASSERT_TRUE(last.has_value());
  EXPECT_EQ(last->state(), v1::JOB_STATE_SUCCEEDED);
  EXPECT_EQ(last->policy_version(), 7);
  EXPECT_GE(reports.size(), 2u);
  ASSERT_OK_AND_ASSIGN(v1::Job done, jobs.Get(started.job_id()));
  EXPECT_EQ(done.state(), v1::JOB_STATE_SUCCEEDED);
  EXPECT_EQ(done.policy_version(), 7);
  // The target is free again.
  EXPECT_OK(jobs.Start(AdaptJob("night"), [](JobContext&) -> absl::StatusOr<int64_t> { return 8; }).status());
}

TEST_F(JobsCoreTest, ASecondJobForATargetIsAbortedAndACancelEndsTheFirst) {
  JobManager jobs(store_.get(), {});
  ASSERT_OK(jobs.Init());
  std::atomic<bool> running{false};
  ASSERT_OK_AND_ASSIGN(v1::Job first, jobs.Start(AdaptJob("night"), [&](JobContext& c) -> absl::StatusOr<int64_t> {
    running = true;
    for (int i = 0; i < 20000; ++i) {  // bounded: 20 s
      if (!c.Report(learning::Progress())) return absl::CancelledError("cancel requested");
      std::this_thread::sleep_for(std::chrono::milliseconds(1));
    }
    return 1;
  }));
  for (int i = 0; i < 2000 && !running; ++i) std::this_thread::sleep_for(std::chrono::milliseconds(5));
  EXPECT_THAT(jobs.Start(AdaptJob("night"), [](JobContext&) -> absl::StatusOr<int64_t> { return 2; }).status(),
              StatusIs(absl::StatusCode::kAborted, HasSubstr(first.job_id())));
  // Another target is not blocked.
  EXPECT_OK(jobs.Start(AdaptJob("snow"), [](JobContext&) -> absl::StatusOr<int64_t> { return 3; }).status());
  Reports reports;
  ASSERT_OK(jobs.Watch(first.job_id(), reports.watcher()).status());
  ASSERT_OK(jobs.Cancel(first.job_id()).status());
  const std::optional<v1::JobProgress> last = reports.Final();
  ASSERT_TRUE(last.has_value());
  EXPECT_EQ(last->state(), v1::JOB_STATE_CANCELLED);
  EXPECT_EQ(last->policy_version(), 0);
}

TEST_F(JobsCoreTest, AJobThatWasRunningWhenTheServerStoppedIsListedAsFailedAfterARestart) {
  {
    storage::JobTable table(store_.get());
    v1::Job job = AdaptJob("night");
    job.set_job_id("adapt-interrupted");
    job.set_state(v1::JOB_STATE_RUNNING);
    ASSERT_OK(Await([&](storage::Store::Done done) { table.Put(job, std::move(done)); }));
  }
  for (int restart = 0; restart < 2; ++restart) {  // persisted as FAILED, not re-marked
    JobManager jobs(store_.get(), {});
    ASSERT_OK(jobs.Init());
    ASSERT_OK_AND_ASSIGN(v1::Job job, jobs.Get("adapt-interrupted"));
    EXPECT_EQ(job.state(), v1::JOB_STATE_FAILED);
    EXPECT_THAT(job.error(), HasSubstr("interrupted"));
    EXPECT_EQ(job.last_progress().error_code(), static_cast<int>(absl::StatusCode::kAborted));
  }
  ASSERT_OK_AND_ASSIGN(std::vector<v1::Job> stored, storage::JobTable(store_.get()).LoadAll());
  ASSERT_EQ(stored.size(), 1u);
  EXPECT_EQ(stored[0].state(), v1::JOB_STATE_FAILED);
}

// ---- PolicyStore ----

v1::Policy TinyPolicy(const std::string& task) {
  v1::Policy p;
  p.set_task(task);
  p.set_action_count(2);
  p.set_state_dim(1);
  for (float v : {0.5f, -0.5f, 1.0f, 2.0f}) p.add_parameters(v);
  return p;
}

std::shared_ptr<storage::ImportanceWeightsRecord> TinyWeights(const std::string& task) {
  auto w = std::make_shared<storage::ImportanceWeightsRecord>();
  w->task = task;
  w->job_id = "adapt-1";
  w->logit_keys = {storage::StepKey(1, 0)};
  w->logits = {0.0f};
  w->row_keys = w->logit_keys;
  w->row_logits = {0.0f};
  w->row_weights = {1.0f};
  return w;
}

// A policy and its weights land in one transaction: if the weights cannot
// be written, the policy is not published, no watcher hears of it, and
// the version is not used up.
TEST_F(JobsCoreTest, APolicyWhoseWeightsFailIsNotPublishedAndItsVersionIsNotUsedUp) {
  PolicyStore policies(store_.get());
  std::atomic<int> heard{0};
  policies.Watch("night", [&](const v1::Policy&) { ++heard; });
  {
    std::unique_ptr<storage::Database> db = RawDatabase();
    ASSERT_OK(db->Exec("CREATE TRIGGER no_weights BEFORE INSERT ON importance_weights "
                       "BEGIN SELECT RAISE(ABORT, 'weights refused'); END;"));
  }
  const absl::Status refused = policies.Publish(TinyPolicy("night"), TinyWeights("night")).status();
  EXPECT_FALSE(refused.ok());
  EXPECT_THAT(std::string(refused.message()), HasSubstr("weights refused"));
  EXPECT_THAT(policies.Get("night", 0, false).status(), StatusIs(absl::StatusCode::kNotFound, HasSubstr("night")));
  EXPECT_EQ(heard.load(), 0);
  {
    std::unique_ptr<storage::Database> db = RawDatabase();
    ASSERT_OK(db->Exec("DROP TRIGGER no_weights"));
  }
  ASSERT_OK_AND_ASSIGN(int64_t version, policies.Publish(TinyPolicy("night"), TinyWeights("night")));
  EXPECT_EQ(version, 1);
  EXPECT_EQ(heard.load(), 1);
  ASSERT_OK_AND_ASSIGN(storage::ImportanceWeightsRecord weights, policies.GetWeights("night"));
  EXPECT_EQ(weights.policy_version, 1);
  EXPECT_THAT(policies.GetWeights("snow").status(), StatusIs(absl::StatusCode::kNotFound, HasSubstr("snow")));
}

// ---- StateCache ----

// An episode that grew since its states were computed gets the states of
// its new steps only; the cached ones are not recomputed or changed.
TEST_F(JobsCoreTest, TheStateCacheComputesOnlyTheStepsAddedSinceItsLastComputation) {
  ASSERT_OK(CreateTask("classic", v1::SPLIT_TRAIN).status());
  WorldModelStore models(store_.get(), nullptr);
  {
    absl::StatusOr<world_model::WorldModel> model = world_model::WorldModel::Create(
        world_model::MicroVae(), world_model::MdnRnnArchitecture{world_model::MicroVae().latent, 5, 7, 2},
        world_model::DefaultPreprocessing(16, 16));
    ASSERT_OK(model.status());
    std::mt19937 rng(3);
    model->Initialize(rng);
    v1::WorldModel message;
    model->ToProto(&message);
    ASSERT_OK_AND_ASSIGN(int64_t version, models.Publish(std::move(message), ""));
    ASSERT_EQ(version, 1);
  }
  StateCache cache(store_.get(), &models);
  const int64_t id = CreateEpisode("grows", "classic").value();
  auto steps = [](int from, int to) {
    std::vector<v1::Step> out;
    for (int i = from; i < to; ++i) {
      out.push_back(Step("grows", i, i % 5, std::nullopt, true));
      *out.back().mutable_observation()->mutable_image() = PngImage(16, 16, i, true);
    }
    return out;
  };
  ASSERT_OK(WriteSteps(id, steps(0, 6)));
  ASSERT_OK_AND_ASSIGN(EnsureReport first, cache.Ensure(1, {id}));
  EXPECT_EQ(first.computed_steps, 6);
  EXPECT_EQ(first.cached_steps, 0);
  ASSERT_OK_AND_ASSIGN(std::vector<StateCache::Row> before, cache.Read(1, id, 0, 0));
  ASSERT_EQ(before.size(), 6u);

  ASSERT_OK_AND_ASSIGN(EnsureReport again, cache.Ensure(1, {id}));
  EXPECT_EQ(again.computed_steps, 0);
  EXPECT_EQ(again.cached_steps, 6);

  ASSERT_OK(WriteSteps(id, steps(6, 10)));
  ASSERT_OK_AND_ASSIGN(EnsureReport grown, cache.Ensure(1, {id}));
  EXPECT_EQ(grown.computed_steps, 4);
  EXPECT_EQ(grown.cached_steps, 6);
  ASSERT_OK_AND_ASSIGN(std::vector<StateCache::Row> after, cache.Read(1, id, 0, 0));
  ASSERT_EQ(after.size(), 10u);
  for (size_t t = 0; t < before.size(); ++t) EXPECT_EQ(after[t].state, before[t].state) << "step " << t;
  // A feature-vector episode has no frames: skipped and reported.
  const int64_t features = CreateEpisode("features", "classic").value();
  ASSERT_OK(WriteSteps(features, FeatureSteps("features", 2)));
  ASSERT_OK_AND_ASSIGN(EnsureReport skipped, cache.Ensure(1, {features}));
  ASSERT_EQ(skipped.skipped.size(), 1u);
  EXPECT_THAT(skipped.skipped[0], HasSubstr("feature vectors"));
}

}  // namespace
}  // namespace metaadapt::jobs
