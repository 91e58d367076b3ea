// Recording simulator episodes to metaadapt-server: an EpisodeSink that
// turns each episode into an EpisodeStart, PNG-encoded 64 x 64 Steps (with
// the expert's label, the agent's action and expert_in_control), override
// events and an EpisodeEnd, sent through the client library's Recorder (so
// a dropped connection resumes without loss).
//
// Also the subcommands that use the server: record, record-expert and
// trial (a policy fetched from the server driving, through the world-model
// agent of the client library).
//
// Thread safety: one ServerSink per rollout thread; the Recorder may be
// shared between sinks.
#ifndef METAADAPT_CLIENT_SIM_RECORD_H_
#define METAADAPT_CLIENT_SIM_RECORD_H_

#include <cstdint>
#include <functional>
#include <memory>
#include <ostream>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "client/lib/recorder.h"
#include "client/sim/cli.h"
#include "client/sim/drivers.h"
#include "client/sim/rollout.h"
#include "metaadapt/v1/demonstration.grpc.pb.h"

namespace metaadapt::sim {

// The server's view of a simulator task: the same name and split, 5
// actions, and the theme as labels. Creates it unless it exists (with the
// same split; another split is FAILED_PRECONDITION).
absl::Status EnsureServerTask(v1::DemonstrationService::Stub& stub, const TaskSpec& task);

struct ServerSinkOptions {
  v1::Source source = v1::SOURCE_EXPERT;
  int32_t trial = 0;
  int64_t policy_version = 0;
  // Episode ids are "<prefix><task>-s<seed>"; a run prefix keeps reruns apart.
  std::string episode_prefix;
  // Optional: the label recorded for step k in place of the expert's (the
  // experiment runner's corrupted demonstrations); the rollout itself, and
  // the summary's agreement, keep the expert's true label.
  std::function<int(int64_t step, int expert_action)> relabel;
};

class ServerSink : public EpisodeSink {
 public:
  // recorder: not owned, outlives the sink.
  ServerSink(client::Recorder* recorder, ServerSinkOptions options)
      : recorder_(recorder), options_(std::move(options)) {}

  absl::Status BeginEpisode(const EpisodeInfo& info) override;
  absl::Status OnOverride(const OverrideEvent& event) override;
  absl::Status OnStep(const StepRecord& step) override;
  absl::Status EndEpisode(const EpisodeSummary& summary) override;

  // The id of the episode being (or last) recorded.
  const std::string& episode_id() const { return episode_id_; }

 private:
  client::Recorder* const recorder_;
  const ServerSinkOptions options_;
  std::string episode_id_;
  int64_t start_ns_ = 0;
};

// One episode recorded to the server.
struct RecordedEpisode {
  std::string episode_id;
  EpisodeSummary summary;
};

// What RecordEpisodes runs.
struct RecordPlan {
  std::vector<TaskSpec> tasks;
  // Not owned; drives every episode.
  Driver* driver = nullptr;
  // Named in the final line.
  std::string driver_name;
  ServerSinkOptions sink;
  // The seed of episode e (0, 1, ...) on a task.
  std::function<uint64_t(const TaskSpec& task, int episode)> seed;
  // Called after each episode is recorded (e.g. to read the driver's
  // per-episode state); optional.
  std::function<void(const RecordedEpisode& episode)> on_episode;
  // Also receives every episode, after the server's sink; optional, not
  // owned.
  EpisodeSink* also_to = nullptr;
};

// The loop behind record and trial: creates plan.tasks on the server
// (EnsureServerTask), runs options.episodes episodes of plan.driver on each
// under the override supervisor (options.supervise, options.max_steps),
// records each through a ServerSink and the Recorder, prints a summary line
// per episode ("<episode id>: " FormatSummary) and the totals to `out`, and
// progress during long episodes (every options.progress_seconds) to
// `progress`; returns once the recorder has everything committed.
absl::StatusOr<std::vector<RecordedEpisode>> RecordEpisodes(const CliOptions& options,
                                                            const RecordPlan& plan,
                                                            std::ostream& out,
                                                            std::ostream& progress);

// metaadapt-sim record: rollouts of --driver (default the expert) on --task
// (or every task of --split) under the override supervisor, recorded to
// --server with every step labelled by the expert (DAgger); prints a summary
// per episode and the committed totals. Expert runs are SOURCE_EXPERT,
// others SOURCE_AGENT with --trial as their trial index.
absl::Status RunRecord(const CliOptions& options, std::ostream& out, std::ostream& progress);

// What a trial run drove and recorded.
struct TrialResult {
  // The policy: its task ("" for the global theta*) and version, and the
  // world model its states come from.
  std::string policy_task;
  int64_t policy_version = 0;
  int64_t world_model_version = 0;
  int state_dim = 0;
  std::vector<RecordedEpisode> episodes;
  // With keep_states: per episode, the state s_k of each step k as the
  // client's agent computed it (steps x state_dim values, row-major).
  std::vector<std::vector<float>> states;
};

// What a caller of RunTrialEpisodes (tests, tools) wants besides the
// recording.
struct TrialHooks {
  bool keep_states = false;
  // Also receives every episode (RecordPlan::also_to); not owned.
  EpisodeSink* also_to = nullptr;
};

// metaadapt-sim trial: --episodes episodes on --task driven by a policy
// from --server, locally, through the world-model agent (PolicyDriver):
//   1. the policy: --policy_task's ("" the global theta*; unset: --task's
//      own if it has any, else the global one), version --policy_version
//      (0: the latest);
//   2. the world model its provenance names (FAILED_PRECONDITION if it was
//      trained on feature vectors: provenance.world_model_version 0);
//   3. the episodes, under the expert's labels and overrides, recorded as
//      SOURCE_AGENT with the policy's version and trial index --trial, ids
//      "<prefix>trial<T>-<policy task or global>-v<version>-<task>-s<seed>".
// Episode e of trial T drives the task's trial seed number T * episodes + e
// (past the list: seed + that number); with --seed given, seed + e. Prints
// what drove, then as record.
absl::StatusOr<TrialResult> RunTrialEpisodes(const CliOptions& options, std::ostream& out,
                                             std::ostream& progress, const TrialHooks& hooks = {});
absl::Status RunTrial(const CliOptions& options, std::ostream& out, std::ostream& progress);

}  // namespace metaadapt::sim

#endif  // METAADAPT_CLIENT_SIM_RECORD_H_
