#include "client/lib/recorder.h"

#include <random>

#include "absl/strings/str_cat.h"
#include "client/lib/channel.h"
#include "common/grpc_status.h"
#include "common/log.h"
#include "common/status.h"

namespace metaadapt::client {
namespace {

bool Retryable(const grpc::Status& status) {
  // UNAVAILABLE: the connection dropped or the server is shutting down.
  // CANCELLED without an error of ours: the transport cut the call.
  return status.error_code() == grpc::StatusCode::UNAVAILABLE ||
         status.error_code() == grpc::StatusCode::CANCELLED;
}

}  // namespace

absl::StatusOr<std::unique_ptr<Recorder>> Recorder::Create(RecorderOptions options) {
  if (options.target.empty()) return absl::InvalidArgumentError("target: empty");
  if (options.max_unacked < 1) return absl::InvalidArgumentError("max_unacked: must be positive");
  std::unique_ptr<Recorder> recorder(new Recorder(std::move(options)));
  if (!recorder->options_.spool.path.empty()) {
    ASSIGN_OR_RETURN(recorder->spool_, Spool::Open(recorder->options_.spool));
    RETURN_IF_ERROR(recorder->Recover());
  }
  recorder->worker_ = std::thread([r = recorder.get()] { r->Run(); });
  return recorder;
}

absl::Status Recorder::Recover() {
  std::vector<Spool::Episode> episodes;
  std::vector<Spool::Message> messages;
  RETURN_IF_ERROR(spool_->Load(&episodes, &messages));
  absl::MutexLock lock(&mu_);
  for (Spool::Episode& held : episodes) {
    const std::string id = held.start.episode_id();
    Episode& e = episodes_[id];
    e.start = std::move(held.start);
    e.steps_added = held.steps_added;
    e.overrides_added = held.overrides_added;
    e.end_added = held.end_added;
    auto request = std::make_shared<v1::RecordRequest>();
    *request->mutable_start() = e.start;
    outbox_.push_back(Item{Kind::kStart, &e, 0, request, 0, static_cast<int64_t>(request->ByteSizeLong())});
    recovered_.push_back(id);
  }
  for (const Spool::Message& m : messages) {
    auto it = episodes_.find(m.episode_id);
    if (it == episodes_.end()) continue;  // cannot happen: one transaction adds both
    const Kind kind = m.kind == Spool::Kind::kStep       ? Kind::kStep
                      : m.kind == Spool::Kind::kOverride ? Kind::kOverride
                                                         : Kind::kEnd;
    outbox_.push_back(Item{kind, &it->second, m.ordinal, nullptr, m.id, m.bytes});
  }
  return absl::OkStatus();
}

Recorder::Recorder(RecorderOptions options) : options_(std::move(options)) {
  grpc::ChannelArguments args;
  args.SetMaxSendMessageSize(64 << 20);
  args.SetMaxReceiveMessageSize(64 << 20);
  // Reconnect quickly after a cut; the Recorder does its own backoff too.
  args.SetInt(GRPC_ARG_INITIAL_RECONNECT_BACKOFF_MS, 100);
  args.SetInt(GRPC_ARG_MAX_RECONNECT_BACKOFF_MS, 2000);
  args.SetInt(GRPC_ARG_HTTP2_STREAM_LOOKAHEAD_BYTES, 8 << 20);
  ChannelOptions channel;
  channel.credentials = options_.credentials;
  channel.token = options_.token;
  channel.keepalive = options_.keepalive;
  channel.keepalive_timeout = options_.keepalive_timeout;
  channel_ = MakeChannel(options_.target, channel, args);
  stub_ = v1::DemonstrationService::NewStub(channel_);
}

Recorder::~Recorder() { (void)Close(absl::Seconds(5)); }

absl::Status Recorder::Enqueue(Item item) {
  absl::MutexLock lock(&mu_);
  // A spooled message holds no memory here: only in-memory ones count.
  auto room = [&]() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_) {
    return item.request == nullptr || static_cast<int>(outbox_.size()) < options_.max_unacked ||
           !error_.ok() || stopped_;
  };
  mu_.Await(absl::Condition(&room));
  if (!error_.ok()) return error_;
  if (stopped_ || closing_) return absl::FailedPreconditionError("recorder is closed");
  // Anything but a step (start, override, end) goes out without lingering.
  if (item.kind != Kind::kStep) urgent_ = true;
  Episode& e = *item.episode;
  switch (item.kind) {
    case Kind::kStart: break;
    case Kind::kStep: ++e.steps_added; break;
    case Kind::kOverride: ++e.overrides_added; break;
    case Kind::kEnd: e.end_added = true; break;
  }
  outbox_.push_back(std::move(item));
  return absl::OkStatus();
}

