#include "server/service/record_session.h"

#include <algorithm>

#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "common/hash.h"
#include "common/status.h"

namespace metaadapt::service {
namespace {

bool IdChar(char c, bool allow_colon) {
  return absl::ascii_isalnum(c) || c == '.' || c == '_' || c == '-' || (allow_colon && c == ':');
}

absl::Status ValidateName(absl::string_view field, absl::string_view what, absl::string_view value,
                          bool allow_colon) {
  if (value.empty()) return absl::InvalidArgumentError(absl::StrCat(field, ": empty"));
  if (value.size() > 128) {
    return absl::InvalidArgumentError(
        absl::StrCat(field, ": ", value.size(), " characters; at most 128"));
  }
  for (char c : value) {
    if (!IdChar(c, allow_colon)) {
      return absl::InvalidArgumentError(absl::StrCat(
          field, ": '", value.substr(0, 64), "' is not a valid ", what, " (use [A-Za-z0-9._",
          allow_colon ? ":" : "", "-])"));
    }
  }
  return absl::OkStatus();
}

// The content of a step, everything but its episode and index.
uint64_t StepContentHash(const v1::Step& step) {
  HashBuilder h;
  h.Add(step.timestamp_ns());
  const v1::Observation& obs = step.observation();
  h.Add(int64_t{obs.kind_case()});
  if (obs.has_image()) {
    h.Add(int64_t{obs.image().encoding()}).Add(int64_t{obs.image().width()})
        .Add(int64_t{obs.image().height()}).Add(obs.image().data());
  } else if (obs.has_features()) {
    const auto& values = obs.features().values();
    h.Add(absl::string_view(reinterpret_cast<const char*>(values.data()),
                           values.size() * sizeof(float)));
  }
  h.Add(step.has_expert_action() ? int64_t{step.expert_action()} : int64_t{-1} << 40);
  h.Add(step.has_agent_action() ? int64_t{step.agent_action()} : int64_t{-1} << 40);
  h.Add(int64_t{step.expert_in_control()});
  return h.Finish();
}

}  // namespace

absl::Status ValidateLabels(absl::string_view field,
                            const google::protobuf::Map<std::string, std::string>& labels,
                            const RecordLimits& limits) {
  if (static_cast<int>(labels.size()) > limits.max_labels) {
    return absl::InvalidArgumentError(
        absl::StrCat(field, ": ", labels.size(), " labels; at most ", limits.max_labels));
  }
  for (const auto& [key, value] : labels) {
    if (key.empty() || static_cast<int>(key.size() + value.size()) > limits.max_label_bytes) {
      return absl::InvalidArgumentError(absl::StrCat(
          field, "[\"", key.substr(0, 64), "\"]: keys must be non-empty and key plus value at most ",
          limits.max_label_bytes, " bytes"));
    }
  }
  return absl::OkStatus();
}

namespace {

absl::Status ValidateAction(absl::string_view field, int32_t action, const EpisodeState& state,
                            int64_t index) {
  const int32_t count = state.task.task.action_count();
  if (action < 0 || action >= count) {
    return absl::InvalidArgumentError(absl::StrCat(
        "step ", index, " of episode '", state.start.episode_id(), "': ", field, " ", action,
        " is outside [0, ", count, ") of task '", state.task.task.name(), "'"));
  }
  return absl::OkStatus();
}

storage::ObsKind KindOf(v1::ImageEncoding encoding) {
  switch (encoding) {
    case v1::IMAGE_ENCODING_JPEG: return storage::ObsKind::kJpeg;
    case v1::IMAGE_ENCODING_RAW_RGB8: return storage::ObsKind::kRawRgb8;
    default: return storage::ObsKind::kPng;
  }
}

std::string DescribeShape(const storage::EpisodeShape& shape) {
  if (shape.kind == storage::ObsKind::kFeatures) {
    return absl::StrCat("feature vectors of dimension ", shape.feature_dim);
  }
  return absl::StrCat(shape.width, "x", shape.height, "x", shape.channels, " images");
}

// How a failed queued write ends the stream. A full disk (SQLITE_FULL) is
// RESOURCE_EXHAUSTED, gRPC's code for a file system out of space: retrying
// at once cannot help, freeing space can. Anything else (an episode
// deleted meanwhile, a busy file) is UNAVAILABLE: reconnect and resume. In
// both the acks count what is stored.
absl::Status WriteFailure(const std::string& episode_id, const absl::Status& status) {
  if (status.code() == absl::StatusCode::kResourceExhausted) {
    return absl::ResourceExhaustedError(absl::StrCat(
        "episode '", episode_id, "': not stored, the server's database is out of space (", status.message(),
        "); the acks count what is stored: resend the rest once the operator has freed space"));
  }
  return Annotate(absl::UnavailableError(status.message()), absl::StrCat("episode '", episode_id, "': write failed"));
}

}  // namespace

absl::Status ValidateEpisodeId(absl::string_view field, absl::string_view episode_id) {
  return ValidateName(field, "episode id", episode_id, /*allow_colon=*/true);
}

absl::Status ValidateTaskName(absl::string_view field, absl::string_view name) {
  return ValidateName(field, "task name", name, /*allow_colon=*/false);
}

RecordSession::~RecordSession() { Close(); }

void RecordSession::SetSink(Sink* sink) {
  absl::MutexLock lock(&mu_);
  sink_ = sink;
}

void RecordSession::Report(const absl::Status& status) {
  absl::MutexLock lock(&mu_);
  if (sink_ == nullptr) return;
  if (!status.ok()) sink_->OnFailed(status);
  sink_->OnProgress();
}

void RecordSession::Close() {
  absl::MutexLock lock(&apply_mu_);
  CloseLocked();
}

void RecordSession::CloseLocked() {
  if (closed_) return;
  closed_ = true;
  for (auto& [id, state] : open_) {
    absl::MutexLock lock(&state->mu);
    --state->open_streams;
  }
  open_.clear();
  // Requests that are prevalidated but not yet applied will not be.
  in_flight_.fetch_sub(static_cast<int>(ready_.size()));
  ready_.clear();
}

RecordSession::Checked RecordSession::Prevalidate(const v1::Step& step) const {
  Checked checked;
  checked.hash = StepContentHash(step);
  const v1::Observation& obs = step.observation();
  if (obs.has_image()) {
    absl::StatusOr<ImageShape> image = ValidateImage(obs.image(), limits_.image);
    if (!image.ok()) {
      checked.status = image.status();
      return checked;
    }
    checked.shape.kind = KindOf(obs.image().encoding());
    checked.shape.width = image->width;
    checked.shape.height = image->height;
    checked.shape.channels = image->channels;
  } else if (obs.has_features()) {
    checked.status = ValidateFeatures(obs.features());
    if (checked.status.ok() && obs.features().values_size() > limits_.max_feature_dim) {
      checked.status = absl::InvalidArgumentError(absl::StrCat(
          "observation.features has ", obs.features().values_size(), " values; at most ",
          limits_.max_feature_dim));
    }
    checked.shape.kind = storage::ObsKind::kFeatures;
    checked.shape.feature_dim = obs.features().values_size();
  } else {
    checked.status = absl::InvalidArgumentError("observation: empty; set image or features");
  }
  return checked;
}

absl::Status RecordSession::Handle(const v1::RecordRequest& request) {
  std::vector<Checked> checked;
  if (request.has_step()) checked.push_back(Prevalidate(request.step()));
  for (const v1::Step& step : request.steps().steps()) checked.push_back(Prevalidate(step));
  absl::MutexLock lock(&apply_mu_);
  if (closed_) return absl::FailedPreconditionError("the stream is closed");
  return Apply(request, checked);
}

void RecordSession::Submit(std::unique_ptr<v1::RecordRequest> request) {
  auto job = std::make_shared<Job>();
  job->seq = next_seq_++;
  in_flight_.fetch_add(1);
  const int steps = request->has_step() ? 1 : request->steps().steps_size();
  job->request = std::move(request);
  job->checked.resize(steps);
  // Chunks of a StepBatch decode in parallel; small requests in one task.
  constexpr int kStepsPerChunk = 64;
  const int chunks = std::max(1, (steps + kStepsPerChunk - 1) / kStepsPerChunk);
  job->chunks_left.store(chunks);
  for (int c = 0; c < chunks; ++c) {
    auto task = [self = shared_from_this(), job, c, steps] {
      const v1::RecordRequest& r = *job->request;
      const int end = std::min(steps, (c + 1) * kStepsPerChunk);
      for (int i = c * kStepsPerChunk; i < end; ++i) {
        job->checked[i] = self->Prevalidate(r.has_step() ? r.step() : r.steps().steps(i));
      }
      if (job->chunks_left.fetch_sub(1) == 1) self->Prevalidated(job);
    };
    if (pool_ != nullptr) {
      pool_->Schedule(std::move(task));
    } else {
      task();
    }
  }
}

void RecordSession::SubmitClose() {
  auto job = std::make_shared<Job>();
  job->seq = next_seq_++;
  in_flight_.fetch_add(1);
  if (pool_ != nullptr) {
    pool_->Schedule([self = shared_from_this(), job] { self->Prevalidated(job); });
  } else {
    Prevalidated(job);
  }
}

void RecordSession::Prevalidated(std::shared_ptr<Job> job) {
  absl::Status failure;
  {
    absl::MutexLock lock(&apply_mu_);
    if (closed_) {
      in_flight_.fetch_sub(1);
    } else {
      ready_[job->seq] = std::move(job);
      // Apply every request that is next in line; the thread that completes
      // the head of the line applies those queued behind it too.
      while (!ready_.empty() && ready_.begin()->first == next_apply_) {
        std::shared_ptr<Job> next = std::move(ready_.begin()->second);
        ready_.erase(ready_.begin());
        ++next_apply_;
        if (!failed_) {
          if (next->request == nullptr) {
            CloseLocked();
          } else {
            absl::Status status = Apply(*next->request, next->checked);
            if (!status.ok()) {
              failed_ = true;
              failure = status;
              // Stays counted in flight until the failure is reported, so
              // that the stream cannot finish OK in between.
              continue;
            }
          }
        }
        in_flight_.fetch_sub(1);
        if (closed_) break;
      }
      if (failed_) CloseLocked();
    }
  }
  Report(failure);
  if (!failure.ok()) {
    in_flight_.fetch_sub(1);
    Report(absl::OkStatus());  // progress: the sink may finish now
  }
}

absl::Status RecordSession::Apply(const v1::RecordRequest& request,
                                  const std::vector<Checked>& checked) {
  switch (request.kind_case()) {
    case v1::RecordRequest::kStart: return ApplyStart(request.start());
    case v1::RecordRequest::kStep: return ApplySteps({&request.step()}, checked);
    case v1::RecordRequest::kSteps: {
      if (request.steps().steps_size() == 0) {
        return absl::InvalidArgumentError("steps: empty StepBatch");
      }
      std::vector<const v1::Step*> steps(request.steps().steps_size());
      for (int i = 0; i < request.steps().steps_size(); ++i) steps[i] = &request.steps().steps(i);
      return ApplySteps(steps, checked);
    }
    case v1::RecordRequest::kOverrideEvent: return ApplyOverride(request.override_event());
    case v1::RecordRequest::kEnd: return ApplyEnd(request.end());
    case v1::RecordRequest::kQuery: return ApplyQuery(request.query());
    case v1::RecordRequest::KIND_NOT_SET: break;
  }
  return absl::InvalidArgumentError(
      "request: empty RecordRequest; set one of start, step, steps, override_event, end, query");
}

storage::Store::Done RecordSession::AfterWrite(std::shared_ptr<EpisodeState> state,
                                               std::function<void(EpisodeState&)> commit) {
  pending_.fetch_add(1);
  return [self = shared_from_this(), state = std::move(state),
          commit = std::move(commit)](const absl::Status& status) {
    self->Completed(state, status, commit);
  };
}

void RecordSession::Completed(const std::shared_ptr<EpisodeState>& state, const absl::Status& status,
                              const std::function<void(EpisodeState&)>& commit) {
  v1::RecordAck ack;
  const absl::Status failure =
      status.ok() ? absl::OkStatus() : WriteFailure(state->start.episode_id(), status);
  {
    absl::MutexLock lock(&state->mu);
    if (status.ok()) {
      if (commit) commit(*state);
    } else if (state->poison.ok()) {
      state->poison = failure;
    }
    ack = state->Ack();
  }
  if (!status.ok()) registry_->Evict(state);
  // The ack reaches the sink before pending_ drops, so that a sink deciding
  // whether it may finish always sees either a pending write or the ack.
  absl::MutexLock lock(&mu_);
  if (sink_ != nullptr) {
    if (status.ok()) {
      sink_->OnAck(ack);
    } else {
      sink_->OnFailed(failure);
    }
  }
  pending_.fetch_sub(1);
  if (sink_ != nullptr) sink_->OnProgress();
}

void RecordSession::QueueUnknownAck(const std::string& episode_id) {
  pending_.fetch_add(1);
  store_->AfterQueuedWrites([self = shared_from_this(), episode_id](const absl::Status&) {
    v1::RecordAck ack;
    ack.set_episode_id(episode_id);
    ack.set_known(false);
    absl::MutexLock lock(&self->mu_);
    if (self->sink_ != nullptr) self->sink_->OnAck(ack);
    self->pending_.fetch_sub(1);
    if (self->sink_ != nullptr) self->sink_->OnProgress();
  });
}

absl::StatusOr<std::shared_ptr<EpisodeState>> RecordSession::OpenEpisode(
    const std::string& field, const std::string& episode_id) {
  RETURN_IF_ERROR(ValidateEpisodeId(field, episode_id));
  auto it = open_.find(episode_id);
  if (it == open_.end()) {
    return absl::FailedPreconditionError(absl::StrCat(
        field, ": episode '", episode_id,
        "' was not started on this stream; send its EpisodeStart first"));
  }
  return it->second;
}

absl::Status RecordSession::ApplyStart(const v1::EpisodeStart& start) {
  RETURN_IF_ERROR(ValidateEpisodeId("start.episode_id", start.episode_id()));
  RETURN_IF_ERROR(ValidateTaskName("start.task", start.task()));
  if (start.source() != v1::SOURCE_EXPERT && start.source() != v1::SOURCE_AGENT &&
      start.source() != v1::SOURCE_HUMAN) {
    return absl::InvalidArgumentError(
        absl::StrCat("start.source: must be SOURCE_EXPERT, SOURCE_AGENT or SOURCE_HUMAN (episode '",
                     start.episode_id(), "')"));
  }
  if (start.trial() < 0) {
    return absl::InvalidArgumentError(absl::StrCat("start.trial: ", start.trial(), " is negative"));
  }
  if (start.policy_version() < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("start.policy_version: ", start.policy_version(), " is negative"));
  }
  RETURN_IF_ERROR(ValidateLabels("start.labels", start.labels(), limits_));

