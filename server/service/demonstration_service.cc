#include "server/service/demonstration_service.h"

#include <algorithm>
#include <deque>
#include <thread>
#include <vector>

#include <malloc.h>

#include <grpcpp/alarm.h>

#include "absl/strings/str_cat.h"
#include "common/log.h"
#include "common/grpc_status.h"
#include "common/status.h"
#include "common/time.h"
#include "server/service/access.h"
#include "server/service/reactors.h"

namespace metaadapt::service {

// One Record stream. Reads a request, parses it, hands it to the session
// (which prevalidates it on the ingest pool and applies it in order) and
// reads the next at once, up to kMaxInFlight requests ahead; writes the
// session's acks one at a time, coalescing acks of the same episode that
// queue up behind a write in flight. The stream is raw (ByteBuffer) so that
// a request that does not parse ends it with INVALID_ARGUMENT rather than
// looking like the client's half-close.
class RecordReactor final : public grpc::ServerBidiReactor<grpc::ByteBuffer, grpc::ByteBuffer>,
                            public RecordSession::Sink {
 public:
  // Requests read ahead of the sequencer: enough to keep both pool threads
  // decoding while one request is applied.
  static constexpr int kMaxInFlight = 4;

  RecordReactor(DemonstrationServiceImpl* service, grpc::CallbackServerContext* context)
      : service_(service),
        peer_(context->peer()),
        caller_(service->options_.access->CheckStream(context, "/metaadapt.v1.DemonstrationService/Record")),
        session_(std::make_shared<RecordSession>(service->store_, &service->registry_,
                                                 service->ingest_pool_.get(),
                                                 service->options_.limits)) {
    session_->set_on_episode_ended(service->options_.on_episode_ended);
    if (caller_.ok()) session_->set_bound_tasks(caller_->tasks);
    session_->SetSink(this);
  }

  // refusal: OK, or why the stream is refused before it reads anything
  // (the server is shutting down; a stream limit).
  void Begin(const absl::Status& refusal) {
    absl::MutexLock lock(&mu_);
    if (!caller_.ok()) return RefuseLocked(caller_.status());
    if (!refusal.ok()) {
      finish_status_ = refusal;
      stop_reading_ = true;
      MaybeFinishLocked();
      return;
    }
    StartReadLocked();
  }
  const std::string& peer() const { return peer_; }

  void OnReadDone(bool ok) override {
    absl::MutexLock lock(&mu_);
    reading_ = false;
    if (!ok) {
      // The client half-closed (or went away): release its episodes once
      // everything it sent is applied, before the status goes out, so that
      // a client that saw OK can delete them at once.
      if (!stop_reading_) session_->SubmitClose();
      stop_reading_ = true;
      return MaybeFinishLocked();
    }
    if (stop_reading_) {
      // After a shutdown or an error, requests still in flight are dropped:
      // the client resends them after reconnecting.
      return MaybeFinishLocked();
    }
    ++requests_read_;
    // The transport lets a little more than the limit through (server.cc),
    // so that the refusal can name the request and the limit.
    const int64_t size = static_cast<int64_t>(read_buffer_.Length());
    if (size > service_->options_.max_message_bytes) {
      return RefuseLocked(absl::ResourceExhaustedError(absl::StrCat(
          "request ", requests_read_, " on this stream is ", size,
          " bytes, more than the server's limit of ", service_->options_.max_message_bytes,
          " bytes (--max_message_bytes); the stream ends here")));
    }
    auto request = std::make_unique<v1::RecordRequest>();
    const grpc::Status parsed =
        grpc::SerializationTraits<v1::RecordRequest>::Deserialize(&read_buffer_, request.get());
    if (!parsed.ok()) {
      return RefuseLocked(absl::InvalidArgumentError(absl::StrCat(
          "request ", requests_read_, " on this stream does not parse as metaadapt.v1.RecordRequest",
          parsed.error_message().empty() ? "" : absl::StrCat(" (", parsed.error_message(), ")"),
          "; the stream ends here")));
    }
    // A token revoked while the stream is open stops it at this message;
    // a token bound to tasks records only those.
    if (absl::Status s = service_->options_.access->StillValid(*caller_); !s.ok()) return RefuseLocked(s);
    if (request->has_start() && !Access::Reaches(*caller_, request->start().task())) {
      return RefuseLocked(absl::PermissionDeniedError(absl::StrCat("Record: start.task: token '", caller_->token_id,
                                                                   "' is not bound to task '",
                                                                   request->start().task(), "'")));
    }
    session_->Submit(std::move(request));
    MaybeReadLocked();
  }

  void OnWriteDone(bool ok) override {
    absl::MutexLock lock(&mu_);
    writing_ = false;
    if (!ok) client_gone_ = true;
    StartNextWriteLocked();
    MaybeFinishLocked();
  }

  void OnCancel() override {
    absl::MutexLock lock(&mu_);
    client_gone_ = true;
    stop_reading_ = true;
    MaybeFinishLocked();
  }

  void OnDone() override {
    session_->SetSink(nullptr);
    session_->Close();
    service_->Unregister(this);
    delete this;
  }

  // --- RecordSession::Sink (pool and writer threads) ---
  void OnAck(const v1::RecordAck& ack) override {
    absl::MutexLock lock(&mu_);
    if (client_gone_ || finished_) return;
    // A newer ack of the same episode supersedes one still waiting.
    if (!acks_.empty() && acks_.back().episode_id() == ack.episode_id()) {
      acks_.back() = ack;
    } else {
      acks_.push_back(ack);
    }
    StartNextWriteLocked();
  }

  void OnFailed(const absl::Status& status) override {
    absl::MutexLock lock(&mu_);
    if (status.code() == absl::StatusCode::kUnavailable) {
      METAADAPT_LOG(ERROR) << "Record stream from " << peer_ << ": " << status;
    } else {
      METAADAPT_LOG(INFO) << "Record stream from " << peer_ << " rejected a request: " << status;
    }
    if (finish_status_.ok()) finish_status_ = status;
    stop_reading_ = true;
    MaybeFinishLocked();
  }

  void OnProgress() override {
    absl::MutexLock lock(&mu_);
    MaybeReadLocked();
    MaybeFinishLocked();
  }

  // From the service: finish once the queued writes are acked.
  void Shutdown() {
    absl::MutexLock lock(&mu_);
    if (finish_status_.ok()) {
      finish_status_ = absl::UnavailableError("server is shutting down; reconnect and resume");
    }
    stop_reading_ = true;
    MaybeFinishLocked();
  }

 private:
  // A request that never reaches the session (too large, does not parse):
  // the requests before it are still applied and acked, nothing after it is
  // read, and the client learns where to resume from the acks.
  void RefuseLocked(const absl::Status& status) ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_) {
    METAADAPT_LOG(INFO) << "Record stream from " << peer_ << " rejected a request: " << status;
    if (finish_status_.ok()) finish_status_ = status;
    stop_reading_ = true;
    MaybeFinishLocked();
  }

