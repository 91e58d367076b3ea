// What the trial tests share: a tiny world model and a random policy on
// its states, the shipped tasks, and the overrides' consistency check.
#ifndef METAADAPT_TESTS_SIM_TRIAL_UTIL_H_
#define METAADAPT_TESTS_SIM_TRIAL_UTIL_H_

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

// 3 x 64 x 64: encoder 4, 8, 8, 8 channels (64 -> 31 -> 14 -> 6 -> 2),
// latent 4, decoder 8 -> 5 -> 13 -> 30 -> 64 (kernels 5, 5, 6, 6).
inline world_model::VaeArchitecture TinyVae() {
  world_model::VaeArchitecture a;
  a.input = {3, 64, 64};
  a.encoder_channels = {4, 8, 8, 8};
  a.latent = 4;
  a.decoder_dense = 8;
  a.decoder_channels = {8, 8, 4, 3};
  return a;
}

// A randomly initialised world model (version 1) for frames of
// frame_size x frame_size.
inline v1::WorldModel TinyWorldModel(uint32_t seed, int frame_size = 64) {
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
inline v1::Policy RandomPolicy(int state_dim, uint32_t seed, int actions = 5) {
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

inline TaskSpec LoadSimTask(const std::string& name) {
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
inline void ExpectOverridesConsistent(const std::vector<CollectingSink::Step>& steps,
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

}  // namespace metaadapt::sim

#endif  // METAADAPT_TESTS_SIM_TRIAL_UTIL_H_