  if (auto it = open_.find(start.episode_id()); it != open_.end()) {
    // Started again on the same stream: allowed if identical (a client that
    // re-sends its start to learn the resume point), refused with the answer
    // a new stream would get otherwise.
    if (absl::Status same = SameStart(it->second->start, start); !same.ok()) {
      return Annotate(same, absl::StrCat("start of episode '", start.episode_id(), "'"));
    }
    store_->AfterQueuedWrites(AfterWrite(it->second, nullptr));
    return absl::OkStatus();
  }
  if (open_unended_ >= limits_.max_open_episodes_per_stream) {
    return absl::ResourceExhaustedError(absl::StrCat(
        "start of episode '", start.episode_id(), "': this stream already has ", open_unended_,
        " episodes started and not ended (--max_open_episodes_per_stream=", limits_.max_open_episodes_per_stream,
        "); end one first"));
  }
  absl::StatusOr<EpisodeRegistry::Opened> opened = registry_->Open(
      start, [this](std::shared_ptr<EpisodeState> state) { return AfterWrite(std::move(state), nullptr); },
      /*name_task=*/bound_tasks_.empty());
  if (!opened.ok()) {
    return Annotate(opened.status(), absl::StrCat("start of episode '", start.episode_id(), "'"));
  }
  if (!opened->created) store_->AfterQueuedWrites(AfterWrite(opened->state, nullptr));
  {
    absl::MutexLock lock(&opened->state->mu);
    if (!opened->state->end_accepted) ++open_unended_;
  }
  open_[start.episode_id()] = opened->state;
  return absl::OkStatus();
}

