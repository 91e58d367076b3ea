#include "server/jobs/weights_report.h"

#include <algorithm>

#include "absl/container/flat_hash_map.h"
#include "common/learning/importance_weights.h"
#include "common/status.h"
#include "server/jobs/dataset.h"

namespace metaadapt::jobs {

absl::StatusOr<WeightsReport> BuildWeightsReport(storage::Store& store, PolicyStore& policies,
                                                 const std::string& test_task, int64_t limit,
                                                 int audit_size) {
  ASSIGN_OR_RETURN(storage::ImportanceWeightsRecord w, policies.GetWeights(test_task));
  const int64_t n = static_cast<int64_t>(w.row_keys.size());
  // The episodes the rows come from (not every episode in the file).
  std::vector<int64_t> episode_ids;
  for (int64_t key : w.row_keys) {
    const int64_t e = StepKeyEpisode(key);
    if (episode_ids.empty() || episode_ids.back() != e) episode_ids.push_back(e);
  }
  ASSIGN_OR_RETURN(auto names, store.EpisodeNames(episode_ids));
  // Task indices for SummarizeWeights' mass; -1: deleted episode.
  std::vector<std::string> task_names;
  absl::flat_hash_map<std::string, int32_t> task_index;
  std::vector<int32_t> task_of(n, -1);
  for (int64_t i = 0; i < n; ++i) {
    auto it = names.find(StepKeyEpisode(w.row_keys[i]));
    if (it == names.end()) continue;
    auto [t, inserted] = task_index.try_emplace(it->second.task, static_cast<int32_t>(task_names.size()));
    if (inserted) task_names.push_back(it->second.task);
    task_of[i] = t->second;
  }
  const learning::WeightsSummary summary = learning::SummarizeWeights(
      Eigen::Map<const learning::VectorF>(w.row_weights.data(), n), task_of.data(), nullptr,
      std::max(audit_size, 0));

  auto row = [&](int64_t i) {
    WeightsRow r;
    if (auto it = names.find(StepKeyEpisode(w.row_keys[i])); it != names.end()) {
      r.episode_id = it->second.key;
      r.task = it->second.task;
    }
    r.step_index = StepKeyIndex(w.row_keys[i]);
    r.p = w.row_logits[i];
    r.weight = w.row_weights[i];
    return r;
  };
  WeightsReport report;
  report.job_id = w.job_id;
  report.policy_version = w.policy_version;
  report.samples = n;
  report.effective_sample_size = summary.effective_sample_size;
  for (size_t t = 0; t < task_names.size(); ++t) {
    report.mass_per_task.emplace_back(task_names[t], t < summary.mass_per_task.size() ? summary.mass_per_task[t] : 0.0);
  }
  const int64_t rows = limit > 0 ? std::min(n, limit) : n;
  report.rows.reserve(rows);
  for (int64_t i = 0; i < rows; ++i) report.rows.push_back(row(i));
  for (int64_t i : summary.lowest) report.lowest.push_back(row(i));
  for (int64_t i : summary.highest) report.highest.push_back(row(i));
  return report;
}

}  // namespace metaadapt::jobs
