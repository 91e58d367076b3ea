// The experiment runner: the paper's evaluation (PAPER.md sections 4 and 5)
// end to end against a running metaadapt-server, through its public API
// only, with the simulator behind the Simulator interface. One
// ExperimentConfig (experiment.proto) fixes everything.
//
// For each seed s (a repetition of the whole protocol):
//   1. the expert drives each train task expert_episodes_per_task times,
//      recorded as "<run>.s<s>.<task>" (<run>: the config's name, and the
//      run id if given);
//   2. TrainWorldModel on those episodes;
//   3. TrainPolicy on them (theta_0), then dagger_rounds rounds: theta_r-1
//      drives each train task once (recorded, expert-labelled, supervised),
//      TrainPolicy continues from theta_r-1 on everything; theta* is the
//      last. Its closed-loop accuracy on each train task is measured on
//      held-out seeds;
//   4. per test task T: theta* is evaluated on T's evaluation seeds; then
//      per arm m, on the server task "<run>.s<s>.<T>.<m>" (so that each
//      arm's D_test holds only its own trials): for t = 1..trials, the
//      arm's current policy (theta* before the first Adapt) drives one
//      supervised trial, recorded, then Adapt(m) with tau^ =
//      adapt_iterations from theta* on D_test = the trials so far (the
//      importance weights persist across trials, the server's default).
//      After each trial count in evaluate_after the new policy is evaluated
//      on the same evaluation seeds as theta* (not recorded).
// Simulator seeds, with B = 100000 s: expert episode e on a train task
// B + e; DAgger round r B + 10000 + r; test trial t B + 20000 + t (the same
// for every arm); evaluation episode i B + 30000 + i (the same for every
// arm and trial count); theta*'s train-task check B + 40000 + i; test-task
// frames for the world model (test_frame_episodes) B + 50000 + e. Tasks mix
// their own salt into the seed, so equal seeds on two tasks differ.
//
// Outputs, in out_dir: results.md (the tables, beside the paper's),
// results.csv (every aggregated number, one per row: table, seed, task,
// arm, trials, metric, value), episodes.csv (every episode driven),
// overrides.csv (every override's step), adapt_progress.csv (every Adapt
// progress report: the loss curves), weights.csv and positions.csv (P of
// every training sample after each trial, and where the sample was, for
// the first weight_dump_seeds seeds), config.textproto (the config as run),
// and with `plots`, the PNGs that experiment_plots.py draws from the CSVs.
//
// Thread safety: RunExperiment runs on the caller's thread; nothing is
// shared between calls.
#ifndef METAADAPT_CLIENT_SIM_EXPERIMENT_H_
#define METAADAPT_CLIENT_SIM_EXPERIMENT_H_

#include <ostream>
#include <string>
#include <vector>

#include "client/lib/channel.h"
#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "client/sim/simulator.h"
#include "experiment.pb.h"

namespace metaadapt::sim {

// Parses a text-format ExperimentConfig, applies defaults (seeds [1],
// simulator car-racing) and checks it against `simulator`'s tasks: errors
// are INVALID_ARGUMENT naming the field (e.g. "arms[2].parameters.iterations:
// must be 0, the config's adapt_iterations sets tau^ for every arm").
absl::StatusOr<ExperimentConfig> ParseExperimentConfig(const std::string& text);
absl::Status ValidateExperimentConfig(const ExperimentConfig& config, const Simulator& simulator);
// Reads and parses a config file (NOT_FOUND if it cannot be read).
absl::StatusOr<ExperimentConfig> LoadExperimentConfig(const std::string& path);

// A partial run: keeps only the listed seeds and test tasks
// (comma-separated; empty: all) of `config`. Each must be in the config
// (INVALID_ARGUMENT naming the flag otherwise); with an empty test_tasks in
// the config, any test task of the simulator may be named. The config as
// run (config.textproto) then says what ran.
absl::Status RestrictExperiment(const std::string& seeds, const std::string& test_tasks,
                                ExperimentConfig* config);

struct ExperimentOptions {
  // metaadapt-server host:port, and the channel's credentials (default
  // plaintext).
  std::string server;
  client::ChannelOptions channel;
  // Where the outputs go (created if missing; existing files are replaced).
  std::string out_dir;
  // The plotting interpreter (needs matplotlib) and script; empty script:
  // DefaultPlotScript().
  std::string python = "/usr/bin/python3";
  std::string plot_script;
  // The file the config was read from, named in results.md.
  std::string config_path;
  // Server task names start "<config name>-<run_id>" ([A-Za-z0-9-]; empty:
  // "<config name>"), so that one server holds several runs of a config
  // apart. It does not change any seed: a run is reproducible from the
  // config alone.
  std::string run_id;
  // Continue the run in out_dir on the same server (the same database),
  // after an interruption or to grow it by seeds, test tasks or arms:
  // config.textproto there gives the run id (run_id must be empty or the
  // same) and the config, which `config` may extend only by seeds, test
  // tasks and arms (MergeForResume). What finished is kept and not run
  // again; an interrupted arm runs again from its first trial (its server
  // task's episodes deleted first); a seed whose demonstrations started but
  // whose theta* did not finish is refused (FAILED_PRECONDITION). The
  // outputs then describe the whole run; results.md's timings are this
  // invocation's.
  bool resume = false;
};

// --resume's config: `previous` (the run's config.textproto) with the
// seeds, test tasks and arms of `requested` that it lacks appended.
// INVALID_ARGUMENT if any other field differs (naming it), or if an arm
// of the same name is defined otherwise.
absl::StatusOr<ExperimentConfig> MergeForResume(const ExperimentConfig& previous, const ExperimentConfig& requested);

// P(a random x of `high` exceeds a random y of `low`), ties counting one
// half: the AUROC of a score separating the two sets, by ranks
// (Mann-Whitney U), O((n + m) log(n + m)). Both non-empty.
double Auroc(const std::vector<double>& high, const std::vector<double>& low);

// experiment_plots.py: METAADAPT_EXPERIMENT_PLOTS if set, else the
// installed copy, else the source tree's.
std::string DefaultPlotScript();

// Runs the protocol above. Progress per phase goes to `progress`, the
// simulator's per-episode lines and each job's details to `log`; the
// terminal summary (the accuracy table) ends on `progress`. A failed job or
// episode ends the run with its status; the outputs written so far stay.
absl::Status RunExperiment(const ExperimentConfig& config, Simulator& simulator,
                           const ExperimentOptions& options, std::ostream& progress,
                           std::ostream& log);

}  // namespace metaadapt::sim

#endif  // METAADAPT_CLIENT_SIM_EXPERIMENT_H_
