#include "client/sim/simulator.h"

#include <algorithm>
#include <atomic>
#include <mutex>
#include <random>
#include <sstream>
#include <thread>

#include "absl/strings/str_cat.h"
#include "client/sim/cli.h"
#include "client/sim/gym_simulator.h"
#include "client/sim/policy_driver.h"
#include "client/sim/record.h"
#include "client/sim/rollout.h"
#include "client/sim/tasks.h"
#include "common/status.h"

namespace metaadapt::sim {
namespace {

EpisodeOutcome ToOutcome(const EpisodeSummary& s, const CollectingSink& sink, bool keep_positions) {
  EpisodeOutcome o;
  o.seed = s.seed;
  o.steps = s.steps;
  o.agreements = s.agreements;
  o.agent_steps = s.agent_steps;
  o.agent_step_agreements = s.agent_step_agreements;
  o.overrides = s.overrides;
  o.progress = s.tile_fraction;
  o.reward = s.reward;
  o.action_counts.assign(5, 0);
  for (const CollectingSink::Step& step : sink.steps()) {
    if (step.agent_action >= 0 && step.agent_action < 5) ++o.action_counts[static_cast<size_t>(step.agent_action)];
  }
  for (const OverrideEvent& e : sink.overrides()) {
    if (e.kind == OverrideEvent::Kind::kStart) o.override_steps.push_back(e.step_index);
  }
  if (keep_positions) {
    o.xy.reserve(2 * sink.steps().size());
    for (const CollectingSink::Step& step : sink.steps()) {
      o.xy.push_back(static_cast<float>(step.state.x_m));
      o.xy.push_back(static_cast<float>(step.state.y_m));
    }
  }
  return o;
}

class CarRacingSimulator : public Simulator {
 public:
  CarRacingSimulator(SimulatorOptions options, std::vector<TaskSpec> specs)
      : options_(std::move(options)), specs_(std::move(specs)) {
    for (const TaskSpec& t : specs_) {
      tasks_.push_back({t.name, t.split == SPLIT_TEST ? v1::SPLIT_TEST : v1::SPLIT_TRAIN, t.description});
    }
  }

  std::string name() const override { return "car-racing"; }
  const std::vector<SimulatorTask>& tasks() const override { return tasks_; }

  absl::StatusOr<std::vector<EpisodeOutcome>> Run(const EpisodePlan& plan, std::ostream& log) override {
    ASSIGN_OR_RETURN(TaskSpec spec, FindTask(specs_, plan.task));
    if (plan.seeds.empty()) return std::vector<EpisodeOutcome>{};
    if ((plan.policy == nullptr) != (plan.world_model == nullptr)) {
      return absl::InvalidArgumentError("EpisodePlan: a policy needs its world model, and only then");
    }
    return plan.server_task.empty() ? RunLocal(spec, plan, log) : RunRecorded(spec, plan, log);
  }

 private:
  absl::StatusOr<std::unique_ptr<Driver>> MakeEpisodeDriver(const EpisodePlan& plan) const {
    if (plan.policy == nullptr) return std::unique_ptr<Driver>(std::make_unique<ExpertDriver>());
    ASSIGN_OR_RETURN(std::unique_ptr<PolicyDriver> driver,
                     PolicyDriver::Create(*plan.world_model, *plan.policy));
    return std::unique_ptr<Driver>(std::move(driver));
  }

  CliOptions Cli(int episodes) const {
    CliOptions cli;
    cli.server = options_.server;
    cli.channel = options_.channel;
    cli.episodes = episodes;
    cli.max_steps = options_.max_steps;
    cli.progress_seconds = 0;
    cli.supervise = true;
    return cli;
  }

