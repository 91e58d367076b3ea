#include "client/lib/recorder.h"

#include <random>

#include "absl/strings/str_cat.h"
#include "client/lib/channel.h"
#include "common/grpc_status.h"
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
  recorder->worker_ = std::thread([r = recorder.get()] { r->Run(); });
  return recorder;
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
  channel_ = MakeChannel(options_.target, channel, args);
  stub_ = v1::DemonstrationService::NewStub(channel_);
}

Recorder::~Recorder() { (void)Close(absl::Seconds(5)); }

absl::Status Recorder::Enqueue(Kind kind, const std::string& episode_id, int64_t ordinal,
                               v1::RecordRequest request) {
  auto shared = std::make_shared<const v1::RecordRequest>(std::move(request));
  absl::MutexLock lock(&mu_);
  auto room = [this]() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_) {
    return static_cast<int>(outbox_.size()) < options_.max_unacked || !error_.ok() || stopped_;
  };
  mu_.Await(absl::Condition(&room));
  if (!error_.ok()) return error_;
  if (stopped_ || closing_) return absl::FailedPreconditionError("recorder is closed");
  // Anything but a step (start, override, end) goes out without lingering.
  if (kind != Kind::kStep) urgent_ = true;
  outbox_.push_back(Item{kind, &episodes_.at(episode_id), ordinal, std::move(shared)});
  return absl::OkStatus();
}

absl::Status Recorder::StartEpisode(const v1::EpisodeStart& start) {
  {
    absl::MutexLock lock(&mu_);
    if (episodes_.contains(start.episode_id())) {
      return absl::FailedPreconditionError(
          absl::StrCat("episode '", start.episode_id(), "' was already started on this recorder"));
    }
    episodes_[start.episode_id()].start = start;
  }
  v1::RecordRequest request;
  *request.mutable_start() = start;
  return Enqueue(Kind::kStart, start.episode_id(), 0, std::move(request));
}

absl::Status Recorder::AddStep(v1::Step step) {
  int64_t ordinal;
  {
    absl::MutexLock lock(&mu_);
    auto it = episodes_.find(step.episode_id());
    if (it == episodes_.end() || it->second.end_added) {
      return absl::FailedPreconditionError(
          absl::StrCat("step for episode '", step.episode_id(), "' which is not open"));
    }
    if (step.index() != it->second.steps_added) {
      return absl::InvalidArgumentError(absl::StrCat("step.index: expected ", it->second.steps_added,
                                                     ", got ", step.index()));
    }
    ordinal = it->second.steps_added++;
  }
  const std::string id = step.episode_id();
  v1::RecordRequest request;
  *request.mutable_step() = std::move(step);
  return Enqueue(Kind::kStep, id, ordinal, std::move(request));
}

absl::Status Recorder::AddOverride(v1::OverrideEvent event) {
  int64_t ordinal;
  {
    absl::MutexLock lock(&mu_);
    auto it = episodes_.find(event.episode_id());
    if (it == episodes_.end() || it->second.end_added) {
      return absl::FailedPreconditionError(
          absl::StrCat("override for episode '", event.episode_id(), "' which is not open"));
    }
    ordinal = it->second.overrides_added++;
  }
  const std::string id = event.episode_id();
  v1::RecordRequest request;
  *request.mutable_override_event() = std::move(event);
  return Enqueue(Kind::kOverride, id, ordinal, std::move(request));
}

absl::Status Recorder::EndEpisode(const std::string& episode_id) {
  int64_t steps;
  {
    absl::MutexLock lock(&mu_);
    auto it = episodes_.find(episode_id);
    if (it == episodes_.end() || it->second.end_added) {
      return absl::FailedPreconditionError(absl::StrCat("episode '", episode_id, "' is not open"));
    }
    it->second.end_added = true;
    steps = it->second.steps_added;
  }
  v1::RecordRequest request;
  request.mutable_end()->set_episode_id(episode_id);
  request.mutable_end()->set_step_count(steps);
  return Enqueue(Kind::kEnd, episode_id, 0, std::move(request));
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
  absl::MutexLock lock(&mu_);
  auto it = episodes_.find(ack.episode_id());
  if (it == episodes_.end()) return;
  Episode& e = it->second;
  e.start_acked = true;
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
}

grpc::Status Recorder::RunStream() {
  grpc::ClientContext context;
  std::unique_ptr<grpc::ClientReaderWriter<v1::RecordRequest, v1::RecordAck>> stream =
      stub_->Record(&context);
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
  std::vector<std::shared_ptr<const v1::RecordRequest>> picked;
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
      picked.push_back(item.request);
      if (item.kind == Kind::kStep) {
        size_t bytes = item.request->step().ByteSizeLong();
        while (next_send_ < outbox_.size() && outbox_[next_send_].kind == Kind::kStep &&
               static_cast<int>(picked.size()) < options_.max_batch_steps &&
               bytes < static_cast<size_t>(options_.max_batch_bytes)) {
          picked.push_back(outbox_[next_send_].request);
          bytes += outbox_[next_send_++].request->step().ByteSizeLong();
        }
      }
      more = next_send_ < outbox_.size();
    }
    if (picked.empty()) continue;
    v1::RecordRequest batch;
    const v1::RecordRequest* request = picked.front().get();
    if (picked.front()->has_step()) {
      // Consecutive steps go out as one StepBatch: whatever has queued up
      // since the last write.
      v1::StepBatch* steps = batch.mutable_steps();
      steps->mutable_steps()->Reserve(static_cast<int>(picked.size()));
      for (const auto& r : picked) *steps->add_steps() = r->step();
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
    grpc::Status status = RunStream();
    absl::MutexLock lock(&mu_);
    if (status.ok() || (closing_ && outbox_.empty())) break;
    if (!Retryable(status)) {
      error_ = Annotate(FromGrpcStatus(status), "recording failed");
      break;
    }
    // A stream that made progress resets the backoff.
    if (absl::Now() - started > absl::Seconds(1)) {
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
  }
  if (worker_.joinable()) worker_.join();
  return flushed;
}

EpisodeProgress Recorder::Progress(const std::string& episode_id) const {
  absl::MutexLock lock(&mu_);
  auto it = episodes_.find(episode_id);
  return it == episodes_.end() ? EpisodeProgress{} : it->second.progress;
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