absl::Status RecordSession::ApplySteps(const std::vector<const v1::Step*>& steps,
                                       const std::vector<Checked>& checked) {
  // New steps are queued as groups, one per run of steps of one episode,
  // each with one completion callback: the writer usually commits a group
  // in one transaction, and acks it once instead of step by step. Steps
  // before a refused one still go.
  std::vector<storage::StepRow> rows;
  std::shared_ptr<EpisodeState> group_state;
  auto flush = [&] {
    if (rows.empty()) return;
    const int64_t last = rows.back().index;
    store_->InsertSteps(std::move(rows), AfterWrite(group_state, [last](EpisodeState& s) {
                          s.mu.AssertHeld();  // Completed runs commit callbacks under s.mu
                          s.committed_steps = std::max(s.committed_steps, last + 1);
                        }));
    rows.clear();
  };
  absl::Status status;
  for (size_t i = 0; i < steps.size(); ++i) {
    std::shared_ptr<EpisodeState> state;
    storage::StepRow row;
    status = ApplyStep(*steps[i], checked[i], &state, &row);
    if (!status.ok()) break;
    if (state != group_state) {
      flush();
      group_state = state;
    }
    if (row.episode_id == 0) {  // an identical resend: nothing to store, but an ack
      flush();
      store_->AfterQueuedWrites(AfterWrite(state, nullptr));
      continue;
    }
    rows.push_back(std::move(row));
  }
  flush();
  return status;
}

