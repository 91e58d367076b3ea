// `metaadapt-sim trial` with the real server: expert episodes recorded, a
// tiny world model and a policy on its states trained, a trial run through
// RunTrialEpisodes on a test task and read back (source, policy version,
// labels, overrides), and the server's ReadStates equal to the states the
// client computed. Also the refusal of a policy trained on feature vectors.
#include "tests/sim/trial_util.h"

namespace metaadapt::sim {
namespace {

using ::metaadapt::testing::StatusIs;
using ::testing::AllOf;
using ::testing::HasSubstr;

using testing::In;


class TrialServerTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = testing::MakeTempDir("metaadapt-sim-trial");
    server_ = std::make_unique<testing::ServerProcess>(
        METAADAPT_SERVER_BINARY, dir_ + "/db.sqlite", std::vector<std::string>{"--job_threads=1"});
    ASSERT_OK(server_->Start());
    auto channel = grpc::CreateChannel(server_->address(), grpc::InsecureChannelCredentials());
    demos_ = v1::DemonstrationService::NewStub(channel);
    training_ = v1::TrainingService::NewStub(channel);
    models_ = v1::ModelService::NewStub(channel);
  }
  void TearDown() override {
    if (HasFailure() && server_ != nullptr) std::printf("server log:\n%s\n", server_->ReadLog().c_str());
    server_.reset();
    std::filesystem::remove_all(dir_);
  }
  CliOptions Options(const std::string& task) const {
    CliOptions o;
    o.server = server_->address();
    o.task = task;
    o.progress_seconds = 0;
    o.max_steps = 150;
    return o;
  }

  std::string dir_;
  std::unique_ptr<testing::ServerProcess> server_;
  std::unique_ptr<v1::DemonstrationService::Stub> demos_;
  std::unique_ptr<v1::TrainingService::Stub> training_;
  std::unique_ptr<v1::ModelService::Stub> models_;
};

