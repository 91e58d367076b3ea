// metaadapt-ctl: flags -> the commands of client/tools/ctl.h.
//
//   metaadapt-ctl wait   --server=127.0.0.1:50051 [--timeout_s=30]
//   metaadapt-ctl demo   --server=... [--episodes=3 --steps=200]
//   metaadapt-ctl stats  --server=...
//   metaadapt-ctl tasks  --server=...
//   metaadapt-ctl adapt-demo --server=...   train theta* and adapt it to a
//        test task on synthetic feature-vector demonstrations (task shift),
//        printing the job progress and where the importance weights went
//   metaadapt-ctl train-world-model --server=... [--tasks=a,b] [--vae_epochs=N
//        --mdn_epochs=N --max_frames=N]   TrainWorldModel, progress per epoch
//   metaadapt-ctl world-model --server=... [--version=0] [--sheet=out.png]
//        the world model's header (JSON) and its reconstruction sheet
//   metaadapt-ctl train-policy --server=... [--tasks=a,b] [--policy_steps=N] [--standardize_states]
//        TrainPolicy (theta*) on the states AUTO picks
//   metaadapt-ctl adapt --server=... --test_task=T [--method=weighted --tasks=a,b
//        --iterations=N --beta --gamma --scale_free_gamma --kl_weight --objective=direction
//        --normalize_sample_gradients]
//        Adapt theta* to T (on the states theta* was trained on)
//   metaadapt-ctl export --server=... --task=T --out=DIR   a task's demonstrations
//        as a portable folder (docs/datasets.md)
//   metaadapt-ctl import --server=... --in=DIR [--as_task=NAME --episode_prefix=P]
//        records an exported folder; a rerun resumes and skips what is stored
#include <cstdio>
#include <optional>
#include <string>
#include <vector>

#include "client/lib/channel_flags.h"
#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/strings/str_split.h"
#include "client/lib/channel.h"
#include "client/tools/ctl.h"
#include "common/flags.h"
#include "common/status.h"

ABSL_FLAG(std::string, server, "127.0.0.1:50051", "metaadapt-server address");
ABSL_FLAG(std::string, task, "", "export: the task to export");
ABSL_FLAG(std::string, out, "", "export: the folder to write (new or empty)");
ABSL_FLAG(std::string, in, "", "import: the exported folder to read");
ABSL_FLAG(std::string, as_task, "", "import: import under this task name (empty: the folder's)");
ABSL_FLAG(std::string, episode_prefix, "", "import: prepended to every episode id");
ABSL_FLAG(int, timeout_s, 30, "wait: seconds to wait for the server");
ABSL_FLAG(int, episodes, 3, "demo: episodes to record per task");
ABSL_FLAG(int, steps, 200, "demo: steps per episode");
ABSL_FLAG(std::string, tasks, "", "train-world-model, train-policy: comma-separated tasks (empty: every TRAIN task)");
ABSL_FLAG(int, vae_epochs, 0, "train-world-model: V epochs (0: the server's default, 10)");
ABSL_FLAG(int, mdn_epochs, 0, "train-world-model: M epochs (0: the server's default, 20)");
ABSL_FLAG(double, vae_learning_rate, 0, "train-world-model: Adam step of V (0: the server's default, 1e-4)");
ABSL_FLAG(int, vae_batch_size, 0, "train-world-model: frames per V step (0: the server's default, 100)");
ABSL_FLAG(double, alpha, 0, "train-policy: SGD step size (0: the server's default, 0.01)");
ABSL_FLAG(int64_t, max_frames, 0, "train-world-model: train V on at most this many frames (0: default)");
ABSL_FLAG(bool, model_free, false, "train-world-model: s = z only (no M)");
ABSL_FLAG(int64_t, version, 0, "world-model: version (0: the latest)");
ABSL_FLAG(std::string, sheet, "", "world-model: write the reconstruction sheet PNG here");
ABSL_FLAG(std::string, test_task, "", "adapt: the TEST task to adapt to");
ABSL_FLAG(std::string, method, "weighted", "adapt: weighted, dagger or finetune");
ABSL_FLAG(int64_t, iterations, 0, "adapt: outer iterations (0: the server's default, 4000)");
ABSL_FLAG(int64_t, base_version, 0, "adapt: the global policy to start from (0: the latest)");
ABSL_FLAG(double, beta, 0, "adapt: policy step size (0: the server's default, 0.01)");
ABSL_FLAG(double, gamma, 0, "adapt: p step size (0: the server's default, 0.05)");
ABSL_FLAG(bool, scale_free_gamma, false, "adapt: step p by gamma * N");
ABSL_FLAG(double, kl_weight, 0, "adapt: KL(P || uniform) penalty");
ABSL_FLAG(std::string, objective, "magnitude",
          "adapt: what the importance weights match: magnitude (the paper's J) or direction (cosine)");
