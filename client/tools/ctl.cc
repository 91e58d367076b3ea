#include "client/tools/ctl.h"

#include <algorithm>
#include <cstdio>
#include <fstream>
#include <random>
#include <string>

#include <google/protobuf/util/json_util.h>
#include <grpcpp/grpcpp.h>

#include "absl/strings/str_cat.h"
#include "absl/time/clock.h"
#include "client/lib/agent.h"
#include "client/lib/models.h"
#include "client/lib/channel.h"
#include "client/lib/client.h"
#include "client/lib/dataset_folder.h"
#include "client/lib/recorder.h"
#include "client/lib/synthetic.h"
#include "common/grpc_status.h"
#include "common/status.h"

namespace metaadapt::ctl {
namespace {


std::string ToJson(const google::protobuf::Message& message) {
  std::string json;
  google::protobuf::util::JsonPrintOptions options;
  options.add_whitespace = true;
  options.always_print_primitive_fields = true;
  (void)google::protobuf::util::MessageToJsonString(message, &json, options);
  return json;
}

absl::Status EnsureTask(client::Client& server, const std::string& name, v1::Split split) {
  v1::Task task;
  task.set_name(name);
  task.set_split(split);
  task.set_action_count(5);
  (*task.mutable_labels())["source"] = "metaadapt-ctl demo";
  const absl::Status created = server.CreateTask(task).status();
  return absl::IsAlreadyExists(created) ? absl::OkStatus() : created;
}

// The summary of a test task's importance weights: ESS and the P mass on
// each training task, against the uniform share.
absl::Status PrintWeights(client::Client& server, const std::string& test) {
  ASSIGN_OR_RETURN(const v1::WeightsSummary summary, server.GetImportanceWeights(test, /*limit=*/1));
  std::printf("importance weights of the last run over %lld training steps, ESS %.1f:\n",
              static_cast<long long>(summary.samples()), summary.effective_sample_size());
  std::vector<std::pair<std::string, double>> mass(summary.mass_per_task().begin(), summary.mass_per_task().end());
  std::sort(mass.begin(), mass.end());
  for (const auto& [name, m] : mass) {
    std::printf("  P mass on %-24s %.3f (uniform share %.3f)\n", name.c_str(), m, 1.0 / mass.size());
  }
  return absl::OkStatus();
}

std::string MethodName(v1::AdaptMethod method) {
  switch (method) {
    case v1::ADAPT_METHOD_DAGGER: return "dagger";
    case v1::ADAPT_METHOD_FINETUNE: return "finetune";
    default: return "weighted";
  }
}

void PrintLine(const std::string& line) {
  std::printf("%s\n", line.c_str());
  std::fflush(stdout);
}

}  // namespace

absl::Status Export(const Target& target, const std::string& task, const std::string& out_dir) {
  client::ExportOptions options;
  options.target = target.address;
  options.channel = target.channel;
  options.task = task;
  options.out_dir = out_dir;
  options.progress = PrintLine;
  ASSIGN_OR_RETURN(const client::DatasetSummary summary, client::ExportTask(options));
  std::printf("exported task %s: %lld episodes, %lld steps, %lld overrides, %lld frame bytes to %s\n", task.c_str(),
              static_cast<long long>(summary.episodes), static_cast<long long>(summary.steps),
              static_cast<long long>(summary.overrides), static_cast<long long>(summary.frame_bytes),
              out_dir.c_str());
  return absl::OkStatus();
}

absl::Status Import(const Target& target, const std::string& in_dir, const std::string& as_task,
                    const std::string& episode_prefix) {
  client::ImportOptions options;
  options.target = target.address;
  options.channel = target.channel;
  options.in_dir = in_dir;
  options.as_task = as_task;
  options.episode_prefix = episode_prefix;
  options.progress = PrintLine;
  ASSIGN_OR_RETURN(const client::DatasetSummary summary, client::ImportFolder(options));
  std::printf("imported %s: %lld episodes, %lld steps, %lld overrides committed; %lld episodes already stored\n",
              in_dir.c_str(), static_cast<long long>(summary.episodes), static_cast<long long>(summary.steps),
              static_cast<long long>(summary.overrides), static_cast<long long>(summary.episodes_present));
  return absl::OkStatus();
}

absl::StatusOr<v1::AdaptMethod> ParseMethod(absl::string_view method) {
  if (method == "weighted") return v1::ADAPT_METHOD_WEIGHTED;
  if (method == "dagger") return v1::ADAPT_METHOD_DAGGER;
  if (method == "finetune") return v1::ADAPT_METHOD_FINETUNE;
  return absl::InvalidArgumentError(
      absl::StrCat("--method: '", method, "' is not weighted, dagger or finetune"));
}

absl::StatusOr<v1::MatchObjective> ParseObjective(absl::string_view objective) {
  if (objective == "magnitude") return v1::MATCH_OBJECTIVE_MAGNITUDE;
  if (objective == "direction") return v1::MATCH_OBJECTIVE_DIRECTION;
  return absl::InvalidArgumentError(
      absl::StrCat("--objective: '", objective, "' is not magnitude or direction"));
}

absl::StatusOr<v1::PolicyOptimizer> ParseOptimizer(absl::string_view optimizer) {
  if (optimizer == "sgd") return v1::POLICY_OPTIMIZER_SGD;
  if (optimizer == "adam") return v1::POLICY_OPTIMIZER_ADAM;
  return absl::InvalidArgumentError(absl::StrCat("--optimizer: '", optimizer, "' is not sgd or adam"));
}

absl::Status Wait(const Target& target, absl::Duration timeout) {
  auto channel = client::MakeChannel(target.address, target.channel);
  if (!channel->WaitForConnected(absl::ToChronoTime(absl::Now() + timeout))) {
    return absl::UnavailableError(absl::StrCat("no server at ", target.address, " after ",
                                               absl::FormatDuration(timeout)));
  }
  return absl::OkStatus();
}

absl::Status Demo(const Target& target, int episodes, int steps) {
  ASSIGN_OR_RETURN(std::unique_ptr<client::Client> server, client::Client::Connect(target.address, target.channel));
  const std::vector<std::pair<std::string, v1::Split>> tasks = {
      {"demo-train-a", v1::SPLIT_TRAIN}, {"demo-train-b", v1::SPLIT_TRAIN}, {"demo-test", v1::SPLIT_TEST}};
  for (const auto& [name, split] : tasks) RETURN_IF_ERROR(EnsureTask(*server, name, split));

  client::RecorderOptions options;
  options.target = target.address;
  options.credentials = target.channel.credentials;
  options.token = target.channel.token;
  ASSIGN_OR_RETURN(std::unique_ptr<client::Recorder> recorder, client::Recorder::Create(options));
  const absl::Time start = absl::Now();
  const std::string run = absl::StrCat(absl::ToUnixMillis(start));
  int64_t total = 0;
  for (size_t t = 0; t < tasks.size(); ++t) {
    for (int e = 0; e < episodes; ++e) {
      v1::EpisodeStart episode;
      episode.set_episode_id(absl::StrCat(tasks[t].first, "-", run, "-", e));
      episode.set_task(tasks[t].first);
      episode.set_trial(e);
      episode.set_source(v1::SOURCE_EXPERT);
      RETURN_IF_ERROR(recorder->StartEpisode(episode));
      const uint64_t seed = t * 1000 + e;
      for (int i = 0; i < steps; ++i) {
        RETURN_IF_ERROR(recorder->AddStep(client::SyntheticPngStep(episode.episode_id(), seed, i)));
        // One synthetic takeover per episode, as a supervisor would report.
        if (i == steps / 2) {
          v1::OverrideEvent event;
          event.set_episode_id(episode.episode_id());
          event.set_step_index(i);
          event.set_kind(v1::OverrideEvent::KIND_START);
          event.set_reason("demo");
          RETURN_IF_ERROR(recorder->AddOverride(event));
          event.set_step_index(i + 1);
          event.set_kind(v1::OverrideEvent::KIND_END);
          RETURN_IF_ERROR(recorder->AddOverride(event));
        }
      }
      RETURN_IF_ERROR(recorder->EndEpisode(episode.episode_id()));
      total += steps;
    }
  }
  RETURN_IF_ERROR(recorder->Close(absl::Seconds(60)));
  const double seconds = absl::ToDoubleSeconds(absl::Now() - start);
  std::printf("recorded %lld steps (64x64 PNG) in %d episodes over %zu tasks in %.2f s: %.0f steps/s committed\n",
              static_cast<long long>(total), episodes * static_cast<int>(tasks.size()), tasks.size(),
              seconds, total / seconds);
  return absl::OkStatus();
}

absl::Status Stats(const Target& target) {
  ASSIGN_OR_RETURN(std::unique_ptr<client::Client> server, client::Client::Connect(target.address, target.channel));
  ASSIGN_OR_RETURN(const v1::GetStatsResponse stats, server->GetStats());
  std::printf("%s\n", ToJson(stats).c_str());
  return absl::OkStatus();
}

// Three TRAIN tasks whose inputs overlap but whose labelling rules differ,
// and a TEST task that follows the first rule (PAPER.md section 6, claim 1's
// setting without the noise): the weights should find the first task.
absl::Status AdaptDemo(const Target& target) {
  ASSIGN_OR_RETURN(std::unique_ptr<client::Client> server, client::Client::Connect(target.address, target.channel));
  const std::string run = absl::StrCat(absl::ToUnixMillis(absl::Now()));
  const std::vector<std::string> train = {"rule-0-" + run, "rule-1-" + run, "rule-2-" + run};
  const std::string test = "follows-rule-0-" + run;
  for (const std::string& name : train) RETURN_IF_ERROR(EnsureTask(*server, name, v1::SPLIT_TRAIN));
  RETURN_IF_ERROR(EnsureTask(*server, test, v1::SPLIT_TEST));
  client::RecorderOptions options;
  options.target = target.address;
  options.credentials = target.channel.credentials;
  options.token = target.channel.token;
  ASSIGN_OR_RETURN(std::unique_ptr<client::Recorder> recorder, client::Recorder::Create(options));
  std::mt19937 rng(42);
  auto record = [&](const std::string& task, int rule, int steps) -> absl::Status {
    v1::EpisodeStart start;
    start.set_episode_id(task + "-ep");
    start.set_task(task);
    start.set_source(v1::SOURCE_EXPERT);
    RETURN_IF_ERROR(recorder->StartEpisode(start));
    for (int i = 0; i < steps; ++i) {
      RETURN_IF_ERROR(recorder->AddStep(client::SyntheticRuleStep(start.episode_id(), i, rule, rng)));
    }
    return recorder->EndEpisode(start.episode_id());
  };
  for (int r = 0; r < 3; ++r) RETURN_IF_ERROR(record(train[r], r, 400));
  RETURN_IF_ERROR(record(test, 0, 150));
  RETURN_IF_ERROR(recorder->Close(absl::Seconds(60)));
  std::printf("recorded 3 x 400 training steps (three labelling rules) and 150 test steps (rule 0)\n");

  // Every 100th iteration of a job, once.
  auto every_100 = [](const char* what) {
    return client::FollowOptions{[what, last = int64_t{-1}](const v1::JobProgress& p) mutable {
      const bool fresh = p.iteration() != last;
      last = p.iteration();
      if (fresh && p.iteration() > 0 && p.iteration() % 100 == 0) {
        std::printf("  %s %s: iteration %lld/%lld, train loss %.3f, test loss %.3f, ESS %.1f\n", what,
                    p.job_id().c_str(), static_cast<long long>(p.iteration()),
                    static_cast<long long>(p.iterations()), p.weighted_train_loss(), p.test_loss(),
                    p.effective_sample_size());
      }
    }};
  };
  {
    v1::TrainPolicyRequest request;
    for (const std::string& name : train) request.add_train_tasks(name);
    request.mutable_parameters()->set_steps(500);
    request.mutable_parameters()->set_alpha(0.5f);
    ASSIGN_OR_RETURN(v1::JobProgress done, server->TrainPolicy(request, every_100("TrainPolicy")));
    std::printf("theta*: global policy version %lld\n", static_cast<long long>(done.policy_version()));
  }
  // The paper's method as published, then with a KL penalty that keeps P
  // spread (beyond the paper): without it P can collapse onto a few
  // samples and the policy step then follows those alone.
  struct Run {
    v1::AdaptMethod method;
    const char* name;
    float kl_weight;
  };
  for (const Run& r : {Run{v1::ADAPT_METHOD_DAGGER, "DAGGER", 0}, Run{v1::ADAPT_METHOD_FINETUNE, "FINETUNE", 0},
                       Run{v1::ADAPT_METHOD_WEIGHTED, "WEIGHTED", 0},
                       Run{v1::ADAPT_METHOD_WEIGHTED, "WEIGHTED+KL", 0.05f}}) {
    const v1::AdaptMethod method = r.method;
    const char* name = r.name;
    v1::AdaptRequest request;
    request.set_test_task(test);
    request.set_method(method);
    for (const std::string& t : train) request.add_train_tasks(t);
    request.mutable_parameters()->set_iterations(300);
    request.mutable_parameters()->set_beta(0.5f);
    request.mutable_parameters()->set_gamma(0.05f);  // the paper's gamma, times N
    request.mutable_parameters()->set_scale_free_gamma(true);
    request.mutable_parameters()->set_kl_weight(r.kl_weight);
    request.mutable_parameters()->set_reset_weights(true);
    ASSIGN_OR_RETURN(v1::JobProgress done, server->Adapt(request, every_100(name)));
    std::printf("%-11s -> policy version %lld of '%s': D_test accuracy %.3f, ESS %.1f\n", name,
                static_cast<long long>(done.policy_version()), test.c_str(), done.test_accuracy(),
                done.effective_sample_size());
  }
  return PrintWeights(*server, test);
}

absl::Status Tasks(const Target& target) {
  ASSIGN_OR_RETURN(std::unique_ptr<client::Client> server, client::Client::Connect(target.address, target.channel));
  ASSIGN_OR_RETURN(const std::vector<v1::Task> listed, server->ListTasks());
  v1::ListTasksResponse tasks;
  for (const v1::Task& t : listed) *tasks.add_tasks() = t;
  std::printf("%s\n", ToJson(tasks).c_str());
  return absl::OkStatus();
}

absl::Status TrainWorldModel(const Target& target, const v1::TrainWorldModelRequest& request) {
  ASSIGN_OR_RETURN(std::unique_ptr<client::Client> server, client::Client::Connect(target.address, target.channel));
  v1::JobProgress last;
  std::string last_key;
  client::FollowOptions follow;
  follow.on_progress = [&](const v1::JobProgress& progress) {
    const v1::WorldModelProgress& wm = progress.world_model();
    const std::string key = absl::StrCat(wm.phase(), "/", wm.epoch());
    if (key != last_key && !last_key.empty() && last.world_model().phase() != "frames") {
      const v1::WorldModelProgress& w = last.world_model();
      if (w.phase() == "vae") {
        std::printf("  %s V epoch %d/%d: reconstruction %.2f + KL %.2f per frame, %.0f frames/s\n",
                    last.job_id().c_str(), w.epoch(), w.epochs(), w.reconstruction_loss(), w.kl_loss(),
                    w.items_per_second());
      } else if (w.phase() == "mdn_rnn") {
        std::printf("  %s M epoch %d/%d: NLL %.3f per latent dimension, %.0f transitions/s\n",
                    last.job_id().c_str(), w.epoch(), w.epochs(), w.loss(), w.items_per_second());
      }
    }
    if (key != last_key && wm.phase() == "states" && last.world_model().phase() != "states") {
      std::printf("  %s computing the states of the stored steps\n", progress.job_id().c_str());
    }
    last_key = key;
    last = progress;
  };
  ASSIGN_OR_RETURN(last, server->TrainWorldModel(request, follow));
  std::printf("world model version %lld (%.0f s)\n", static_cast<long long>(last.world_model_version()),
              last.elapsed_seconds());
  return absl::OkStatus();
}

absl::Status WorldModel(const Target& target, int64_t version, const std::string& sheet_path) {
  ASSIGN_OR_RETURN(std::unique_ptr<client::Client> server, client::Client::Connect(target.address, target.channel));
  std::string sheet;
  ASSIGN_OR_RETURN(v1::WorldModel model, server->GetWorldModel(version, sheet_path.empty() ? nullptr : &sheet));
  int64_t parameters = 0;
  for (const v1::ParameterTensor& t : model.parameters()) parameters += t.values_size();
  model.clear_parameters();
  std::printf("%s\nparameters: %lld\n", ToJson(model).c_str(), static_cast<long long>(parameters));
  if (!sheet_path.empty()) {
    std::ofstream out(sheet_path, std::ios::binary);
    out.write(sheet.data(), static_cast<std::streamsize>(sheet.size()));
    if (!out) return absl::UnavailableError(absl::StrCat("sheet: cannot write '", sheet_path, "'"));
    std::printf("reconstruction sheet (frames above, decodings below): %s\n", sheet_path.c_str());
  }
  return absl::OkStatus();
}

absl::Status TrainPolicy(const Target& target, const v1::TrainPolicyRequest& request) {
  ASSIGN_OR_RETURN(std::unique_ptr<client::Client> server, client::Client::Connect(target.address, target.channel));
  ASSIGN_OR_RETURN(const v1::JobProgress last, server->TrainPolicy(request));
  ASSIGN_OR_RETURN(v1::Policy policy, server->GetPolicy("", last.policy_version()));
  std::printf("theta*: global policy version %lld on %lld samples, states of %s (%d values%s), train loss %.3f\n",
              static_cast<long long>(policy.version()),
              static_cast<long long>(policy.provenance().train_samples()),
              policy.provenance().world_model_version() == 0
                  ? "recorded feature vectors"
                  : absl::StrCat("world model version ", policy.provenance().world_model_version()).c_str(),
              policy.state_dim(),
              policy.state_standardization().mean_size() > 0 ? ", standardised" : "",
              policy.provenance().final_train_loss());
  std::printf("  %lld steps taken, final gradient norm %.3g\n",
              static_cast<long long>(policy.provenance().train_steps_taken()),
              policy.provenance().final_gradient_norm());
  return absl::OkStatus();
}

absl::Status Adapt(const Target& target, const v1::AdaptRequest& request) {
  ASSIGN_OR_RETURN(std::unique_ptr<client::Client> server, client::Client::Connect(target.address, target.channel));
  const std::string& test = request.test_task();
  const std::string method = MethodName(request.method());
  ASSIGN_OR_RETURN(const v1::JobProgress last, server->Adapt(request));
  ASSIGN_OR_RETURN(v1::Policy policy, server->GetPolicy(test, last.policy_version()));
  std::printf("%s -> policy version %lld of '%s' (%lld D_test, %lld D_train samples): D_test accuracy %.3f, "
              "ESS %.1f, %.1f s\n",
              method.c_str(), static_cast<long long>(policy.version()), test.c_str(),
              static_cast<long long>(policy.provenance().test_samples()),
              static_cast<long long>(policy.provenance().train_samples()), last.test_accuracy(),
              last.effective_sample_size(), last.elapsed_seconds());
  if (last.train_manifold_distance() > 0) {
    std::printf("  D_test's states lie %.2f z-units from the nearest D_train state (median); D_train's "
                "lie %.2f from other episodes' states: %.1fx\n",
                last.test_manifold_distance(), last.train_manifold_distance(),
                last.test_manifold_distance() / last.train_manifold_distance());
  }
  if (request.method() == v1::ADAPT_METHOD_WEIGHTED) {
    std::printf("  cos(G^T P, g_test) %.3f, ||g_test|| %.3g\n", last.gradient_cosine(),
                last.test_gradient_norm());
    return PrintWeights(*server, test);
  }
  return absl::OkStatus();
}

}  // namespace metaadapt::ctl
