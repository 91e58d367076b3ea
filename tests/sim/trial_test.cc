// `metaadapt-sim trial` without a server: a policy driving the simulator
// through the client library's world-model agent (PolicyDriver). Over a
// tiny, randomly initialised world model, every action and state of a
// supervised episode equals what an independent Agent fed the same frames
// and applied actions returns; overrides agree with expert_in_control;
// wrong-sized frames are refused with a clear status, up front and
// mid-episode. With the real server: trial_server_test.cc.
#include "tests/sim/trial_util.h"

namespace metaadapt::sim {
namespace {

using ::metaadapt::testing::StatusIs;
using ::testing::AllOf;
using ::testing::HasSubstr;

TEST(TinyVaeTest, Composes) {
  ASSERT_OK_AND_ASSIGN(world_model::VaeShapes shapes, world_model::ComputeVaeShapes(TinyVae()));
  EXPECT_EQ(shapes.encoder_features, 8 * 2 * 2);
  EXPECT_EQ(shapes.decoder.back().size(), 3 * 64 * 64);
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

}  // namespace
}  // namespace metaadapt::sim
