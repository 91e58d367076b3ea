#include "server/jobs/dataset.h"

#include <cstring>

#include "absl/container/flat_hash_map.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "common/status.h"

namespace metaadapt::jobs {
std::string TaskIdList(const std::vector<storage::TaskRecord>& tasks) {
  std::vector<std::string> ids;
  for (const storage::TaskRecord& t : tasks) ids.push_back(absl::StrCat(t.id));
  return absl::StrJoin(ids, ",");
}

DatasetRows::DatasetRows(Dataset& data, int64_t n, int state_dim,
                         const std::vector<storage::TaskRecord>& tasks)
    : data_(data) {
  for (size_t i = 0; i < tasks.size(); ++i) task_index_[tasks[i].id] = static_cast<int32_t>(i);
  data_.state_dim = state_dim;
  // Preallocated once: nothing per row but the copy into S.
  data_.S.resize(n, state_dim);
  data_.actions.resize(n);
  data_.episode_of.resize(n);
  data_.task_of.resize(n);
  data_.row_keys.resize(n);
}

void DatasetRows::Add(int64_t episode, int64_t index, int32_t action, int64_t task_id,
                      const void* state) {
  if (episode != last_episode_) {
    data_.episode_ids.push_back(episode);
    last_episode_ = episode;
  }
  std::memcpy(data_.S.row(row_).data(), state, sizeof(float) * data_.state_dim);
  data_.actions[row_] = action;
  data_.episode_of[row_] = static_cast<int32_t>(data_.episode_ids.size() - 1);
  data_.task_of[row_] = task_index_.at(task_id);
  data_.row_keys[row_] = StepKey(episode, index);
  ++row_;
}

learning::Demonstrations Dataset::View() const {
  learning::Demonstrations view;
  view.states = S.data();
  view.actions = actions.data();
  view.episode_ids = episode_of.data();
  view.task_ids = task_of.data();
  view.size = S.rows();
  view.state_dim = state_dim;
  return view;
}

void Dataset::Permute(const std::vector<int64_t>& order) {
  learning::MatrixRM s(S.rows(), S.cols());
  learning::VectorI a(actions.size());
  std::vector<int32_t> e(order.size()), t(order.size());
  std::vector<int64_t> k(order.size());
  for (size_t i = 0; i < order.size(); ++i) {
    s.row(static_cast<int64_t>(i)) = S.row(order[i]);
    a[static_cast<int64_t>(i)] = actions[order[i]];
    e[i] = episode_of[order[i]];
    t[i] = task_of[order[i]];
    k[i] = row_keys[order[i]];
  }
  S = std::move(s);
  actions = std::move(a);
  episode_of = std::move(e);
  task_of = std::move(t);
  row_keys = std::move(k);
}

absl::StatusOr<int64_t> FeatureStateSource::Count(const std::vector<storage::TaskRecord>& tasks) {
  if (tasks.empty()) return 0;
  int64_t count = 0;
  RETURN_IF_ERROR(store_->Read([&](storage::Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(count, db.QueryInt(absl::StrCat(
        "SELECT COUNT(*) FROM steps s JOIN episodes e ON s.episode_id = e.id WHERE e.task_id IN (",
        TaskIdList(tasks), ") AND s.obs_kind = 4 AND s.expert_action IS NOT NULL")));
    return absl::OkStatus();
  }));
  return count;
}

absl::StatusOr<Dataset> FeatureStateSource::Load(const std::vector<storage::TaskRecord>& tasks) {
  Dataset data;
  for (const storage::TaskRecord& t : tasks) {
    data.task_ids.push_back(t.id);
    data.task_names.push_back(t.task.name());
  }
  if (tasks.empty()) return data;
  RETURN_IF_ERROR(store_->Read([&](storage::Database& db) -> absl::Status {
    // One read transaction: the count and the rows see the same commit.
    RETURN_IF_ERROR(db.Exec("BEGIN"));
    struct End {
      storage::Database& db;
      ~End() { (void)db.Exec("COMMIT"); }
    } end{db};
    const std::string where = absl::StrCat(
        "FROM steps s JOIN episodes e ON s.episode_id = e.id WHERE e.task_id IN (", TaskIdList(tasks),
        ") AND s.expert_action IS NOT NULL");
    ASSIGN_OR_RETURN(int64_t n, db.QueryInt(absl::StrCat("SELECT COUNT(*) ", where, " AND s.obs_kind = 4")));
    ASSIGN_OR_RETURN(data.skipped_image_steps,
                     db.QueryInt(absl::StrCat("SELECT COUNT(*) ", where, " AND s.obs_kind <> 4")));
    ASSIGN_OR_RETURN(int64_t dim, db.QueryInt(absl::StrCat(
        "SELECT IFNULL(MAX(length(s.obs)), 0) / 4 ", where, " AND s.obs_kind = 4")));
    DatasetRows rows(data, n, static_cast<int>(dim), tasks);
    ASSIGN_OR_RETURN(storage::StatementLease q, db.Prepare(absl::StrCat(
        "SELECT s.episode_id, s.idx, s.expert_action, e.task_id, e.episode_key, s.obs ", where,
        " AND s.obs_kind = 4 ORDER BY s.episode_id, s.idx")));
    while (rows.size() < n) {
      ASSIGN_OR_RETURN(bool more, q->Step());
      if (!more) break;
      const absl::string_view blob = q->ColumnBlob(5);
      if (static_cast<int64_t>(blob.size()) != dim * 4) {
        return absl::InvalidArgumentError(absl::StrCat(
            "states whose dimensions disagree: episode '", q->ColumnText(4), "' has ",
            blob.size() / 4, "-dimensional feature vectors, others ", dim,
            "; train on tasks whose states agree"));
      }
      rows.Add(q->ColumnInt(0), q->ColumnInt(1), static_cast<int32_t>(q->ColumnInt(2)), q->ColumnInt(3),
               blob.data());
    }
    if (rows.size() != n) return absl::InternalError("steps changed while being read");
    return absl::OkStatus();
  }));
  return data;
}

}  // namespace metaadapt::jobs