  void StartReadLocked() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_) {
    reading_ = true;
    read_buffer_.Clear();
    StartRead(&read_buffer_);
  }

  // Reads on while the session keeps up: few requests waiting to be
  // applied, and a bounded number of writes queued (the memory one fast
  // client can pin).
  void MaybeReadLocked() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_) {
    if (reading_ || stop_reading_ || finished_) return;
    if (session_->in_flight() >= kMaxInFlight) return;
    if (session_->pending() >= service_->options_.max_pending_writes_per_stream) return;
    StartReadLocked();
  }

  void StartNextWriteLocked() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_) {
    if (writing_ || finished_ || client_gone_ || acks_.empty()) return;
    writing_ = true;
    write_buffer_.Clear();  // the previous ack's write is done; Serialize needs it empty
    bool own_buffer = false;
    const grpc::Status serialized =
        grpc::SerializationTraits<v1::RecordAck>::Serialize(acks_.front(), &write_buffer_, &own_buffer);
    acks_.pop_front();
    if (!serialized.ok()) {  // an ack is a few small fields: cannot happen
      writing_ = false;
      client_gone_ = true;
      METAADAPT_LOG(ERROR) << "Record stream from " << peer_
                           << ": an ack did not serialize: " << serialized.error_message();
      return;
    }
    StartWrite(&write_buffer_);
  }

  // Finishes when no more requests will be handled and everything the
  // session took is applied, committed and acked (or the client is gone).
  void MaybeFinishLocked() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_) {
    if (finished_ || !stop_reading_ || writing_) return;
    if (!client_gone_ && (session_->in_flight() > 0 || session_->pending() > 0 || !acks_.empty())) {
      return;
    }
    finished_ = true;
    Finish(ToGrpcStatus(finish_status_));
  }

  DemonstrationServiceImpl* const service_;
  const std::string peer_;
  const absl::StatusOr<security::Caller> caller_;  // the token the stream opened with
  const std::shared_ptr<RecordSession> session_;

  absl::Mutex mu_;  // guards everything below
  grpc::ByteBuffer read_buffer_ ABSL_GUARDED_BY(mu_);   // the read in progress
  int64_t requests_read_ ABSL_GUARDED_BY(mu_) = 0;     // counting from 1, for errors
  std::deque<v1::RecordAck> acks_ ABSL_GUARDED_BY(mu_);
  grpc::ByteBuffer write_buffer_ ABSL_GUARDED_BY(mu_);  // the ack being written
  bool reading_ ABSL_GUARDED_BY(mu_) = false;
  bool writing_ ABSL_GUARDED_BY(mu_) = false;
  bool stop_reading_ ABSL_GUARDED_BY(mu_) = false;
  bool client_gone_ ABSL_GUARDED_BY(mu_) = false;
  bool finished_ ABSL_GUARDED_BY(mu_) = false;
  absl::Status finish_status_ ABSL_GUARDED_BY(mu_);
};

