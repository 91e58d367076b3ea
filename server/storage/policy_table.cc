#include "server/storage/policy_table.h"

#include <cmath>
#include <cstring>

#include "absl/strings/str_cat.h"
#include "common/status.h"
#include "common/time.h"

namespace metaadapt::storage {
namespace {

constexpr char kPolicyColumns[] =
    "SELECT task, version, action_count, state_dim, parameters, provenance, create_time_ns, "
    "state_standardization FROM policies ";

void FromRow(Statement& q, bool with_parameters, v1::Policy* policy) {
  policy->set_task(std::string(q.ColumnText(0)));
  policy->set_version(q.ColumnInt(1));
  policy->set_action_count(static_cast<int32_t>(q.ColumnInt(2)));
  policy->set_state_dim(static_cast<int32_t>(q.ColumnInt(3)));
  if (with_parameters) {
    const absl::string_view blob = q.ColumnBlob(4);
    policy->mutable_parameters()->Resize(static_cast<int>(blob.size() / 4), 0.0f);
    if (!blob.empty()) std::memcpy(policy->mutable_parameters()->mutable_data(), blob.data(), blob.size());
  }
  const absl::string_view provenance = q.ColumnBlob(5);
  policy->mutable_provenance()->ParseFromArray(provenance.data(), static_cast<int>(provenance.size()));
  *policy->mutable_create_time() = ToTimestamp(q.ColumnInt(6));
  if (!q.ColumnIsNull(7)) {
    const absl::string_view z = q.ColumnBlob(7);
    policy->mutable_state_standardization()->ParseFromArray(z.data(), static_cast<int>(z.size()));
  }
}

absl::Status PutWeights(Database& db, const ImportanceWeightsRecord& w, int64_t now_ns) {
  ASSIGN_OR_RETURN(StatementLease q, db.Prepare(
      "INSERT OR REPLACE INTO importance_weights(task, job_id, policy_version, sharing, "
      "logit_keys, logits, row_keys, row_logits, row_weights, update_time_ns) "
      "VALUES(?, ?, ?, ?, ?, ?, ?, ?, ?, ?)"));
  q->BindText(1, w.task);
  q->BindText(2, w.job_id);
  q->BindInt(3, w.policy_version);
  q->BindInt(4, w.sharing);
  q->BindBlobNoCopy(5, AsBlob(w.logit_keys));
  q->BindBlobNoCopy(6, AsBlob(w.logits));
  q->BindBlobNoCopy(7, AsBlob(w.row_keys));
  q->BindBlobNoCopy(8, AsBlob(w.row_logits));
  q->BindBlobNoCopy(9, AsBlob(w.row_weights));
  q->BindInt(10, now_ns);
  return q->Run();
}

}  // namespace

void PolicyTable::Insert(std::shared_ptr<v1::Policy> policy,
                         std::shared_ptr<ImportanceWeightsRecord> weights, int64_t now_ns,
                         Store::Done done) {
  Write(
      [policy, weights, now_ns](Database& db) -> absl::Status {
        int64_t latest = 0;
        {
          ASSIGN_OR_RETURN(StatementLease m, db.Prepare(
              "SELECT IFNULL(MAX(version), 0) FROM policies WHERE task = ?"));
          m->BindText(1, policy->task());
          ASSIGN_OR_RETURN(bool row, m->Step());
          if (row) latest = m->ColumnInt(0);
        }
        policy->set_version(latest + 1);
        *policy->mutable_create_time() = ToTimestamp(now_ns);
        ASSIGN_OR_RETURN(StatementLease q, db.Prepare(
            "INSERT INTO policies(task, version, action_count, state_dim, parameters, provenance, "
            "create_time_ns, state_standardization) VALUES(?, ?, ?, ?, ?, ?, ?, ?)"));
        q->BindText(1, policy->task());
        q->BindInt(2, policy->version());
        q->BindInt(3, policy->action_count());
        q->BindInt(4, policy->state_dim());
        q->BindBlobNoCopy(5, absl::string_view(reinterpret_cast<const char*>(policy->parameters().data()),
                                               policy->parameters_size() * sizeof(float)));
        q->BindBlob(6, policy->provenance().SerializeAsString());
        q->BindInt(7, now_ns);
        if (policy->state_standardization().mean_size() > 0) {
          q->BindBlob(8, policy->state_standardization().SerializeAsString());
        } else {
          q->BindNull(8);
        }
        RETURN_IF_ERROR(q->Run());
        if (weights != nullptr) {
          weights->policy_version = policy->version();
          RETURN_IF_ERROR(PutWeights(db, *weights, now_ns));
        }
        return absl::OkStatus();
      },
      std::move(done));
}

absl::StatusOr<std::optional<v1::Policy>> PolicyTable::Get(const std::string& task, int64_t version,
                                                           bool with_parameters) {
  std::optional<v1::Policy> policy;
  RETURN_IF_ERROR(Read([&](Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(StatementLease q, db.Prepare(absl::StrCat(
        kPolicyColumns, "WHERE task = ?1 AND (?2 = 0 OR version = ?2) ORDER BY version DESC LIMIT 1")));
    q->BindText(1, task);
    q->BindInt(2, version);
    ASSIGN_OR_RETURN(bool found, q->Step());
    if (found) FromRow(*q, with_parameters, &policy.emplace());
    return absl::OkStatus();
  }));
  return policy;
}

absl::StatusOr<std::vector<v1::Policy>> PolicyTable::List(const std::string& task, bool all_tasks) {
  std::vector<v1::Policy> policies;
  RETURN_IF_ERROR(Read([&](Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(StatementLease q, db.Prepare(absl::StrCat(
        kPolicyColumns, "WHERE ?2 OR task = ?1 ORDER BY task, version DESC")));
    q->BindText(1, task);
    q->BindInt(2, all_tasks ? 1 : 0);
    while (true) {
      ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      FromRow(*q, false, &policies.emplace_back());
    }
    return absl::OkStatus();
  }));
  return policies;
}

absl::StatusOr<ImportanceWeightsRecord> DecodeImportanceWeights(const std::string& task,
                                                                const ImportanceWeightsColumns& columns) {
  const std::string what = absl::StrCat("importance weights of task '", task, "'");
  if (!v1::WeightSharing_IsValid(static_cast<int>(columns.sharing)) ||
      columns.sharing == v1::WEIGHT_SHARING_UNSPECIFIED || columns.sharing != static_cast<int>(columns.sharing)) {
    return absl::DataLossError(absl::StrCat(what, ": sharing ", columns.sharing, " is not a known value"));
  }
  ImportanceWeightsRecord w;
  w.task = task;
  w.sharing = static_cast<v1::WeightSharing>(columns.sharing);
  ASSIGN_OR_RETURN(w.logit_keys, FromBlob<int64_t>(columns.logit_keys, what + ", logit_keys"));
  ASSIGN_OR_RETURN(w.logits, FromBlob<float>(columns.logits, what + ", logits"));
  ASSIGN_OR_RETURN(w.row_keys, FromBlob<int64_t>(columns.row_keys, what + ", row_keys"));
  ASSIGN_OR_RETURN(w.row_logits, FromBlob<float>(columns.row_logits, what + ", row_logits"));
  ASSIGN_OR_RETURN(w.row_weights, FromBlob<float>(columns.row_weights, what + ", row_weights"));
  const size_t rows = w.row_keys.size();
  if (w.row_logits.size() != rows || w.row_weights.size() != rows || w.logits.size() != w.logit_keys.size()) {
    return absl::DataLossError(absl::StrCat(what, ": blobs of disagreeing lengths (", w.logit_keys.size(),
                                            " logit keys, ", w.logits.size(), " logits, ", rows, " rows, ",
                                            w.row_logits.size(), " row logits, ", w.row_weights.size(),
                                            " row weights)"));
  }
  for (float p : w.logits) {
    if (!std::isfinite(p)) return absl::DataLossError(absl::StrCat(what, ": a logit is not finite"));
  }
  for (size_t i = 0; i < rows; ++i) {
    if (!std::isfinite(w.row_logits[i])) return absl::DataLossError(absl::StrCat(what, ": a row logit is not finite"));
    if (!(w.row_weights[i] >= 0.0f && w.row_weights[i] <= 1.0f)) {
      return absl::DataLossError(absl::StrCat(what, ": row ", i, "'s weight ", w.row_weights[i],
                                              " is outside [0, 1]"));
    }
  }
  return w;
}

absl::StatusOr<std::optional<ImportanceWeightsRecord>> PolicyTable::GetWeights(const std::string& task) {
  std::optional<ImportanceWeightsRecord> out;
  RETURN_IF_ERROR(Read([&](Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(StatementLease q, db.Prepare(
        "SELECT job_id, policy_version, sharing, logit_keys, logits, row_keys, row_logits, "
        "row_weights FROM importance_weights WHERE task = ?"));
    q->BindText(1, task);
    ASSIGN_OR_RETURN(bool found, q->Step());
    if (!found) return absl::OkStatus();
    ImportanceWeightsColumns columns;
    columns.sharing = q->ColumnInt(2);
    columns.logit_keys = q->ColumnBlob(3);
    columns.logits = q->ColumnBlob(4);
    columns.row_keys = q->ColumnBlob(5);
    columns.row_logits = q->ColumnBlob(6);
    columns.row_weights = q->ColumnBlob(7);
    ASSIGN_OR_RETURN(ImportanceWeightsRecord w, DecodeImportanceWeights(task, columns));
    w.job_id = std::string(q->ColumnText(0));
    w.policy_version = q->ColumnInt(1);
    out = std::move(w);
    return absl::OkStatus();
  }));
  return out;
}

}  // namespace metaadapt::storage
