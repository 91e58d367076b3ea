#include "client/sim/cli.h"

#include <algorithm>

#include <opencv2/imgproc.hpp>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/time/clock.h"
#include "absl/time/time.h"
#include "client/sim/drivers.h"
#include "client/sim/render.h"

namespace metaadapt::sim {

absl::StatusOr<std::vector<TaskSpec>> LoadTasks(const CliOptions& options) {
  return LoadTaskFile(options.tasks_path.empty() ? DefaultTasksPath() : options.tasks_path);
}

EnvOptions MakeEnvOptions(const CliOptions& options) {
  EnvOptions env;
  if (options.max_steps != 0) env.max_steps = options.max_steps;  // < 0: Create refuses it
  return env;
}

absl::Status RunList(const CliOptions& options, std::ostream& out) {
  absl::StatusOr<std::vector<TaskSpec>> tasks = LoadTasks(options);
  if (!tasks.ok()) return tasks.status();
  out << absl::StrFormat("%-16s %-5s %5s %6s %6s %7s %6s %6s  %s\n", "task", "split", "grip",
                         "grass", "kW", "radius", "sharp", "noise", "description");
  for (const TaskSpec& t : *tasks) {
    out << absl::StrFormat("%-16s %-5s %5.2f %6.2f %6.0f %7.0f %6.2f %6.3f  %s\n", t.name,
                           SplitName(t.split), t.car.grip, t.car.grass_friction,
                           t.car.engine_power_w / 1e3, t.track.radius_m, t.track.turn_sharpness,
                           t.observation_noise_sigma, t.description);
  }
  return absl::OkStatus();
}

absl::StatusOr<cv::Mat> RenderContactSheet(const std::vector<TaskSpec>& tasks,
                                           int frames_per_task, uint64_t seed) {
  if (frames_per_task < 1 || frames_per_task > 16) {
    return absl::InvalidArgumentError("frames per task must be in [1, 16]");
  }
  constexpr int kLabelWidth = 170;
  constexpr int kFrameCell = 2 * kFrameSize;         // 192
  constexpr int kObsCell = 3 * kObservationSize;     // 192
  constexpr int kGap = 6;
  constexpr int kHeader = 26;
  const int width = kLabelWidth + frames_per_task * (kFrameCell + kGap) + kObsCell + kGap;
  const int row_height = kFrameCell + kGap;
  const int height = kHeader + static_cast<int>(tasks.size()) * row_height;
  cv::Mat sheet(height, width, CV_8UC3, cv::Scalar(32, 32, 32));
  const cv::Scalar text(235, 235, 235), dim(170, 170, 170);
  cv::putText(sheet, "task", cv::Point(8, 18), cv::FONT_HERSHEY_SIMPLEX, 0.5, dim, 1, cv::LINE_AA);
  cv::putText(sheet, "96x96 frames (expert driving), 2x", cv::Point(kLabelWidth, 18),
              cv::FONT_HERSHEY_SIMPLEX, 0.5, dim, 1, cv::LINE_AA);
  cv::putText(sheet, "64x64 observation, 3x",
              cv::Point(kLabelWidth + frames_per_task * (kFrameCell + kGap), 18),
              cv::FONT_HERSHEY_SIMPLEX, 0.5, dim, 1, cv::LINE_AA);

  // Sample steps spread over the first ~10 s of an expert lap.
  std::vector<int> sample_steps;
  for (int f = 0; f < frames_per_task; ++f) sample_steps.push_back(60 + f * 420 / frames_per_task);
  cv::Mat scaled;
  for (size_t t = 0; t < tasks.size(); ++t) {
    const TaskSpec& task = tasks[t];
    const int y0 = kHeader + static_cast<int>(t) * row_height;
    cv::putText(sheet, task.name, cv::Point(8, y0 + 30), cv::FONT_HERSHEY_SIMPLEX, 0.6, text, 1,
                cv::LINE_AA);
    cv::putText(sheet, SplitName(task.split), cv::Point(8, y0 + 54), cv::FONT_HERSHEY_SIMPLEX,
                0.5, dim, 1, cv::LINE_AA);
    cv::putText(sheet, absl::StrFormat("grip %.2f", task.car.grip), cv::Point(8, y0 + 76),
                cv::FONT_HERSHEY_SIMPLEX, 0.45, dim, 1, cv::LINE_AA);
    if (task.observation_noise_sigma > 0.0) {
      cv::putText(sheet, absl::StrFormat("noise %.2f", task.observation_noise_sigma),
                  cv::Point(8, y0 + 96), cv::FONT_HERSHEY_SIMPLEX, 0.45, dim, 1, cv::LINE_AA);
    }
    absl::StatusOr<std::unique_ptr<CarRacingEnv>> env = CarRacingEnv::Create(task);
    if (!env.ok()) return env.status();
    if (absl::Status st = (*env)->Reset(seed); !st.ok()) return st;
    const Expert expert(&(*env)->track(), (*env)->car_params());
    int step = 0;
    for (int f = 0; f < frames_per_task; ++f) {
      while (step < sample_steps[f] && !(*env)->done()) {
        absl::StatusOr<StepResult> r = (*env)->Step(expert.Label((*env)->state()));
        if (!r.ok()) return r.status();
        ++step;
      }
      cv::resize((*env)->frame(), scaled, cv::Size(kFrameCell, kFrameCell), 0, 0,
                 cv::INTER_NEAREST);
      scaled.copyTo(sheet(cv::Rect(kLabelWidth + f * (kFrameCell + kGap), y0, kFrameCell,
                                   kFrameCell)));
    }
    cv::resize((*env)->observation().rgb, scaled, cv::Size(kObsCell, kObsCell), 0, 0,
               cv::INTER_NEAREST);
    scaled.copyTo(sheet(cv::Rect(kLabelWidth + frames_per_task * (kFrameCell + kGap), y0,
                                 kObsCell, kObsCell)));
  }
  return sheet;
}

absl::Status RunRender(const CliOptions& options, std::ostream& out) {
  absl::StatusOr<std::vector<TaskSpec>> tasks = LoadTasks(options);
  if (!tasks.ok()) return tasks.status();
  absl::StatusOr<cv::Mat> sheet = RenderContactSheet(*tasks, options.frames_per_task, options.seed);
  if (!sheet.ok()) return sheet.status();
  if (!WriteRgbImage(options.out, *sheet)) {
    return absl::UnavailableError(absl::StrCat("cannot write ", options.out));
  }
  out << absl::StrFormat("wrote %s: %d tasks, %dx%d px\n", options.out, tasks->size(),
                         sheet->cols, sheet->rows);
  return absl::OkStatus();
}

std::string FormatSummary(const EpisodeSummary& s) {
  const double agent_agreement =
      s.agent_steps > 0 ? 100.0 * s.agent_step_agreements / s.agent_steps : 0.0;
  return absl::StrFormat(
      "episode %d seed %d: steps %4d  tiles %5.1f %% (%d/%d)  reward %7.1f  overrides %2d "
      "(expert drove %d steps)  agreement %5.1f %% (agent-driven steps %5.1f %%)  %s",
      s.episode_index, s.seed, s.steps, 100.0 * s.tile_fraction, s.tiles_visited, s.tile_count,
      s.reward, s.overrides, s.expert_steps, 100.0 * s.agreement(), agent_agreement,
      TerminationName(s.termination));
}

absl::Status RunRollout(const CliOptions& options, std::ostream& out, std::ostream& progress) {
  if (options.task.empty()) return absl::InvalidArgumentError("--task is required");
  if (options.episodes < 1) return absl::InvalidArgumentError("--episodes must be >= 1");
  absl::StatusOr<std::vector<TaskSpec>> tasks = LoadTasks(options);
  if (!tasks.ok()) return tasks.status();
  absl::StatusOr<TaskSpec> task = FindTask(*tasks, options.task);
  if (!task.ok()) return task.status();
  absl::StatusOr<std::unique_ptr<Driver>> driver = MakeDriver(options.driver, options.seed);
  if (!driver.ok()) return driver.status();
  absl::StatusOr<std::unique_ptr<CarRacingEnv>> env =
      CarRacingEnv::Create(*task, MakeEnvOptions(options));
  if (!env.ok()) return env.status();

  out << absl::StrFormat("task %s (%s), driver %s, %d episode(s) from seed %d, supervisor %s\n",
                         task->name, SplitName(task->split), options.driver, options.episodes,
                         options.seed, options.supervise ? "on" : "off");
  const absl::Time start = absl::Now();
  absl::Time last_progress = start;
  int episode = 0;
  RolloutOptions ro;
  ro.supervise = options.supervise;
  ro.progress_every_steps = options.progress_seconds > 0.0 ? 50 : 0;
  ro.progress = [&](int64_t step) {
    const absl::Time now = absl::Now();
    if (now - last_progress < absl::Seconds(options.progress_seconds)) return;
    last_progress = now;
    progress << absl::StrFormat("  [%s] episode %d/%d, step %d\n", task->name, episode + 1,
                                options.episodes, step);
  };
  int64_t steps = 0, overrides = 0, agreements = 0;
  double tiles = 0.0, reward = 0.0;
  for (episode = 0; episode < options.episodes; ++episode) {
    absl::StatusOr<EpisodeSummary> s =
        RunEpisode(**env, options.seed + episode, **driver, nullptr, ro, episode);
    if (!s.ok()) return s.status();
    out << FormatSummary(*s) << "\n";
    steps += s->steps;
    overrides += s->overrides;
    agreements += s->agreements;
    tiles += s->tile_fraction;
    reward += s->reward;
  }
  const double seconds = absl::ToDoubleSeconds(absl::Now() - start);
  out << absl::StrFormat(
      "total: %d episodes, %d steps, mean tiles %.1f %%, mean reward %.1f, overrides %d, "
      "agreement %.1f %%, %.0f steps/s\n",
      options.episodes, steps, 100.0 * tiles / options.episodes, reward / options.episodes,
      overrides, steps > 0 ? 100.0 * agreements / steps : 0.0, seconds > 0 ? steps / seconds : 0.0);
  return absl::OkStatus();
}

}  // namespace metaadapt::sim
