// Recording simulator episodes to metaadapt-server: an EpisodeSink that
// turns each episode into an EpisodeStart, PNG-encoded 64 x 64 Steps (with
// the expert's label, the agent's action and expert_in_control), override
// events and an EpisodeEnd, sent through the client library's Recorder (so
// a dropped connection resumes without loss).
//
// Thread safety: one ServerSink per rollout thread; the Recorder may be
// shared between sinks.
#ifndef METAADAPT_CLIENT_SIM_RECORD_H_
#define METAADAPT_CLIENT_SIM_RECORD_H_

#include <memory>
#include <ostream>
#include <string>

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

// metaadapt-sim record: rollouts of --driver (default the expert) on --task
// (or every task of --split) under the override supervisor, recorded to
// --server with every step labelled by the expert (DAgger); prints a summary
// per episode and the committed totals. Expert runs are SOURCE_EXPERT,
// others SOURCE_AGENT with --trial as their trial index.
absl::Status RunRecord(const CliOptions& options, std::ostream& out, std::ostream& progress);

}  // namespace metaadapt::sim

#endif  // METAADAPT_CLIENT_SIM_RECORD_H_