TEST_F(TrialServerTest, TrialReadsBackAsAnAgentEpisodeWithTheServersStates) {
  // 1. Expert demonstrations: 3 short episodes on each of 2 train tasks.
  for (const char* task : {"classic", "dusk"}) {
    CliOptions o = Options(task);
    o.episodes = 3;
    std::ostringstream out, progress;
    ASSERT_OK(RunRecord(o, out, progress));
    std::printf("%s", out.str().c_str());
  }

  // 2. A tiny world model on their frames.
  int64_t world_model_version = 0;
  {
    grpc::ClientContext context;
    context.set_deadline(In(240));
    v1::TrainWorldModelRequest request;
    request.add_tasks("classic");
    request.add_tasks("dusk");
    v1::WorldModelParameters* p = request.mutable_parameters();
    p->set_latent(4);
    for (int c : {4, 8, 8, 8}) p->add_encoder_channels(c);
    p->set_decoder_dense(8);
    for (int c : {8, 8, 4, 3}) p->add_decoder_channels(c);
    p->set_hidden(8);
    p->set_components(2);
    p->set_vae_epochs(1);
    p->set_mdn_epochs(1);
    p->set_vae_batch_size(32);
    auto reader = training_->TrainWorldModel(&context, request);
    const testing::JobStream d = testing::Drain(reader);
    ASSERT_TRUE(d.status.ok()) << "TrainWorldModel: " << d.status.error_code() << " "
                               << d.status.error_message();
    ASSERT_EQ(d.last().state(), v1::JOB_STATE_SUCCEEDED) << d.last().DebugString();
    world_model_version = d.last().world_model_version();
    ASSERT_GT(world_model_version, 0) << d.last().DebugString();
  }

  // 3. The global policy on its states.
  int64_t policy_version = 0;
  {
    grpc::ClientContext context;
    context.set_deadline(In(240));
    v1::TrainPolicyRequest request;
    request.add_train_tasks("classic");
    request.add_train_tasks("dusk");
    request.set_states(v1::STATE_INPUT_WORLD_MODEL);
    request.set_world_model_version(world_model_version);
    request.mutable_parameters()->set_steps(50);
    request.mutable_parameters()->set_alpha(0.1f);
    auto reader = training_->TrainPolicy(&context, request);
    const testing::JobStream d = testing::Drain(reader);
    ASSERT_TRUE(d.status.ok()) << "TrainPolicy: " << d.status.error_code() << " "
                               << d.status.error_message();
    ASSERT_EQ(d.last().state(), v1::JOB_STATE_SUCCEEDED) << d.last().DebugString();
    policy_version = d.last().policy_version();
    ASSERT_GT(policy_version, 0);
  }

  // 4. A trial on a test task (it has no policy of its own: the global one
  // drives).
  CliOptions o = Options("night");
  // Long enough for the barely trained policy to leave the road.
  o.max_steps = 400;
  std::ostringstream out, progress;
  CollectingSink local;
  TrialHooks hooks;
  hooks.keep_states = true;
  hooks.also_to = &local;
  ASSERT_OK_AND_ASSIGN(TrialResult trial, RunTrialEpisodes(o, out, progress, hooks));
  std::printf("%s", out.str().c_str());
  EXPECT_EQ(trial.policy_task, "");
  EXPECT_EQ(trial.policy_version, policy_version);
  EXPECT_EQ(trial.world_model_version, world_model_version);
  EXPECT_EQ(trial.state_dim, 4 + 8);
  ASSERT_EQ(trial.episodes.size(), 1u);
  ASSERT_EQ(trial.states.size(), 1u);
  const RecordedEpisode& recorded = trial.episodes[0];
  const int64_t n = recorded.summary.steps;
  ASSERT_EQ(static_cast<int64_t>(local.steps().size()), n);
  ASSERT_EQ(static_cast<int64_t>(trial.states[0].size()), n * trial.state_dim);
  EXPECT_THAT(out.str(), HasSubstr("policy global version " + std::to_string(policy_version)));
  EXPECT_THAT(out.str(), HasSubstr(recorded.episode_id + ": episode 0 seed 11: steps"));

  // 5. The episode as stored.
  {
    grpc::ClientContext context;
    context.set_deadline(In(30));
    v1::GetEpisodeRequest request;
    request.set_episode_id(recorded.episode_id);
    request.set_include_overrides(true);
    v1::GetEpisodeResponse got;
    ASSERT_TRUE(demos_->GetEpisode(&context, request, &got).ok());
    const v1::Episode& e = got.episode();
    EXPECT_EQ(e.task(), "night");
    EXPECT_EQ(e.source(), v1::SOURCE_AGENT);
    EXPECT_EQ(e.policy_version(), policy_version);
    EXPECT_EQ(e.trial(), 0);
    EXPECT_TRUE(e.ended());
    EXPECT_EQ(e.step_count(), n);
    EXPECT_EQ(e.labeled_step_count(), n);
    ASSERT_EQ(got.overrides_size(), static_cast<int>(local.overrides().size()));
    for (int i = 0; i < got.overrides_size(); ++i) {
      const OverrideEvent& want = local.overrides()[i];
      EXPECT_EQ(got.overrides(i).step_index(), want.step_index) << i;
      EXPECT_EQ(got.overrides(i).kind(), want.kind == OverrideEvent::Kind::kStart
                                             ? v1::OverrideEvent::KIND_START
                                             : v1::OverrideEvent::KIND_END)
          << i;
      EXPECT_EQ(got.overrides(i).reason(), want.reason) << i;
    }
    ExpectOverridesConsistent(local.steps(), local.overrides(), recorded.summary);
    // The barely trained policy needs the expert (at seed 11 of night, 400
    // steps: once, for 227 steps), so the events, and states of steps where
    // M was fed the expert's actions, are exercised.
    EXPECT_GT(recorded.summary.overrides, 0);
    std::printf("trial episode %s: %lld steps, %d override events\n", recorded.episode_id.c_str(),
                static_cast<long long>(n), got.overrides_size());
  }
  {
    grpc::ClientContext context;
    context.set_deadline(In(30));
    v1::ReadStepsRequest request;
    request.set_episode_id(recorded.episode_id);
    request.set_skip_observations(true);
    auto reader = demos_->ReadSteps(&context, request);
    std::vector<v1::Step> stored;
    v1::Step step;
    while (reader->Read(&step)) stored.push_back(step);
    ASSERT_TRUE(reader->Finish().ok());
    ASSERT_EQ(static_cast<int64_t>(stored.size()), n);
    for (int64_t k = 0; k < n; ++k) {
      const CollectingSink::Step& want = local.steps()[k];
      ASSERT_EQ(stored[k].index(), k);
      ASSERT_TRUE(stored[k].has_expert_action()) << "step " << k;
      ASSERT_TRUE(stored[k].has_agent_action()) << "step " << k;
      ASSERT_EQ(stored[k].expert_action(), want.expert_action) << "step " << k;
      ASSERT_EQ(stored[k].agent_action(), want.agent_action) << "step " << k;
      ASSERT_EQ(stored[k].expert_in_control(), want.expert_in_control) << "step " << k;
    }
  }

  // 6. The server's states of the episode are the client agent's.
  {
    grpc::ClientContext context;
    context.set_deadline(In(120));
    v1::ReadStatesRequest request;
    request.set_episode_id(recorded.episode_id);
    request.set_world_model_version(world_model_version);
    auto reader = models_->ReadStates(&context, request);
    std::vector<v1::StepState> states;
    v1::StatesChunk chunk;
    while (reader->Read(&chunk)) {
      EXPECT_EQ(chunk.world_model_version(), world_model_version);
      for (const v1::StepState& s : chunk.states()) states.push_back(s);
    }
    const grpc::Status status = reader->Finish();
    ASSERT_TRUE(status.ok()) << "ReadStates: " << status.error_code() << " "
                             << status.error_message();
    ASSERT_EQ(static_cast<int64_t>(states.size()), n);
    double max_diff = 0.0;
    for (int64_t k = 0; k < n; ++k) {
      ASSERT_EQ(states[k].step_index(), k);
      ASSERT_EQ(states[k].state_size(), trial.state_dim) << "step " << k;
      for (int j = 0; j < trial.state_dim; ++j) {
        const float client = trial.states[0][k * trial.state_dim + j];
        ASSERT_NEAR(states[k].state(j), client, 1e-5) << "step " << k << " value " << j;
        max_diff = std::max(max_diff, std::abs(static_cast<double>(states[k].state(j)) - client));
      }
    }
    std::printf("ReadStates: %lld states of %d values, max |server - client| = %.3g\n",
                static_cast<long long>(n), trial.state_dim, max_diff);
  }
}

