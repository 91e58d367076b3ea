#include "client/sim/record.h"

#include <algorithm>
#include <chrono>

#include <grpcpp/grpcpp.h>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/time/clock.h"
#include "client/lib/agent.h"
#include "client/lib/models.h"
#include "client/lib/channel.h"
#include "client/sim/policy_driver.h"
#include "common/observation.h"
#include "common/grpc_status.h"
#include "common/status.h"

namespace metaadapt::sim {
namespace {

v1::Split ToApiSplit(Split split) { return split == SPLIT_TEST ? v1::SPLIT_TEST : v1::SPLIT_TRAIN; }

}  // namespace

absl::Status EnsureServerTask(v1::DemonstrationService::Stub& stub, const TaskSpec& task) {
  grpc::ClientContext context;
  context.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(10));
  v1::CreateTaskRequest request;
  v1::Task* t = request.mutable_task();
  t->set_name(task.name);
  t->set_split(ToApiSplit(task.split));
  t->set_action_count(5);
  (*t->mutable_labels())["simulator"] = "metaadapt-sim car-racing";
  (*t->mutable_labels())["description"] = task.description.substr(0, 200);
  (*t->mutable_labels())["observation_noise_sigma"] = absl::StrCat(task.observation_noise_sigma);
  v1::Task created;
  grpc::Status status = stub.CreateTask(&context, request, &created);
  if (status.error_code() != grpc::StatusCode::ALREADY_EXISTS) return FromGrpcStatus(status);
  grpc::ClientContext get_context;
  v1::GetTaskRequest get;
  get.set_name(task.name);
  RETURN_IF_ERROR(FromGrpcStatus(stub.GetTask(&get_context, get, &created)));
  if (created.split() != ToApiSplit(task.split)) {
    return absl::FailedPreconditionError(absl::StrCat(
        "task '", task.name, "' exists on the server as ", v1::Split_Name(created.split()),
        " but the simulator's task file says ", SplitName(task.split)));
  }
  return absl::OkStatus();
}

absl::Status ServerSink::BeginEpisode(const EpisodeInfo& info) {
  episode_id_ = absl::StrCat(options_.episode_prefix, info.task, "-s", info.seed);
  start_ns_ = absl::ToUnixNanos(absl::Now());
  v1::EpisodeStart start;
  start.set_episode_id(episode_id_);
  start.set_task(info.task);
  start.set_trial(options_.trial);
  start.set_source(options_.source);
  start.set_policy_version(options_.policy_version);
  (*start.mutable_labels())["seed"] = absl::StrCat(info.seed);
  (*start.mutable_labels())["tiles"] = absl::StrCat(info.tile_count);
  return recorder_->StartEpisode(start);
}

absl::Status ServerSink::OnOverride(const OverrideEvent& event) {
  v1::OverrideEvent e;
  e.set_episode_id(episode_id_);
  e.set_step_index(event.step_index);
  e.set_kind(event.kind == OverrideEvent::Kind::kStart ? v1::OverrideEvent::KIND_START
                                                        : v1::OverrideEvent::KIND_END);
  e.set_reason(event.reason);
  return recorder_->AddOverride(std::move(e));
}

absl::Status ServerSink::OnStep(const StepRecord& step) {
  v1::Step s;
  s.set_episode_id(episode_id_);
  s.set_index(step.index);
  // Simulated time: 50 steps per second from the episode's start.
  s.set_timestamp_ns(start_ns_ + step.index * 20'000'000LL);
  ASSIGN_OR_RETURN(std::string png, EncodePngRgb(step.observation->rgb));
  v1::EncodedImage* image = s.mutable_observation()->mutable_image();
  image->set_encoding(v1::IMAGE_ENCODING_PNG);
  image->set_data(std::move(png));
  image->set_width(step.observation->rgb.cols);
  image->set_height(step.observation->rgb.rows);
  s.set_expert_action(options_.relabel ? options_.relabel(step.index, step.expert_action) : step.expert_action);
  s.set_agent_action(step.agent_action);
  s.set_expert_in_control(step.expert_in_control);
  return recorder_->AddStep(std::move(s));
}

