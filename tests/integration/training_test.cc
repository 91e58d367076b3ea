// Policy training and importance-weighted adaptation over gRPC, against the
// real server: feature-vector demonstrations recorded through the Recorder,
// TrainPolicy, Adapt with each method, the policy fetched and pushed through
// WatchPolicy, the importance weights read back, cancellation, one job per
// target, a restart mid-job, and the bad requests of the issue.
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <atomic>
#include <functional>
#include <google/protobuf/util/message_differencer.h>

#include <filesystem>
#include <random>
#include <set>
#include <thread>

#include "client/lib/client.h"
#include "client/lib/recorder.h"
#include "client/lib/synthetic.h"
#include "metaadapt/v1/model.grpc.pb.h"
#include "metaadapt/v1/training.grpc.pb.h"
#include "tests/integration/integration_util.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::testing {
namespace {

using ::testing::HasSubstr;

constexpr int kDim = 6;
constexpr int kActions = 5;

// Task shift: inputs overlap, labelling rules differ (SyntheticRuleLabel).
int Label(int rule, const std::vector<float>& x) { return client::SyntheticRuleLabel(rule, x, kActions); }


class TrainingTest : public LiveServerTest {
 protected:
  TrainingTest() : LiveServerTest("metaadapt-training", {"--job_threads=1"}) {}

  // Episodes of `rule` on `task`, `dim`-dimensional features.
  void Record(const std::string& task, int rule, int episodes, int steps, uint64_t seed, int dim = kDim) {
    client::RecorderOptions options;
    options.target = server_->address();
    auto recorder = client::Recorder::Create(options).value();
    std::mt19937 rng(seed);
    std::normal_distribution<float> n(0, 1);
    for (int e = 0; e < episodes; ++e) {
      v1::EpisodeStart start;
      start.set_episode_id(absl::StrCat(task, "-", seed, "-", e));
      start.set_task(task);
      start.set_source(v1::SOURCE_EXPERT);
      ASSERT_OK(recorder->StartEpisode(start));
      for (int i = 0; i < steps; ++i) {
        std::vector<float> x(dim);
        for (float& v : x) v = n(rng);
        v1::Step step;
        step.set_episode_id(start.episode_id());
        step.set_index(i);
        for (float v : x) step.mutable_observation()->mutable_features()->add_values(v);
        step.set_expert_action(Label(rule, x));
        ASSERT_OK(recorder->AddStep(step));
      }
      ASSERT_OK(recorder->EndEpisode(start.episode_id()));
    }
    ASSERT_OK(recorder->Close(absl::Seconds(60)));
  }

  void SetUpTaskShift() {
    ASSERT_TRUE(CreateTask(*demos_, "rule-a", v1::SPLIT_TRAIN).ok());
    ASSERT_TRUE(CreateTask(*demos_, "rule-b", v1::SPLIT_TRAIN).ok());
    ASSERT_TRUE(CreateTask(*demos_, "rule-c", v1::SPLIT_TRAIN).ok());
    ASSERT_TRUE(CreateTask(*demos_, "test-a", v1::SPLIT_TEST).ok());
    Record("rule-a", 0, 2, 200, 1);
    Record("rule-b", 1, 2, 200, 2);
    Record("rule-c", 2, 2, 200, 3);
    Record("test-a", 0, 1, 150, 4);  // the test task follows rule a
  }

  JobStream Train(int64_t steps = 400, bool standardize = false, int64_t initial_version = 0) {
    grpc::ClientContext context;
    context.set_deadline(In(120));
    v1::TrainPolicyRequest request;
    request.mutable_parameters()->set_steps(steps);
    request.mutable_parameters()->set_alpha(0.5f);
    request.mutable_parameters()->set_standardize_states(standardize);
    request.set_initial_version(initial_version);
    auto reader = training_->TrainPolicy(&context, request);
    return Drain(reader);
  }

  v1::AdaptRequest AdaptRequest(v1::AdaptMethod method, int64_t iterations) {
    v1::AdaptRequest request;
    request.set_test_task("test-a");
    request.set_method(method);
    request.mutable_parameters()->set_iterations(iterations);
    request.mutable_parameters()->set_beta(0.5f);
    request.mutable_parameters()->set_scale_free_gamma(true);
    request.mutable_parameters()->set_gamma(0.5f);
    return request;
  }

