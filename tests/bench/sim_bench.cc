// sim_bench: car-racing simulator steps per second on one core, with the
// 96 x 96 render and the 64 x 64 observation (and, on test tasks, its noise)
// made every step, as in a real rollout. The target is 5,000
// steps/s, so that simulation never dominates an experiment.
//
// For each task: `kReps` repetitions of `kStepsPerRep` steps of the expert
// driving (episodes reset as they end). Reported: median steps/s of
// env.Step alone and of the whole loop with the expert's label, and the
// ratio of the former to the target.
//
//   sim_bench [--tasks=path] [--steps=20000] [--reps=7]
#include <sched.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "client/sim/env.h"
#include "client/sim/expert.h"
#include "client/sim/tasks.h"

namespace {

using Clock = std::chrono::steady_clock;
constexpr double kTargetStepsPerSecond = 5000.0;

double Median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

std::string FlagValue(int argc, char** argv, const char* name, const char* fallback) {
  const std::string prefix = std::string("--") + name + "=";
  for (int i = 1; i < argc; ++i) {
    if (std::strncmp(argv[i], prefix.c_str(), prefix.size()) == 0) return argv[i] + prefix.size();
  }
  return fallback;
}

}  // namespace

int main(int argc, char** argv) {
  using namespace metaadapt::sim;
  const int steps_per_rep = std::atoi(FlagValue(argc, argv, "steps", "20000").c_str());
  const int reps = std::atoi(FlagValue(argc, argv, "reps", "7").c_str());
  const std::string tasks_path = FlagValue(argc, argv, "tasks", DefaultTasksPath().c_str());

  // One core: pin to the CPU we start on, and keep OpenCV single-threaded.
  cv::setNumThreads(1);
  cpu_set_t cpus;
  CPU_ZERO(&cpus);
  const int cpu = sched_getcpu();
  CPU_SET(cpu >= 0 ? cpu : 0, &cpus);
  const bool pinned = sched_setaffinity(0, sizeof(cpus), &cpus) == 0;

  absl::StatusOr<std::vector<TaskSpec>> tasks = LoadTaskFile(tasks_path);
  if (!tasks.ok()) {
    std::fprintf(stderr, "sim_bench: %s\n", tasks.status().ToString().c_str());
    return 1;
  }
  std::printf("sim_bench: %d steps x %d reps per task, one core (%s), OpenCV threads %d\n",
              steps_per_rep, reps, pinned ? "pinned" : "not pinned", cv::getNumThreads());
  std::printf("%-16s %-5s %14s %14s %8s\n", "task", "split", "env.Step/s", "with expert/s",
              "ratio");
  std::vector<double> all_env;
  for (const TaskSpec& task : *tasks) {
    absl::StatusOr<std::unique_ptr<CarRacingEnv>> env = CarRacingEnv::Create(task);
    if (!env.ok()) {
      std::fprintf(stderr, "sim_bench: %s\n", env.status().ToString().c_str());
      return 1;
    }
    std::vector<double> env_rates, loop_rates;
    uint64_t seed = 0;
    for (int rep = -1; rep < reps; ++rep) {  // rep -1 warms caches up
      if (!(*env)->Reset(seed++).ok()) return 1;
      auto expert = std::make_unique<Expert>(&(*env)->track(), (*env)->car_params());
      Clock::duration in_step{};
      const Clock::time_point start = Clock::now();
      for (int k = 0; k < steps_per_rep; ++k) {
        if ((*env)->done()) {
          if (!(*env)->Reset(seed++).ok()) return 1;
          expert = std::make_unique<Expert>(&(*env)->track(), (*env)->car_params());
        }
        const int action = expert->Label((*env)->state());
        const Clock::time_point t0 = Clock::now();
        if (!(*env)->Step(action).ok()) return 1;
        in_step += Clock::now() - t0;
      }
      const double total = std::chrono::duration<double>(Clock::now() - start).count();
      if (rep < 0) continue;
      env_rates.push_back(steps_per_rep / std::chrono::duration<double>(in_step).count());
      loop_rates.push_back(steps_per_rep / total);
    }
    const double env_median = Median(env_rates);
    all_env.push_back(env_median);
    std::printf("%-16s %-5s %14.0f %14.0f %7.2fx\n", task.name.c_str(), SplitName(task.split),
                env_median, Median(loop_rates), env_median / kTargetStepsPerSecond);
  }
  const double overall = Median(all_env);
  std::printf("median over tasks: %.0f env steps/s; target %.0f steps/s; ratio %.2fx (%s)\n",
              overall, kTargetStepsPerSecond, overall / kTargetStepsPerSecond,
              overall >= kTargetStepsPerSecond ? "meets the target" : "BELOW the target");
  return 0;
}
