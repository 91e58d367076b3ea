// metaadapt-ctl's commands as a library: small operator commands over the
// real API, for scripts (deploy/quickstart.sh) and for people without
// grpcurl. Each connects to `target`, prints its result to
// stdout and returns the first error (an RPC's status, converted). The
// binary (ctl_main.cc) only turns flags into these arguments.
//
// Thread safety: each call is independent; none shares state.
#ifndef METAADAPT_CLIENT_TOOLS_CTL_H_
#define METAADAPT_CLIENT_TOOLS_CTL_H_

#include <cstdint>
#include <string>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "absl/time/time.h"
#include "client/lib/channel.h"
#include "metaadapt/v1/demonstration.grpc.pb.h"
#include "metaadapt/v1/model.grpc.pb.h"
#include "metaadapt/v1/training.grpc.pb.h"

namespace metaadapt::ctl {

// The server to talk to: host:port, and the channel's credentials (TLS or
// plaintext) and timeout.
struct Target {
  std::string address;
  client::ChannelOptions channel;
};

// Waits until the server accepts connections (UNAVAILABLE after timeout).
absl::Status Wait(const Target& target, absl::Duration timeout);
// Records `episodes` synthetic PNG episodes of `steps` steps on three demo
// tasks, with one takeover each, and prints the committed rate.
absl::Status Demo(const Target& target, int episodes, int steps);
// GetStats and ListTasks, as JSON.
absl::Status Stats(const Target& target);
absl::Status Tasks(const Target& target);
// theta* and an adaptation on synthetic feature vectors (task shift),
// printing the progress and where the importance weights went.
absl::Status AdaptDemo(const Target& target);
// The jobs, following their progress; each prints what it published.
absl::Status TrainWorldModel(const Target& target, const v1::TrainWorldModelRequest& request);
absl::Status TrainPolicy(const Target& target, const v1::TrainPolicyRequest& request);
absl::Status Adapt(const Target& target, const v1::AdaptRequest& request);
// A world model's header as JSON (version 0: the latest), and its
// reconstruction sheet written to sheet_path if not empty.
absl::Status WorldModel(const Target& target, int64_t version, const std::string& sheet_path);

// A task's demonstrations to a portable folder and back
// (client/lib/dataset_folder.h), printing a line per episode and a total.
absl::Status Export(const Target& target, const std::string& task, const std::string& out_dir);
absl::Status Import(const Target& target, const std::string& in_dir, const std::string& as_task,
                    const std::string& episode_prefix);

// Flag values -> enums; INVALID_ARGUMENT naming the flag.
absl::StatusOr<v1::AdaptMethod> ParseMethod(absl::string_view method);
absl::StatusOr<v1::MatchObjective> ParseObjective(absl::string_view objective);
absl::StatusOr<v1::PolicyOptimizer> ParseOptimizer(absl::string_view optimizer);

}  // namespace metaadapt::ctl

#endif  // METAADAPT_CLIENT_TOOLS_CTL_H_