absl::Status ServerSink::EndEpisode(const EpisodeSummary& summary) {
  return recorder_->EndEpisode(episode_id_);
}

absl::StatusOr<std::vector<RecordedEpisode>> RecordEpisodes(const CliOptions& options,
                                                            const RecordPlan& plan,
                                                            std::ostream& out,
                                                            std::ostream& progress) {
  if (plan.driver == nullptr) return absl::InvalidArgumentError("RecordEpisodes: no driver");
  if (plan.tasks.empty()) return absl::InvalidArgumentError("RecordEpisodes: no tasks");
  if (options.episodes < 1) return absl::InvalidArgumentError("--episodes must be >= 1");
  ASSIGN_OR_RETURN(std::shared_ptr<grpc::Channel> stub_channel, client::ConnectToServer(options.server, options.channel));
  auto stub = v1::DemonstrationService::NewStub(stub_channel);
  for (const TaskSpec& t : plan.tasks) RETURN_IF_ERROR(EnsureServerTask(*stub, t));
  client::RecorderOptions recorder_options;
  recorder_options.target = options.server;
  recorder_options.credentials = options.channel.credentials;
  recorder_options.token = options.channel.token;
  ASSIGN_OR_RETURN(std::unique_ptr<client::Recorder> recorder,
                   client::Recorder::Create(recorder_options));
  ServerSink server_sink(recorder.get(), plan.sink);
  TeeSink tee({&server_sink, plan.also_to});
  EpisodeSink* sink = plan.also_to != nullptr ? static_cast<EpisodeSink*>(&tee) : &server_sink;

  const absl::Time start = absl::Now();
  absl::Time last_progress = start;
  const TaskSpec* current_task = nullptr;
  int episode = 0;
  RolloutOptions ro;
  ro.supervise = options.supervise;
  ro.progress_every_steps = options.progress_seconds > 0.0 ? 50 : 0;
  ro.progress = [&](int64_t step) {
    const absl::Time now = absl::Now();
    if (now - last_progress < absl::Seconds(options.progress_seconds)) return;
    last_progress = now;
    progress << absl::StrFormat("  [%s] episode %d/%d, step %d\n", current_task->name, episode + 1,
                                options.episodes, step);
  };
  std::vector<RecordedEpisode> recorded;
  int64_t steps = 0, overrides = 0, agreements = 0;
  double tiles = 0.0, reward = 0.0;
  for (const TaskSpec& task : plan.tasks) {
    current_task = &task;
    ASSIGN_OR_RETURN(std::unique_ptr<CarRacingEnv> env,
                     CarRacingEnv::Create(task, MakeEnvOptions(options)));
    for (episode = 0; episode < options.episodes; ++episode) {
      const uint64_t seed = plan.seed(task, episode);
      ASSIGN_OR_RETURN(EpisodeSummary s, RunEpisode(*env, seed, *plan.driver, sink, ro, episode));
      out << server_sink.episode_id() << ": " << FormatSummary(s) << "\n";
      steps += s.steps;
      overrides += s.overrides;
      agreements += s.agreements;
      tiles += s.tile_fraction;
      reward += s.reward;
      if (options.progress_seconds > 0) {
        progress << absl::StrFormat("  recorded %d steps, %.0f steps/s\n", steps,
                                    steps / std::max(1e-9, absl::ToDoubleSeconds(absl::Now() - start)));
      }
      recorded.push_back({server_sink.episode_id(), s});
      if (plan.on_episode) plan.on_episode(recorded.back());
    }
  }
  RETURN_IF_ERROR(recorder->Close(absl::Seconds(120)));
  const int64_t episodes = static_cast<int64_t>(recorded.size());
  out << absl::StrFormat(
      "total: %d episodes, %d steps, mean tiles %.1f %%, mean reward %.1f, overrides %d, "
      "agreement %.1f %%\n",
      episodes, steps, 100.0 * tiles / episodes, reward / episodes, overrides,
      steps > 0 ? 100.0 * agreements / steps : 0.0);
  out << absl::StrFormat("recorded %d steps (driver %s) on %d task(s) to %s; all committed (%d reconnects)\n",
                         steps, plan.driver_name, plan.tasks.size(), options.server,
                         recorder->reconnects());
  return recorded;
}

