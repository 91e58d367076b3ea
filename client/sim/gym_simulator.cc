#include "client/sim/gym_simulator.h"

#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cerrno>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <vector>

#include <nlohmann/json.hpp>

#include "absl/strings/str_cat.h"
#include "common/status.h"

extern char** environ;

namespace metaadapt::sim {
namespace {

using nlohmann::json;

// The child process and the two pipes to it.
class Child {
 public:
  ~Child() { Stop(); }

  absl::Status Start(const std::vector<std::string>& argv, const std::vector<std::string>& extra_env) {
    int to_child[2], from_child[2];
    if (pipe(to_child) != 0 || pipe(from_child) != 0) {
      return absl::UnavailableError(absl::StrCat("metaadapt-gym: pipe: ", std::strerror(errno)));
    }
    posix_spawn_file_actions_t actions;
    posix_spawn_file_actions_init(&actions);
    posix_spawn_file_actions_adddup2(&actions, to_child[0], STDIN_FILENO);
    posix_spawn_file_actions_adddup2(&actions, from_child[1], STDOUT_FILENO);
    for (int fd : {to_child[0], to_child[1], from_child[0], from_child[1]}) {
      posix_spawn_file_actions_addclose(&actions, fd);
    }
    std::vector<char*> args;
    for (const std::string& a : argv) args.push_back(const_cast<char*>(a.c_str()));
    args.push_back(nullptr);
    std::vector<std::string> env_strings;
    for (char** e = environ; *e != nullptr; ++e) env_strings.emplace_back(*e);
    for (const std::string& e : extra_env) env_strings.push_back(e);
    std::vector<char*> env;
    for (std::string& e : env_strings) env.push_back(e.data());
    env.push_back(nullptr);
    const int rc = posix_spawnp(&pid_, args[0], &actions, nullptr, args.data(), env.data());
    posix_spawn_file_actions_destroy(&actions);
    close(to_child[0]);
    close(from_child[1]);
    if (rc != 0) {
      close(to_child[1]);
      close(from_child[0]);
      pid_ = -1;
      return absl::UnavailableError(absl::StrCat("metaadapt-gym: cannot start '", argv[0], "': ",
                                                 std::strerror(rc),
                                                 " (install client/python, or set $METAADAPT_GYM)"));
    }
    in_ = fdopen(to_child[1], "w");
    out_ = fdopen(from_child[0], "r");
    return absl::OkStatus();
  }

  absl::Status Send(const json& message) {
    const std::string line = message.dump() + "\n";
    if (std::fwrite(line.data(), 1, line.size(), in_) != line.size() || std::fflush(in_) != 0) {
      return Exited("while sending a plan");
    }
    return absl::OkStatus();
  }

  // The next line from the child, parsed.
  absl::StatusOr<json> Receive() {
    char* buffer = nullptr;
    size_t capacity = 0;
    const ssize_t n = getline(&buffer, &capacity, out_);
    std::string line = n > 0 ? std::string(buffer, static_cast<size_t>(n)) : std::string();
    std::free(buffer);
    if (n <= 0) return Exited("before answering");
    json message = json::parse(line, nullptr, /*allow_exceptions=*/false);
    if (message.is_discarded() || !message.is_object() || !message.contains("type")) {
      return absl::InternalError(absl::StrCat("metaadapt-gym: not a message: ", line.substr(0, 200)));
    }
    return message;
  }

  void Stop() {
    if (in_ != nullptr) std::fclose(in_);  // EOF on its stdin: it exits
    in_ = nullptr;
    if (out_ != nullptr) std::fclose(out_);
    out_ = nullptr;
    if (pid_ > 0) {
      int status = 0;
      // Bounded: 10 s for a clean exit, then SIGKILL.
      for (int i = 0; i < 100 && waitpid(pid_, &status, WNOHANG) == 0; ++i) usleep(100 * 1000);
      if (waitpid(pid_, &status, WNOHANG) == 0) {
        kill(pid_, SIGKILL);
        waitpid(pid_, &status, 0);
      }
    }
    pid_ = -1;
  }

 private:
  absl::Status Exited(const char* when) {
    int status = 0;
    std::string how = "closed its output";
    if (pid_ > 0 && waitpid(pid_, &status, 0) == pid_) {
      how = WIFEXITED(status) ? absl::StrCat("exited with status ", WEXITSTATUS(status))
                              : absl::StrCat("was killed by signal ", WTERMSIG(status));
      pid_ = -1;
    }
    return absl::UnavailableError(absl::StrCat("metaadapt-gym ", how, " ", when, " (its stderr says why)"));
  }