absl::Status Recorder::StartEpisode(const v1::EpisodeStart& start) {
  absl::MutexLock add(&add_mu_);
  Episode* episode;
  {
    absl::MutexLock lock(&mu_);
    if (stopped_ || closing_) return absl::FailedPreconditionError("recorder is closed");
    if (episodes_.contains(start.episode_id())) {
      return absl::FailedPreconditionError(
          absl::StrCat("episode '", start.episode_id(), "' was already started on this recorder",
                       spool_ != nullptr ? " or its spool" : ""));
    }
  }
  if (spool_ != nullptr) RETURN_IF_ERROR(spool_->AddEpisode(start));
  {
    absl::MutexLock lock(&mu_);
    episode = &episodes_[start.episode_id()];
    episode->start = start;
  }
  auto request = std::make_shared<v1::RecordRequest>();
  *request->mutable_start() = start;
  const auto bytes = static_cast<int64_t>(request->ByteSizeLong());
  return Enqueue(Item{Kind::kStart, episode, 0, std::move(request), 0, bytes});
}

absl::Status Recorder::Add(Kind kind, v1::RecordRequest request) {
  absl::MutexLock add(&add_mu_);
  const std::string& id = kind == Kind::kStep       ? request.step().episode_id()
                          : kind == Kind::kOverride ? request.override_event().episode_id()
                                                    : request.end().episode_id();
  const char* what = kind == Kind::kStep ? "step" : kind == Kind::kOverride ? "override" : "end";
  Episode* episode;
  int64_t ordinal = 0;
  {
    absl::MutexLock lock(&mu_);
    auto it = episodes_.find(id);
    if (it == episodes_.end() || it->second.end_added) {
      return absl::FailedPreconditionError(absl::StrCat(what, " for episode '", id, "' which is not open"));
    }
    episode = &it->second;
    switch (kind) {
      case Kind::kStep:
        ordinal = episode->steps_added;
        if (request.step().index() != ordinal) {
          return absl::InvalidArgumentError(
              absl::StrCat("step.index: expected ", ordinal, ", got ", request.step().index()));
        }
        break;
      case Kind::kOverride: ordinal = episode->overrides_added; break;
      case Kind::kEnd: request.mutable_end()->set_step_count(episode->steps_added); break;
      case Kind::kStart: break;
    }
  }
  const auto bytes = static_cast<int64_t>(request.ByteSizeLong());
  if (spool_ != nullptr) {
    const Spool::Kind spool_kind = kind == Kind::kStep       ? Spool::Kind::kStep
                                   : kind == Kind::kOverride ? Spool::Kind::kOverride
                                                             : Spool::Kind::kEnd;
    ASSIGN_OR_RETURN(const int64_t spool_id, spool_->Add(spool_kind, id, ordinal, request));
    return Enqueue(Item{kind, episode, ordinal, nullptr, spool_id, bytes});
  }
  return Enqueue(Item{kind, episode, ordinal, std::make_shared<const v1::RecordRequest>(std::move(request)), 0, bytes});
}

absl::Status Recorder::AddStep(v1::Step step) {
  v1::RecordRequest request;
  *request.mutable_step() = std::move(step);
  return Add(Kind::kStep, std::move(request));
}

absl::Status Recorder::AddOverride(v1::OverrideEvent event) {
  v1::RecordRequest request;
  *request.mutable_override_event() = std::move(event);
  return Add(Kind::kOverride, std::move(request));
}

absl::Status Recorder::EndEpisode(const std::string& episode_id) {
  v1::RecordRequest request;
  request.mutable_end()->set_episode_id(episode_id);
  return Add(Kind::kEnd, std::move(request));
}

bool Recorder::Acked(const Item& item) const {
  const Episode& e = *item.episode;
  switch (item.kind) {
    case Kind::kStart: return e.start_acked;
    case Kind::kStep: return e.progress.committed_steps > item.ordinal;
    case Kind::kOverride: return e.progress.committed_overrides > item.ordinal;
    case Kind::kEnd: return e.progress.ended;
  }
  return false;
}