absl::Status RunRecord(const CliOptions& options, std::ostream& out, std::ostream& progress) {
  if (options.server.empty()) return absl::InvalidArgumentError("--server is required");
  if (options.episodes < 1) return absl::InvalidArgumentError("--episodes must be >= 1");
  ASSIGN_OR_RETURN(std::vector<TaskSpec> all, LoadTasks(options));
  RecordPlan plan;
  for (const TaskSpec& t : all) {
    const bool by_name = !options.task.empty() && t.name == options.task;
    const bool by_split = options.task.empty() && !options.split.empty() && SplitName(t.split) == options.split;
    if (by_name || by_split) plan.tasks.push_back(t);
  }
  if (plan.tasks.empty()) {
    return absl::InvalidArgumentError(
        options.task.empty() ? absl::StrCat("--split: no tasks with split '", options.split,
                                            "' (give --task=NAME or --split=train|test)")
                             : absl::StrCat("--task: no task named '", options.task, "'"));
  }
  ASSIGN_OR_RETURN(std::unique_ptr<Driver> driver, MakeDriver(options.driver, options.seed));
  const bool expert_drives = options.driver == "expert";
  plan.driver = driver.get();
  plan.driver_name = options.driver;
  plan.sink.source = expert_drives ? v1::SOURCE_EXPERT : v1::SOURCE_AGENT;
  plan.sink.trial = options.trial;
  plan.sink.episode_prefix = options.episode_prefix;
  // --seed: episode e runs seed + e. Otherwise expert runs use the task's
  // demonstration seeds first, trials its trial seeds; then seed + e.
  plan.seed = [&](const TaskSpec& task, int e) -> uint64_t {
    if (options.seed_given) return options.seed + static_cast<uint64_t>(e);
    const std::vector<uint64_t>& seeds = expert_drives ? task.demonstration_seeds : task.trial_seeds;
    return e < static_cast<int>(seeds.size()) ? seeds[e] : options.seed + e;
  };
  return RecordEpisodes(options, plan, out, progress).status();
}

namespace {

std::string PolicyName(const std::string& task) { return task.empty() ? "global" : task; }

// The policy a trial runs: --policy_task's, or (unset) --task's own if the
// task has any policy, else the global one.
absl::StatusOr<v1::Policy> FetchTrialPolicy(v1::ModelService::Stub& stub, const CliOptions& options) {
  if (options.policy_task.has_value()) {
    absl::StatusOr<v1::Policy> policy =
        client::FetchPolicy(stub, *options.policy_task, options.policy_version);
    if (!policy.ok()) {
      return absl::Status(policy.status().code(),
                          absl::StrCat("policy ", PolicyName(*options.policy_task), " version ",
                                       options.policy_version, ": ", policy.status().message()));
    }
    return policy;
  }
  // Whether the task has a policy at all (NOT_FOUND also for a task the
  // server does not know yet); a missing version of an existing task's
  // policy is an error, not a fallback.
  const absl::Status has =
      client::FetchPolicy(stub, options.task, 0, /*timeout_ms=*/10000, /*metadata_only=*/true).status();
  if (!has.ok() && has.code() != absl::StatusCode::kNotFound) return has;
  CliOptions chosen = options;
  chosen.policy_task = has.ok() ? options.task : "";
  absl::StatusOr<v1::Policy> policy = FetchTrialPolicy(stub, chosen);
  if (!policy.ok() && !has.ok()) {
    return absl::Status(policy.status().code(),
                        absl::StrCat("task ", options.task, " has no policy of its own, and the ",
                                     policy.status().message()));
  }
  return policy;
}

}  // namespace