  pid_t pid_ = -1;
  FILE* in_ = nullptr;
  FILE* out_ = nullptr;
};

const char* SplitName(v1::Split split) { return split == v1::SPLIT_TEST ? "test" : "train"; }

json PlanToJson(const EpisodePlan& plan) {
  json j;
  j["task"] = plan.task;
  j["server_task"] = plan.server_task;
  j["server_split"] = plan.server_split.has_value() ? json(SplitName(*plan.server_split)) : json(nullptr);
  j["seeds"] = plan.seeds;
  j["policy"] = plan.policy == nullptr
                    ? json(nullptr)
                    : json{{"task", plan.policy->task()}, {"version", plan.policy->version()}};
  j["world_model_version"] = plan.world_model == nullptr ? 0 : plan.world_model->version();
  j["trial"] = plan.trial;
  j["episode_prefix"] = plan.episode_prefix;
  j["keep_positions"] = plan.keep_positions;
  j["corrupt_labels"] = plan.corrupt_labels;
  j["corruption_seed"] = plan.corruption_seed;
  return j;
}

absl::StatusOr<EpisodeOutcome> OutcomeFromJson(const json& j) {
  EpisodeOutcome o;
  try {
    o.episode_id = j.value("episode_id", "");
    o.seed = j.at("seed").get<uint64_t>();
    o.steps = j.at("steps").get<int64_t>();
    o.agreements = j.at("agreements").get<int64_t>();
    o.agent_steps = j.at("agent_steps").get<int64_t>();
    o.agent_step_agreements = j.at("agent_step_agreements").get<int64_t>();
    o.overrides = j.at("overrides").get<int64_t>();
    o.override_steps = j.at("override_steps").get<std::vector<int64_t>>();
    o.action_counts = j.at("action_counts").get<std::vector<int64_t>>();
    o.corrupted = j.value("corrupted", false);
    o.progress = j.at("progress").get<double>();
    o.reward = j.at("reward").get<double>();
    o.xy = j.value("xy", std::vector<float>{});
  } catch (const json::exception& e) {
    return absl::InternalError(absl::StrCat("metaadapt-gym: an episode outcome: ", e.what()));
  }
  return o;
}

class GymSimulator : public Simulator {
 public:
  std::string name() const override { return kGymSimulatorName; }
  const std::vector<SimulatorTask>& tasks() const override { return tasks_; }

  absl::StatusOr<std::vector<EpisodeOutcome>> Run(const EpisodePlan& plan, std::ostream& log) override {
    if ((plan.policy == nullptr) != (plan.world_model == nullptr)) {
      return absl::InvalidArgumentError("EpisodePlan: a policy needs its world model, and only then");
    }
    RETURN_IF_ERROR(child_.Send({{"type", "run"}, {"plan", PlanToJson(plan)}}));
    while (true) {
      ASSIGN_OR_RETURN(json message, child_.Receive());
      const std::string type = message["type"].is_string() ? message["type"].get<std::string>() : "";
      if (type == "log") {
        log << message.value("line", "") << "\n";
      } else if (type == "error") {
        const int code = message.value("code", static_cast<int>(absl::StatusCode::kUnknown));
        return absl::Status(static_cast<absl::StatusCode>(code), message.value("message", ""));
      } else if (type == "outcomes") {
        std::vector<EpisodeOutcome> outcomes;
        for (const json& o : message["outcomes"]) {
          ASSIGN_OR_RETURN(EpisodeOutcome outcome, OutcomeFromJson(o));
          outcomes.push_back(std::move(outcome));
        }
        if (outcomes.size() != plan.seeds.size()) {
          return absl::InternalError(absl::StrCat("metaadapt-gym: ", outcomes.size(), " outcomes for ",
                                                  plan.seeds.size(), " seeds"));
        }
        return outcomes;
      } else {
        return absl::InternalError(absl::StrCat("metaadapt-gym: unexpected message type '", type, "'"));
      }
    }
  }

  absl::Status Start(const SimulatorOptions& options) {
    std::vector<std::string> argv = {options.gym_command.empty() ? DefaultGymCommand() : options.gym_command,
                                     "serve", absl::StrCat("--server=", options.server)};
    if (!options.tasks_file.empty()) argv.push_back(absl::StrCat("--tasks=", options.tasks_file));
    if (options.max_steps > 0) argv.push_back(absl::StrCat("--max_steps=", options.max_steps));
    std::vector<std::string> env;
    // The token through the environment, not argv (which `ps` shows).
    if (!options.channel.token.empty()) env.push_back("METAADAPT_TOKEN=" + options.channel.token);
    RETURN_IF_ERROR(child_.Start(argv, env));
    ASSIGN_OR_RETURN(json hello, child_.Receive());
    if (hello["type"] == "error") {
      return absl::Status(static_cast<absl::StatusCode>(hello.value("code", 2)), hello.value("message", ""));
    }
    if (hello["type"] != "hello" || !hello["tasks"].is_array()) {
      return absl::InternalError("metaadapt-gym: expected its hello first");
    }
    for (const json& t : hello["tasks"]) {
      tasks_.push_back({t.value("name", ""), t.value("split", "") == "test" ? v1::SPLIT_TEST : v1::SPLIT_TRAIN,
                        t.value("description", "")});
    }
    return absl::OkStatus();
  }

 private:
  Child child_;
  std::vector<SimulatorTask> tasks_;
};

}  // namespace

std::string DefaultGymCommand() {
  const char* env = std::getenv("METAADAPT_GYM");
  return env != nullptr && *env != '\0' ? env : "metaadapt-gym";
}

absl::StatusOr<std::unique_ptr<Simulator>> MakeGymSimulator(const SimulatorOptions& options) {
  if (options.channel.credentials != nullptr) {
    return absl::InvalidArgumentError(
        "simulator: gymnasium-car-racing connects to the server in plaintext (a loopback server); "
        "TLS credentials are not passed to metaadapt-gym");
  }
  auto simulator = std::make_unique<GymSimulator>();
  RETURN_IF_ERROR(simulator->Start(options));
  return std::unique_ptr<Simulator>(std::move(simulator));
}

}  // namespace metaadapt::sim