void Recorder::PruneLocked() {
  // Acks are per episode, so acked messages can sit behind unacked ones of
  // another episode; drop every acked one, keeping the order of the rest.
  size_t kept = 0, kept_before_cursor = 0;
  for (size_t i = 0; i < outbox_.size(); ++i) {
    if (Acked(outbox_[i])) continue;
    if (i < next_send_) ++kept_before_cursor;
    if (kept != i) outbox_[kept] = std::move(outbox_[i]);
    ++kept;
  }
  outbox_.resize(kept);
  next_send_ = kept_before_cursor;
}

void Recorder::HandleAck(const v1::RecordAck& ack) {
  bool tell_spool = false;
  EpisodeProgress progress;
  {
    absl::MutexLock lock(&mu_);
    auto it = episodes_.find(ack.episode_id());
    if (it == episodes_.end()) return;
    Episode& e = it->second;
    e.start_acked = true;
    if (ack.committed_steps() > e.progress.committed_steps ||
        ack.committed_overrides() > e.progress.committed_overrides || (ack.ended() && !e.progress.ended)) {
      ++acks_with_progress_;
    }
    e.progress.committed_steps = std::max(e.progress.committed_steps, ack.committed_steps());
    e.progress.committed_overrides =
        std::max(e.progress.committed_overrides, ack.committed_overrides());
    e.progress.ended = e.progress.ended || ack.ended();
    // Drop acked messages from the front (the common case: one episode at a
    // time); walk the whole outbox only when it is full.
    while (!outbox_.empty() && Acked(outbox_.front())) {
      outbox_.pop_front();
      if (next_send_ > 0) --next_send_;
    }
    if (static_cast<int>(outbox_.size()) >= options_.max_unacked) PruneLocked();
    progress = e.progress;
    tell_spool = spool_ != nullptr && (progress.committed_steps > e.spool_acked.committed_steps ||
                                       progress.committed_overrides > e.spool_acked.committed_overrides ||
                                       (progress.ended && !e.spool_acked.ended));
    if (tell_spool) e.spool_acked = progress;
  }
  if (tell_spool) {
    // Outside the lock: a delete costs a commit. A failure only means the
    // message is sent again after a restart, which the server recognises.
    const absl::Status status = spool_->Acknowledge(ack.episode_id(), progress.committed_steps,
                                                    progress.committed_overrides, progress.ended);
    if (!status.ok()) METAADAPT_LOG(WARNING) << "spool: " << status;
  }
  if (options_.on_ack) options_.on_ack(ack.episode_id(), progress);
}

