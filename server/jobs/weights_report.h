// GetImportanceWeights' content: a test task's stored importance weights
// (PAPER.md section 3), each row named by its episode and task, with the
// audit of learning::SummarizeWeights (ESS, P mass per task, the lowest-
// and highest-weighted rows; ties towards the lower row).
//
// Rows are in D_train's order at the adaptation that stored them
// (episodes.id, then step index). A row whose episode was deleted since
// keeps its step index, p and P, with an empty episode id and task; its
// mass counts under no task.
#ifndef METAADAPT_SERVER_JOBS_WEIGHTS_REPORT_H_
#define METAADAPT_SERVER_JOBS_WEIGHTS_REPORT_H_

#include <cstdint>
#include <string>
#include <utility>
#include <vector>

#include "absl/status/statusor.h"
#include "server/jobs/policy_store.h"
#include "server/storage/store.h"

namespace metaadapt::jobs {

struct WeightsRow {
  std::string episode_id;  // the client's id; empty if deleted
  std::string task;        // empty if deleted
  int64_t step_index = 0;
  float p = 0.0f;       // the row's logit (its group's when shared)
  float weight = 0.0f;  // P
};

struct WeightsReport {
  std::string job_id;
  int64_t policy_version = 0;
  int64_t samples = 0;  // rows of D_train
  double effective_sample_size = 0.0;
  std::vector<std::pair<std::string, double>> mass_per_task;  // by task name
  std::vector<WeightsRow> rows;     // the first `limit` rows (all if 0)
  std::vector<WeightsRow> lowest;   // lowest P first
  std::vector<WeightsRow> highest;  // highest P first
};

// NOT_FOUND if the task has no weights. audit_size: the lengths of lowest
// and highest (at most samples).
absl::StatusOr<WeightsReport> BuildWeightsReport(storage::Store& store, PolicyStore& policies,
                                                 const std::string& test_task, int64_t limit,
                                                 int audit_size);

}  // namespace metaadapt::jobs

#endif  // METAADAPT_SERVER_JOBS_WEIGHTS_REPORT_H_