absl::Status RecordSession::ApplyStep(const v1::Step& step, const Checked& checked,
                                      std::shared_ptr<EpisodeState>* state_out,
                                      storage::StepRow* row) {
  ASSIGN_OR_RETURN(std::shared_ptr<EpisodeState> state,
                   OpenEpisode("step.episode_id", step.episode_id()));
  *state_out = state;
  const int64_t index = step.index();
  const std::string& id = step.episode_id();
  auto where = [&] { return absl::StrCat("step ", index, " of episode '", id, "'"); };
  if (index < 0) {
    return absl::InvalidArgumentError(absl::StrCat("step.index: ", index, " is negative (episode '",
                                                   id, "')"));
  }
  if (index > storage::kMaxStepIndex) {
    // Steps are keyed by (episode, index) in 24 bits wherever weights refer
    // to them (storage/types.h).
    return absl::InvalidArgumentError(absl::StrCat(
        "step.index: ", index, " is above the limit of ", storage::kMaxStepIndex,
        " (an episode holds at most ", storage::kMaxStepIndex + 1, " steps; episode '", id,
        "'): start a new episode"));
  }
  absl::MutexLock lock(&state->mu);
  if (!state->poison.ok()) return Annotate(state->poison, where());
  const int64_t accepted = static_cast<int64_t>(state->hashes.size());
  if (index < accepted) {
    if (state->hashes[index] != checked.hash) {
      return absl::AlreadyExistsError(
          absl::StrCat(where(), ": index ", index, " is already stored with different content"));
    }
    return absl::OkStatus();  // an identical resend; row->episode_id stays 0
  }
  if (state->end_accepted) {
    return absl::FailedPreconditionError(
        absl::StrCat(where(), ": the episode has ended (", accepted, " steps)"));
  }
  if (index > accepted) {
    return absl::InvalidArgumentError(absl::StrCat("step.index: episode '", id, "' expected step ",
                                                   accepted, ", received ", index, " (a gap)"));
  }
  if (index >= limits_.max_episode_steps) {
    return absl::ResourceExhaustedError(absl::StrCat(
        where(), ": the episode has reached --max_episode_steps=", limits_.max_episode_steps,
        "; start a new episode"));
  }
  if (step.timestamp_ns() < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat(where(), ": step.timestamp_ns ", step.timestamp_ns(), " is negative"));
  }
  if (step.has_expert_action()) {
    RETURN_IF_ERROR(ValidateAction("step.expert_action", step.expert_action(), *state, index));
  }
  if (step.has_agent_action()) {
    RETURN_IF_ERROR(ValidateAction("step.agent_action", step.agent_action(), *state, index));
  }
  if (!checked.status.ok()) return Annotate(checked.status, where());
  const storage::EpisodeShape& shape = checked.shape;
  if (state->shape.has_value()) {
    const storage::EpisodeShape& have = *state->shape;
    const bool both_images =
        have.kind != storage::ObsKind::kFeatures && shape.kind != storage::ObsKind::kFeatures;
    const bool same = both_images ? (have.width == shape.width && have.height == shape.height &&
                                     have.channels == shape.channels)
                                  : (have.kind == shape.kind && have.feature_dim == shape.feature_dim);
    if (!same) {
      return absl::InvalidArgumentError(absl::StrCat(where(), ": observation is ",
                                                     DescribeShape(shape), " but the episode's "
                                                     "first step fixed ", DescribeShape(have)));
    }
  } else {
    state->shape = shape;
    row->sets_shape = shape;
  }
  const v1::Observation& obs = step.observation();
  if (obs.has_image()) {
    row->obs = obs.image().data();
    row->obs_width = obs.image().width();
    row->obs_height = obs.image().height();
  } else {
    row->obs = PackFeatures(
        std::span<const float>(obs.features().values().data(), obs.features().values_size()));
  }
  row->episode_id = state->id;
  row->index = index;
  row->timestamp_ns = step.timestamp_ns();
  if (step.has_expert_action()) row->expert_action = step.expert_action();
  if (step.has_agent_action()) row->agent_action = step.agent_action();
  row->expert_in_control = step.expert_in_control();
  row->content_hash = checked.hash;
  row->obs_kind = shape.kind;
  state->hashes.push_back(checked.hash);
  return absl::OkStatus();
}