grpc::Status Recorder::RunStream() {
  grpc::ClientContext context;
  std::unique_ptr<grpc::ClientReaderWriter<v1::RecordRequest, v1::RecordAck>> stream =
      stub_->Record(&context);
  {
    absl::MutexLock lock(&mu_);
    active_context_ = &context;
  }
  std::thread reader([&] {
    v1::RecordAck ack;
    while (stream->Read(&ack)) HandleAck(ack);
    absl::MutexLock lock(&mu_);
    stream_broken_ = true;
  });

  // Re-open every episode that is not complete, then wait for those acks:
  // they say what is committed, so only the rest is resent.
  bool ok = true;
  std::vector<v1::RecordRequest> starts;
  {
    absl::MutexLock lock(&mu_);
    stream_broken_ = false;
    for (auto& [id, e] : episodes_) {
      e.start_acked = false;
      if (e.progress.ended) continue;
      v1::RecordRequest request;
      *request.mutable_start() = e.start;
      starts.push_back(std::move(request));
    }
    next_send_ = 0;
  }
  for (const v1::RecordRequest& request : starts) {
    if (!(ok = stream->Write(request))) break;
  }
  if (ok && !starts.empty()) {
    absl::MutexLock lock(&mu_);
    auto started = [&]() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_) {
      if (stream_broken_) return true;
      for (const v1::RecordRequest& r : starts) {
        if (!episodes_.at(r.start().episode_id()).start_acked) return false;
      }
      return true;
    };
    mu_.AwaitWithTimeout(absl::Condition(&started), absl::Seconds(10));
    PruneLocked();
  }

  // Send loop: write the outbox in order, coalescing writes while more are
  // waiting (buffer_hint), until closing with everything acked. The
  // messages are picked under the lock and copied into the batch outside it.
  // A spooled message (no request in memory) is read back from the spool
  // after the lock is released.
  std::vector<std::pair<std::shared_ptr<const v1::RecordRequest>, int64_t>> picked;
  grpc::Status spool_error;
  while (ok) {
    bool more = false;
    picked.clear();
    {
      absl::MutexLock lock(&mu_);
      auto ready = [this]() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_) {
        return stream_broken_ || next_send_ < outbox_.size() || (closing_ && outbox_.empty());
      };
      mu_.Await(absl::Condition(&ready));
      if (stream_broken_) break;
      if (next_send_ >= outbox_.size()) break;  // closing, all acked
      // Linger briefly for a fuller batch when only a few steps are waiting
      // and nothing asks for them to go now: each write wakes threads on
      // both sides, which costs more than the step itself on a busy host.
      auto full = [this]() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_) {
        return stream_broken_ || urgent_ || closing_ ||
               static_cast<int>(outbox_.size() - next_send_) >= options_.max_batch_steps / 2;
      };
      if (!full() && options_.linger > absl::ZeroDuration()) {
        mu_.AwaitWithTimeout(absl::Condition(&full), options_.linger);
        if (stream_broken_) break;
      }
      urgent_ = false;
      const Item& item = outbox_[next_send_++];
      // A start already re-sent at the top of this stream is skipped.
      if (item.kind == Kind::kStart && item.episode->start_acked) continue;
      picked.emplace_back(item.request, item.spool_id);
      if (item.kind == Kind::kStep) {
        int64_t bytes = item.bytes;
        while (next_send_ < outbox_.size() && outbox_[next_send_].kind == Kind::kStep &&
               static_cast<int>(picked.size()) < options_.max_batch_steps && bytes < options_.max_batch_bytes) {
          const Item& next = outbox_[next_send_++];
          picked.emplace_back(next.request, next.spool_id);
          bytes += next.bytes;
        }
      }
      more = next_send_ < outbox_.size();
    }
    std::vector<std::shared_ptr<const v1::RecordRequest>> requests;
    requests.reserve(picked.size());
    for (auto& [request, spool_id] : picked) {
      if (request != nullptr) {
        requests.push_back(std::move(request));
        continue;
      }
      absl::StatusOr<v1::RecordRequest> read = spool_->Read(spool_id);
      // Gone: acknowledged (by the ack of a resend) since it was picked;
      // acks cover a prefix, so what follows it is still in order.
      if (absl::IsNotFound(read.status())) continue;
      if (!read.ok()) {
        spool_error = ToGrpcStatus(Annotate(read.status(), "spool"));
        break;
      }
      requests.push_back(std::make_shared<const v1::RecordRequest>(*std::move(read)));
    }
    if (!spool_error.ok()) {
      ok = false;
      break;
    }
    if (requests.empty()) continue;
    v1::RecordRequest batch;
    const v1::RecordRequest* request = requests.front().get();
    if (requests.front()->has_step()) {
      // Consecutive steps go out as one StepBatch: whatever has queued up
      // since the last write.
      v1::StepBatch* steps = batch.mutable_steps();
      steps->mutable_steps()->Reserve(static_cast<int>(requests.size()));
      for (const auto& r : requests) *steps->add_steps() = r->step();
      request = &batch;
    }
    ok = stream->Write(*request, more ? grpc::WriteOptions().set_buffer_hint() : grpc::WriteOptions());
  }
  bool clean_close, server_ended;
  {
    absl::MutexLock lock(&mu_);
    clean_close = closing_ && outbox_.empty() && !stream_broken_;
    server_ended = stream_broken_;  // the reader saw the stream end
  }
  if (clean_close) {
    stream->WritesDone();
  } else if (!server_ended) {
    // Only to unblock the reader: a cancel after the server ended the
    // stream would replace its status (a refusal such as PERMISSION_DENIED,
    // which must not be retried) with CANCELLED, which is retried.
    context.TryCancel();
  }
  reader.join();
  grpc::Status status = stream->Finish();
  {
    absl::MutexLock lock(&mu_);
    active_context_ = nullptr;
  }
  if (!spool_error.ok()) return spool_error;  // not retried: the spool is unreadable
  if (clean_close) return status;
  return status.ok() ? grpc::Status(grpc::StatusCode::UNAVAILABLE, "stream ended early") : status;
}

