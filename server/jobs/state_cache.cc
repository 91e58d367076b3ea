#include "server/jobs/state_cache.h"

#include <chrono>
#include <cstring>
#include <future>
#include <memory>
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

StateCache::StateCache(storage::Store* store, WorldModelStore* models)
    : store_(store), models_(models), background_(1, "metaadapt-states") {}

StateCache::~StateCache() = default;  // background_'s destructor drains it

absl::Status StateCache::EnsureEpisode(LoadedModel& loaded, int64_t episode_id, EnsureReport& report,
                                       int64_t* frames_done) {
  std::string key;
  int64_t kind = 0, width = 0, height = 0, steps = 0, cached = 0;
  RETURN_IF_ERROR(store_->Read([&](storage::Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(storage::StatementLease q, db.Prepare(
        "SELECT episode_key, IFNULL(obs_kind, 0), IFNULL(obs_width, 0), IFNULL(obs_height, 0), "
        "(SELECT COUNT(*) FROM steps WHERE episode_id = ?1), "
        "(SELECT COUNT(*) FROM step_states WHERE world_model_version = ?2 AND episode_id = ?1) "
        "FROM episodes WHERE id = ?1"));
    q->BindInt(1, episode_id);
    q->BindInt(2, loaded.version);
    ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) return absl::OkStatus();  // deleted meanwhile
    key = std::string(q->ColumnText(0));
    kind = q->ColumnInt(1);
    width = q->ColumnInt(2);
    height = q->ColumnInt(3);
    steps = q->ColumnInt(4);
    cached = q->ColumnInt(5);
    return absl::OkStatus();
  }));
  if (key.empty() || steps == 0) return absl::OkStatus();
  ++report.episodes;
  const v1::Preprocessing& pre = loaded.header.preprocessing();
  if (kind == static_cast<int64_t>(storage::ObsKind::kFeatures)) {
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
  auto rows = std::make_shared<learning::MatrixRM>(std::move(states));
  std::promise<absl::Status> committed;
  store_->Write(
      [rows, version, episode_id](storage::Database& db) -> absl::Status {
        ASSIGN_OR_RETURN(storage::StatementLease q, db.Prepare(
            "INSERT OR IGNORE INTO step_states(world_model_version, episode_id, idx, state) "
            "VALUES(?, ?, ?, ?)"));
        for (int64_t t = 0; t < rows->rows(); ++t) {
          q->Reset();
          q->BindInt(1, version);
          q->BindInt(2, episode_id);
          q->BindInt(3, t);
          q->BindBlob(4, absl::string_view(reinterpret_cast<const char*>(rows->row(t).data()),
                                           sizeof(float) * rows->cols()));
          RETURN_IF_ERROR(q->Run());
        }
        return absl::OkStatus();
      },
      [&committed](const absl::Status& status) { committed.set_value(status); });
  return committed.get_future().get();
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
  std::vector<int64_t> ids;
  RETURN_IF_ERROR(store_->Read([&](storage::Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(storage::StatementLease q, db.Prepare("SELECT id FROM episodes ORDER BY id"));
    while (true) {
      ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      ids.push_back(q->ColumnInt(0));
    }
    return absl::OkStatus();
  }));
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
  std::vector<Row> rows;
  RETURN_IF_ERROR(store_->Read([&](storage::Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(storage::StatementLease q, db.Prepare(
        "SELECT idx, state FROM step_states WHERE world_model_version = ?1 AND episode_id = ?2 "
        "AND idx >= ?3 ORDER BY idx LIMIT ?4"));
    q->BindInt(1, version);
    q->BindInt(2, episode_id);
    q->BindInt(3, from);
    q->BindInt(4, limit > 0 ? limit : -1);
    while (true) {
      ASSIGN_OR_RETURN(bool more, q->Step());
      if (!more) break;
      Row& row = rows.emplace_back();
      row.index = q->ColumnInt(0);
      const absl::string_view blob = q->ColumnBlob(1);
      row.state.resize(blob.size() / sizeof(float));
      std::memcpy(row.state.data(), blob.data(), row.state.size() * sizeof(float));
    }
    return absl::OkStatus();
  }));
  return rows;
}

absl::StatusOr<int64_t> WorldModelStateSource::Count(const std::vector<storage::TaskRecord>& tasks) {
  if (tasks.empty()) return 0;
  int64_t count = 0;
  RETURN_IF_ERROR(store_->Read([&](storage::Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(storage::StatementLease q, db.Prepare(absl::StrCat(
        "SELECT COUNT(*) FROM steps s JOIN episodes e ON s.episode_id = e.id WHERE e.task_id IN (",
        TaskIdList(tasks), ") AND e.obs_kind <> 4 AND e.obs_width = ?1 AND e.obs_height = ?2 "
        "AND s.expert_action IS NOT NULL")));
    q->BindInt(1, header_.preprocessing().frame_width());
    q->BindInt(2, header_.preprocessing().frame_height());
    ASSIGN_OR_RETURN(bool row, q->Step());
    if (row) count = q->ColumnInt(0);
    return absl::OkStatus();
  }));
  return count;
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
  std::vector<int64_t> episodes;
  RETURN_IF_ERROR(store_->Read([&](storage::Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(storage::StatementLease q, db.Prepare(absl::StrCat(
        "SELECT id FROM episodes WHERE task_id IN (", TaskIdList(tasks), ") ORDER BY id")));
    while (true) {
      ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      episodes.push_back(q->ColumnInt(0));
    }
    return absl::OkStatus();
  }));
  ASSIGN_OR_RETURN(EnsureReport report, cache_->Ensure(header_.version(), episodes));
  RETURN_IF_ERROR(store_->Read([&](storage::Database& db) -> absl::Status {
    // One read transaction: the count and the rows see the same commit.
    ASSIGN_OR_RETURN(storage::Transaction read, storage::Transaction::Begin(db));
    const std::string from = absl::StrCat(
        "FROM step_states ss JOIN steps s ON s.episode_id = ss.episode_id AND s.idx = ss.idx "
        "JOIN episodes e ON e.id = ss.episode_id WHERE ss.world_model_version = ",
        header_.version(), " AND e.task_id IN (", TaskIdList(tasks), ") AND s.expert_action IS NOT NULL");
    ASSIGN_OR_RETURN(int64_t n, db.QueryInt(absl::StrCat("SELECT COUNT(*) ", from)));
    DatasetRows rows(data, n, header_.state_dim(), tasks);
    ASSIGN_OR_RETURN(storage::StatementLease q, db.Prepare(absl::StrCat(
        "SELECT ss.episode_id, ss.idx, s.expert_action, e.task_id, ss.state ", from,
        " ORDER BY ss.episode_id, ss.idx")));
    while (rows.size() < n) {
      ASSIGN_OR_RETURN(bool more, q->Step());
      if (!more) break;
      const absl::string_view blob = q->ColumnBlob(4);
      if (static_cast<int64_t>(blob.size()) != int64_t{header_.state_dim()} * 4) {
        return absl::DataLossError(absl::StrCat("cached state of episode ", q->ColumnInt(0), " step ",
                                                q->ColumnInt(1), " has the wrong size"));
      }
      rows.Add(q->ColumnInt(0), q->ColumnInt(1), static_cast<int32_t>(q->ColumnInt(2)), q->ColumnInt(3),
               blob.data());
    }
    if (rows.size() != n) return absl::InternalError("states changed while being read");
    return absl::OkStatus();
  }));
  return data;
}

}  // namespace metaadapt::jobs