  // Through RecordEpisodes (the Recorder, with resume), the task renamed to
  // the server's name for it.
  absl::StatusOr<std::vector<EpisodeOutcome>> RunRecorded(TaskSpec spec, const EpisodePlan& plan,
                                                          std::ostream& log) {
    ASSIGN_OR_RETURN(std::unique_ptr<Driver> driver, MakeEpisodeDriver(plan));
    spec.name = plan.server_task;
    if (plan.server_split.has_value()) spec.split = *plan.server_split == v1::SPLIT_TEST ? SPLIT_TEST : SPLIT_TRAIN;
    RecordPlan record;
    record.tasks = {spec};
    record.driver = driver.get();
    record.driver_name = plan.policy == nullptr ? "expert"
                                                : absl::StrCat("policy ", plan.policy->task(), " v",
                                                               plan.policy->version());
    record.sink.source = plan.policy == nullptr ? v1::SOURCE_EXPERT : v1::SOURCE_AGENT;
    record.sink.trial = plan.trial;
    record.sink.policy_version = plan.policy == nullptr ? 0 : plan.policy->version();
    record.sink.episode_prefix = plan.episode_prefix;
    record.seed = [&plan](const TaskSpec&, int e) { return plan.seeds[static_cast<size_t>(e)]; };
    // Corrupted labels: step k of the episode gets another action than the
    // expert's, uniform over the other four, from a generator seeded by the
    // plan and reseeded per episode (on_episode below).
    std::mt19937_64 noise(plan.corruption_seed);
    if (plan.corrupt_labels) {
      record.sink.relabel = [&noise](int64_t, int label) {
        const int other = static_cast<int>(noise() % 4);
        return other >= label ? other + 1 : other;
      };
    }
    CollectingSink collect;
    record.also_to = &collect;
    std::vector<EpisodeOutcome> outcomes;
    record.on_episode = [&](const RecordedEpisode& episode) {
      outcomes.push_back(ToOutcome(episode.summary, collect, plan.keep_positions));
      outcomes.back().episode_id = episode.episode_id;
      outcomes.back().corrupted = plan.corrupt_labels;
      noise.seed(plan.corruption_seed + outcomes.size());
    };
    RETURN_IF_ERROR(
        RecordEpisodes(Cli(static_cast<int>(plan.seeds.size())), record, log, log).status());
    return outcomes;
  }

  // Not recorded: episodes side by side, one env and driver per thread.
  absl::StatusOr<std::vector<EpisodeOutcome>> RunLocal(const TaskSpec& spec, const EpisodePlan& plan,
                                                       std::ostream& log) {
    const int n = static_cast<int>(plan.seeds.size());
    const int threads = std::clamp(options_.threads, 1, n);
    std::vector<EpisodeOutcome> outcomes(static_cast<size_t>(n));
    std::vector<absl::Status> errors(static_cast<size_t>(threads));
    std::atomic<int> next{0};
    const EnvOptions env_options = MakeEnvOptions(Cli(n));
    auto work = [&](int t) {
      absl::StatusOr<std::unique_ptr<CarRacingEnv>> env = CarRacingEnv::Create(spec, env_options);
      absl::StatusOr<std::unique_ptr<Driver>> driver =
          env.ok() ? MakeEpisodeDriver(plan) : absl::StatusOr<std::unique_ptr<Driver>>(env.status());
      if (!driver.ok()) {
        errors[t] = driver.status();
        return;
      }
      CollectingSink collect;
      for (int e = next++; e < n; e = next++) {
        absl::StatusOr<EpisodeSummary> s =
            RunEpisode(**env, plan.seeds[static_cast<size_t>(e)], **driver, &collect, {}, e);
        if (!s.ok()) {
          errors[t] = s.status();
          return;
        }
        outcomes[static_cast<size_t>(e)] = ToOutcome(*s, collect, plan.keep_positions);
      }
    };
    std::vector<std::thread> pool;
    for (int t = 1; t < threads; ++t) pool.emplace_back(work, t);
    work(0);
    for (std::thread& th : pool) th.join();
    for (const absl::Status& s : errors) RETURN_IF_ERROR(s);
    for (const EpisodeOutcome& o : outcomes) {
      log << absl::StrCat(spec.name, " seed ", o.seed, " (not recorded): ", o.steps, " steps, accuracy ",
                          o.accuracy(), ", overrides ", o.overrides, ", progress ", o.progress,
                          ", reward ", o.reward, "\n");
    }
    return outcomes;
  }

  SimulatorOptions options_;
  std::vector<TaskSpec> specs_;
  std::vector<SimulatorTask> tasks_;
};

}  // namespace

absl::StatusOr<std::unique_ptr<Simulator>> MakeSimulator(const SimulatorOptions& options) {
  if (options.name == kGymSimulatorName) return MakeGymSimulator(options);
  if (options.name != "car-racing") {
    return absl::InvalidArgumentError(absl::StrCat("simulator: '", options.name, "' is not known (known: car-racing, ",
                                                   kGymSimulatorName, ")"));
  }
  ASSIGN_OR_RETURN(std::vector<TaskSpec> specs,
                   LoadTaskFile(options.tasks_file.empty() ? DefaultTasksPath() : options.tasks_file));
  return std::unique_ptr<Simulator>(std::make_unique<CarRacingSimulator>(options, std::move(specs)));
}

}  // namespace metaadapt::sim