void Recorder::Run() {
  std::mt19937_64 rng(std::random_device{}());
  absl::Duration backoff = options_.initial_backoff;
  absl::Time failing_since = absl::InfinitePast();
  bool first = true;
  while (true) {
    if (!first) {
      absl::MutexLock lock(&mu_);
      ++reconnects_;
    }
    first = false;
    const absl::Time started = absl::Now();
    int64_t acks_before;
    {
      absl::MutexLock lock(&mu_);
      acks_before = acks_with_progress_;
    }
    grpc::Status status = RunStream();
    absl::MutexLock lock(&mu_);
    if (status.ok() || (closing_ && outbox_.empty())) break;
    if (!Retryable(status)) {
      error_ = Annotate(FromGrpcStatus(status), "recording failed");
      break;
    }
    // A stream that made progress resets the backoff and the deadline: one
    // that lasted, or one whose acks moved an episode on (a link that drops
    // every few hundred milliseconds but carries data is not a dead one).
    if (absl::Now() - started > absl::Seconds(1) || acks_with_progress_ > acks_before) {
      backoff = options_.initial_backoff;
      failing_since = absl::InfinitePast();
    }
    if (failing_since == absl::InfinitePast()) failing_since = absl::Now();
    if (absl::Now() - failing_since > options_.reconnect_deadline) {
      error_ = absl::UnavailableError(absl::StrCat("recording failed: no working stream for ",
                                                   absl::FormatDuration(options_.reconnect_deadline),
                                                   "; last error: ", status.error_message()));
      break;
    }
    std::uniform_real_distribution<double> jitter(0.5, 1.0);
    const absl::Duration wait = backoff * jitter(rng);
    backoff = std::min(backoff * 2, options_.max_backoff);
    auto wake = [this]() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_) { return stopped_; };
    mu_.AwaitWithTimeout(absl::Condition(&wake), wait);
    if (stopped_) break;
  }
  absl::MutexLock lock(&mu_);
  stopped_ = true;
  worker_done_ = true;
}

absl::Status Recorder::Flush(absl::Duration timeout) {
  absl::MutexLock lock(&mu_);
  urgent_ = true;
  auto done = [this]() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_) {
    return outbox_.empty() || !error_.ok() || stopped_;
  };
  if (!mu_.AwaitWithTimeout(absl::Condition(&done), timeout)) {
    return absl::DeadlineExceededError(absl::StrCat(
        "flush: ", outbox_.size(), " messages not acknowledged after ", absl::FormatDuration(timeout)));
  }
  if (!error_.ok()) return error_;
  if (!outbox_.empty()) return absl::FailedPreconditionError("recorder stopped with messages unsent");
  return absl::OkStatus();
}

absl::Status Recorder::Close(absl::Duration timeout) {
  const absl::Time deadline = absl::Now() + timeout;
  absl::Status flushed = Flush(timeout);
  {
    absl::MutexLock lock(&mu_);
    closing_ = true;
    if (!flushed.ok()) stopped_ = true;  // give up on what is left
  }
  if (!flushed.ok()) {
    // Wake a stream blocked in Await and cut it.
    absl::MutexLock lock(&mu_);
    stream_broken_ = true;
    if (active_context_ != nullptr) active_context_->TryCancel();
  }
  {
    // Everything is acked: the stream ends when the server sends its
    // status. One that does not (a link gone silent after the last ack, a
    // server that never finishes) is cancelled at the deadline, and the
    // worker then stops: nothing acked is lost by it.
    absl::MutexLock lock(&mu_);
    auto done = [this]() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_) { return worker_done_; };
    if (worker_.joinable() && !mu_.AwaitWithDeadline(absl::Condition(&done), std::max(deadline, absl::Now() + absl::Seconds(1)))) {
      stopped_ = true;
      stream_broken_ = true;
      if (active_context_ != nullptr) active_context_->TryCancel();
    }
  }
  if (worker_.joinable()) worker_.join();
  return flushed;
}

EpisodeProgress Recorder::Progress(const std::string& episode_id) const {
  absl::MutexLock lock(&mu_);
  auto it = episodes_.find(episode_id);
  return it == episodes_.end() ? EpisodeProgress{} : it->second.progress;
}

std::optional<EpisodeAdded> Recorder::Added(const std::string& episode_id) const {
  absl::MutexLock lock(&mu_);
  auto it = episodes_.find(episode_id);
  if (it == episodes_.end()) return std::nullopt;
  return EpisodeAdded{it->second.steps_added, it->second.overrides_added, it->second.end_added};
}

int Recorder::reconnects() const {
  absl::MutexLock lock(&mu_);
  return reconnects_;
}

absl::Status Recorder::status() const {
  absl::MutexLock lock(&mu_);
  return error_;
}

}  // namespace metaadapt::client
