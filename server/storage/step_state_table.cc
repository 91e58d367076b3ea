#include "server/storage/step_state_table.h"

#include <cstring>

#include "common/status.h"

namespace metaadapt::storage {

absl::StatusOr<std::optional<EpisodeStateStatus>> StepStateTable::Status(int64_t version,
                                                                         int64_t episode_id) {
  std::optional<EpisodeStateStatus> out;
  RETURN_IF_ERROR(Table::Read([&](Database& db) -> absl::Status {
    // One read transaction: the counts and the episode's row agree.
    ASSIGN_OR_RETURN(ReadTransaction read, ReadTransaction::Begin(db));
    ASSIGN_OR_RETURN(StatementLease q, db.Prepare(
        "SELECT episode_key, obs_kind, IFNULL(obs_width, 0), IFNULL(obs_height, 0), "
        "(SELECT COUNT(*) FROM steps WHERE episode_id = ?1), "
        "(SELECT COUNT(*) FROM step_states WHERE world_model_version = ?2 AND episode_id = ?1) "
        "FROM episodes WHERE id = ?1"));
    q->BindInt(1, episode_id);
    q->BindInt(2, version);
    ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) return absl::OkStatus();
    EpisodeStateStatus& s = out.emplace();
    s.key = std::string(q->ColumnText(0));
    if (!q->ColumnIsNull(1)) s.obs_kind = static_cast<ObsKind>(q->ColumnInt(1));
    s.width = static_cast<int>(q->ColumnInt(2));
    s.height = static_cast<int>(q->ColumnInt(3));
    s.steps = q->ColumnInt(4);
    s.cached = q->ColumnInt(5);
    return absl::OkStatus();
  }));
  return out;
}

absl::Status StepStateTable::Insert(int64_t version, int64_t episode_id,
                                    std::shared_ptr<const float> states, int64_t count, int dim) {
  return WriteAndWait([states, count, dim, version, episode_id](Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(StatementLease q, db.Prepare(
        "INSERT OR IGNORE INTO step_states(world_model_version, episode_id, idx, state) "
        "VALUES(?, ?, ?, ?)"));
    for (int64_t t = 0; t < count; ++t) {
      q->Reset();
      q->BindInt(1, version);
      q->BindInt(2, episode_id);
      q->BindInt(3, t);
      q->BindBlobNoCopy(4, absl::string_view(reinterpret_cast<const char*>(states.get() + t * dim),
                                             sizeof(float) * dim));
      RETURN_IF_ERROR(q->Run());
    }
    return absl::OkStatus();
  });
}

absl::StatusOr<std::vector<CachedState>> StepStateTable::Read(int64_t version, int64_t episode_id,
                                                              int64_t from, int64_t limit) {
  std::vector<CachedState> rows;
  RETURN_IF_ERROR(Table::Read([&](Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(StatementLease q, db.Prepare(
        "SELECT idx, state FROM step_states WHERE world_model_version = ?1 AND episode_id = ?2 "
        "AND idx >= ?3 ORDER BY idx LIMIT ?4"));
    q->BindInt(1, version);
    q->BindInt(2, episode_id);
    q->BindInt(3, from);
    q->BindInt(4, limit > 0 ? limit : -1);
    while (true) {
      ASSIGN_OR_RETURN(bool more, q->Step());
      if (!more) break;
      CachedState& row = rows.emplace_back();
      row.index = q->ColumnInt(0);
      ASSIGN_OR_RETURN(row.state, FromBlob<float>(q->ColumnBlob(1), "step_states.state"));
    }
    return absl::OkStatus();
  }));
  return rows;
}

}  // namespace metaadapt::storage