namespace {

// Streams an episode's steps, reading them from SQLite a chunk at a time so
// that a long episode never sits in memory whole. A chunk is at most kChunk
// steps and at most max_bytes of observations (but at least one step): with
// large frames, a client that stops reading pins a few frames, not 64.
// The stream lasts max_duration at most: a client still reading then gets
// DEADLINE_EXCEEDED with the index to read on from at its next message. One
// that stopped reading (a write that never completes) is cancelled by an
// alarm a grace period later (max_duration, at most 10 s), which a reader
// that is only slow never meets.
class ReadStepsReactor final : public grpc::ServerWriteReactor<v1::Step> {
 public:
  static constexpr int64_t kChunk = 64;

  ReadStepsReactor(grpc::CallbackServerContext* context, storage::Store* store, const v1::ReadStepsRequest& request,
                   int64_t max_bytes, absl::Duration max_duration)
      : store_(store),
        request_(request),
        max_bytes_(max_bytes),
        max_duration_(max_duration),
        deadline_(absl::Now() + max_duration),
        next_(request.start_index()) {
    if (request.start_index() < 0) {
      Finish(ToGrpcStatus(absl::InvalidArgumentError(
          absl::StrCat("start_index: ", request.start_index(), " is negative"))));
      return;
    }
    if (request.limit() < 0) {
      Finish(ToGrpcStatus(
          absl::InvalidArgumentError(absl::StrCat("limit: ", request.limit(), " is negative"))));
      return;
    }
    absl::StatusOr<v1::Episode> episode = store_->GetEpisode(request.episode_id());
    if (!episode.ok()) {
      Finish(ToGrpcStatus(episode.status()));
      return;
    }
    remaining_ = request.limit() == 0 ? INT64_MAX : request.limit();
    // The alarm holds the context through `clock_`, which OnDone clears:
    // the context is gone after OnDone, the alarm's callback may run later.
    clock_->context = context;
    const absl::Duration grace = std::min(max_duration_, absl::Seconds(10));
    alarm_.Set(absl::ToChronoTime(deadline_ + grace), [clock = clock_](bool fired) {
      if (!fired) return;
      absl::MutexLock lock(&clock->mu);
      if (clock->context != nullptr) clock->context->TryCancel();
    });
    NextWrite();
  }

  void OnWriteDone(bool ok) override {
    if (!ok) return Finish(grpc::Status(grpc::StatusCode::CANCELLED, "client went away"));
    NextWrite();
  }
  void OnDone() override {
    {
      absl::MutexLock lock(&clock_->mu);
      clock_->context = nullptr;
    }
    alarm_.Cancel();
    delete this;
  }

 private:
  struct Clock {
    absl::Mutex mu;
    grpc::CallbackServerContext* context ABSL_GUARDED_BY(mu) = nullptr;
  };

