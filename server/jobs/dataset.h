// Where the states that policies and importance weights see come from.
//
// A Dataset is D_train or D_test in memory: S (N x d, row n is s_n), the
// expert's actions, and for each row its episode, task and step, so that
// importance weights can be reported per training step and persisted across
// runs. Rows are in (episode id, step index) order.
//
// StateSource is the one interface through which jobs get states:
// FeatureStateSource reads steps recorded with feature-vector observations,
// WorldModelStateSource (state_cache.h) the states a world-model version
// gives image steps.
#ifndef METAADAPT_SERVER_JOBS_DATASET_H_
#define METAADAPT_SERVER_JOBS_DATASET_H_

#include <cstdint>
#include <string>
#include <vector>

#include "absl/container/flat_hash_map.h"
#include "absl/status/statusor.h"
#include "common/learning/adapt.h"
#include "common/learning/eigen.h"
#include "server/storage/labelled_steps.h"
#include "server/storage/store.h"

namespace metaadapt::jobs {

using storage::StepKey;
using storage::StepKeyEpisode;
using storage::StepKeyIndex;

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

// The tasks' row ids (tasks.id), in order.
std::vector<int64_t> TaskIds(const std::vector<storage::TaskRecord>& tasks);

// Fills a Dataset's rows in (episode, step) order into buffers sized once
// for n rows, keeping episode_ids and the per-row indices consistent.
class DatasetRows {
 public:
  // data's task_ids/task_names must list `tasks` (in order) already.
  DatasetRows(Dataset& data, int64_t n, int state_dim, const std::vector<storage::TaskRecord>& tasks);
  // One row (state: state_dim floats; task_id one of the tasks). At most
  // n rows.
  void Add(const storage::LabelledStep& step);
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

// States are the feature vectors clients recorded (ObsKind::kFeatures).
class FeatureStateSource : public StateSource {
 public:
  explicit FeatureStateSource(storage::Store* store) : steps_(store) {}
  absl::StatusOr<Dataset> Load(const std::vector<storage::TaskRecord>& tasks) override;
  absl::StatusOr<int64_t> Count(const std::vector<storage::TaskRecord>& tasks) override;

 private:
  storage::LabelledSteps steps_;
};

}  // namespace metaadapt::jobs

#endif  // METAADAPT_SERVER_JOBS_DATASET_H_
