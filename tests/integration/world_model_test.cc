// The world model through the real server: image episodes recorded through
// the Recorder, TrainWorldModel (its phases streamed), GetWorldModel in
// chunks with the reconstruction sheet, the cached states against the
// client Agent's (within 1e-5), TrainPolicy and Adapt on world-model states,
// states for steps recorded after the model, a restart, and every bad
// request of the issue, each leaving the stored data as it was.
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <filesystem>
#include <set>
#include <thread>

#include <opencv2/imgcodecs.hpp>

#include "client/lib/agent.h"
#include "client/lib/models.h"
#include "client/lib/recorder.h"
#include "client/lib/synthetic.h"
#include "common/observation.h"
#include "metaadapt/v1/model.grpc.pb.h"
#include "metaadapt/v1/training.grpc.pb.h"
#include "tests/integration/integration_util.h"
#include "common/sqlite/sqlite.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::testing {
namespace {

using ::testing::HasSubstr;



class WorldModelTest : public LiveServerTest {
 protected:
  WorldModelTest() : LiveServerTest("metaadapt-world-model", {"--job_threads=1"}) {}

  // Synthetic image episodes (size x size PNG); the agent "drives" on odd
  // steps (agent_action set, the expert in control on the others), so the
  // executed action differs from the label on some steps.
  void Record(const std::string& task, int episodes, int steps, uint64_t seed, int size = 64,
              v1::Source source = v1::SOURCE_EXPERT) {
    client::RecorderOptions options;
    options.target = server_->address();
    auto recorder = client::Recorder::Create(options).value();
    for (int e = 0; e < episodes; ++e) {
      v1::EpisodeStart start;
      start.set_episode_id(absl::StrCat(task, "-", seed, "-", e));
      start.set_task(task);
      start.set_source(source);
      ASSERT_OK(recorder->StartEpisode(start));
      for (int i = 0; i < steps; ++i) {
        v1::Step step = client::SyntheticPngStep(start.episode_id(), seed * 100 + e, i, size);
        step.set_expert_in_control(i % 2 == 0);
        step.set_agent_action((step.expert_action() + 1 + i % 3) % 5);
        ASSERT_OK(recorder->AddStep(step));
      }
      ASSERT_OK(recorder->EndEpisode(start.episode_id()));
    }
    ASSERT_OK(recorder->Close(absl::Seconds(60)));
  }

  JobStream TrainWorldModel(const v1::TrainWorldModelRequest& request) {
    grpc::ClientContext context;
    context.set_deadline(In(300));
    auto reader = training_->TrainWorldModel(&context, request);
    return Drain(reader);
  }
  JobStream TrainWorldModel() {
    v1::TrainWorldModelRequest request;
    *request.mutable_parameters() = TinyWorldModelParameters();
    return TrainWorldModel(request);
  }

  grpc::Status ReadStates(const std::string& episode, int64_t version, std::vector<v1::StepState>* out) {
    grpc::ClientContext context;
    context.set_deadline(In(120));
    v1::ReadStatesRequest request;
    request.set_episode_id(episode);
    request.set_world_model_version(version);
    auto reader = models_->ReadStates(&context, request);
    v1::StatesChunk chunk;
    while (reader->Read(&chunk)) {
      for (const v1::StepState& s : chunk.states()) out->push_back(s);
    }
    return reader->Finish();
  }

  int64_t StoredSteps() {
    grpc::ClientContext context;
    context.set_deadline(In(10));
    v1::GetStatsResponse stats;
    EXPECT_TRUE(demos_->GetStats(&context, v1::GetStatsRequest(), &stats).ok());
    return stats.train_steps() + stats.test_steps();
  }

