// `metaadapt-sim trial`: a policy driving the simulator through the
// client library's world-model agent (PolicyDriver).
//
// Without a server: over a tiny, randomly initialised world model, every
// action and state of a supervised episode equals what an independent Agent
// fed the same frames and applied actions returns; overrides agree with
// expert_in_control; wrong-sized frames are refused with a clear status,
// up front and mid-episode.
//
// With the real server: expert episodes recorded, a tiny world model and a
// policy on its states trained, a trial run through RunTrialEpisodes on a
// test task and read back (source, policy version, labels, overrides), and
// the server's ReadStates equal to the states the client computed. Also the
// refusal of a policy trained on feature vectors.
#include <algorithm>
#include <cmath>
#include <filesystem>
#include <random>
#include <set>
#include <sstream>

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <grpcpp/grpcpp.h>
#include <opencv2/imgproc.hpp>

#include "client/lib/agent.h"
#include "client/lib/recorder.h"
#include "client/sim/policy_driver.h"
#include "client/sim/record.h"
#include "client/sim/rollout.h"
#include "client/sim/tasks.h"
#include "common/world_model/architecture.h"
#include "common/world_model/world_model.h"
#include "metaadapt/v1/model.grpc.pb.h"
#include "metaadapt/v1/training.grpc.pb.h"
#include "tests/integration/integration_util.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::sim {
namespace {

using ::metaadapt::testing::StatusIs;
using ::testing::AllOf;
using ::testing::HasSubstr;

// 3 x 64 x 64: encoder 4, 8, 8, 8 channels (64 -> 31 -> 14 -> 6 -> 2),
// latent 4, decoder 8 -> 5 -> 13 -> 30 -> 64 (kernels 5, 5, 6, 6).
world_model::VaeArchitecture TinyVae() {
  world_model::VaeArchitecture a;
  a.input = {3, 64, 64};
  a.encoder_channels = {4, 8, 8, 8};
  a.latent = 4;
  a.decoder_dense = 8;
  a.decoder_channels = {8, 8, 4, 3};
  return a;
}

TEST(TinyVaeTest, Composes) {
  ASSERT_OK_AND_ASSIGN(world_model::VaeShapes shapes, world_model::ComputeVaeShapes(TinyVae()));
  EXPECT_EQ(shapes.encoder_features, 8 * 2 * 2);
  EXPECT_EQ(shapes.decoder.back().size(), 3 * 64 * 64);
}

// A randomly initialised world model (version 1) for frames of
// frame_size x frame_size.
v1::WorldModel TinyWorldModel(uint32_t seed, int frame_size = 64) {
  const world_model::MdnRnnArchitecture mdn{/*latent=*/4, /*actions=*/5, /*hidden=*/8,
                                            /*components=*/2};
  absl::StatusOr<world_model::WorldModel> model = world_model::WorldModel::Create(
      TinyVae(), mdn, world_model::DefaultPreprocessing(frame_size, frame_size));
  if (!model.ok()) {
    ADD_FAILURE() << model.status();
    return v1::WorldModel();
  }
  std::mt19937 rng(seed);
  model->Initialize(rng);
  v1::WorldModel message;
  model->ToProto(&message);
  message.set_version(1);
  return message;
}

// Random W and b, on states of the world model version 1. The weights are
// large next to the biases so that the action follows the state.
v1::Policy RandomPolicy(int state_dim, uint32_t seed, int actions = 5) {
  std::mt19937 rng(seed);
  std::normal_distribution<float> w(0.0f, 20.0f), b(0.0f, 0.1f);
  v1::Policy policy;
  policy.set_version(3);
  policy.set_action_count(actions);
  policy.set_state_dim(state_dim);
  for (int i = 0; i < actions * state_dim; ++i) policy.add_parameters(w(rng));
  for (int a = 0; a < actions; ++a) policy.add_parameters(b(rng));
  policy.mutable_provenance()->set_world_model_version(1);
  return policy;
}

TaskSpec LoadSimTask(const std::string& name) {
  absl::StatusOr<std::vector<TaskSpec>> tasks = LoadTaskFile(DefaultTasksPath());
  absl::StatusOr<TaskSpec> task = tasks.ok() ? FindTask(*tasks, name) : tasks.status();
  // A helper that returns a value cannot ASSERT: fail the test, do not
  // dereference.
  if (!task.ok()) {
    ADD_FAILURE() << task.status();
    return TaskSpec();
  }
  return *task;
}

// expert_in_control exactly on the steps of [START, END) (overrides.h), and
// the applied action the expert's there, the agent's elsewhere.
void ExpectOverridesConsistent(const std::vector<CollectingSink::Step>& steps,
                               const std::vector<OverrideEvent>& events,
                               const EpisodeSummary& summary) {
  std::vector<bool> want(steps.size(), false);
  int starts = 0;
  for (size_t i = 0; i < events.size(); i += 2) {
    ASSERT_EQ(events[i].kind, OverrideEvent::Kind::kStart) << i;
    ASSERT_LT(i + 1, events.size()) << "a START without its END";
    ASSERT_EQ(events[i + 1].kind, OverrideEvent::Kind::kEnd) << i + 1;
    ASSERT_LT(events[i].step_index, events[i + 1].step_index);
    for (int64_t k = events[i].step_index; k < events[i + 1].step_index; ++k) want[k] = true;
    ++starts;
  }
  EXPECT_EQ(starts, summary.overrides);
  int64_t expert_steps = 0;
  for (size_t k = 0; k < steps.size(); ++k) {
    ASSERT_EQ(steps[k].expert_in_control, want[k]) << "step " << k;
    ASSERT_EQ(steps[k].applied_action,
              steps[k].expert_in_control ? steps[k].expert_action : steps[k].agent_action)
        << "step " << k;
    expert_steps += steps[k].expert_in_control;
  }
  EXPECT_EQ(expert_steps, summary.expert_steps);
}

class PolicyDriverTest : public ::testing::Test {
 protected:
  void SetUp() override {
    world_model_ = TinyWorldModel(7);
    policy_ = RandomPolicy(world_model_.state_dim(), 8);
    ASSERT_EQ(world_model_.state_dim(), 4 + 8);
  }
  v1::WorldModel world_model_;
  v1::Policy policy_;
};

TEST_F(PolicyDriverTest, ActsAsAnIndependentAgentOnTheSameFramesAndAppliedActions) {
  PolicyDriverOptions options;
  options.keep_states = true;
  ASSERT_OK_AND_ASSIGN(auto driver, PolicyDriver::Create(world_model_, policy_, options));
  EnvOptions env_options;
  env_options.max_steps = 400;
  ASSERT_OK_AND_ASSIGN(auto env, CarRacingEnv::Create(LoadSimTask("classic"), env_options));

  for (const bool supervise : {true, false}) {
    SCOPED_TRACE(supervise ? "supervised" : "unsupervised");
    CollectingSink sink(/*keep_observations=*/true);
    RolloutOptions ro;
    ro.supervise = supervise;
    ASSERT_OK_AND_ASSIGN(EpisodeSummary summary, RunEpisode(*env, 1, *driver, &sink, ro));
    const std::vector<CollectingSink::Step>& steps = sink.steps();
    ASSERT_EQ(static_cast<int64_t>(steps.size()), summary.steps);
    ASSERT_EQ(driver->steps(), summary.steps);
    ASSERT_EQ(driver->states().size(), steps.size() * driver->state_dim());

    // The independent agent, fed the recorded frames and applied actions.
    ASSERT_OK_AND_ASSIGN(auto agent, client::Agent::Create(world_model_, policy_));
    agent->Reset();
    std::set<int> actions;
    for (size_t k = 0; k < steps.size(); ++k) {
      ASSERT_OK_AND_ASSIGN(int action, agent->Act(steps[k].observation));
      ASSERT_EQ(action, steps[k].agent_action) << "step " << k;
      const absl::Span<const float> mine = driver->state(static_cast<int64_t>(k));
      for (int j = 0; j < agent->state_dim(); ++j) {
        ASSERT_EQ(mine[j], agent->state()[j]) << "step " << k << " value " << j;
      }
      agent->Observe(steps[k].applied_action);
      actions.insert(action);
    }
    std::printf("%s: %lld steps, %zu distinct agent actions, %d overrides (%lld expert steps)\n",
                supervise ? "supervised" : "unsupervised", static_cast<long long>(summary.steps),
                actions.size(), summary.overrides, static_cast<long long>(summary.expert_steps));

    ExpectOverridesConsistent(steps, sink.overrides(), summary);
    if (supervise) {
      // A random policy leaves the road or stalls within 400 steps.
      EXPECT_GT(summary.overrides, 0);
    } else {
      EXPECT_TRUE(sink.overrides().empty());
      EXPECT_EQ(summary.expert_steps, 0);
    }
  }
}

TEST_F(PolicyDriverTest, TheAgentAppliesThePolicysStateStandardization) {
  // A policy trained on standardised states: the Agent must
  // feed it (s - mean) ./ scale, while its state() stays the raw s_t that
  // the server's states are compared with.
  v1::Policy standardized = policy_;
  std::mt19937 rng(3);
  std::uniform_real_distribution<float> u(0.2f, 3.0f);
  for (int j = 0; j < standardized.state_dim(); ++j) {
    standardized.mutable_state_standardization()->add_mean(u(rng) - 1.5f);
    standardized.mutable_state_standardization()->add_scale(u(rng));
  }
  ASSERT_OK_AND_ASSIGN(auto raw_agent, client::Agent::Create(world_model_, policy_));
  ASSERT_OK_AND_ASSIGN(auto agent, client::Agent::Create(world_model_, standardized));
  const int A = policy_.action_count(), d = policy_.state_dim();
  for (int k = 0; k < 5; ++k) {
    const cv::Mat frame(64, 64, CV_8UC3, cv::Scalar(40 * k, 200 - 30 * k, 90));
    ASSERT_OK_AND_ASSIGN(int action, agent->Act(frame));
    ASSERT_OK(raw_agent->Act(frame).status());
    for (int j = 0; j < d; ++j) ASSERT_EQ(agent->state()[j], raw_agent->state()[j]) << j;
    // softmax(W s_z + b) by hand.
    std::vector<double> logits(A);
    for (int a = 0; a < A; ++a) {
      logits[a] = standardized.parameters(A * d + a);
      for (int j = 0; j < d; ++j) {
        const double s_z = (agent->state()[j] - standardized.state_standardization().mean(j)) /
                           standardized.state_standardization().scale(j);
        logits[a] += standardized.parameters(a * d + j) * s_z;
      }
    }
    const double top = *std::max_element(logits.begin(), logits.end());
    double sum = 0;
    for (double& l : logits) sum += (l = std::exp(l - top));
    for (int a = 0; a < A; ++a) {
      EXPECT_NEAR(agent->probabilities()(0, a), logits[a] / sum, 1e-5) << "frame " << k;
    }
    EXPECT_EQ(action, std::max_element(logits.begin(), logits.end()) - logits.begin());
    agent->Observe(action);
    raw_agent->Observe(action);
  }
  // Statistics of the wrong size are refused with the field named.
  v1::Policy bad = standardized;
  bad.mutable_state_standardization()->mutable_scale()->RemoveLast();
  EXPECT_THAT(client::Agent::Create(world_model_, bad).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("state_standardization")));
}