TEST_F(TrialServerTest, RefusesAPolicyTrainedOnFeatureVectors) {
  // A global policy on feature vectors of a non-simulator train task.
  {
    grpc::ClientContext context;
    v1::CreateTaskRequest request;
    request.mutable_task()->set_name("features");
    request.mutable_task()->set_split(v1::SPLIT_TRAIN);
    request.mutable_task()->set_action_count(5);
    v1::Task task;
    ASSERT_TRUE(demos_->CreateTask(&context, request, &task).ok());
  }
  {
    client::RecorderOptions options;
    options.target = server_->address();
    ASSERT_OK_AND_ASSIGN(auto recorder, client::Recorder::Create(options));
    v1::EpisodeStart start;
    start.set_episode_id("features-0");
    start.set_task("features");
    start.set_source(v1::SOURCE_EXPERT);
    ASSERT_OK(recorder->StartEpisode(start));
    for (int i = 0; i < 50; ++i) {
      v1::Step step;
      step.set_episode_id("features-0");
      step.set_index(i);
      for (int j = 0; j < 4; ++j) step.mutable_observation()->mutable_features()->add_values(0.1f * (i % 7) - j);
      step.set_expert_action(i % 5);
      ASSERT_OK(recorder->AddStep(step));
    }
    ASSERT_OK(recorder->EndEpisode("features-0"));
    ASSERT_OK(recorder->Close(absl::Seconds(60)));
  }
  {
    grpc::ClientContext context;
    context.set_deadline(In(120));
    v1::TrainPolicyRequest request;
    request.add_train_tasks("features");
    request.set_states(v1::STATE_INPUT_FEATURES);
    request.mutable_parameters()->set_steps(10);
    auto reader = training_->TrainPolicy(&context, request);
    const testing::JobStream d = testing::Drain(reader);
    ASSERT_TRUE(d.status.ok()) << d.status.error_message();
    ASSERT_EQ(d.last().policy_version(), 1);
  }

  std::ostringstream out, progress;
  // classic has no policy of its own: the global one is chosen, and refused.
  EXPECT_THAT(RunTrialEpisodes(Options("classic"), out, progress).status(),
              StatusIs(absl::StatusCode::kFailedPrecondition,
                       HasSubstr("policy global version 1 was trained on recorded feature vectors "
                                 "(provenance.world_model_version 0)")));
  // Asked for explicitly, a task's policy that does not exist is NOT_FOUND.
  CliOptions explicit_task = Options("classic");
  explicit_task.policy_task = "classic";
  EXPECT_THAT(RunTrialEpisodes(explicit_task, out, progress).status(),
              StatusIs(absl::StatusCode::kNotFound, HasSubstr("policy classic version 0")));
  // Nothing was recorded but the feature episode.
  grpc::ClientContext context;
  v1::ListEpisodesRequest request;
  v1::ListEpisodesResponse episodes;
  ASSERT_TRUE(demos_->ListEpisodes(&context, request, &episodes).ok());
  ASSERT_EQ(episodes.episodes_size(), 1);
  EXPECT_EQ(episodes.episodes(0).episode_id(), "features-0");
}

}  // namespace
}  // namespace metaadapt::sim
