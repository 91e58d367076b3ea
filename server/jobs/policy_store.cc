#include "server/jobs/policy_store.h"

#include <chrono>
#include <cstring>
#include <future>

#include "absl/strings/str_cat.h"
#include "common/status.h"
#include "common/time.h"

namespace metaadapt::jobs {
namespace {

void FromRow(storage::Statement& q, bool with_parameters, v1::Policy* policy) {
  policy->set_task(std::string(q.ColumnText(0)));
  policy->set_version(q.ColumnInt(1));
  policy->set_action_count(static_cast<int32_t>(q.ColumnInt(2)));
  policy->set_state_dim(static_cast<int32_t>(q.ColumnInt(3)));
  if (with_parameters) {
    const absl::string_view blob = q.ColumnBlob(4);
    policy->mutable_parameters()->Resize(static_cast<int>(blob.size() / 4), 0.0f);
    std::memcpy(policy->mutable_parameters()->mutable_data(), blob.data(), blob.size());
  }
  const absl::string_view provenance = q.ColumnBlob(5);
  policy->mutable_provenance()->ParseFromArray(provenance.data(), static_cast<int>(provenance.size()));
  const int64_t ns = q.ColumnInt(6);
  policy->mutable_create_time()->set_seconds(ns / 1000000000);
  policy->mutable_create_time()->set_nanos(static_cast<int32_t>(ns % 1000000000));
  if (!q.ColumnIsNull(7)) {
    const absl::string_view z = q.ColumnBlob(7);
    policy->mutable_state_standardization()->ParseFromArray(z.data(), static_cast<int>(z.size()));
  }
}

}  // namespace

std::string DescribeTarget(const std::string& task) {
  return task.empty() ? std::string("the global policy") : absl::StrCat("task '", task, "'");
}

absl::StatusOr<int64_t> PolicyStore::Publish(
    v1::Policy policy, std::function<absl::Status(storage::Database&, int64_t)> extra) {
  auto shared = std::make_shared<v1::Policy>(std::move(policy));
  const int64_t now = NowNs();
  std::promise<absl::Status> committed;
  store_->Write(
      [shared, extra, now](storage::Database& db) -> absl::Status {
        int64_t latest = 0;
        {
          ASSIGN_OR_RETURN(storage::StatementLease m, db.Prepare(
              "SELECT IFNULL(MAX(version), 0) FROM policies WHERE task = ?"));
          m->BindText(1, shared->task());
          ASSIGN_OR_RETURN(bool row, m->Step());
          if (row) latest = m->ColumnInt(0);
        }
        shared->set_version(latest + 1);
        shared->mutable_create_time()->set_seconds(now / 1000000000);
        shared->mutable_create_time()->set_nanos(static_cast<int32_t>(now % 1000000000));
        ASSIGN_OR_RETURN(storage::StatementLease q, db.Prepare(
            "INSERT INTO policies(task, version, action_count, state_dim, parameters, provenance, "
            "create_time_ns, state_standardization) VALUES(?, ?, ?, ?, ?, ?, ?, ?)"));
        q->BindText(1, shared->task());
        q->BindInt(2, shared->version());
        q->BindInt(3, shared->action_count());
        q->BindInt(4, shared->state_dim());
        q->BindBlob(5, absl::string_view(reinterpret_cast<const char*>(shared->parameters().data()),
                                         shared->parameters_size() * sizeof(float)));
        q->BindBlob(6, shared->provenance().SerializeAsString());
        q->BindInt(7, now);
        if (shared->state_standardization().mean_size() > 0) {
          q->BindBlob(8, shared->state_standardization().SerializeAsString());
        } else {
          q->BindNull(8);
        }
        RETURN_IF_ERROR(q->Run());
        if (extra) RETURN_IF_ERROR(extra(db, shared->version()));
        return absl::OkStatus();
      },
      [this, shared, &committed](const absl::Status& status) {
        if (status.ok()) {
          absl::MutexLock lock(&mu_);
          for (const auto& [token, watcher] : watchers_) {
            if (watcher.first == shared->task()) watcher.second(*shared);
          }
        }
        committed.set_value(status);
      });
  RETURN_IF_ERROR(committed.get_future().get());
  return shared->version();
}

absl::StatusOr<v1::Policy> PolicyStore::Get(const std::string& task, int64_t version,
                                            bool with_parameters) {
  v1::Policy policy;
  bool found = false;
  RETURN_IF_ERROR(store_->Read([&](storage::Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(storage::StatementLease q, db.Prepare(
        "SELECT task, version, action_count, state_dim, parameters, provenance, create_time_ns, "
        "state_standardization "
        "FROM policies WHERE task = ?1 AND (?2 = 0 OR version = ?2) ORDER BY version DESC LIMIT 1"));
    q->BindText(1, task);
    q->BindInt(2, version);
    ASSIGN_OR_RETURN(found, q->Step());
    if (found) FromRow(*q, with_parameters, &policy);
    return absl::OkStatus();
  }));
  if (!found) {
    return absl::NotFoundError(version == 0
                                   ? absl::StrCat("no policy for ", DescribeTarget(task), " yet")
                                   : absl::StrCat("policy version ", version, " of ",
                                                  DescribeTarget(task), " not found"));
  }
  return policy;
}

absl::StatusOr<std::vector<v1::Policy>> PolicyStore::List(const std::string& task, bool all_tasks) {
  std::vector<v1::Policy> policies;
  RETURN_IF_ERROR(store_->Read([&](storage::Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(storage::StatementLease q, db.Prepare(
        "SELECT task, version, action_count, state_dim, parameters, provenance, create_time_ns, "
        "state_standardization "
        "FROM policies WHERE ?2 OR task = ?1 ORDER BY task, version DESC"));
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

int64_t PolicyStore::Watch(const std::string& task, std::function<void(const v1::Policy&)> on_policy) {
  absl::MutexLock lock(&mu_);
  const int64_t token = next_token_++;
  watchers_[token] = {task, std::move(on_policy)};
  return token;
}

void PolicyStore::Unwatch(int64_t token) {
  absl::MutexLock lock(&mu_);
  watchers_.erase(token);
}

}  // namespace metaadapt::jobs
