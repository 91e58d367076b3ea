// Where the states that policies and importance weights see come from.
//
// A Dataset is D_train or D_test in memory: S (N x d, row n is s_n), the
// expert's actions, and for each row its episode, task and step, so that
// importance weights can be reported per training step and persisted across
// runs. Rows are in (episode id, step index) order.
//
// StateSource is the one interface through which jobs get states. Today's
// source reads steps recorded with feature-vector observations; the world
// model plugs image episodes in behind the same interface (states cached
// per world-model version).
#ifndef METAADAPT_SERVER_JOBS_DATASET_H_
#define METAADAPT_SERVER_JOBS_DATASET_H_

#include <cstdint>
#include <string>
#include <vector>

#include "absl/container/flat_hash_map.h"
#include "absl/status/statusor.h"
#include "common/learning/adapt.h"
#include "common/learning/eigen.h"
#include "server/storage/store.h"

namespace metaadapt::jobs {

// A step's identity that survives restarts: episodes.id << 24 | index.
inline int64_t StepKey(int64_t episode_id, int64_t index) { return (episode_id << 24) | index; }
inline int64_t StepKeyEpisode(int64_t key) { return key >> 24; }
inline int64_t StepKeyIndex(int64_t key) { return key & ((int64_t{1} << 24) - 1); }

struct Dataset {
  learning::MatrixRM S;             // N x d
  learning::VectorI actions;        // N, the expert's labels
  std::vector<int32_t> episode_of;  // N: index into episode_ids
  std::vector<int32_t> task_of;     // N: index into task_names
  std::vector<int64_t> row_keys;    // N: StepKey of each row
  std::vector<int64_t> episode_ids;  // episodes.id, one per distinct episode
  std::vector<int64_t> task_ids;     // tasks.id, one per task asked for
  std::vector<std::string> task_names;
  int64_t skipped_image_steps = 0;   // labelled steps whose states need the world model
  int state_dim = 0;

  int64_t size() const { return S.rows(); }
  // A view for the learning engine (valid while this Dataset lives).
  learning::Demonstrations View() const;
  // Reorders rows (and their ids) so that row i comes from old row order[i].
  void Permute(const std::vector<int64_t>& order);
};

// "3,5,8": the tasks' row ids, for SQL's IN (...).
std::string TaskIdList(const std::vector<storage::TaskRecord>& tasks);

// Fills a Dataset's rows in (episode, step) order into buffers sized once
// for n rows, keeping episode_ids and the per-row indices consistent.
class DatasetRows {
 public:
  // data's task_ids/task_names must list `tasks` (in order) already.
  DatasetRows(Dataset& data, int64_t n, int state_dim, const std::vector<storage::TaskRecord>& tasks);
  // One row: episodes.id, step index, the expert's label, tasks.id (one of
  // the tasks) and state_dim floats. At most n rows.
  void Add(int64_t episode, int64_t index, int32_t action, int64_t task_id, const void* state);
  int64_t size() const { return row_; }

 private:
  Dataset& data_;
  absl::flat_hash_map<int64_t, int32_t> task_index_;
  int64_t row_ = 0;
  int64_t last_episode_ = -1;
};

class StateSource {
 public:
  virtual ~StateSource() = default;
  // The labelled steps of `tasks`. INVALID_ARGUMENT if states disagree in
  // dimension (naming the episode).
  virtual absl::StatusOr<Dataset> Load(const std::vector<storage::TaskRecord>& tasks) = 0;
  // How many labelled steps of `tasks` it can provide (cheap; for the
  // FAILED_PRECONDITION checks of the RPCs).
  virtual absl::StatusOr<int64_t> Count(const std::vector<storage::TaskRecord>& tasks) = 0;
};

// States are the feature vectors clients recorded (obs_kind = features).
class FeatureStateSource : public StateSource {
 public:
  explicit FeatureStateSource(storage::Store* store) : store_(store) {}
  absl::StatusOr<Dataset> Load(const std::vector<storage::TaskRecord>& tasks) override;
  absl::StatusOr<int64_t> Count(const std::vector<storage::TaskRecord>& tasks) override;

 private:
  storage::Store* const store_;
};

}  // namespace metaadapt::jobs

#endif  // METAADAPT_SERVER_JOBS_DATASET_H_
