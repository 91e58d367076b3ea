// Versioned policies in SQLite, and the push side of WatchPolicy.
//
// Publish() assigns the next version of a task (the global theta* is task
// "") inside the writer's transaction, together with any extra write the
// job needs to land atomically with it (the task's importance weights), so
// that a policy and the weights behind it appear together or not at all.
// Watchers hear of a version only after it is committed.
//
// Thread safety: all methods are thread safe.
#ifndef METAADAPT_SERVER_JOBS_POLICY_STORE_H_
#define METAADAPT_SERVER_JOBS_POLICY_STORE_H_

#include <functional>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "absl/base/thread_annotations.h"
#include "absl/status/statusor.h"
#include "absl/synchronization/mutex.h"
#include "metaadapt/v1/model.pb.h"
#include "server/storage/policy_table.h"
#include "server/storage/store.h"

namespace metaadapt::jobs {

class PolicyStore {
 public:
  explicit PolicyStore(storage::Store* store) : table_(store) {}

  // Blocks until committed; returns the version. `weights` (may be null)
  // become the task's importance weights in the same transaction, tagged
  // with the version assigned.
  absl::StatusOr<int64_t> Publish(v1::Policy policy,
                                  std::shared_ptr<storage::ImportanceWeightsRecord> weights)
      ABSL_LOCKS_EXCLUDED(mu_);

  // version 0: the latest. NOT_FOUND names the task and version.
  absl::StatusOr<v1::Policy> Get(const std::string& task, int64_t version, bool with_parameters);
  // Newest first, without parameters; all_tasks: every task's.
  absl::StatusOr<std::vector<v1::Policy>> List(const std::string& task, bool all_tasks);

  // The importance weights of a test task; NOT_FOUND if it has none.
  absl::StatusOr<storage::ImportanceWeightsRecord> GetWeights(const std::string& task);

  // Calls `on_policy` with every version of `task` published from now on
  // (on the writer thread: it must be quick). Returns a token for Unwatch.
  int64_t Watch(const std::string& task, std::function<void(const v1::Policy&)> on_policy)
      ABSL_LOCKS_EXCLUDED(mu_);
  void Unwatch(int64_t token) ABSL_LOCKS_EXCLUDED(mu_);

 private:
  storage::PolicyTable table_;
  absl::Mutex mu_;  // guards the watchers
  int64_t next_token_ ABSL_GUARDED_BY(mu_) = 1;
  std::map<int64_t, std::pair<std::string, std::function<void(const v1::Policy&)>>> watchers_
      ABSL_GUARDED_BY(mu_);
};

// Human-readable target: "the global policy" or "task 'x'".
std::string DescribeTarget(const std::string& task);

}  // namespace metaadapt::jobs

#endif  // METAADAPT_SERVER_JOBS_POLICY_STORE_H_