  void NextWrite() {
    if (absl::Now() >= deadline_) {
      return Finish(grpc::Status(
          grpc::StatusCode::DEADLINE_EXCEEDED,
          absl::StrCat("ReadSteps of episode '", request_.episode_id(), "' lasted longer than --max_read_seconds=",
                       absl::ToInt64Seconds(max_duration_), "; the steps before index ", next_,
                       " were sent: read on with start_index=", next_)));
    }
    if (position_ == chunk_.size()) {
      chunk_.clear();
      position_ = 0;
      if (remaining_ > 0 && !exhausted_) {
        absl::StatusOr<std::vector<v1::Step>> chunk =
            store_->ReadSteps(request_.episode_id(), next_, std::min(kChunk, remaining_),
                              request_.skip_observations(), max_bytes_);
        if (!chunk.ok()) return Finish(ToGrpcStatus(chunk.status()));
        chunk_ = *std::move(chunk);
        // An empty chunk is the end; a short one may only have hit the byte
        // bound, so the next read tells.
        exhausted_ = chunk_.empty();
      }
      if (chunk_.empty()) return Finish(grpc::Status::OK);
    }
    const v1::Step& step = chunk_[position_++];
    next_ = step.index() + 1;
    --remaining_;
    StartWrite(&step);
  }

  storage::Store* const store_;
  const v1::ReadStepsRequest request_;
  const int64_t max_bytes_;
  const absl::Duration max_duration_;
  const absl::Time deadline_;
  const std::shared_ptr<Clock> clock_ = std::make_shared<Clock>();
  grpc::Alarm alarm_;
  int64_t next_;
  int64_t remaining_ = 0;
  bool exhausted_ = false;
  std::vector<v1::Step> chunk_;
  size_t position_ = 0;
};

absl::Status ValidateNewTask(const v1::Task& task, const RecordLimits& limits) {
  RETURN_IF_ERROR(ValidateTaskName("task.name", task.name()));
  if (task.split() != v1::SPLIT_TRAIN && task.split() != v1::SPLIT_TEST) {
    return absl::InvalidArgumentError("task.split: must be SPLIT_TRAIN or SPLIT_TEST");
  }
  if (task.action_count() < 2 || task.action_count() > 256) {
    return absl::InvalidArgumentError(
        absl::StrCat("task.action_count: ", task.action_count(), " is outside 2..256"));
  }
  RETURN_IF_ERROR(ValidateLabels("task.labels", task.labels(), limits));
  return absl::OkStatus();
}

}  // namespace

DemonstrationServiceImpl::DemonstrationServiceImpl(storage::Store* store,
                                                   DemonstrationServiceOptions options)
    : store_(store),
      options_(options),
      registry_(store),
      ingest_pool_(std::make_unique<ThreadPool>(
          options.ingest_threads > 0 ? options.ingest_threads
                                     : std::max(1u, std::thread::hardware_concurrency()),
          "ingest")) {}

DemonstrationServiceImpl::~DemonstrationServiceImpl() = default;

grpc::ServerUnaryReactor* DemonstrationServiceImpl::CreateTask(grpc::CallbackServerContext* context,
                                                               const v1::CreateTaskRequest* request,
                                                               v1::Task* response) {
  absl::StatusOr<security::Caller> caller = options_.access->Check(context, "/metaadapt.v1.DemonstrationService/CreateTask", *request);
  if (!caller.ok()) return FinishNow(context, caller.status());
  if (absl::Status s = ValidateNewTask(request->task(), options_.limits); !s.ok()) {
    return FinishNow(context, s);
  }
  if (store_->FindTask(request->task().name()).ok()) {
    return FinishNow(context, absl::AlreadyExistsError(absl::StrCat(
                                  "task.name: a task named '", request->task().name(),
                                  "' already exists")));
  }
  grpc::ServerUnaryReactor* reactor = context->DefaultReactor();
  store_->CreateTask(request->task(), [reactor, response](absl::StatusOr<v1::Task> task) {
    if (task.ok()) *response = *std::move(task);
    reactor->Finish(ToGrpcStatus(task.status()));
  });
  return reactor;
}

grpc::ServerUnaryReactor* DemonstrationServiceImpl::GetTask(grpc::CallbackServerContext* context,
                                                            const v1::GetTaskRequest* request,
                                                            v1::Task* response) {
  absl::StatusOr<security::Caller> caller = options_.access->Check(context, "/metaadapt.v1.DemonstrationService/GetTask", *request);
  if (!caller.ok()) return FinishNow(context, caller.status());
  if (absl::Status s = ValidateTaskName("name", request->name()); !s.ok()) return FinishNow(context, s);
  absl::StatusOr<storage::TaskRecord> record = store_->FindTask(request->name());
  if (record.ok()) *response = record->task;
  return FinishNow(context, record.status());
}