ABSL_FLAG(bool, normalize_sample_gradients, false,
          "adapt: divide every training gradient by its norm (P weighs directions, not sizes)");
ABSL_FLAG(bool, reset_weights, false, "adapt: start from p = 0, not the task's stored weights");
ABSL_FLAG(int64_t, policy_steps, 0, "train-policy: SGD steps (0: the server's default, 3000)");
ABSL_FLAG(bool, standardize_states, false,
          "train-policy: standardise the states with D_train's mean and standard deviation");
ABSL_FLAG(std::string, optimizer, "sgd", "train-policy: sgd (the paper's) or adam");
ABSL_FLAG(double, gradient_tolerance, 0,
          "train-policy: stop once the gradient norm is below this (0: run every step)");

namespace metaadapt {
namespace {

std::vector<std::string> TaskList() {
  std::vector<std::string> out;
  for (absl::string_view t : absl::StrSplit(absl::GetFlag(FLAGS_tasks), ',', absl::SkipEmpty())) {
    out.emplace_back(t);
  }
  return out;
}

absl::StatusOr<v1::TrainWorldModelRequest> TrainWorldModelRequest() {
  v1::TrainWorldModelRequest request;
  for (const std::string& t : TaskList()) request.add_tasks(t);
  v1::WorldModelParameters* p = request.mutable_parameters();
  p->set_vae_epochs(absl::GetFlag(FLAGS_vae_epochs));
  p->set_mdn_epochs(absl::GetFlag(FLAGS_mdn_epochs));
  p->set_max_frames(absl::GetFlag(FLAGS_max_frames));
  p->set_vae_learning_rate(static_cast<float>(absl::GetFlag(FLAGS_vae_learning_rate)));
  p->set_vae_batch_size(absl::GetFlag(FLAGS_vae_batch_size));
  if (absl::GetFlag(FLAGS_model_free)) p->set_state_kind(v1::STATE_KIND_Z);
  return request;
}

absl::StatusOr<v1::TrainPolicyRequest> TrainPolicyRequest() {
  v1::TrainPolicyRequest request;
  for (const std::string& t : TaskList()) request.add_train_tasks(t);
  v1::TrainPolicyParameters* p = request.mutable_parameters();
  p->set_steps(absl::GetFlag(FLAGS_policy_steps));
  p->set_alpha(static_cast<float>(absl::GetFlag(FLAGS_alpha)));
  p->set_standardize_states(absl::GetFlag(FLAGS_standardize_states));
  ASSIGN_OR_RETURN(const v1::PolicyOptimizer optimizer, ctl::ParseOptimizer(absl::GetFlag(FLAGS_optimizer)));
  p->set_optimizer(optimizer);
  p->set_gradient_tolerance(static_cast<float>(absl::GetFlag(FLAGS_gradient_tolerance)));
  return request;
}

absl::StatusOr<v1::AdaptRequest> AdaptRequest() {
  v1::AdaptRequest request;
  request.set_test_task(absl::GetFlag(FLAGS_test_task));
  request.set_base_version(absl::GetFlag(FLAGS_base_version));
  ASSIGN_OR_RETURN(const v1::AdaptMethod method, ctl::ParseMethod(absl::GetFlag(FLAGS_method)));
  request.set_method(method);
  for (const std::string& t : TaskList()) request.add_train_tasks(t);
  v1::AdaptParameters* p = request.mutable_parameters();
  p->set_iterations(absl::GetFlag(FLAGS_iterations));
  p->set_beta(static_cast<float>(absl::GetFlag(FLAGS_beta)));
  p->set_gamma(static_cast<float>(absl::GetFlag(FLAGS_gamma)));
  p->set_scale_free_gamma(absl::GetFlag(FLAGS_scale_free_gamma));
  p->set_kl_weight(static_cast<float>(absl::GetFlag(FLAGS_kl_weight)));
  p->set_reset_weights(absl::GetFlag(FLAGS_reset_weights));
  p->set_normalize_sample_gradients(absl::GetFlag(FLAGS_normalize_sample_gradients));
  ASSIGN_OR_RETURN(const v1::MatchObjective objective, ctl::ParseObjective(absl::GetFlag(FLAGS_objective)));
  p->set_objective(objective);
  return request;
}

// nullopt for an unknown command.
std::optional<absl::Status> Run(const std::string& command, const ctl::Target& server) {
  if (command == "wait") return ctl::Wait(server, absl::Seconds(absl::GetFlag(FLAGS_timeout_s)));
  if (command == "demo") return ctl::Demo(server, absl::GetFlag(FLAGS_episodes), absl::GetFlag(FLAGS_steps));
  if (command == "stats") return ctl::Stats(server);
  if (command == "adapt-demo") return ctl::AdaptDemo(server);
  if (command == "tasks") return ctl::Tasks(server);
  if (command == "export") return ctl::Export(server, absl::GetFlag(FLAGS_task), absl::GetFlag(FLAGS_out));
  if (command == "import") {
    return ctl::Import(server, absl::GetFlag(FLAGS_in), absl::GetFlag(FLAGS_as_task),
                       absl::GetFlag(FLAGS_episode_prefix));
  }
  if (command == "world-model") {
    return ctl::WorldModel(server, absl::GetFlag(FLAGS_version), absl::GetFlag(FLAGS_sheet));
  }
  if (command == "train-world-model") {
    ASSIGN_OR_RETURN(const v1::TrainWorldModelRequest request, TrainWorldModelRequest());
    return ctl::TrainWorldModel(server, request);
  }
  if (command == "train-policy") {
    ASSIGN_OR_RETURN(const v1::TrainPolicyRequest request, TrainPolicyRequest());
    return ctl::TrainPolicy(server, request);
  }
  if (command == "adapt") {
    ASSIGN_OR_RETURN(const v1::AdaptRequest request, AdaptRequest());
    return ctl::Adapt(server, request);
  }
  return std::nullopt;
}

}  // namespace
}  // namespace metaadapt