absl::StatusOr<TrialResult> RunTrialEpisodes(const CliOptions& options, std::ostream& out,
                                             std::ostream& progress, const TrialHooks& hooks) {
  if (options.server.empty()) return absl::InvalidArgumentError("--server is required");
  if (options.task.empty()) return absl::InvalidArgumentError("--task is required");
  if (options.episodes < 1) return absl::InvalidArgumentError("--episodes must be >= 1");
  if (options.trial < 0) return absl::InvalidArgumentError("--trial must be >= 0");
  if (options.policy_version < 0) return absl::InvalidArgumentError("--policy_version must be >= 0");
  ASSIGN_OR_RETURN(std::vector<TaskSpec> all, LoadTasks(options));
  ASSIGN_OR_RETURN(TaskSpec task, FindTask(all, options.task));

  ASSIGN_OR_RETURN(std::shared_ptr<grpc::Channel> models_channel, client::ConnectToServer(options.server, options.channel));

  auto models = v1::ModelService::NewStub(models_channel);
  ASSIGN_OR_RETURN(v1::Policy policy, FetchTrialPolicy(*models, options));
  const int64_t wm_version = policy.provenance().world_model_version();
  if (wm_version == 0) {
    return absl::FailedPreconditionError(absl::StrCat(
        "policy ", PolicyName(policy.task()), " version ", policy.version(),
        " was trained on recorded feature vectors (provenance.world_model_version 0), not on "
        "world-model states of frames, so it cannot drive from camera frames; train one with "
        "TrainPolicy states=STATE_INPUT_WORLD_MODEL (or adapt from such a base)"));
  }
  absl::StatusOr<v1::WorldModel> world_model = client::FetchWorldModel(*models, wm_version);
  if (!world_model.ok()) {
    return absl::Status(world_model.status().code(),
                        absl::StrCat("world model version ", wm_version, " (that policy ",
                                     PolicyName(policy.task()), " version ", policy.version(),
                                     " was trained on): ", world_model.status().message()));
  }
  PolicyDriverOptions driver_options;
  driver_options.keep_states = hooks.keep_states;
  ASSIGN_OR_RETURN(std::unique_ptr<PolicyDriver> driver,
                   PolicyDriver::Create(*world_model, policy, driver_options));

  TrialResult result;
  result.policy_task = policy.task();
  result.policy_version = policy.version();
  result.world_model_version = world_model->version();
  result.state_dim = driver->state_dim();
  out << absl::StrFormat(
      "trial %d on %s (%s): policy %s version %d (trained on world model version %d, %d-value "
      "states), %d episode(s)\n",
      options.trial, task.name, SplitName(task.split), PolicyName(policy.task()), policy.version(),
      world_model->version(), driver->state_dim(), options.episodes);

  RecordPlan plan;
  plan.tasks = {task};
  plan.driver = driver.get();
  plan.driver_name = absl::StrCat("policy ", PolicyName(policy.task()), " v", policy.version());
  plan.sink.source = v1::SOURCE_AGENT;
  plan.sink.trial = options.trial;
  plan.sink.policy_version = policy.version();
  plan.sink.episode_prefix = absl::StrCat(options.episode_prefix, "trial", options.trial, "-",
                                          PolicyName(policy.task()), "-v", policy.version(), "-");
  // --seed: episode e runs seed + e. Otherwise trial T's episode e takes
  // the task's trial seed T * episodes + e (then seed + that index).
  plan.seed = [&](const TaskSpec& t, int e) -> uint64_t {
    if (options.seed_given) return options.seed + static_cast<uint64_t>(e);
    const int64_t i = static_cast<int64_t>(options.trial) * options.episodes + e;
    return i < static_cast<int64_t>(t.trial_seeds.size()) ? t.trial_seeds[i]
                                                          : options.seed + static_cast<uint64_t>(i);
  };
  plan.also_to = hooks.also_to;
  if (hooks.keep_states) {
    plan.on_episode = [&](const RecordedEpisode&) { result.states.push_back(driver->states()); };
  }
  ASSIGN_OR_RETURN(result.episodes, RecordEpisodes(options, plan, out, progress));
  return result;
}

absl::Status RunTrial(const CliOptions& options, std::ostream& out, std::ostream& progress) {
  return RunTrialEpisodes(options, out, progress).status();
}

}  // namespace metaadapt::sim