grpc::ServerUnaryReactor* DemonstrationServiceImpl::ListTasks(grpc::CallbackServerContext* context,
                                                              const v1::ListTasksRequest* request,
                                                              v1::ListTasksResponse* response) {
  absl::StatusOr<security::Caller> caller = options_.access->Check(context, "/metaadapt.v1.DemonstrationService/ListTasks", *request);
  if (!caller.ok()) return FinishNow(context, caller.status());
  for (v1::Task& task : store_->ListTasks(request->split())) {
    if (Access::Reaches(*caller, task.name())) *response->add_tasks() = std::move(task);
  }
  return FinishNow(context, absl::OkStatus());
}

grpc::ServerBidiReactor<grpc::ByteBuffer, grpc::ByteBuffer>* DemonstrationServiceImpl::Record(
    grpc::CallbackServerContext* context) {
  auto* reactor = new RecordReactor(this, context);
  // The client's address without its port: one robot reconnecting from a
  // new port is still one peer.
  const std::string host = reactor->peer().substr(0, reactor->peer().rfind(':'));
  absl::Status refusal;
  {
    absl::MutexLock lock(&mu_);
    const int from_peer = static_cast<int>(std::count_if(
        streams_.begin(), streams_.end(), [&](RecordReactor* r) {
          return r->peer().substr(0, r->peer().rfind(':')) == host;
        }));
    if (shutting_down_) {
      refusal = absl::UnavailableError("server is shutting down; reconnect and resume");
    } else if (static_cast<int>(streams_.size()) >= options_.max_record_streams) {
      refusal = absl::ResourceExhaustedError(absl::StrCat(
          "Record: ", streams_.size(), " streams are open, the limit (--max_record_streams=",
          options_.max_record_streams, "); retry later"));
    } else if (from_peer >= options_.max_record_streams_per_peer) {
      refusal = absl::ResourceExhaustedError(absl::StrCat(
          "Record: ", from_peer, " streams are open from ", host, ", the limit (--max_record_streams_per_peer=",
          options_.max_record_streams_per_peer, "); close one or retry later"));
    }
    streams_.insert(reactor);
  }
  reactor->Begin(refusal);
  return reactor;
}

void DemonstrationServiceImpl::Unregister(RecordReactor* reactor) {
  bool last = false;
  {
    absl::MutexLock lock(&mu_);
    streams_.erase(reactor);
    last = streams_.empty() && !shutting_down_;
  }
  // malloc_trim walks every arena: off the gRPC thread, and only when no
  // stream is left to slow down.
  if (last && options_.release_memory_after_streams) ingest_pool_->Schedule([] { malloc_trim(0); });
}

void DemonstrationServiceImpl::BeginShutdown(absl::Duration timeout) {
  std::vector<RecordReactor*> streams;
  {
    absl::MutexLock lock(&mu_);
    shutting_down_ = true;
    streams.assign(streams_.begin(), streams_.end());
    // Shutdown() only takes the reactor's own lock and never deletes it
    // synchronously (OnDone runs later, on a gRPC thread, and needs mu_).
    for (RecordReactor* reactor : streams) reactor->Shutdown();
    auto all_done = [this]() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_) { return streams_.empty(); };
    mu_.AwaitWithTimeout(absl::Condition(&all_done), timeout);
    if (!streams_.empty()) {
      METAADAPT_LOG(WARNING) << streams_.size() << " Record streams still open after "
                             << absl::FormatDuration(timeout);
    }
  }
}

grpc::ServerUnaryReactor* DemonstrationServiceImpl::ListEpisodes(
    grpc::CallbackServerContext* context, const v1::ListEpisodesRequest* request,
    v1::ListEpisodesResponse* response) {
  absl::StatusOr<security::Caller> caller = options_.access->Check(context, "/metaadapt.v1.DemonstrationService/ListEpisodes", *request);
  if (!caller.ok()) return FinishNow(context, caller.status());
  if (!request->task().empty()) {
    if (absl::Status s = ValidateTaskName("task", request->task()); !s.ok()) {
      return FinishNow(context, s);
    }
  }
  absl::StatusOr<std::vector<v1::Episode>> episodes = store_->ListEpisodes(request->task());
  if (episodes.ok()) {
    for (v1::Episode& e : *episodes) *response->add_episodes() = std::move(e);
  }
  return FinishNow(context, episodes.status());
}

