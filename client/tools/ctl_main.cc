// metaadapt-ctl: small operator commands over the real API, for scripts
// (deploy/quickstart.sh) and for people without grpcurl.
//
//   metaadapt-ctl wait   --server=127.0.0.1:50051 [--timeout_s=30]
//   metaadapt-ctl demo   --server=... [--episodes=3 --steps=200]
//   metaadapt-ctl stats  --server=...
//   metaadapt-ctl tasks  --server=...
#include <cstdio>
#include <string>

#include <google/protobuf/util/json_util.h>
#include <grpcpp/grpcpp.h>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/flags/usage.h"
#include "absl/strings/str_cat.h"
#include "absl/time/clock.h"
#include "client/lib/recorder.h"
#include "client/lib/synthetic.h"
#include "common/status.h"
#include "metaadapt/v1/demonstration.grpc.pb.h"

ABSL_FLAG(std::string, server, "127.0.0.1:50051", "metaadapt-server address");
ABSL_FLAG(int, timeout_s, 30, "wait: seconds to wait for the server");
ABSL_FLAG(int, episodes, 3, "demo: episodes to record per task");
ABSL_FLAG(int, steps, 200, "demo: steps per episode");

namespace metaadapt {
namespace {

std::string ToJson(const google::protobuf::Message& message) {
  std::string json;
  google::protobuf::util::JsonPrintOptions options;
  options.add_whitespace = true;
  options.always_print_primitive_fields = true;
  (void)google::protobuf::util::MessageToJsonString(message, &json, options);
  return json;
}

absl::Status Wait(const std::string& target, absl::Duration timeout) {
  auto channel = grpc::CreateChannel(target, grpc::InsecureChannelCredentials());
  if (!channel->WaitForConnected(absl::ToChronoTime(absl::Now() + timeout))) {
    return absl::UnavailableError(absl::StrCat("no server at ", target, " after ",
                                               absl::FormatDuration(timeout)));
  }
  return absl::OkStatus();
}

absl::Status EnsureTask(v1::DemonstrationService::Stub& stub, const std::string& name, v1::Split split) {
  grpc::ClientContext context;
  v1::CreateTaskRequest request;
  request.mutable_task()->set_name(name);
  request.mutable_task()->set_split(split);
  request.mutable_task()->set_action_count(5);
  (*request.mutable_task()->mutable_labels())["source"] = "metaadapt-ctl demo";
  v1::Task task;
  grpc::Status status = stub.CreateTask(&context, request, &task);
  if (status.error_code() == grpc::StatusCode::ALREADY_EXISTS) return absl::OkStatus();
  return FromGrpcStatus(status);
}

absl::Status Demo(const std::string& target, int episodes, int steps) {
  auto stub = v1::DemonstrationService::NewStub(
      grpc::CreateChannel(target, grpc::InsecureChannelCredentials()));
  const std::vector<std::pair<std::string, v1::Split>> tasks = {
      {"demo-train-a", v1::SPLIT_TRAIN}, {"demo-train-b", v1::SPLIT_TRAIN}, {"demo-test", v1::SPLIT_TEST}};
  for (const auto& [name, split] : tasks) RETURN_IF_ERROR(EnsureTask(*stub, name, split));

  client::RecorderOptions options;
  options.target = target;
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

absl::Status Stats(const std::string& target) {
  auto stub = v1::DemonstrationService::NewStub(
      grpc::CreateChannel(target, grpc::InsecureChannelCredentials()));
  grpc::ClientContext context;
  v1::GetStatsResponse stats;
  RETURN_IF_ERROR(FromGrpcStatus(stub->GetStats(&context, v1::GetStatsRequest(), &stats)));
  std::printf("%s\n", ToJson(stats).c_str());
  return absl::OkStatus();
}

absl::Status Tasks(const std::string& target) {
  auto stub = v1::DemonstrationService::NewStub(
      grpc::CreateChannel(target, grpc::InsecureChannelCredentials()));
  grpc::ClientContext context;
  v1::ListTasksResponse tasks;
  RETURN_IF_ERROR(FromGrpcStatus(stub->ListTasks(&context, v1::ListTasksRequest(), &tasks)));
  std::printf("%s\n", ToJson(tasks).c_str());
  return absl::OkStatus();
}

}  // namespace
}  // namespace metaadapt

int main(int argc, char** argv) {
  absl::SetProgramUsageMessage("metaadapt-ctl wait|demo|stats|tasks --server=HOST:PORT");
  std::vector<char*> args = absl::ParseCommandLine(argc, argv);
  if (args.size() != 2) {
    std::fprintf(stderr, "usage: metaadapt-ctl wait|demo|stats|tasks --server=HOST:PORT\n");
    return 2;
  }
  const std::string command = args[1];
  const std::string server = absl::GetFlag(FLAGS_server);
  absl::Status status;
  if (command == "wait") {
    status = metaadapt::Wait(server, absl::Seconds(absl::GetFlag(FLAGS_timeout_s)));
  } else if (command == "demo") {
    status = metaadapt::Demo(server, absl::GetFlag(FLAGS_episodes), absl::GetFlag(FLAGS_steps));
  } else if (command == "stats") {
    status = metaadapt::Stats(server);
  } else if (command == "tasks") {
    status = metaadapt::Tasks(server);
  } else {
    std::fprintf(stderr, "metaadapt-ctl: unknown command '%s'\n", command.c_str());
    return 2;
  }
  if (!status.ok()) {
    std::fprintf(stderr, "metaadapt-ctl %s: %s\n", command.c_str(), status.ToString().c_str());
    return 1;
  }
  return 0;
}
