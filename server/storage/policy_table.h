// Versioned policies (schema v2, v4) and the importance weights of each test
// task (schema v2), which are written together: an adapted policy and the
// weights behind it appear in one transaction or not at all.
//
// Thread safety: thread safe (table.h).
#ifndef METAADAPT_SERVER_STORAGE_POLICY_TABLE_H_
#define METAADAPT_SERVER_STORAGE_POLICY_TABLE_H_

#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "metaadapt/v1/model.pb.h"
#include "server/storage/table.h"

namespace metaadapt::storage {

// A test task's importance weights as stored (one row per task: the latest
// WEIGHTED adaptation's). The logits p are per logit (sample, episode or
// task, by `sharing`); the rows are D_train's at that adaptation, in D_train's
// order (episodes.id, then step index).
struct ImportanceWeightsRecord {
  std::string task;  // the test task
  std::string job_id;
  int64_t policy_version = 0;  // set by PolicyTable::Insert
  v1::WeightSharing sharing = v1::WEIGHT_SHARING_PER_SAMPLE;
  std::vector<int64_t> logit_keys;  // per logit: step key, episodes.id or tasks.id
  std::vector<float> logits;        // p, one per logit
  std::vector<int64_t> row_keys;    // per D_train row: its step key (jobs/dataset.h)
  std::vector<float> row_logits;    // p of each row's logit
  std::vector<float> row_weights;   // P per row
};

// The stored columns of a task's importance weights.
struct ImportanceWeightsColumns {
  int64_t sharing = 0;
  absl::string_view logit_keys, logits, row_keys, row_logits, row_weights;
};

// The columns decoded and checked: every blob a whole number of values, the
// lengths agreeing (a logit per logit key, a logit and a weight per row),
// `sharing` a known value, every logit finite and every weight in [0, 1].
// DATA_LOSS naming the task and what is wrong. Fuzzed by
// tests/fuzz/weights_blob_fuzz.cc.
absl::StatusOr<ImportanceWeightsRecord> DecodeImportanceWeights(const std::string& task,
                                                                const ImportanceWeightsColumns& columns);

class PolicyTable : public Table {
 public:
  explicit PolicyTable(Store* store) : Table(store) {}

  // Inside one writer transaction: assigns policy's version (the task's
  // latest + 1) and create_time (now_ns), inserts it, and if `weights` is
  // given replaces the task's importance weights with it (policy_version
  // set to the new version). `done` runs on the writer thread after the
  // commit; the shared values are read there, not copied.
  void Insert(std::shared_ptr<v1::Policy> policy, std::shared_ptr<ImportanceWeightsRecord> weights,
              int64_t now_ns, Store::Done done);

  // version 0: the latest. nullopt if there is none.
  absl::StatusOr<std::optional<v1::Policy>> Get(const std::string& task, int64_t version,
                                                bool with_parameters);
  // Newest first per task, without parameters; all_tasks: every task's.
  absl::StatusOr<std::vector<v1::Policy>> List(const std::string& task, bool all_tasks);

  // The task's importance weights; nullopt if it has none.
  absl::StatusOr<std::optional<ImportanceWeightsRecord>> GetWeights(const std::string& task);
};

}  // namespace metaadapt::storage

#endif  // METAADAPT_SERVER_STORAGE_POLICY_TABLE_H_
