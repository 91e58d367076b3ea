// The labelled steps that D_train and D_test are read from (PAPER.md
// section 4): steps with an expert label, of given tasks, with their state
// either as recorded (feature-vector observations) or as cached under a
// world-model version (image steps, step_state_table.h).
//
// A scan is one read transaction (a plain BEGIN: the writer is never kept
// waiting, however long the scan): its row count and its rows see the same
// commit. Rows come in (episodes.id, step index) order. Task lists are
// bound as parameters, so the statement texts are the same for every list.
//
// Thread safety: thread safe (table.h).
#ifndef METAADAPT_SERVER_STORAGE_LABELLED_STEPS_H_
#define METAADAPT_SERVER_STORAGE_LABELLED_STEPS_H_

#include <cstdint>
#include <functional>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "server/storage/table.h"

namespace metaadapt::storage {

// One labelled step; the views are valid during the callback only.
struct LabelledStep {
  int64_t episode_id = 0;  // episodes.id
  int64_t index = 0;
  int32_t expert_action = 0;
  int64_t task_id = 0;     // tasks.id
  absl::string_view state;        // float32 values
  absl::string_view episode_key;  // the client's episode id
};

struct ScanSize {
  int64_t rows = 0;       // the rows that follow
  int state_dim = 0;
  // Feature scans: labelled image steps of the tasks, which have no
  // recorded state.
  int64_t skipped_image_steps = 0;
};

class LabelledSteps : public Table {
 public:
  explicit LabelledSteps(Store* store) : Table(store) {}

  using Begin = std::function<void(const ScanSize&)>;
  using Row = std::function<absl::Status(const LabelledStep&)>;

  // Labelled feature-vector steps of the tasks (tasks.id).
  absl::StatusOr<int64_t> CountFeatureSteps(const std::vector<int64_t>& task_ids);
  // `begin` once, then `row` per step; state_dim is the longest feature
  // vector's (INVALID_ARGUMENT, naming the episode, if one disagrees).
  absl::Status ScanFeatureSteps(const std::vector<int64_t>& task_ids, const Begin& begin,
                                const Row& row);

  // Labelled image steps of the tasks in episodes of width x height frames.
  absl::StatusOr<int64_t> CountImageSteps(const std::vector<int64_t>& task_ids, int width, int height);
  // The labelled steps of the tasks whose state is cached under `version`;
  // DATA_LOSS if a cached state is not state_dim floats.
  absl::Status ScanCachedStates(int64_t version, int state_dim, const std::vector<int64_t>& task_ids,
                                const Begin& begin, const Row& row);
};

}  // namespace metaadapt::storage

#endif  // METAADAPT_SERVER_STORAGE_LABELLED_STEPS_H_
