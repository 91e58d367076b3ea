#include "server/service/episode_registry.h"

#include <chrono>

#include "absl/strings/str_cat.h"
#include "common/status.h"
#include "common/time.h"
#include "google/protobuf/util/message_differencer.h"

namespace metaadapt::service {

v1::RecordAck EpisodeState::Ack() {
  v1::RecordAck ack;
  ack.set_episode_id(start.episode_id());
  ack.set_committed_steps(committed_steps);
  ack.set_committed_overrides(committed_overrides);
  ack.set_ended(ended);
  ack.set_known(true);
  return ack;
}

absl::StatusOr<std::shared_ptr<EpisodeState>> EpisodeRegistry::FindLocked(
    const std::string& episode_id) {
  if (auto it = live_.find(episode_id); it != live_.end()) {
    if (std::shared_ptr<EpisodeState> state = it->second.lock()) return state;
    live_.erase(it);
  }
  ASSIGN_OR_RETURN(std::optional<storage::EpisodeSnapshot> snapshot, store_->LoadEpisode(episode_id));
  if (!snapshot.has_value()) return std::shared_ptr<EpisodeState>();
  auto state = std::make_shared<EpisodeState>(snapshot->id, std::move(snapshot->task),
                                              std::move(snapshot->start));
  {
    absl::MutexLock lock(&state->mu);
    state->shape = snapshot->shape;
    state->hashes = std::move(snapshot->step_hashes);
    state->committed_steps = static_cast<int64_t>(state->hashes.size());
    state->overrides = std::move(snapshot->overrides);
    state->committed_overrides = static_cast<int64_t>(state->overrides.size());
    state->end_accepted = state->ended = snapshot->ended;
  }
  live_[episode_id] = state;
  return state;
}

absl::StatusOr<std::shared_ptr<EpisodeState>> EpisodeRegistry::Find(const std::string& episode_id) {
  absl::MutexLock lock(&mu_);
  return FindLocked(episode_id);
}

absl::Status SameStart(const v1::EpisodeStart& existing, const v1::EpisodeStart& request, bool name_task) {
  auto mismatch = [&](absl::string_view field, auto have, auto want) {
    return absl::AlreadyExistsError(absl::StrCat(
        "start.episode_id: episode '", request.episode_id(), "' already exists with ", field, " ",
        have, "; this start says ", want, " (use a new episode id)"));
  };
  if (existing.task() != request.task()) {
    // A caller bound to tasks is not told the name of another.
    if (!name_task) {
      return absl::AlreadyExistsError(absl::StrCat("start.episode_id: episode '", request.episode_id(),
                                                   "' already exists with another task; this start says '",
                                                   request.task(), "' (use a new episode id)"));
    }
    return mismatch("task", absl::StrCat("'", existing.task(), "'"),
                    absl::StrCat("'", request.task(), "'"));
  }
  if (existing.trial() != request.trial()) return mismatch("trial", existing.trial(), request.trial());
  if (existing.source() != request.source()) {
    return mismatch("source", v1::Source_Name(existing.source()), v1::Source_Name(request.source()));
  }
  if (existing.policy_version() != request.policy_version()) {
    return mismatch("policy_version", existing.policy_version(), request.policy_version());
  }
  v1::EpisodeStart a, b;
  *a.mutable_labels() = existing.labels();
  *b.mutable_labels() = request.labels();
  if (!google::protobuf::util::MessageDifferencer::Equals(a, b)) {
    return mismatch("labels", "that differ", "others");
  }
  return absl::OkStatus();
}

absl::StatusOr<EpisodeRegistry::Opened> EpisodeRegistry::Open(const v1::EpisodeStart& start,
                                                              const MakeDone& make_done, bool name_task) {
  ASSIGN_OR_RETURN(storage::TaskRecord task, store_->FindTask(start.task()));
  absl::MutexLock lock(&mu_);
  ASSIGN_OR_RETURN(std::shared_ptr<EpisodeState> state, FindLocked(start.episode_id()));
  if (state != nullptr) {
    RETURN_IF_ERROR(SameStart(state->start, start, name_task));
    absl::MutexLock state_lock(&state->mu);
    if (state->deleting) {
      return absl::UnavailableError(absl::StrCat(
          "start.episode_id: episode '", start.episode_id(), "' is being deleted; retry"));
    }
    ++state->open_streams;
    return Opened{std::move(state), false};
  }
  state = std::make_shared<EpisodeState>(store_->AllocateEpisodeId(), task, start);
  {
    absl::MutexLock state_lock(&state->mu);
    state->open_streams = 1;
  }
  live_[start.episode_id()] = state;
  storage::EpisodeRow row;
  row.id = state->id;
  row.task_id = task.id;
  row.start = start;
  row.start_time_ns = NowNs();
  store_->InsertEpisode(std::move(row), make_done(state));
  return Opened{std::move(state), true};
}

void EpisodeRegistry::Delete(const std::string& episode_id,
                             std::function<void(absl::StatusOr<v1::DeleteEpisodeResponse>)> done) {
  std::shared_ptr<EpisodeState> state;
  {
    absl::MutexLock lock(&mu_);
    absl::StatusOr<std::shared_ptr<EpisodeState>> found = FindLocked(episode_id);
    if (!found.ok()) return done(found.status());
    state = *std::move(found);
    if (state == nullptr) {
      return done(absl::NotFoundError(absl::StrCat("episode '", episode_id, "' not found")));
    }
    absl::MutexLock state_lock(&state->mu);
    if (state->open_streams > 0 && !state->end_accepted) {
      return done(absl::FailedPreconditionError(absl::StrCat(
          "episode '", episode_id,
          "' is being recorded by an open Record stream; send its EpisodeEnd or close the stream "
          "first")));
    }
    if (state->deleting) {
      return done(absl::FailedPreconditionError(
          absl::StrCat("episode '", episode_id, "' is already being deleted")));
    }
    state->deleting = true;
  }
  store_->DeleteEpisode(state->id, [this, state, done = std::move(done)](
                                       absl::StatusOr<std::pair<int64_t, int64_t>> counts) {
    {
      absl::MutexLock lock(&mu_);
      auto it = live_.find(state->start.episode_id());
      if (it != live_.end() && it->second.lock() == state) live_.erase(it);
    }
    if (!counts.ok()) {
      absl::MutexLock state_lock(&state->mu);
      state->deleting = false;
      return done(counts.status());
    }
    {
      absl::MutexLock state_lock(&state->mu);
      // Any stream still holding it must not write.
      state->poison = absl::UnavailableError(absl::StrCat(
          "episode '", state->start.episode_id(), "' was deleted while a stream wrote it; a new start records it anew"));
    }
    v1::DeleteEpisodeResponse response;
    response.set_deleted_steps(counts->first);
    response.set_deleted_overrides(counts->second);
    done(response);
  });
}

void EpisodeRegistry::Evict(const std::shared_ptr<EpisodeState>& state) {
  absl::MutexLock lock(&mu_);
  auto it = live_.find(state->start.episode_id());
  if (it != live_.end() && it->second.lock() == state) live_.erase(it);
}

}  // namespace metaadapt::service
