#include "server/storage/labelled_steps.h"

#include "absl/strings/str_cat.h"
#include "common/status.h"

namespace metaadapt::storage {
namespace {

constexpr int kFeatures = static_cast<int>(ObsKind::kFeatures);

// ?1: the task ids (BindIntList); ?2: ObsKind::kFeatures.
#define METAADAPT_LABELLED_FROM                                                      \
  "FROM steps s JOIN episodes e ON s.episode_id = e.id "                            \
  "WHERE e.task_id IN (SELECT value FROM json_each(?1)) AND s.expert_action IS NOT NULL "

absl::Status Scan(StatementLease& q, int64_t n, int64_t state_bytes, const LabelledSteps::Row& row,
                  int state_column, int key_column, bool features) {
  int64_t done = 0;
  while (done < n) {
    ASSIGN_OR_RETURN(bool more, q->Step());
    if (!more) break;
    LabelledStep step;
    step.episode_id = q->ColumnInt(0);
    step.index = q->ColumnInt(1);
    step.expert_action = static_cast<int32_t>(q->ColumnInt(2));
    step.task_id = q->ColumnInt(3);
    step.state = q->ColumnBlob(state_column);
    if (key_column >= 0) step.episode_key = q->ColumnText(key_column);
    if (static_cast<int64_t>(step.state.size()) != state_bytes) {
      if (features) {
        return absl::InvalidArgumentError(absl::StrCat(
            "states whose dimensions disagree: episode '", step.episode_key, "' has ",
            step.state.size() / 4, "-dimensional feature vectors, others ", state_bytes / 4,
            "; train on tasks whose states agree"));
      }
      return absl::DataLossError(absl::StrCat("cached state of episode ", step.episode_id, " step ",
                                              step.index, " has the wrong size"));
    }
    RETURN_IF_ERROR(row(step));
    ++done;
  }
  if (done != n) return absl::InternalError("steps changed while being read");
  return absl::OkStatus();
}

}  // namespace

absl::StatusOr<int64_t> LabelledSteps::CountFeatureSteps(const std::vector<int64_t>& task_ids) {
  int64_t count = 0;
  RETURN_IF_ERROR(Read([&](Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(StatementLease q, db.Prepare(
        "SELECT COUNT(*) " METAADAPT_LABELLED_FROM "AND s.obs_kind = ?2"));
    q->BindIntList(1, task_ids);
    q->BindInt(2, kFeatures);
    ASSIGN_OR_RETURN(bool row, q->Step());
    if (row) count = q->ColumnInt(0);
    return absl::OkStatus();
  }));
  return count;
}

absl::Status LabelledSteps::ScanFeatureSteps(const std::vector<int64_t>& task_ids, const Begin& begin,
                                             const Row& row) {
  return Read([&](Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(ReadTransaction read, ReadTransaction::Begin(db));
    ScanSize size;
    {
      ASSIGN_OR_RETURN(StatementLease q, db.Prepare(
          "SELECT COUNT(*), IFNULL(SUM(s.obs_kind <> ?2), 0), "
          "IFNULL(MAX(CASE WHEN s.obs_kind = ?2 THEN length(s.obs) END), 0) / 4 "
          METAADAPT_LABELLED_FROM));
      q->BindIntList(1, task_ids);
      q->BindInt(2, kFeatures);
      ASSIGN_OR_RETURN(bool counted, q->Step());
      if (counted) {
        size.skipped_image_steps = q->ColumnInt(1);
        size.rows = q->ColumnInt(0) - size.skipped_image_steps;
        size.state_dim = static_cast<int>(q->ColumnInt(2));
      }
    }
    begin(size);
    ASSIGN_OR_RETURN(StatementLease q, db.Prepare(
        "SELECT s.episode_id, s.idx, s.expert_action, e.task_id, s.obs, e.episode_key "
        METAADAPT_LABELLED_FROM "AND s.obs_kind = ?2 ORDER BY s.episode_id, s.idx"));
    q->BindIntList(1, task_ids);
    q->BindInt(2, kFeatures);
    return Scan(q, size.rows, int64_t{size.state_dim} * 4, row, 4, 5, /*features=*/true);
  });
}

absl::StatusOr<int64_t> LabelledSteps::CountImageSteps(const std::vector<int64_t>& task_ids, int width,
                                                       int height) {
  int64_t count = 0;
  RETURN_IF_ERROR(Read([&](Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(StatementLease q, db.Prepare(
        "SELECT COUNT(*) " METAADAPT_LABELLED_FROM
        "AND e.obs_kind <> ?2 AND e.obs_width = ?3 AND e.obs_height = ?4"));
    q->BindIntList(1, task_ids);
    q->BindInt(2, kFeatures);
    q->BindInt(3, width);
    q->BindInt(4, height);
    ASSIGN_OR_RETURN(bool row, q->Step());
    if (row) count = q->ColumnInt(0);
    return absl::OkStatus();
  }));
  return count;
}

absl::Status LabelledSteps::ScanCachedStates(int64_t version, int state_dim,
                                             const std::vector<int64_t>& task_ids, const Begin& begin,
                                             const Row& row) {
  return Read([&](Database& db) -> absl::Status {
    // A plain BEGIN, not Transaction's BEGIN IMMEDIATE: a scan of a whole
    // dataset must not hold the write lock while clients record.
    ASSIGN_OR_RETURN(ReadTransaction read, ReadTransaction::Begin(db));
    constexpr char kFrom[] =
        "FROM step_states ss JOIN steps s ON s.episode_id = ss.episode_id AND s.idx = ss.idx "
        "JOIN episodes e ON e.id = ss.episode_id WHERE ss.world_model_version = ?2 "
        "AND e.task_id IN (SELECT value FROM json_each(?1)) AND s.expert_action IS NOT NULL ";
    ScanSize size;
    size.state_dim = state_dim;
    {
      ASSIGN_OR_RETURN(StatementLease q, db.Prepare(absl::StrCat("SELECT COUNT(*) ", kFrom)));
      q->BindIntList(1, task_ids);
      q->BindInt(2, version);
      ASSIGN_OR_RETURN(bool counted, q->Step());
      if (counted) size.rows = q->ColumnInt(0);
    }
    begin(size);
    ASSIGN_OR_RETURN(StatementLease q, db.Prepare(absl::StrCat(
        "SELECT ss.episode_id, ss.idx, s.expert_action, e.task_id, ss.state ", kFrom,
        "ORDER BY ss.episode_id, ss.idx")));
    q->BindIntList(1, task_ids);
    q->BindInt(2, version);
    return Scan(q, size.rows, int64_t{state_dim} * 4, row, 4, -1, /*features=*/false);
  });
}

#undef METAADAPT_LABELLED_FROM

}  // namespace metaadapt::storage