TEST_F(PolicyDriverTest, RefusesAWrongSizedFrameWithAClearStatus) {
  ASSERT_OK_AND_ASSIGN(auto driver, PolicyDriver::Create(world_model_, policy_));
  ASSERT_OK(driver->BeginEpisode(EpisodeInfo{}));
  Observation64 small;
  small.rgb = cv::Mat(32, 32, CV_8UC3, cv::Scalar(10, 20, 30));
  EXPECT_EQ(driver->Act(small, TrueState{}), -1);
  EXPECT_THAT(driver->error(), StatusIs(absl::StatusCode::kInvalidArgument,
                                        HasSubstr("frame is 32x32, the world model takes 64x64")));
  // A new episode clears it.
  ASSERT_OK(driver->BeginEpisode(EpisodeInfo{}));
  EXPECT_OK(driver->error());
  Observation64 good;
  good.rgb = cv::Mat(64, 64, CV_8UC3, cv::Scalar(10, 20, 30));
  EXPECT_GE(driver->Act(good, TrueState{}), 0);
}

// Substitutes a wrong-sized frame from step `bad_step` on.
class ShrinkingDriver : public Driver {
 public:
  ShrinkingDriver(Driver* inner, int64_t bad_step) : inner_(inner), bad_step_(bad_step) {}
  absl::Status BeginEpisode(const EpisodeInfo& info) override {
    step_ = 0;
    return inner_->BeginEpisode(info);
  }
  int Act(const Observation64& obs, const TrueState& state) override {
    if (step_++ < bad_step_) return inner_->Act(obs, state);
    Observation64 small;
    cv::resize(obs.rgb, small.rgb, cv::Size(48, 48));
    return inner_->Act(small, state);
  }
  void OnApplied(int action) override { inner_->OnApplied(action); }
  absl::Status error() const override { return inner_->error(); }