absl::Status RecordSession::ApplyOverride(const v1::OverrideEvent& event) {
  ASSIGN_OR_RETURN(std::shared_ptr<EpisodeState> state,
                   OpenEpisode("override_event.episode_id", event.episode_id()));
  const std::string& id = event.episode_id();
  if (event.kind() != v1::OverrideEvent::KIND_START && event.kind() != v1::OverrideEvent::KIND_END) {
    return absl::InvalidArgumentError(absl::StrCat(
        "override_event.kind: must be KIND_START or KIND_END (episode '", id, "')"));
  }
  if (static_cast<int>(event.reason().size()) > limits_.max_reason_bytes) {
    return absl::InvalidArgumentError(absl::StrCat("override_event.reason: ", event.reason().size(),
                                                   " bytes; at most ", limits_.max_reason_bytes));
  }
  bool duplicate = false;
  {
    absl::MutexLock lock(&state->mu);
    for (const v1::OverrideEvent& have : state->overrides) {
      if (have.step_index() == event.step_index() && have.kind() == event.kind()) {
        if (have.reason() != event.reason()) {
          return absl::AlreadyExistsError(absl::StrCat(
              "override_event: episode '", id, "' already has a ",
              v1::OverrideEvent::Kind_Name(event.kind()), " at step ", event.step_index(),
              " with reason '", have.reason(), "'"));
        }
        duplicate = true;
      }
    }
    if (!duplicate) {
      const int64_t accepted = static_cast<int64_t>(state->hashes.size());
      if (state->end_accepted) {
        return absl::FailedPreconditionError(
            absl::StrCat("override_event: episode '", id, "' has ended"));
      }
      if (event.step_index() < 0 || event.step_index() > accepted) {
        return absl::InvalidArgumentError(absl::StrCat(
            "override_event.step_index: ", event.step_index(), " of episode '", id,
            "' must be a step already sent or the next one (0..", accepted, ")"));
      }
      const bool open = !state->overrides.empty() &&
                        state->overrides.back().kind() == v1::OverrideEvent::KIND_START;
      if (event.kind() == v1::OverrideEvent::KIND_START && open) {
        return absl::FailedPreconditionError(absl::StrCat(
            "override_event: START at step ", event.step_index(), " of episode '", id,
            "' while the override that started at step ", state->overrides.back().step_index(),
            " has not ended"));
      }
      if (event.kind() == v1::OverrideEvent::KIND_END) {
        if (!open) {
          return absl::FailedPreconditionError(absl::StrCat(
              "override_event: END at step ", event.step_index(), " of episode '", id,
              "' without an open START"));
        }
        if (event.step_index() < state->overrides.back().step_index()) {
          return absl::InvalidArgumentError(absl::StrCat(
              "override_event.step_index: END at step ", event.step_index(), " of episode '", id,
              "' precedes its START at step ", state->overrides.back().step_index()));
        }
      }
      if (!state->poison.ok()) return Annotate(state->poison, "override_event");
      state->overrides.push_back(event);
    }
  }
  if (duplicate) {
    store_->AfterQueuedWrites(AfterWrite(state, nullptr));
    return absl::OkStatus();
  }
  store_->InsertOverride(state->id, event, AfterWrite(state, [](EpisodeState& s) {
                           s.mu.AssertHeld();
                           ++s.committed_overrides;
                         }));
  return absl::OkStatus();
}