grpc::ServerUnaryReactor* DemonstrationServiceImpl::GetEpisode(grpc::CallbackServerContext* context,
                                                               const v1::GetEpisodeRequest* request,
                                                               v1::GetEpisodeResponse* response) {
  absl::StatusOr<security::Caller> caller = options_.access->Check(context, "/metaadapt.v1.DemonstrationService/GetEpisode", *request);
  if (!caller.ok()) return FinishNow(context, caller.status());
  if (absl::Status s = ValidateEpisodeId("episode_id", request->episode_id()); !s.ok()) {
    return FinishNow(context, s);
  }
  absl::StatusOr<v1::Episode> episode = store_->GetEpisode(request->episode_id());
  if (!episode.ok()) return FinishNow(context, episode.status());
  *response->mutable_episode() = *std::move(episode);
  if (request->include_overrides()) {
    absl::StatusOr<std::vector<v1::OverrideEvent>> events = store_->GetOverrides(request->episode_id());
    if (!events.ok()) return FinishNow(context, events.status());
    for (v1::OverrideEvent& e : *events) *response->add_overrides() = std::move(e);
  }
  return FinishNow(context, absl::OkStatus());
}

grpc::ServerWriteReactor<v1::Step>* DemonstrationServiceImpl::ReadSteps(
    grpc::CallbackServerContext* context, const v1::ReadStepsRequest* request) {
  absl::StatusOr<security::Caller> caller = options_.access->Check(context, "/metaadapt.v1.DemonstrationService/ReadSteps", *request);
  if (!caller.ok()) return Refuse<v1::Step>(caller.status());
  if (absl::Status s = ValidateEpisodeId("episode_id", request->episode_id()); !s.ok()) {
    return new RefusedWriter<v1::Step>(s);
  }
  return new ReadStepsReactor(context, store_, *request, options_.read_ahead_bytes_per_stream,
                              options_.max_read_duration);
}

grpc::ServerUnaryReactor* DemonstrationServiceImpl::DeleteEpisode(
    grpc::CallbackServerContext* context, const v1::DeleteEpisodeRequest* request,
    v1::DeleteEpisodeResponse* response) {
  absl::StatusOr<security::Caller> caller = options_.access->Check(context, "/metaadapt.v1.DemonstrationService/DeleteEpisode", *request);
  if (!caller.ok()) return FinishNow(context, caller.status());
  if (absl::Status s = ValidateEpisodeId("episode_id", request->episode_id()); !s.ok()) {
    return FinishNow(context, s);
  }
  grpc::ServerUnaryReactor* reactor = context->DefaultReactor();
  registry_.Delete(request->episode_id(),
                   [reactor, response](absl::StatusOr<v1::DeleteEpisodeResponse> result) {
                     if (result.ok()) *response = *std::move(result);
                     reactor->Finish(ToGrpcStatus(result.status()));
                   });
  return reactor;
}

grpc::ServerUnaryReactor* DemonstrationServiceImpl::GetServerInfo(
    grpc::CallbackServerContext* context, const v1::GetServerInfoRequest* request,
    v1::ServerInfo* response) {
  absl::StatusOr<security::Caller> caller = options_.access->Check(context, "/metaadapt.v1.DemonstrationService/GetServerInfo", *request);
  if (!caller.ok()) return FinishNow(context, caller.status());
  response->set_max_message_bytes(options_.max_message_bytes);
  response->set_read_ahead_bytes(options_.read_ahead_bytes_per_stream);
  *response->mutable_server_start_time() = ToTimestamp(store_->start_time_ns());
  return FinishNow(context, absl::OkStatus());
}

grpc::ServerUnaryReactor* DemonstrationServiceImpl::GetStats(grpc::CallbackServerContext* context,
                                                             const v1::GetStatsRequest* request,
                                                             v1::GetStatsResponse* response) {
  absl::StatusOr<security::Caller> caller = options_.access->Check(context, "/metaadapt.v1.DemonstrationService/GetStats", *request);
  if (!caller.ok()) return FinishNow(context, caller.status());
  absl::StatusOr<v1::GetStatsResponse> stats = store_->Stats();
  if (stats.ok()) *response = *std::move(stats);
  return FinishNow(context, stats.status());
}

}  // namespace metaadapt::service
