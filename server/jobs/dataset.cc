#include "server/jobs/dataset.h"

#include <cstring>
#include <optional>

#include "absl/container/flat_hash_map.h"
#include "absl/strings/str_cat.h"
#include "common/status.h"

namespace metaadapt::jobs {
std::vector<int64_t> TaskIds(const std::vector<storage::TaskRecord>& tasks) {
  std::vector<int64_t> ids;
  ids.reserve(tasks.size());
  for (const storage::TaskRecord& t : tasks) ids.push_back(t.id);
  return ids;
}

DatasetRows::DatasetRows(Dataset& data, int64_t n, int state_dim,
                         const std::vector<storage::TaskRecord>& tasks)
    : data_(data) {
  for (size_t i = 0; i < tasks.size(); ++i) task_index_[tasks[i].id] = static_cast<int32_t>(i);
  data_.state_dim = state_dim;
  // Preallocated once: nothing per row but the copy into S.
  data_.S.resize(n, state_dim);
  data_.actions.resize(n);
  data_.episode_of.resize(n);
  data_.task_of.resize(n);
  data_.row_keys.resize(n);
}

void DatasetRows::Add(const storage::LabelledStep& step) {
  if (step.episode_id != last_episode_) {
    data_.episode_ids.push_back(step.episode_id);
    last_episode_ = step.episode_id;
  }
  std::memcpy(data_.S.row(row_).data(), step.state.data(), sizeof(float) * data_.state_dim);
  data_.actions[row_] = step.expert_action;
  data_.episode_of[row_] = static_cast<int32_t>(data_.episode_ids.size() - 1);
  data_.task_of[row_] = task_index_.at(step.task_id);
  data_.row_keys[row_] = StepKey(step.episode_id, step.index);
  ++row_;
}

learning::Demonstrations Dataset::View() const {
  learning::Demonstrations view;
  view.states = S.data();
  view.actions = actions.data();
  view.episode_ids = episode_of.data();
  view.task_ids = task_of.data();
  view.size = S.rows();
  view.state_dim = state_dim;
  return view;
}

void Dataset::Permute(const std::vector<int64_t>& order) {
  learning::MatrixRM s(S.rows(), S.cols());
  learning::VectorI a(actions.size());
  std::vector<int32_t> e(order.size()), t(order.size());
  std::vector<int64_t> k(order.size());
  for (size_t i = 0; i < order.size(); ++i) {
    s.row(static_cast<int64_t>(i)) = S.row(order[i]);
    a[static_cast<int64_t>(i)] = actions[order[i]];
    e[i] = episode_of[order[i]];
    t[i] = task_of[order[i]];
    k[i] = row_keys[order[i]];
  }
  S = std::move(s);
  actions = std::move(a);
  episode_of = std::move(e);
  task_of = std::move(t);
  row_keys = std::move(k);
}

absl::StatusOr<int64_t> FeatureStateSource::Count(const std::vector<storage::TaskRecord>& tasks) {
  if (tasks.empty()) return 0;
  return steps_.CountFeatureSteps(TaskIds(tasks));
}

absl::StatusOr<Dataset> FeatureStateSource::Load(const std::vector<storage::TaskRecord>& tasks) {
  Dataset data;
  for (const storage::TaskRecord& t : tasks) {
    data.task_ids.push_back(t.id);
    data.task_names.push_back(t.task.name());
  }
  if (tasks.empty()) return data;
  std::optional<DatasetRows> rows;
  RETURN_IF_ERROR(steps_.ScanFeatureSteps(
      data.task_ids,
      [&](const storage::ScanSize& size) {
        data.skipped_image_steps = size.skipped_image_steps;
        rows.emplace(data, size.rows, size.state_dim, tasks);
      },
      [&](const storage::LabelledStep& step) {
        rows->Add(step);
        return absl::OkStatus();
      }));
  return data;
}

}  // namespace metaadapt::jobs
