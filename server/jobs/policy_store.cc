#include "server/jobs/policy_store.h"

#include <future>

#include "absl/strings/str_cat.h"
#include "common/status.h"
#include "common/time.h"

namespace metaadapt::jobs {

std::string DescribeTarget(const std::string& task) {
  return task.empty() ? std::string("the global policy") : absl::StrCat("task '", task, "'");
}

absl::StatusOr<int64_t> PolicyStore::Publish(v1::Policy policy,
                                             std::shared_ptr<storage::ImportanceWeightsRecord> weights) {
  auto shared = std::make_shared<v1::Policy>(std::move(policy));
  std::promise<absl::Status> committed;
  table_.Insert(shared, std::move(weights), NowNs(), [this, shared, &committed](const absl::Status& status) {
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
  ASSIGN_OR_RETURN(std::optional<v1::Policy> policy, table_.Get(task, version, with_parameters));
  if (!policy.has_value()) {
    return absl::NotFoundError(version == 0
                                   ? absl::StrCat("no policy for ", DescribeTarget(task), " yet")
                                   : absl::StrCat("policy version ", version, " of ",
                                                  DescribeTarget(task), " not found"));
  }
  return *std::move(policy);
}

absl::StatusOr<std::vector<v1::Policy>> PolicyStore::List(const std::string& task, bool all_tasks) {
  return table_.List(task, all_tasks);
}

absl::StatusOr<storage::ImportanceWeightsRecord> PolicyStore::GetWeights(const std::string& task) {
  ASSIGN_OR_RETURN(std::optional<storage::ImportanceWeightsRecord> weights, table_.GetWeights(task));
  if (!weights.has_value()) {
    return absl::NotFoundError(absl::StrCat("no importance weights for task '", task,
                                            "' yet: run Adapt with the WEIGHTED method first"));
  }
  return *std::move(weights);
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