  JobStream Adapt(const v1::AdaptRequest& request) {
    grpc::ClientContext context;
    context.set_deadline(In(300));
    auto reader = training_->Adapt(&context, request);
    return Drain(reader);
  }

  v1::Policy GetPolicy(const std::string& task, grpc::Status* status = nullptr) {
    grpc::ClientContext context;
    v1::GetPolicyRequest request;
    request.set_task(task);
    v1::Policy policy;
    grpc::Status s = models_->GetPolicy(&context, request, &policy);
    if (status != nullptr) *status = s;
    return policy;
  }

};

TEST_F(TrainingTest, TrainAdaptFetchWatchAndAuditTheWeights) {
  SetUpTaskShift();
  JobStream trained = Train();
  ASSERT_TRUE(trained.status.ok()) << trained.status.error_message();
  ASSERT_GE(trained.progress.size(), 2u);
  EXPECT_EQ(trained.last().state(), v1::JOB_STATE_SUCCEEDED);
  EXPECT_EQ(trained.last().policy_version(), 1);
  v1::Policy theta = GetPolicy("");
  EXPECT_EQ(theta.version(), 1);
  EXPECT_EQ(theta.state_dim(), kDim);
  EXPECT_EQ(theta.parameters_size(), kActions * (kDim + 1));
  EXPECT_EQ(theta.provenance().train_samples(), 1200);
  EXPECT_EQ(theta.provenance().kind(), v1::JOB_KIND_TRAIN_POLICY);

  // A client watching the test task's policy hears of the adapted version.
  grpc::ClientContext watch_context;
  v1::WatchPolicyRequest watch;
  watch.set_task("test-a");
  auto watcher = models_->WatchPolicy(&watch_context, watch);
  v1::Policy pushed;
  std::thread watch_thread([&] { watcher->Read(&pushed); });

  JobStream adapted = Adapt(AdaptRequest(v1::ADAPT_METHOD_WEIGHTED, 150));
  ASSERT_TRUE(adapted.status.ok()) << adapted.status.error_message();
  EXPECT_EQ(adapted.last().state(), v1::JOB_STATE_SUCCEEDED);
  EXPECT_EQ(adapted.last().policy_version(), 1);
  EXPECT_GT(adapted.last().effective_sample_size(), 0.0);
  // The test task's states come from the training distribution: as near
  // to D_train as D_train is to itself.
  ASSERT_GT(adapted.last().train_manifold_distance(), 0.0);
  EXPECT_NEAR(adapted.last().test_manifold_distance() / adapted.last().train_manifold_distance(), 1.0, 0.4);
  watch_thread.join();
  watch_context.TryCancel();
  EXPECT_EQ(pushed.task(), "test-a");
  EXPECT_EQ(pushed.version(), 1);
  EXPECT_EQ(pushed.parameters_size(), kActions * (kDim + 1));

  v1::Policy phi = GetPolicy("test-a");
  EXPECT_EQ(phi.provenance().method(), v1::ADAPT_METHOD_WEIGHTED);
  EXPECT_EQ(phi.provenance().base_version(), 1);
  EXPECT_EQ(phi.provenance().test_samples(), 150);
  EXPECT_EQ(phi.provenance().train_samples(), 1200);

  // The weights: one per training step, and the P mass on the task whose
  // rule the test task follows far above its uniform share (1/3).
  grpc::ClientContext weights_context;
  v1::GetImportanceWeightsRequest wr;
  wr.set_test_task("test-a");
  auto reader = models_->GetImportanceWeights(&weights_context, wr);
  v1::ImportanceWeightsChunk chunk;
  int64_t rows = 0;
  double total = 0;
  v1::WeightsSummary summary;
  while (reader->Read(&chunk)) {
    if (chunk.has_weight()) {
      ++rows;
      total += chunk.weight().weight();
      ASSERT_FALSE(chunk.weight().episode_id().empty());
    } else {
      summary = chunk.summary();
    }
  }
  ASSERT_TRUE(reader->Finish().ok());
  EXPECT_EQ(rows, 1200);
  EXPECT_NEAR(total, 1.0, 1e-3);
  EXPECT_EQ(summary.samples(), 1200);
  EXPECT_EQ(summary.policy_version(), 1);
  ASSERT_TRUE(summary.mass_per_task().contains("rule-a"));
  EXPECT_GT(summary.mass_per_task().at("rule-a"), 0.6) << "uniform share is 0.33";
  ASSERT_EQ(summary.highest_size(), 10);
  EXPECT_EQ(summary.highest(0).task(), "rule-a");
  EXPECT_GE(summary.highest(0).weight(), summary.lowest(0).weight());

  // The baselines are methods of the same engine; each publishes a version.
  std::map<std::string, double> accuracy;
  accuracy["weighted"] = adapted.last().test_accuracy();
  for (auto [method, name] : {std::pair{v1::ADAPT_METHOD_DAGGER, "dagger"},
                              std::pair{v1::ADAPT_METHOD_FINETUNE, "finetune"}}) {
    JobStream r = Adapt(AdaptRequest(method, 150));
    ASSERT_TRUE(r.status.ok()) << name << ": " << r.status.error_message();
    accuracy[name] = r.last().test_accuracy();
  }
  EXPECT_EQ(GetPolicy("test-a").version(), 3);
  for (const auto& [name, acc] : accuracy) std::printf("D_test accuracy, %s: %.3f\n", name.c_str(), acc);
  EXPECT_GT(accuracy["weighted"], accuracy["dagger"]);

  // WEIGHTED again on bfloat16 states: it runs through the API, records the
  // precision in the version's provenance and finds the same task.
  v1::AdaptRequest bf16 = AdaptRequest(v1::ADAPT_METHOD_WEIGHTED, 150);
  bf16.mutable_parameters()->set_state_precision(v1::STATE_PRECISION_BFLOAT16);
  bf16.mutable_parameters()->set_reset_weights(true);
  JobStream rounded = Adapt(bf16);
  ASSERT_TRUE(rounded.status.ok()) << rounded.status.error_message();
  const v1::Policy phi16 = GetPolicy("test-a");
  EXPECT_EQ(phi16.version(), 4);
  EXPECT_EQ(phi16.provenance().adapt_parameters().state_precision(), v1::STATE_PRECISION_BFLOAT16);
  EXPECT_NEAR(rounded.last().test_accuracy(), accuracy["weighted"], 0.05);
}

// Defect: the weights audit broke ties towards the higher row, while
// importance_weights.h (and now the proto) promise the lower; and the rows
// of a deleted episode are documented now: empty ids, no task's mass.
TEST_F(TrainingTest, TheAuditBreaksTiesTowardsTheEarlierRowAndDeletedEpisodesKeepTheirRows) {
  SetUpTaskShift();
  ASSERT_TRUE(Train().status.ok());
  // One logit per task: every row of a task has the same weight.
  v1::AdaptRequest request = AdaptRequest(v1::ADAPT_METHOD_WEIGHTED, 50);
  request.mutable_parameters()->set_sharing(v1::WEIGHT_SHARING_PER_TASK);
  JobStream adapted = Adapt(request);
  ASSERT_TRUE(adapted.status.ok()) << adapted.status.error_message();

  auto read = [&](std::vector<v1::ImportanceWeight>* rows, v1::WeightsSummary* summary) {
    grpc::ClientContext context;
    v1::GetImportanceWeightsRequest wr;
    wr.set_test_task("test-a");
    wr.set_audit_size(5);
    auto reader = models_->GetImportanceWeights(&context, wr);
    v1::ImportanceWeightsChunk chunk;
    while (reader->Read(&chunk)) {
      if (chunk.has_weight()) rows->push_back(chunk.weight());
      if (chunk.has_summary()) *summary = chunk.summary();
    }
    return reader->Finish();
  };
  std::vector<v1::ImportanceWeight> rows;
  v1::WeightsSummary summary;
  ASSERT_TRUE(read(&rows, &summary).ok());
  ASSERT_EQ(rows.size(), 1200u);
  auto row_of = [&](const v1::ImportanceWeight& w) {
    for (size_t i = 0; i < rows.size(); ++i) {
      if (rows[i].episode_id() == w.episode_id() && rows[i].step_index() == w.step_index()) {
        return static_cast<int64_t>(i);
      }
    }
    return int64_t{-1};
  };
  // 400 rows share the top weight: the audit names the first five of them,
  // in row order; likewise for the bottom.
  for (const auto* list : {&summary.highest(), &summary.lowest()}) {
    ASSERT_EQ(list->size(), 5);
    for (int i = 1; i < list->size(); ++i) {
      ASSERT_EQ((*list)[i].weight(), (*list)[0].weight());
      EXPECT_LT(row_of((*list)[i - 1]), row_of((*list)[i])) << "ties in row order";
    }
    int64_t first = -1;
    for (size_t i = 0; i < rows.size() && first < 0; ++i) {
      if (rows[i].weight() == (*list)[0].weight()) first = static_cast<int64_t>(i);
    }
    EXPECT_EQ(row_of((*list)[0]), first) << "the earliest row of the tied weight";
  }
  EXPECT_NE(summary.highest(0).task(), summary.lowest(0).task());

  // Delete one episode of a training task: its rows stay, nameless.
  const std::string gone = rows.front().episode_id();
  const std::string gone_task = rows.front().task();
  {
    grpc::ClientContext context;
    v1::DeleteEpisodeRequest del;
    del.set_episode_id(gone);
    v1::DeleteEpisodeResponse response;
    ASSERT_TRUE(demos_->DeleteEpisode(&context, del, &response).ok());
  }
  std::vector<v1::ImportanceWeight> after;
  v1::WeightsSummary after_summary;
  ASSERT_TRUE(read(&after, &after_summary).ok());
  ASSERT_EQ(after.size(), rows.size());
  double gone_mass = 0;
  int64_t nameless = 0;
  for (size_t i = 0; i < rows.size(); ++i) {
    EXPECT_EQ(after[i].step_index(), rows[i].step_index());
    EXPECT_EQ(after[i].weight(), rows[i].weight());
    if (rows[i].episode_id() == gone) {
      ++nameless;
      gone_mass += rows[i].weight();
      EXPECT_EQ(after[i].episode_id(), "");
      EXPECT_EQ(after[i].task(), "");
    } else {
      EXPECT_EQ(after[i].episode_id(), rows[i].episode_id());
    }
  }
  EXPECT_EQ(nameless, 200);
  EXPECT_NEAR(after_summary.mass_per_task().at(gone_task),
              summary.mass_per_task().at(gone_task) - gone_mass, 1e-5);
}

// Standardised states: D_train's statistics are published with
// theta*, survive a restart, carry over to adaptations and to continued
// training, and a raw-state policy cannot be continued as a standardised one.
TEST_F(TrainingTest, StandardizedStatesTravelWithThePolicyAndItsAdaptations) {
  SetUpTaskShift();
  JobStream raw = Train(400, false);
  ASSERT_TRUE(raw.status.ok()) << raw.status.error_message();
  EXPECT_EQ(GetPolicy("").state_standardization().mean_size(), 0);  // the paper's: raw states
  JobStream z = Train(400, true);
  ASSERT_TRUE(z.status.ok()) << z.status.error_message();
  const v1::Policy theta = GetPolicy("");
  ASSERT_EQ(theta.version(), 2);
  ASSERT_EQ(theta.state_standardization().mean_size(), kDim);
  ASSERT_EQ(theta.state_standardization().scale_size(), kDim);
  for (int j = 0; j < kDim; ++j) {
    // The recorded features are N(0, 1): 1,200 rows of them.
    EXPECT_NEAR(theta.state_standardization().mean(j), 0.0f, 0.15f) << j;
    EXPECT_NEAR(theta.state_standardization().scale(j), 1.0f, 0.15f) << j;
  }
  EXPECT_TRUE(theta.provenance().train_parameters().standardize_states());
  EXPECT_EQ(theta.provenance().train_steps_taken(), 400);  // no tolerance: every step
  EXPECT_GT(theta.provenance().final_gradient_norm(), 0.0);

  // Stored, not recomputed: the same after a restart.
  ASSERT_OK(server_->Stop().status());
  ASSERT_OK(server_->Start());
  Connect();
  const v1::Policy reloaded = GetPolicy("");
  EXPECT_TRUE(google::protobuf::util::MessageDifferencer::Equals(reloaded.state_standardization(),
                                                                 theta.state_standardization()));

  JobStream adapted = Adapt(AdaptRequest(v1::ADAPT_METHOD_WEIGHTED, 100));
  ASSERT_TRUE(adapted.status.ok()) << adapted.status.error_message();
  const v1::Policy phi = GetPolicy("test-a");
  EXPECT_TRUE(google::protobuf::util::MessageDifferencer::Equals(phi.state_standardization(),
                                                                 theta.state_standardization()));
  EXPECT_GT(adapted.last().test_accuracy(), 0.8);

  // Continuing theta* (DAgger aggregation) keeps its statistics.
  JobStream continued = Train(50, false, 2);
  ASSERT_TRUE(continued.status.ok()) << continued.status.error_message();
  EXPECT_TRUE(google::protobuf::util::MessageDifferencer::Equals(GetPolicy("").state_standardization(),
                                                                 theta.state_standardization()));
  // A raw-state policy cannot be continued as a standardised one.
  JobStream refused = Train(50, true, 1);
  EXPECT_THAT(refused.status,
              StatusIs(absl::StatusCode::kInvalidArgument,
                       AllOf(HasSubstr("parameters.standardize_states"),
                             HasSubstr("initial_version 1 takes raw states"))));
}

// Label noise (PAPER.md section 6, claim 1): half of the training steps
// carry a wrong label; the test task is clean. Through the real API, the
// corrupted steps get less weight than the clean ones, P ranks clean above
// corrupted far better than chance, and a KL penalty spreads P (a higher
// effective sample size).
TEST_F(TrainingTest, CorruptedDemonstrationsGetLessWeightAndThePenaltySpreadsIt) {
  ASSERT_TRUE(CreateTask(*demos_, "noisy", v1::SPLIT_TRAIN).ok());
  ASSERT_TRUE(CreateTask(*demos_, "clean-test", v1::SPLIT_TEST).ok());
  std::set<std::pair<std::string, int64_t>> corrupted;
  {
    client::RecorderOptions options;
    options.target = server_->address();
    auto recorder = client::Recorder::Create(options).value();
    std::mt19937 rng(7);
    std::normal_distribution<float> n(0, 1);
    std::uniform_int_distribution<int> other(1, kActions - 1);
    for (int e = 0; e < 4; ++e) {
      v1::EpisodeStart start;
      start.set_episode_id(absl::StrCat("noisy-", e));
      start.set_task("noisy");
      start.set_source(v1::SOURCE_HUMAN);
      ASSERT_OK(recorder->StartEpisode(start));
      for (int i = 0; i < 200; ++i) {
        std::vector<float> x(kDim);
        for (float& v : x) v = n(rng);
        int label = Label(0, x);
        if ((i + e) % 2 == 0) {  // half the labels corrupted
          label = (label + other(rng)) % kActions;
          corrupted.insert({start.episode_id(), i});
        }
        v1::Step step;
        step.set_episode_id(start.episode_id());
        step.set_index(i);
        for (float v : x) step.mutable_observation()->mutable_features()->add_values(v);
        step.set_expert_action(label);
        ASSERT_OK(recorder->AddStep(step));
      }
      ASSERT_OK(recorder->EndEpisode(start.episode_id()));
    }
    ASSERT_OK(recorder->Close(absl::Seconds(60)));
  }
  Record("clean-test", 0, 1, 200, 8);
  ASSERT_TRUE(Train(300).status.ok());

  auto adapt = [&](float kl_weight) {
    v1::AdaptRequest request = AdaptRequest(v1::ADAPT_METHOD_WEIGHTED, 150);
    request.set_test_task("clean-test");
    request.mutable_parameters()->set_kl_weight(kl_weight);
    request.mutable_parameters()->set_reset_weights(true);
    JobStream r = Adapt(request);
    EXPECT_TRUE(r.status.ok()) << r.status.error_message();
    return r.last().effective_sample_size();
  };
  const double ess_plain = adapt(0.0f);

  grpc::ClientContext context;
  v1::GetImportanceWeightsRequest wr;
  wr.set_test_task("clean-test");
  auto reader = models_->GetImportanceWeights(&context, wr);
  v1::ImportanceWeightsChunk chunk;
  std::vector<std::pair<float, bool>> weights;  // (P, clean)
  while (reader->Read(&chunk)) {
    if (!chunk.has_weight()) continue;
    const bool bad = corrupted.contains({chunk.weight().episode_id(), chunk.weight().step_index()});
    weights.push_back({chunk.weight().weight(), !bad});
  }
  ASSERT_TRUE(reader->Finish().ok());
  ASSERT_EQ(weights.size(), 800u);
  double clean_sum = 0, bad_sum = 0;
  int clean_n = 0, bad_n = 0;
  for (auto [w, clean] : weights) {
    (clean ? clean_sum : bad_sum) += w;
    (clean ? clean_n : bad_n) += 1;
  }
  ASSERT_EQ(bad_n, 400);
  EXPECT_LT(bad_sum / bad_n, 0.5 * clean_sum / clean_n);
  // AUROC: the chance that a clean step outweighs a corrupted one.
  std::sort(weights.begin(), weights.end());
  double rank_sum = 0;
  for (size_t i = 0; i < weights.size(); ++i) {
    if (weights[i].second) rank_sum += static_cast<double>(i + 1);
  }
  const double auroc = (rank_sum - clean_n * (clean_n + 1) / 2.0) / (double(clean_n) * bad_n);
  std::printf("label noise through the API: mean P clean %.3g, corrupted %.3g, AUROC %.3f\n",
              clean_sum / clean_n, bad_sum / bad_n, auroc);
  EXPECT_GT(auroc, 0.8);

  const double ess_penalised = adapt(0.05f);
  std::printf("effective sample size: %.1f plain, %.1f with a KL penalty of 0.05\n", ess_plain,
              ess_penalised);
  EXPECT_GT(ess_penalised, 2.0 * ess_plain);
}

// client::Client follows a job to its end: every report reaches
// on_progress in order, and the cancel flag, set from the progress
// callback here, cancels the job on the server, whose CANCELLED report
// ends the follow.
TEST_F(TrainingTest, TheClientFollowsAJobToItsEndAndItsCancelFlagCancelsIt) {
  SetUpTaskShift();
  ASSERT_OK_AND_ASSIGN(std::unique_ptr<client::Client> server, client::Client::Connect(server_->address()));
  v1::TrainPolicyRequest train;
  train.mutable_parameters()->set_steps(100);
  train.mutable_parameters()->set_alpha(0.5f);
  std::vector<v1::JobProgress> reports;
  client::FollowOptions follow;
  follow.on_progress = [&](const v1::JobProgress& p) { reports.push_back(p); };
  ASSERT_OK_AND_ASSIGN(const v1::JobProgress trained, server->TrainPolicy(train, follow));
  EXPECT_EQ(trained.state(), v1::JOB_STATE_SUCCEEDED);
  ASSERT_FALSE(reports.empty());
  EXPECT_EQ(reports.back().job_id(), trained.job_id());
  for (size_t i = 1; i < reports.size(); ++i) EXPECT_EQ(reports[i].job_id(), reports[0].job_id());
  ASSERT_OK_AND_ASSIGN(const v1::Policy theta, server->GetPolicy("", trained.policy_version()));
  EXPECT_EQ(theta.version(), trained.policy_version());

  std::atomic<bool> cancel{false};
  client::FollowOptions cancelling;
  cancelling.cancel = &cancel;
  cancelling.on_progress = [&](const v1::JobProgress&) { cancel = true; };
  const absl::StatusOr<v1::JobProgress> adapted =
      server->Adapt(AdaptRequest(v1::ADAPT_METHOD_WEIGHTED, 5'000'000), cancelling);
  EXPECT_EQ(adapted.status().code(), absl::StatusCode::kCancelled) << adapted.status();
  ASSERT_OK_AND_ASSIGN(const std::vector<v1::Job> jobs, [&]() -> absl::StatusOr<std::vector<v1::Job>> {
    grpc::ClientContext context;
    v1::ListJobsRequest request;
    request.set_task("test-a");
    v1::ListJobsResponse response;
    const grpc::Status status = server->training().ListJobs(&context, request, &response);
    if (!status.ok()) return absl::UnknownError(status.error_message());
    return std::vector<v1::Job>(response.jobs().begin(), response.jobs().end());
  }());
  ASSERT_EQ(jobs.size(), 1u);
  EXPECT_EQ(jobs[0].state(), v1::JOB_STATE_CANCELLED);
}

TEST_F(TrainingTest, CancelledJobPublishesNothingAndSecondJobForATargetIsAborted) {
  SetUpTaskShift();
  ASSERT_TRUE(Train(100).status.ok());
  grpc::ClientContext context;
  auto reader = training_->Adapt(&context, AdaptRequest(v1::ADAPT_METHOD_WEIGHTED, 5'000'000));
  v1::JobProgress first;
  ASSERT_TRUE(reader->Read(&first));
  const std::string job_id = first.job_id();
  // One job per target.
  JobStream second = Adapt(AdaptRequest(v1::ADAPT_METHOD_FINETUNE, 10));
  EXPECT_THAT(second.status, StatusIs(absl::StatusCode::kAborted, HasSubstr(job_id)));
  {
    grpc::ClientContext cancel_context;
    v1::CancelJobRequest cancel;
    cancel.set_job_id(job_id);
    v1::Job job;
    ASSERT_TRUE(training_->CancelJob(&cancel_context, cancel, &job).ok());
  }
  JobStream rest = Drain(reader);
  EXPECT_EQ(rest.status.error_code(), grpc::StatusCode::CANCELLED) << rest.status.error_message();
  EXPECT_EQ(rest.last().state(), v1::JOB_STATE_CANCELLED);
  grpc::Status status;
  GetPolicy("test-a", &status);
  EXPECT_THAT(status, StatusIs(absl::StatusCode::kNotFound, HasSubstr("test-a")));
  // The target is free again.
  EXPECT_TRUE(Adapt(AdaptRequest(v1::ADAPT_METHOD_FINETUNE, 10)).status.ok());
}

TEST_F(TrainingTest, JobsSurviveAsRecordsAndAnInterruptedOneShowsAsFailed) {
  SetUpTaskShift();
  ASSERT_TRUE(Train(100).status.ok());
  std::string job_id;
  {
    grpc::ClientContext context;
    auto reader = training_->Adapt(&context, AdaptRequest(v1::ADAPT_METHOD_WEIGHTED, 5'000'000));
    v1::JobProgress p;
    ASSERT_TRUE(reader->Read(&p));
    job_id = p.job_id();
    // The job outlives the caller's stream.
    context.TryCancel();
    (void)reader->Finish();
  }
  {
    grpc::ClientContext context;
    v1::GetJobRequest get;
    get.set_job_id(job_id);
    v1::Job job;
    ASSERT_TRUE(training_->GetJob(&context, get, &job).ok());
    EXPECT_TRUE(job.state() == v1::JOB_STATE_RUNNING || job.state() == v1::JOB_STATE_QUEUED);
  }
  server_->Kill();  // a crash mid-job
  ASSERT_OK(server_->Start());
  Connect();
  grpc::ClientContext context;
  v1::ListJobsRequest list;
  v1::ListJobsResponse jobs;
  ASSERT_TRUE(training_->ListJobs(&context, list, &jobs).ok());
  ASSERT_EQ(jobs.jobs_size(), 2);
  EXPECT_EQ(jobs.jobs(0).state(), v1::JOB_STATE_SUCCEEDED);
  EXPECT_EQ(jobs.jobs(1).job_id(), job_id);
  EXPECT_EQ(jobs.jobs(1).state(), v1::JOB_STATE_FAILED);
  EXPECT_THAT(jobs.jobs(1).error(), HasSubstr("interrupted"));
  grpc::Status status;
  GetPolicy("test-a", &status);
  EXPECT_EQ(status.error_code(), grpc::StatusCode::NOT_FOUND);
  EXPECT_EQ(GetPolicy("").version(), 1);  // what was published before is intact
}

TEST_F(TrainingTest, BadRequestsGetClearStatuses) {
  ASSERT_TRUE(CreateTask(*demos_, "rule-a", v1::SPLIT_TRAIN).ok());
  ASSERT_TRUE(CreateTask(*demos_, "test-a", v1::SPLIT_TEST).ok());
  // Nothing recorded yet.
  EXPECT_THAT(Train().status, StatusIs(absl::StatusCode::kFailedPrecondition,
                                       AllOf(HasSubstr("D_train is empty"), HasSubstr("record"))));
  Record("rule-a", 0, 1, 100, 1);
  EXPECT_THAT(Adapt(AdaptRequest(v1::ADAPT_METHOD_WEIGHTED, 10)).status,
              StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("TrainPolicy first")));
  ASSERT_TRUE(Train(50).status.ok());
  EXPECT_THAT(Adapt(AdaptRequest(v1::ADAPT_METHOD_WEIGHTED, 10)).status,
              StatusIs(absl::StatusCode::kFailedPrecondition,
                       AllOf(HasSubstr("D_test is empty"), HasSubstr("test-a"))));
  Record("test-a", 0, 1, 50, 2);
  v1::AdaptRequest unknown = AdaptRequest(v1::ADAPT_METHOD_WEIGHTED, 10);
  unknown.set_test_task("nope");
  EXPECT_THAT(Adapt(unknown).status, StatusIs(absl::StatusCode::kNotFound, HasSubstr("nope")));
  v1::AdaptRequest train_as_test = AdaptRequest(v1::ADAPT_METHOD_WEIGHTED, 10);
  train_as_test.set_test_task("rule-a");
  EXPECT_THAT(Adapt(train_as_test).status,
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("TRAIN task")));
  v1::AdaptRequest bad_gamma = AdaptRequest(v1::ADAPT_METHOD_WEIGHTED, 10);
  bad_gamma.mutable_parameters()->set_gamma(-1);
  EXPECT_THAT(Adapt(bad_gamma).status,
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("parameters: gamma")));
  for (auto [field, set] : std::vector<std::pair<std::string, std::function<void(v1::TrainPolicyParameters*)>>>{
           {"parameters.optimizer: unknown value 7",
            [](v1::TrainPolicyParameters* p) { p->set_optimizer(static_cast<v1::PolicyOptimizer>(7)); }},
           {"parameters: gradient_tolerance", [](v1::TrainPolicyParameters* p) { p->set_gradient_tolerance(-2); }}}) {
    grpc::ClientContext context;
    v1::TrainPolicyRequest request;
    set(request.mutable_parameters());
    auto reader = training_->TrainPolicy(&context, request);
    EXPECT_THAT(Drain(reader).status, StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr(field)));
  }
  v1::AdaptRequest bf16_shared = AdaptRequest(v1::ADAPT_METHOD_WEIGHTED, 10);
  bf16_shared.mutable_parameters()->set_state_precision(v1::STATE_PRECISION_BFLOAT16);
  bf16_shared.mutable_parameters()->set_sharing(v1::WEIGHT_SHARING_PER_TASK);
  EXPECT_THAT(Adapt(bf16_shared).status,
              StatusIs(absl::StatusCode::kInvalidArgument,
                       HasSubstr("parameters: state_precision: BFLOAT16 needs per-sample weights")));
  v1::AdaptRequest bad_precision = AdaptRequest(v1::ADAPT_METHOD_WEIGHTED, 10);
  bad_precision.mutable_parameters()->set_state_precision(static_cast<v1::StatePrecision>(9));
  EXPECT_THAT(Adapt(bad_precision).status,
              StatusIs(absl::StatusCode::kInvalidArgument,
                       HasSubstr("parameters.state_precision: unknown value 9")));
  v1::AdaptRequest bad_version = AdaptRequest(v1::ADAPT_METHOD_WEIGHTED, 10);
  bad_version.set_base_version(42);
  EXPECT_THAT(Adapt(bad_version).status,
              StatusIs(absl::StatusCode::kNotFound, HasSubstr("version 42")));
  v1::AdaptRequest bad_tasks = AdaptRequest(v1::ADAPT_METHOD_WEIGHTED, 10);
  bad_tasks.add_train_tasks("missing-task");
  EXPECT_THAT(Adapt(bad_tasks).status,
              StatusIs(absl::StatusCode::kNotFound, HasSubstr("missing-task")));
  {
    grpc::ClientContext context;
    v1::TrainPolicyRequest request;
    request.mutable_parameters()->set_steps(-5);
    auto reader = training_->TrainPolicy(&context, request);
    EXPECT_THAT(Drain(reader).status,
                StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("parameters.steps")));
  }
  // States whose dimensions disagree.
  ASSERT_TRUE(CreateTask(*demos_, "wide", v1::SPLIT_TRAIN).ok());
  Record("wide", 0, 1, 20, 3, kDim + 2);
  JobStream mixed = Train(10);
  EXPECT_THAT(mixed.status, StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("dimensions disagree")));
  EXPECT_EQ(mixed.last().state(), v1::JOB_STATE_FAILED);
  {
    grpc::ClientContext context;
    v1::GetJobRequest get;
    get.set_job_id("no-such-job");
    v1::Job job;
    EXPECT_THAT(training_->GetJob(&context, get, &job),
                StatusIs(absl::StatusCode::kNotFound, HasSubstr("no-such-job")));
  }
  {
    grpc::ClientContext context;
    v1::GetImportanceWeightsRequest wr;
    wr.set_test_task("test-a");
    auto reader = models_->GetImportanceWeights(&context, wr);
    v1::ImportanceWeightsChunk chunk;
    while (reader->Read(&chunk)) {
    }
    EXPECT_THAT(reader->Finish(), StatusIs(absl::StatusCode::kNotFound, HasSubstr("WEIGHTED")));
  }
}

}  // namespace
}  // namespace metaadapt::testing