  void SetUpTasks() {
    ASSERT_TRUE(CreateTask(*demos_, "track-a", v1::SPLIT_TRAIN).ok());
    ASSERT_TRUE(CreateTask(*demos_, "track-b", v1::SPLIT_TRAIN).ok());
    ASSERT_TRUE(CreateTask(*demos_, "night", v1::SPLIT_TEST).ok());
    Record("track-a", 2, 40, 1);
    Record("track-b", 2, 40, 2);
    Record("night", 1, 30, 3, 64, v1::SOURCE_AGENT);
  }

};

TEST_F(WorldModelTest, TrainsPublishesAndServesTheWorldModel) {
  SetUpTasks();
  const JobStream job = TrainWorldModel();
  ASSERT_TRUE(job.status.ok()) << job.status.error_message();
  std::set<std::string> phases;
  int64_t states_reports = 0;
  for (const v1::JobProgress& p : job.progress) {
    phases.insert(p.world_model().phase());
    // World-model figures travel in world_model, never in the adaptation's fields.
    EXPECT_EQ(p.weighted_train_loss(), 0.0) << p.world_model().phase();
    if (p.world_model().phase() == "vae") {
      EXPECT_GT(p.world_model().loss(), 0.0);
    }
    if (p.world_model().phase() == "states") {
      ++states_reports;
      EXPECT_GE(p.world_model().episodes(), p.world_model().episodes_done());
      EXPECT_GT(p.world_model().episodes_done(), 0);
      EXPECT_EQ(p.world_model().epoch(), 0);
    }
  }
  EXPECT_GT(states_reports, 0);
  EXPECT_TRUE(phases.count("vae") && phases.count("mdn_rnn") && phases.count("states"))
      << "phases seen: " << phases.size();
  EXPECT_EQ(job.last().state(), v1::JOB_STATE_SUCCEEDED);
  EXPECT_EQ(job.last().world_model_version(), 1);

  std::string sheet;
  ASSERT_OK_AND_ASSIGN(v1::WorldModel model, client::FetchWorldModel(*models_, 0, &sheet));
  EXPECT_EQ(model.version(), 1);
  EXPECT_EQ(model.state_kind(), v1::STATE_KIND_Z_AND_H);
  EXPECT_EQ(model.state_dim(), 4 + 8);
  EXPECT_EQ(model.preprocessing().frame_width(), 64);
  EXPECT_EQ(model.provenance().episodes(), 4);  // the expert episodes of the train tasks
  EXPECT_EQ(model.provenance().frames(), 160);
  EXPECT_GT(model.provenance().final_reconstruction_loss(), 0.0);
  // The sheet: 8 frames over their decodings, scaled 2x.
  const cv::Mat png = cv::imdecode(std::vector<uint8_t>(sheet.begin(), sheet.end()), cv::IMREAD_COLOR);
  ASSERT_FALSE(png.empty());
  EXPECT_EQ(png.rows, 2 * 64 * 2);
  EXPECT_EQ(png.cols, 8 * 64 * 2);

  grpc::ClientContext context;
  context.set_deadline(In(10));
  v1::ListWorldModelsResponse list;
  ASSERT_TRUE(models_->ListWorldModels(&context, v1::ListWorldModelsRequest(), &list).ok());
  ASSERT_EQ(list.world_models_size(), 1);
  EXPECT_EQ(list.world_models(0).parameters_size(), 0);  // headers only
}

TEST_F(WorldModelTest, AgentStatesEqualTheServersCachedStates) {
  SetUpTasks();
  ASSERT_TRUE(TrainWorldModel().status.ok());
  ASSERT_OK_AND_ASSIGN(v1::WorldModel model, client::FetchWorldModel(*models_, 0));
  // A policy over the model's states, so that an Agent can be built.
  v1::Policy policy;
  policy.set_version(1);
  policy.set_action_count(5);
  policy.set_state_dim(model.state_dim());
  policy.mutable_parameters()->Resize(5 * (model.state_dim() + 1), 0.01f);
  policy.mutable_provenance()->set_world_model_version(model.version());
  ASSERT_OK_AND_ASSIGN(std::unique_ptr<client::Agent> agent, client::Agent::Create(model, policy));

  for (const std::string episode : {"track-a-1-0", "night-3-0"}) {
    std::vector<v1::StepState> states;
    ASSERT_TRUE(ReadStates(episode, 0, &states).ok()) << episode;
    const std::vector<v1::Step> steps = ReadAll(*demos_, episode);
    ASSERT_EQ(states.size(), steps.size());
    agent->Reset();
    double worst = 0.0;
    for (size_t t = 0; t < steps.size(); ++t) {
      ASSERT_OK_AND_ASSIGN(cv::Mat rgb, DecodeImageRgb(steps[t].observation().image()));
      ASSERT_OK(agent->Act(rgb).status());
      const v1::Step& s = steps[t];
      agent->Observe(s.expert_in_control() ? s.expert_action() : s.agent_action());
      ASSERT_EQ(states[t].step_index(), static_cast<int64_t>(t));
      ASSERT_EQ(states[t].state_size(), agent->state_dim());
      for (int j = 0; j < agent->state_dim(); ++j) {
        worst = std::max(worst, std::abs(double{states[t].state(j)} - agent->state()[j]));
      }
    }
    EXPECT_LT(worst, 1e-5) << episode;
    // h carries the past: states differ after the first step.
    EXPECT_NE(states[0].state(5), states[10].state(5));
  }
}

TEST_F(WorldModelTest, PoliciesTrainAndAdaptOnWorldModelStates) {
  SetUpTasks();
  ASSERT_TRUE(TrainWorldModel().status.ok());
  {
    grpc::ClientContext context;
    context.set_deadline(In(120));
    v1::TrainPolicyRequest request;
    request.set_states(v1::STATE_INPUT_WORLD_MODEL);
    request.mutable_parameters()->set_steps(50);
    auto reader = training_->TrainPolicy(&context, request);
    const JobStream r = Drain(reader);
    ASSERT_TRUE(r.status.ok()) << r.status.error_message();
  }
  ASSERT_OK_AND_ASSIGN(v1::Policy theta, client::FetchPolicy(*models_, "", 0));
  EXPECT_EQ(theta.state_dim(), 12);
  EXPECT_EQ(theta.provenance().world_model_version(), 1);
  EXPECT_EQ(theta.provenance().train_samples(), 160);
  // AUTO picks the world model too: the tasks have no feature vectors.
  {
    grpc::ClientContext context;
    context.set_deadline(In(120));
    v1::TrainPolicyRequest request;
    request.mutable_parameters()->set_steps(10);
    auto reader = training_->TrainPolicy(&context, request);
    ASSERT_TRUE(Drain(reader).status.ok());
  }
  // Adapt follows the base policy's world model, with D_test from images.
  grpc::ClientContext context;
  context.set_deadline(In(120));
  v1::AdaptRequest request;
  request.set_test_task("night");
  request.set_method(v1::ADAPT_METHOD_WEIGHTED);
  request.mutable_parameters()->set_iterations(20);
  auto reader = training_->Adapt(&context, request);
  const JobStream r = Drain(reader);
  ASSERT_TRUE(r.status.ok()) << r.status.error_message();
  ASSERT_OK_AND_ASSIGN(v1::Policy phi, client::FetchPolicy(*models_, "night", 0));
  EXPECT_EQ(phi.provenance().world_model_version(), 1);
  EXPECT_EQ(phi.provenance().test_samples(), 30);
}

TEST_F(WorldModelTest, StepsRecordedLaterAndAfterARestartGetTheirStates) {
  SetUpTasks();
  ASSERT_TRUE(TrainWorldModel().status.ok());
  Record("track-a", 1, 25, 9);  // after the model was published
  // The server computes its states in the background once it ends; read
  // the file directly, so that ReadStates (which would compute them) is
  // not what makes them appear. Bounded: 100 polls of 100 ms.
  storage::OpenOptions read_only;
  read_only.read_only = true;
  ASSERT_OK_AND_ASSIGN(std::unique_ptr<storage::Database> db,
                       storage::Database::Open(db_path(), read_only));
  int64_t cached = 0;
  for (int i = 0; i < 100 && cached < 25; ++i) {
    ASSERT_OK_AND_ASSIGN(cached, db->QueryInt(
        "SELECT COUNT(*) FROM step_states WHERE episode_id = "
        "(SELECT id FROM episodes WHERE episode_key = 'track-a-9-0')"));
    if (cached < 25) std::this_thread::sleep_for(std::chrono::milliseconds(100));
  }
  EXPECT_EQ(cached, 25);
  db.reset();
  std::vector<v1::StepState> states;
  ASSERT_TRUE(ReadStates("track-a-9-0", 1, &states).ok());
  EXPECT_EQ(states.size(), 25u);
  server_.reset();
  StartServer();
  std::vector<v1::StepState> again;
  ASSERT_TRUE(ReadStates("track-a-9-0", 1, &again).ok());
  ASSERT_EQ(again.size(), states.size());
  for (size_t i = 0; i < states.size(); ++i) {
    for (int j = 0; j < states[i].state_size(); ++j) ASSERT_EQ(again[i].state(j), states[i].state(j));
  }
  ASSERT_OK_AND_ASSIGN(v1::WorldModel model, client::FetchWorldModel(*models_, 1));
  EXPECT_EQ(model.version(), 1);
}

TEST_F(WorldModelTest, OneWorldModelJobAtATimeAndACancelledOnePublishesNothing) {
  SetUpTasks();
  // A long job: many epochs of the tiny model.
  v1::TrainWorldModelRequest request;
  *request.mutable_parameters() = TinyWorldModelParameters();
  request.mutable_parameters()->set_vae_epochs(5000);
  grpc::ClientContext context;
  context.set_deadline(In(120));
  auto reader = training_->TrainWorldModel(&context, request);
  v1::JobProgress first;
  ASSERT_TRUE(reader->Read(&first));
  // A second world-model job is refused; a policy job is another target
  // (it fails for its own reason: there are no states yet).
  const JobStream second = TrainWorldModel();
  EXPECT_THAT(second.status, StatusIs(absl::StatusCode::kAborted,
                                      HasSubstr("is already writing the world model")));
  {
    grpc::ClientContext c;
    c.set_deadline(In(30));
    v1::TrainPolicyRequest policy_request;
    policy_request.set_states(v1::STATE_INPUT_WORLD_MODEL);
    auto policy_reader = training_->TrainPolicy(&c, policy_request);
    EXPECT_THAT(Drain(policy_reader).status,
                StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("no world model yet")));
  }
  {
    grpc::ClientContext c;
    c.set_deadline(In(10));
    v1::CancelJobRequest cancel;
    cancel.set_job_id(first.job_id());
    v1::Job job;
    ASSERT_TRUE(training_->CancelJob(&c, cancel, &job).ok());
  }
  const JobStream rest = Drain(reader);
  EXPECT_THAT(rest.status, StatusIs(absl::StatusCode::kCancelled, HasSubstr("cancel")));
  EXPECT_THAT(client::FetchWorldModel(*models_, 0).status(),
              StatusIs(absl::StatusCode::kNotFound, HasSubstr("no world model yet")));
  // The target is free again.
  EXPECT_TRUE(TrainWorldModel().status.ok());
}

