#include "client/sim/rollout.h"

#include "absl/strings/str_format.h"

namespace metaadapt::sim {

absl::Status CollectingSink::BeginEpisode(const EpisodeInfo& info) {
  steps_.clear();
  overrides_.clear();
  return absl::OkStatus();
}

absl::Status CollectingSink::OnOverride(const OverrideEvent& event) {
  overrides_.push_back(event);
  return absl::OkStatus();
}

absl::Status CollectingSink::OnStep(const StepRecord& step) {
  Step s{step.index,          step.expert_action, step.agent_action, step.applied_action,
         step.expert_in_control, step.reward,      *step.state,       cv::Mat()};
  if (keep_observations_) s.observation = step.observation->rgb.clone();
  steps_.push_back(std::move(s));
  return absl::OkStatus();
}

absl::Status CollectingSink::EndEpisode(const EpisodeSummary& summary) {
  summaries_.push_back(summary);
  return absl::OkStatus();
}

absl::Status TeeSink::BeginEpisode(const EpisodeInfo& info) {
  for (EpisodeSink* s : sinks_) {
    if (absl::Status st = s->BeginEpisode(info); !st.ok()) return st;
  }
  return absl::OkStatus();
}

absl::Status TeeSink::OnOverride(const OverrideEvent& event) {
  for (EpisodeSink* s : sinks_) {
    if (absl::Status st = s->OnOverride(event); !st.ok()) return st;
  }
  return absl::OkStatus();
}

absl::Status TeeSink::OnStep(const StepRecord& step) {
  for (EpisodeSink* s : sinks_) {
    if (absl::Status st = s->OnStep(step); !st.ok()) return st;
  }
  return absl::OkStatus();
}

absl::Status TeeSink::EndEpisode(const EpisodeSummary& summary) {
  for (EpisodeSink* s : sinks_) {
    if (absl::Status st = s->EndEpisode(summary); !st.ok()) return st;
  }
  return absl::OkStatus();
}

absl::Status ExpertDriver::BeginEpisode(const EpisodeInfo& info) {
  if (info.env == nullptr) return absl::InvalidArgumentError("ExpertDriver needs info.env");
  expert_ = std::make_unique<Expert>(&info.env->track(), info.env->car_params(), options_);
  return absl::OkStatus();
}

int ExpertDriver::Act(const Observation64& obs, const TrueState& state) {
  return expert_ != nullptr ? expert_->Label(state) : kNoop;
}

absl::StatusOr<EpisodeSummary> RunEpisode(CarRacingEnv& env, uint64_t seed, Driver& driver,
                                          EpisodeSink* sink, const RolloutOptions& options,
                                          int episode_index) {
  if (absl::Status st = env.Reset(seed); !st.ok()) return st;
  EpisodeInfo info;
  info.task = env.task().name;
  info.split = env.task().split;
  info.seed = seed;
  info.episode_index = episode_index;
  info.tile_count = env.track().tile_count();
  info.track_length_m = env.track().length_m();
  info.env = &env;
  if (absl::Status st = driver.BeginEpisode(info); !st.ok()) return st;
  if (sink != nullptr) {
    if (absl::Status st = sink->BeginEpisode(info); !st.ok()) return st;
  }
  const Expert expert(&env.track(), env.car_params(), options.expert);
  Supervisor supervisor(options.supervisor, env.track().half_width_m());

  EpisodeSummary summary;
  summary.task = info.task;
  summary.seed = seed;
  summary.episode_index = episode_index;
  summary.tile_count = info.tile_count;
  // The state s_k is copied: env.Step overwrites env.state().
  TrueState state = env.state();
  // o_k and its frame, kept for the sink: env.Step renders o_{k+1} over
  // them. Copies into buffers allocated once (~40 KB a step).
  Observation64 obs_k;
  cv::Mat frame_k;
  int64_t k = 0;
  while (!env.done()) {
    if (sink != nullptr) {
      env.observation().rgb.copyTo(obs_k.rgb);
      env.frame().copyTo(frame_k);
    }
    const int label = expert.Label(state);
    const int agent = driver.Act(env.observation(), state);
    if (agent < 0 || agent >= kNumActions) {
      if (absl::Status st = driver.error(); agent < 0 && !st.ok()) {
        return absl::Status(st.code(), absl::StrFormat("driver failed at step %d of %s seed %d: %s",
                                                       k, info.task, seed, st.message()));
      }
      return absl::InvalidArgumentError(absl::StrFormat(
          "driver chose action %d at step %d of %s seed %d; actions are in [0, %d)", agent, k,
          info.task, seed, kNumActions));
    }
    bool expert_in_control = false;
    if (options.supervise) {
      Supervisor::Decision d = supervisor.Update(k, state);
      expert_in_control = d.expert_in_control;
      if (d.event.has_value() && sink != nullptr) {
        if (absl::Status st = sink->OnOverride(*d.event); !st.ok()) return st;
      }
    }
    const int applied = expert_in_control ? label : agent;
    driver.OnApplied(applied);
    absl::StatusOr<StepResult> result = env.Step(applied);
    if (!result.ok()) return result.status();

    ++summary.steps;
    summary.agreements += agent == label;
    if (expert_in_control) {
      ++summary.expert_steps;
    } else {
      ++summary.agent_steps;
      summary.agent_step_agreements += agent == label;
    }
    if (sink != nullptr) {
      StepRecord rec;
      rec.index = k;
      rec.observation = &obs_k;
      rec.frame = &frame_k;
      rec.expert_action = label;
      rec.agent_action = agent;
      rec.applied_action = applied;
      rec.expert_in_control = expert_in_control;
      rec.reward = result->reward;
      rec.state = &state;
      if (absl::Status st = sink->OnStep(rec); !st.ok()) return st;
    }
    state = env.state();
    ++k;
    if (options.progress && options.progress_every_steps > 0 &&
        k % options.progress_every_steps == 0) {
      options.progress(k);
    }
  }
  if (options.supervise) {
    if (std::optional<OverrideEvent> end = supervisor.Finish(k); end.has_value() && sink != nullptr) {
      if (absl::Status st = sink->OnOverride(*end); !st.ok()) return st;
    }
  }
  summary.overrides = supervisor.override_count();
  summary.tiles_visited = env.state().tiles_visited;
  summary.tile_fraction =
      summary.tile_count > 0 ? static_cast<double>(summary.tiles_visited) / summary.tile_count : 0.0;
  summary.reward = env.episode_reward();
  summary.termination = env.termination();
  if (sink != nullptr) {
    if (absl::Status st = sink->EndEpisode(summary); !st.ok()) return st;
  }
  return summary;
}

}  // namespace metaadapt::sim
