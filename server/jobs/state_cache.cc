#include "server/jobs/state_cache.h"

#include <chrono>
#include <cstring>
#include <future>
#include <memory>
#include <optional>
#include <utility>

#include "absl/strings/str_cat.h"
#include "common/log.h"
#include "common/observation.h"
#include "common/status.h"

namespace metaadapt::jobs {
namespace {

// Steps read from the store per query while gathering an episode's frames.
constexpr int64_t kReadChunk = 256;

}  // namespace

int32_t ExecutedAction(const v1::Step& step) {
  if (step.expert_in_control() && step.has_expert_action()) return step.expert_action();
  if (step.has_agent_action()) return step.agent_action();
  if (step.has_expert_action()) return step.expert_action();
  return 0;
}

absl::StatusOr<int64_t> ReadEpisodeFrames(storage::Store& store, const std::string& key, int64_t steps,
                                          const world_model::WorldModel& model, uint8_t* pixels,
                                          std::vector<int32_t>* actions) {
  const int64_t size = model.input().size();
  int64_t n = 0;
  while (n < steps) {
    ASSIGN_OR_RETURN(std::vector<v1::Step> chunk, store.ReadSteps(key, n, kReadChunk, false));
    if (chunk.empty()) break;
    for (const v1::Step& step : chunk) {
      if (n >= steps) break;
      const std::string where = absl::StrCat("episode '", key, "' step ", step.index());
      absl::StatusOr<cv::Mat> rgb = DecodeImageRgb(step.observation().image());
      if (!rgb.ok()) return Annotate(rgb.status(), where);
      RETURN_IF_ERROR(Annotate(model.Preprocess(*rgb, pixels + n * size), where));
      actions->push_back(ExecutedAction(step));
      ++n;
    }
  }
  return n;
}

absl::StatusOr<StatesTarget> ResolveStatesTarget(storage::Store& store, WorldModelStore& models,
                                                 const std::string& episode_key, int64_t version) {
  ASSIGN_OR_RETURN(const v1::WorldModel header, models.GetHeader(version));
  ASSIGN_OR_RETURN(std::optional<storage::EpisodeSnapshot> episode, store.LoadEpisode(episode_key));
  if (!episode.has_value()) return absl::NotFoundError(absl::StrCat("episode '", episode_key, "' not found"));
  const std::optional<storage::EpisodeShape>& shape = episode->shape;
  if (!shape.has_value() || shape->kind == storage::ObsKind::kFeatures) {
    return absl::FailedPreconditionError(absl::StrCat(
        "episode '", episode_key, "' has no frames (", shape.has_value() ? "feature vectors" : "no steps yet",
        "): only image steps have world-model states"));
  }
  const v1::Preprocessing& pre = header.preprocessing();
  if (shape->width != pre.frame_width() || shape->height != pre.frame_height()) {
    return absl::FailedPreconditionError(absl::StrCat(
        "episode '", episode_key, "' has frames of ", shape->width, "x", shape->height,
        "; world model version ", header.version(), " takes ", pre.frame_width(), "x",
        pre.frame_height()));
  }
  return StatesTarget{episode->id, header.version()};
}

StateCache::StateCache(storage::Store* store, WorldModelStore* models)
    : store_(store), states_(store), models_(models), background_(1, "metaadapt-states", /*nice=*/10) {}

StateCache::~StateCache() = default;  // background_'s destructor drains it

absl::Status StateCache::EnsureEpisode(LoadedModel& loaded, int64_t episode_id, EnsureReport& report,
                                       int64_t* frames_done) {
  ASSIGN_OR_RETURN(std::optional<storage::EpisodeStateStatus> status,
                   states_.Status(loaded.version, episode_id));
  if (!status.has_value() || status->steps == 0) return absl::OkStatus();  // deleted, or empty
  const std::string& key = status->key;
  const int64_t width = status->width, height = status->height, steps = status->steps;
  const int64_t cached = status->cached;
  ++report.episodes;
  const v1::Preprocessing& pre = loaded.header.preprocessing();
  if (status->obs_kind == storage::ObsKind::kFeatures) {
    report.skipped.push_back(absl::StrCat("episode '", key, "': feature vectors, no frames"));
    return absl::OkStatus();
  }
  if (width != pre.frame_width() || height != pre.frame_height()) {
    report.skipped.push_back(absl::StrCat("episode '", key, "': frames of ", width, "x", height,
                                          ", the world model takes ", pre.frame_width(), "x",
                                          pre.frame_height()));
    return absl::OkStatus();
  }
  if (cached >= steps) {
    report.cached_steps += cached;
    return absl::OkStatus();
  }

  absl::MutexLock model_lock(&loaded.mu);
  world_model::WorldModel& model = *loaded.model;
  world_model::FrameSet frames;
  frames.shape = model.input();
  frames.pixels.resize(static_cast<size_t>(steps * frames.shape.size()));
  std::vector<int32_t> actions;
  actions.reserve(static_cast<size_t>(steps));
  ASSIGN_OR_RETURN(const int64_t n, ReadEpisodeFrames(*store_, key, steps, model, frames.pixels.data(),
                                                      &actions));
  frames.pixels.resize(static_cast<size_t>(n * frames.shape.size()));
  learning::MatrixRM states;
  RETURN_IF_ERROR(model.EpisodeStates(frames, actions, &states));
  *frames_done += n;

  RETURN_IF_ERROR(Insert(loaded.version, episode_id, std::move(states)));
  report.computed_steps += n - cached;
  report.cached_steps += cached;
  return absl::OkStatus();
}

absl::Status StateCache::Insert(int64_t version, int64_t episode_id, learning::MatrixRM states) {
  auto rows = std::make_shared<const learning::MatrixRM>(std::move(states));
  // Aliasing: the pointer is the matrix's data, the ownership the matrix's.
  std::shared_ptr<const float> data(rows, rows->data());
  return states_.Insert(version, episode_id, std::move(data), rows->rows(), static_cast<int>(rows->cols()));
}

absl::StatusOr<EnsureReport> StateCache::Ensure(int64_t version, const std::vector<int64_t>& episode_ids,
                                                const Progress& progress) {
  ASSIGN_OR_RETURN(std::shared_ptr<LoadedModel> loaded, models_->Load(version));
  absl::MutexLock lock(&mu_);
  EnsureReport report;
  int64_t frames = 0;
  const auto start = std::chrono::steady_clock::now();
  for (size_t i = 0; i < episode_ids.size(); ++i) {
    if (stopping_.load()) return absl::UnavailableError("server is shutting down");
    RETURN_IF_ERROR(EnsureEpisode(*loaded, episode_ids[i], report, &frames));
    if (progress) {
      const double seconds =
          std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
      if (!progress(static_cast<int64_t>(i + 1), static_cast<int64_t>(episode_ids.size()),
                    frames / std::max(1e-9, seconds))) {
        return absl::CancelledError("computing states cancelled");
      }
    }
  }
  for (const std::string& s : report.skipped) METAADAPT_LOG(INFO) << "no states: " << s;
  return report;
}

absl::StatusOr<EnsureReport> StateCache::EnsureAll(int64_t version, const Progress& progress) {
  ASSIGN_OR_RETURN(std::vector<int64_t> ids, store_->EpisodeIds(nullptr));
  return Ensure(version, ids, progress);
}

void StateCache::EnsureAsync(int64_t version, std::vector<int64_t> episode_ids,
                             std::function<void(absl::StatusOr<EnsureReport>)> done) {
  background_.Schedule([this, version, ids = std::move(episode_ids), done = std::move(done)] {
    done(Ensure(version, ids));
  });
}

void StateCache::OnEpisodeEnded(int64_t episode_id) {
  background_.Schedule([this, episode_id] {
    if (stopping_.load()) return;
    absl::StatusOr<int64_t> latest = models_->LatestVersion();
    if (!latest.ok() || *latest == 0) return;
    absl::StatusOr<EnsureReport> report = Ensure(*latest, {episode_id});
    if (!report.ok()) {
      METAADAPT_LOG(WARNING) << "states of episode " << episode_id << " under world model " << *latest
                             << ": " << report.status();
    }
  });
}

absl::StatusOr<std::vector<StateCache::Row>> StateCache::Read(int64_t version, int64_t episode_id,
                                                              int64_t from, int64_t limit) {
  return states_.Read(version, episode_id, from, limit);
}

absl::StatusOr<int64_t> WorldModelStateSource::Count(const std::vector<storage::TaskRecord>& tasks) {
  if (tasks.empty()) return 0;
  return steps_.CountImageSteps(TaskIds(tasks), header_.preprocessing().frame_width(),
                                header_.preprocessing().frame_height());
}

absl::StatusOr<Dataset> WorldModelStateSource::Load(const std::vector<storage::TaskRecord>& tasks) {
  Dataset data;
  data.state_dim = header_.state_dim();
  for (const storage::TaskRecord& t : tasks) {
    data.task_ids.push_back(t.id);
    data.task_names.push_back(t.task.name());
  }
  if (tasks.empty()) return data;
  // The tasks' episodes get their missing states first.
  ASSIGN_OR_RETURN(std::vector<int64_t> episodes, store_->EpisodeIds(&data.task_ids));
  ASSIGN_OR_RETURN(EnsureReport report, cache_->Ensure(header_.version(), episodes));
  std::optional<DatasetRows> rows;
  RETURN_IF_ERROR(steps_.ScanCachedStates(
      header_.version(), header_.state_dim(), data.task_ids,
      [&](const storage::ScanSize& size) { rows.emplace(data, size.rows, size.state_dim, tasks); },
      [&](const storage::LabelledStep& step) {
        rows->Add(step);
        return absl::OkStatus();
      }));
  return data;
}

}  // namespace metaadapt::jobs