TEST_F(WorldModelTest, ACrashMidJobLeavesThePublishedModelAndItsStates) {
  SetUpTasks();
  ASSERT_TRUE(TrainWorldModel().status.ok());
  std::vector<v1::StepState> before;
  ASSERT_TRUE(ReadStates("track-b-2-1", 1, &before).ok());
  std::string job_id;
  {
    v1::TrainWorldModelRequest request;
    *request.mutable_parameters() = TinyWorldModelParameters();
    request.mutable_parameters()->set_vae_epochs(5000);
    grpc::ClientContext context;
    context.set_deadline(In(60));
    auto reader = training_->TrainWorldModel(&context, request);
    v1::JobProgress p;
    ASSERT_TRUE(reader->Read(&p));
    job_id = p.job_id();
    context.TryCancel();  // the job outlives the stream
    (void)reader->Finish();
  }
  server_->Kill();  // a crash mid-job
  ASSERT_OK(server_->Start());
  Connect();
  {
    grpc::ClientContext context;
    context.set_deadline(In(10));
    v1::GetJobRequest get;
    get.set_job_id(job_id);
    v1::Job job;
    ASSERT_TRUE(training_->GetJob(&context, get, &job).ok());
    EXPECT_EQ(job.kind(), v1::JOB_KIND_TRAIN_WORLD_MODEL);
    EXPECT_EQ(job.state(), v1::JOB_STATE_FAILED);
    EXPECT_THAT(job.error(), HasSubstr("interrupted"));
  }
  ASSERT_OK_AND_ASSIGN(v1::WorldModel latest, client::FetchWorldModel(*models_, 0));
  EXPECT_EQ(latest.version(), 1);
  std::vector<v1::StepState> after;
  ASSERT_TRUE(ReadStates("track-b-2-1", 1, &after).ok());
  ASSERT_EQ(after.size(), before.size());
  for (size_t i = 0; i < after.size(); ++i) {
    for (int j = 0; j < after[i].state_size(); ++j) ASSERT_EQ(after[i].state(j), before[i].state(j));
  }
  const JobStream next = TrainWorldModel();
  ASSERT_TRUE(next.status.ok()) << next.status.error_message();
  EXPECT_EQ(next.last().world_model_version(), 2);
}