 private:
  Driver* inner_;
  int64_t bad_step_;
  int64_t step_ = 0;
};

TEST_F(PolicyDriverTest, AWrongSizedFrameMidEpisodeFailsTheRolloutWithTheAgentsStatus) {
  ASSERT_OK_AND_ASSIGN(auto policy_driver, PolicyDriver::Create(world_model_, policy_));
  ShrinkingDriver driver(policy_driver.get(), 5);
  ASSERT_OK_AND_ASSIGN(auto env, CarRacingEnv::Create(LoadSimTask("classic")));
  CollectingSink sink;
  EXPECT_THAT(RunEpisode(*env, 1, driver, &sink).status(),
              StatusIs(absl::StatusCode::kInvalidArgument,
                       AllOf(HasSubstr("driver failed at step 5 of classic seed 1: "),
                             HasSubstr("frame is 48x48, the world model takes 64x64"))));
  EXPECT_EQ(sink.steps().size(), 5u);
  EXPECT_TRUE(sink.summaries().empty());
}

TEST_F(PolicyDriverTest, RefusesAWorldModelForOtherFrameSizesBeforeTheFirstStep) {
  const v1::WorldModel for_96 = TinyWorldModel(7, /*frame_size=*/96);
  ASSERT_OK_AND_ASSIGN(auto driver, PolicyDriver::Create(for_96, policy_));
  ASSERT_OK_AND_ASSIGN(auto env, CarRacingEnv::Create(LoadSimTask("classic")));
  CollectingSink sink;
  EXPECT_THAT(RunEpisode(*env, 1, *driver, &sink).status(),
              StatusIs(absl::StatusCode::kFailedPrecondition,
                       HasSubstr("world model version 1 takes 96x96 frames; the simulator's "
                                 "observations are 64x64")));
  EXPECT_TRUE(sink.steps().empty());
}

TEST_F(PolicyDriverTest, RefusesPoliciesOfOtherStatesOrActions) {
  v1::Policy other_model = policy_;
  other_model.mutable_provenance()->set_world_model_version(2);
  EXPECT_THAT(PolicyDriver::Create(world_model_, other_model).status(),
              StatusIs(absl::StatusCode::kFailedPrecondition,
                       HasSubstr("trained on world model version 2, not 1")));
  EXPECT_THAT(PolicyDriver::Create(world_model_, RandomPolicy(world_model_.state_dim(), 1, 3)).status(),
              StatusIs(absl::StatusCode::kFailedPrecondition,
                       HasSubstr("chooses among 3 actions; the simulator has 5")));
}

// --- Against the real server. ---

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