int main(int argc, char** argv) {
  metaadapt::InitFlagsUsage("metaadapt-ctl wait|demo|adapt-demo|stats|tasks|export|import|train-world-model|world-model|train-policy|adapt --server=HOST:PORT");
  std::vector<char*> args = absl::ParseCommandLine(argc, argv);
  if (args.size() != 2) {
    std::fprintf(stderr, "usage: metaadapt-ctl wait|demo|adapt-demo|stats|tasks|export|import|train-world-model|world-model|train-policy|adapt --server=HOST:PORT\n");
    return 2;
  }
  const std::string command = args[1];
  metaadapt::ctl::Target server;
  server.address = absl::GetFlag(FLAGS_server);
  absl::StatusOr<metaadapt::client::ChannelOptions> channel = metaadapt::client::ChannelOptionsFromFlags();
  if (!channel.ok()) {
    std::fprintf(stderr, "metaadapt-ctl: %s\n", std::string(channel.status().message()).c_str());
    return 2;
  }
  server.channel = *std::move(channel);
  const std::optional<absl::Status> ran = metaadapt::Run(command, server);
  if (!ran.has_value()) {
    std::fprintf(stderr, "metaadapt-ctl: unknown command '%s'\n", command.c_str());
    return 2;
  }
  const absl::Status& status = *ran;
  if (!status.ok()) {
    std::fprintf(stderr, "metaadapt-ctl %s: %s\n", command.c_str(), status.ToString().c_str());
    return 1;
  }
  return 0;
}