TEST_F(WorldModelTest, BadRequestsGetClearStatusesAndChangeNothing) {
  ASSERT_TRUE(CreateTask(*demos_, "track-a", v1::SPLIT_TRAIN).ok());
  ASSERT_TRUE(CreateTask(*demos_, "big", v1::SPLIT_TRAIN).ok());
  ASSERT_TRUE(CreateTask(*demos_, "vectors", v1::SPLIT_TRAIN).ok());
  // Before any world model: NOT_FOUND / FAILED_PRECONDITION.
  EXPECT_THAT(client::FetchWorldModel(*models_, 0).status(),
              StatusIs(absl::StatusCode::kNotFound, HasSubstr("no world model yet")));
  // An episode without frames, and no image episodes to train on.
  ASSERT_TRUE(RunStream(*demos_, {StartRequest("vec-0", "vectors"), AsRequest(FeatureStep("vec-0", 0)),
                                  EndRequest("vec-0", 1)})
                  .status.ok());
  {
    v1::TrainWorldModelRequest request;
    request.add_tasks("vectors");
    EXPECT_THAT(TrainWorldModel(request).status,
                StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("no image episodes")));
  }
  Record("track-a", 1, 20, 1);
  Record("big", 1, 20, 2, /*size=*/32);
  const int64_t stored = StoredSteps();
  // Frames of two sizes.
  {
    v1::TrainWorldModelRequest request;
    request.add_tasks("track-a");
    request.add_tasks("big");
    EXPECT_THAT(TrainWorldModel(request).status,
                StatusIs(absl::StatusCode::kInvalidArgument,
                         HasSubstr("frames of more than one size: episode 'track-a-1-0' has 64x64, "
                                   "episode 'big-2-0' 32x32")));
  }
  // Parameters out of range, named.
  {
    v1::TrainWorldModelRequest request;
    request.add_tasks("track-a");
    *request.mutable_parameters() = TinyWorldModelParameters();
    request.mutable_parameters()->set_vae_epochs(-1);
    EXPECT_THAT(TrainWorldModel(request).status,
                StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("parameters.vae_epochs")));
    request.mutable_parameters()->set_vae_epochs(1);
    request.mutable_parameters()->clear_decoder_channels();
    request.mutable_parameters()->add_decoder_channels(3);
    EXPECT_THAT(TrainWorldModel(request).status,
                StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("parameters.decoder_channels")));
  }
  {
    v1::TrainWorldModelRequest request;
    request.add_tasks("no-such-task");
    EXPECT_THAT(TrainWorldModel(request).status,
                StatusIs(absl::StatusCode::kNotFound, HasSubstr("no-such-task")));
    request.clear_tasks();
    request.add_sources(99);
    EXPECT_THAT(TrainWorldModel(request).status,
                StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("sources: 99")));
  }
  {
    grpc::ClientContext context;
    context.set_deadline(In(30));
    v1::TrainPolicyRequest request;
    request.set_states(v1::STATE_INPUT_WORLD_MODEL);
    auto reader = training_->TrainPolicy(&context, request);
    EXPECT_THAT(Drain(reader).status,
                StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("no world model yet")));
  }
  std::vector<v1::StepState> none;
  EXPECT_THAT(ReadStates("track-a-1-0", 0, &none),
              StatusIs(absl::StatusCode::kNotFound, HasSubstr("no world model yet")));

  // Chosen episodes: unknown, without frames, or mixed with tasks.
  {
    v1::TrainWorldModelRequest request;
    request.add_episode_ids("missing-episode");
    EXPECT_THAT(TrainWorldModel(request).status,
                StatusIs(absl::StatusCode::kNotFound, HasSubstr("episode 'missing-episode' not found")));
    request.clear_episode_ids();
    request.add_episode_ids("vec-0");
    EXPECT_THAT(TrainWorldModel(request).status,
                StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("'vec-0' has no frames")));
    request.add_tasks("track-a");
    EXPECT_THAT(TrainWorldModel(request).status,
                StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("not both")));
  }

  // Now a model of the 64x64 frames of one chosen episode.
  v1::TrainWorldModelRequest request;
  request.add_episode_ids("track-a-1-0");
  *request.mutable_parameters() = TinyWorldModelParameters();
  ASSERT_TRUE(TrainWorldModel(request).status.ok());
  ASSERT_OK_AND_ASSIGN(v1::WorldModel header, client::FetchWorldModel(*models_, 0));
  EXPECT_EQ(header.provenance().episodes(), 1);
  EXPECT_EQ(header.provenance().frames(), 20);
  EXPECT_THAT(ReadStates("vec-0", 0, &none),
              StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("has no frames")));
  EXPECT_THAT(ReadStates("big-2-0", 0, &none),
              StatusIs(absl::StatusCode::kFailedPrecondition,
                       HasSubstr("frames of 32x32; world model version 1 takes 64x64")));
  EXPECT_THAT(ReadStates("nope", 0, &none), StatusIs(absl::StatusCode::kNotFound, HasSubstr("nope")));
  EXPECT_THAT(ReadStates("track-a-1-0", 7, &none),
              StatusIs(absl::StatusCode::kNotFound, HasSubstr("world model version 7 not found")));
  EXPECT_THAT(client::FetchWorldModel(*models_, 7).status(),
              StatusIs(absl::StatusCode::kNotFound, HasSubstr("version 7")));
  EXPECT_TRUE(none.empty());
  // Nothing stored was lost, and the good episode is intact.
  EXPECT_EQ(StoredSteps(), stored);
  EXPECT_EQ(ReadAll(*demos_, "track-a-1-0").size(), 20u);
}

}  // namespace
}  // namespace metaadapt::testing
