#include "client/sim/record.h"

#include <grpcpp/grpcpp.h>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/time/clock.h"
#include "common/observation.h"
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
  s.set_expert_action(step.expert_action);
  s.set_agent_action(step.agent_action);
  s.set_expert_in_control(step.expert_in_control);
  return recorder_->AddStep(std::move(s));
}

absl::Status ServerSink::EndEpisode(const EpisodeSummary& summary) {
  return recorder_->EndEpisode(episode_id_);
}

absl::Status RunRecord(const CliOptions& options, std::ostream& out, std::ostream& progress) {
  if (options.server.empty()) return absl::InvalidArgumentError("--server is required");
  if (options.episodes < 1) return absl::InvalidArgumentError("--episodes must be >= 1");
  ASSIGN_OR_RETURN(std::vector<TaskSpec> all, LoadTasks(options));
  std::vector<TaskSpec> tasks;
  for (const TaskSpec& t : all) {
    const bool by_name = !options.task.empty() && t.name == options.task;
    const bool by_split = options.task.empty() && !options.split.empty() && SplitName(t.split) == options.split;
    if (by_name || by_split) tasks.push_back(t);
  }
  if (tasks.empty()) {
    return absl::InvalidArgumentError(
        options.task.empty() ? absl::StrCat("--split: no tasks with split '", options.split,
                                            "' (give --task=NAME or --split=train|test)")
                             : absl::StrCat("--task: no task named '", options.task, "'"));
  }
  auto stub = v1::DemonstrationService::NewStub(
      grpc::CreateChannel(options.server, grpc::InsecureChannelCredentials()));
  for (const TaskSpec& t : tasks) RETURN_IF_ERROR(EnsureServerTask(*stub, t));
  client::RecorderOptions recorder_options;
  recorder_options.target = options.server;
  ASSIGN_OR_RETURN(std::unique_ptr<client::Recorder> recorder,
                   client::Recorder::Create(recorder_options));
  const bool expert_drives = options.driver == "expert";
  ServerSinkOptions sink_options;
  sink_options.source = expert_drives ? v1::SOURCE_EXPERT : v1::SOURCE_AGENT;
  sink_options.trial = options.trial;
  sink_options.episode_prefix = options.episode_prefix;
  ServerSink sink(recorder.get(), sink_options);
  ASSIGN_OR_RETURN(std::unique_ptr<Driver> driver, MakeDriver(options.driver, options.seed));
  RolloutOptions ro;
  ro.supervise = options.supervise;
  const absl::Time start = absl::Now();
  int64_t steps = 0;
  for (const TaskSpec& task : tasks) {
    ASSIGN_OR_RETURN(std::unique_ptr<CarRacingEnv> env, CarRacingEnv::Create(task));
    for (int e = 0; e < options.episodes; ++e) {
      // Expert runs use the task's demonstration seeds first, trials its
      // trial seeds; then seed + e.
      const std::vector<uint64_t>& seeds =
          expert_drives ? task.demonstration_seeds : task.trial_seeds;
      const uint64_t seed = e < static_cast<int>(seeds.size()) ? seeds[e] : options.seed + e;
      ASSIGN_OR_RETURN(EpisodeSummary s, RunEpisode(*env, seed, *driver, &sink, ro, e));
      out << sink.episode_id() << ": " << FormatSummary(s) << "\n";
      steps += s.steps;
      if (options.progress_seconds > 0) {
        progress << absl::StrFormat("  recorded %d steps, %.0f steps/s\n", steps,
                                    steps / std::max(1e-9, absl::ToDoubleSeconds(absl::Now() - start)));
      }
    }
  }
  RETURN_IF_ERROR(recorder->Close(absl::Seconds(120)));
  out << absl::StrFormat("recorded %d steps (driver %s) on %d task(s) to %s; all committed (%d reconnects)\n",
                         steps, options.driver, tasks.size(), options.server, recorder->reconnects());
  return absl::OkStatus();
}

}  // namespace metaadapt::sim