absl::Status RecordSession::ApplyEnd(const v1::EpisodeEnd& end) {
  ASSIGN_OR_RETURN(std::shared_ptr<EpisodeState> state,
                   OpenEpisode("end.episode_id", end.episode_id()));
  bool duplicate = false;
  {
    absl::MutexLock lock(&state->mu);
    const int64_t accepted = static_cast<int64_t>(state->hashes.size());
    if (end.step_count() != accepted) {
      return absl::InvalidArgumentError(absl::StrCat("end.step_count: episode '", end.episode_id(),
                                                     "' has ", accepted, " steps, the end says ",
                                                     end.step_count()));
    }
    if (!state->poison.ok()) return Annotate(state->poison, "end");
    duplicate = state->end_accepted;
    state->end_accepted = true;
  }
  if (!duplicate) open_unended_ = std::max(0, open_unended_ - 1);
  if (duplicate) {
    store_->AfterQueuedWrites(AfterWrite(state, nullptr));
    return absl::OkStatus();
  }
  store_->EndEpisode(state->id, end.step_count(),
                     AfterWrite(state, [ended = on_episode_ended_](EpisodeState& s) {
                       s.mu.AssertHeld();
                       s.ended = true;
                       if (ended) ended(s.id);
                     }));
  return absl::OkStatus();
}

absl::Status RecordSession::ApplyQuery(const v1::ResumeQuery& query) {
  RETURN_IF_ERROR(ValidateEpisodeId("query.episode_id", query.episode_id()));
  ASSIGN_OR_RETURN(std::shared_ptr<EpisodeState> state, registry_->Find(query.episode_id()));
  const bool foreign = state != nullptr && !bound_tasks_.empty() &&
                       std::find(bound_tasks_.begin(), bound_tasks_.end(), state->task.task.name()) ==
                           bound_tasks_.end();
  if (state == nullptr || foreign) {
    QueueUnknownAck(query.episode_id());
  } else {
    store_->AfterQueuedWrites(AfterWrite(state, nullptr));
  }
  return absl::OkStatus();
}

}  // namespace metaadapt::service
