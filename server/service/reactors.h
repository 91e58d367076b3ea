// Small reactor helpers shared by the gRPC services.
//
//   return FinishNow(context, status);          // a unary RPC answered at once
//   return Refuse<v1::Step>(status);              // a server stream refused before it starts
//   auto* w = new QueueWriter<T>();  ...  w->Start(chunks, status);  // written in order, maybe later
//   auto* w = new PushWriter<T>();  w->Push(progress, final);          // fed by a producer thread
#ifndef METAADAPT_SERVER_SERVICE_REACTORS_H_
#define METAADAPT_SERVER_SERVICE_REACTORS_H_

#include <deque>
#include <functional>
#include <vector>

#include <grpcpp/server_context.h>
#include <grpcpp/support/server_callback.h>

#include "absl/base/thread_annotations.h"
#include "absl/synchronization/mutex.h"

#include "absl/status/status.h"
#include "common/grpc_status.h"
#include "common/status.h"

namespace metaadapt::service {

inline grpc::ServerUnaryReactor* FinishNow(grpc::CallbackServerContext* context,
                                           const absl::Status& status) {
  grpc::ServerUnaryReactor* reactor = context->DefaultReactor();
  reactor->Finish(ToGrpcStatus(status));
  return reactor;
}

// A server-streaming reactor that writes nothing and ends with `status`.
template <typename T>
class RefusedWriter final : public grpc::ServerWriteReactor<T> {
 public:
  explicit RefusedWriter(const absl::Status& status) { this->Finish(ToGrpcStatus(status)); }
  void OnDone() override { delete this; }
};

// The state of a server stream written from other threads: the messages
// queued, the one being written, the end queued, the client's cancel. It
// performs nothing itself: each event returns what the reactor must do next
// (start a write, finish, or nothing), so that the rules are one piece of
// code, tested without gRPC (tests/server/reactors_test.cc).
//
// Rules: one write at a time; once a cancel or a failed write is seen, no
// further write starts and the stream finishes CANCELLED as soon as no write
// is in flight (also when the write in flight then succeeds); the end
// status is sent after every queued message. newest_only: a queued message
// not yet being written is replaced by the next (progress reports and
// policies supersede each other). hold_until_end: a cancel does not finish
// the stream before End() (the producer still holds the reactor and will
// call End(): the reactor must outlive that call).
//
// Thread safety: none; the reactor calls it under its mutex.
template <typename T>
class StreamState {
 public:
  struct Action {
    enum Kind { kNone, kWrite, kFinish } kind = kNone;
    const T* message = nullptr;  // kWrite: valid until the write completes
    absl::Status status;         // kFinish
  };

  StreamState(bool newest_only, bool hold_until_end)
      : newest_only_(newest_only), hold_until_end_(hold_until_end) {}

  // Ignored once the end is queued or the stream has finished.
  Action Push(T message) {
    if (end_queued_ || finished_) return {};
    if (newest_only_ && !pending_.empty()) {
      pending_.back() = std::move(message);
    } else {
      pending_.push_back(std::move(message));
    }
    return Next();
  }
  // The stream ends with `status` after the queued messages; only the first
  // End counts.
  Action End(const absl::Status& status) {
    if (end_queued_ || finished_) return {};
    end_queued_ = true;
    end_status_ = status;
    return Next();
  }
  Action WriteDone(bool ok) {
    writing_ = false;
    if (!ok) cancelled_ = true;
    return Next();
  }
  Action Cancel() {
    cancelled_ = true;
    return Next();
  }
  bool finished() const { return finished_; }

 private:
  Action Next() {
    if (writing_ || finished_) return {};
    if (cancelled_) {
      if (hold_until_end_ && !end_queued_) return {};
      finished_ = true;
      return {Action::kFinish, nullptr, absl::CancelledError("cancelled by the client")};
    }
    if (!pending_.empty()) {
      current_ = std::move(pending_.front());
      pending_.pop_front();
      writing_ = true;
      return {Action::kWrite, &current_, absl::OkStatus()};
    }
    if (end_queued_) {
      finished_ = true;
      return {Action::kFinish, nullptr, end_status_};
    }
    return {};
  }

  const bool newest_only_;
  const bool hold_until_end_;
  std::deque<T> pending_;
  T current_;
  absl::Status end_status_;
  bool writing_ = false;
  bool end_queued_ = false;
  bool cancelled_ = false;
  bool finished_ = false;
};

// A server-streaming reactor driven by a StreamState. on_done runs once,
// before the reactor deletes itself (unsubscribe producers there).
template <typename T>
class StreamWriter : public grpc::ServerWriteReactor<T> {
 public:
  void set_on_done(std::function<void()> on_done) {
    absl::MutexLock lock(&mu_);
    on_done_ = std::move(on_done);
  }

  void OnWriteDone(bool ok) override {
    absl::MutexLock lock(&mu_);
    Do(state_.WriteDone(ok));
  }
  void OnCancel() override {
    absl::MutexLock lock(&mu_);
    Do(state_.Cancel());
  }
  void OnDone() override {
    std::function<void()> on_done;
    {
      absl::MutexLock lock(&mu_);
      on_done = std::move(on_done_);
    }
    if (on_done) on_done();
    delete this;
  }

 protected:
  StreamWriter(bool newest_only, bool hold_until_end) : state_(newest_only, hold_until_end) {}

  void Do(const typename StreamState<T>::Action& action) ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_) {
    if (action.kind == StreamState<T>::Action::kWrite) this->StartWrite(action.message);
    if (action.kind == StreamState<T>::Action::kFinish) this->Finish(ToGrpcStatus(action.status));
  }

  absl::Mutex mu_;
  StreamState<T> state_ ABSL_GUARDED_BY(mu_);
  std::function<void()> on_done_ ABSL_GUARDED_BY(mu_);
};

template <typename T>
grpc::ServerWriteReactor<T>* Refuse(const absl::Status& status) {
  return new RefusedWriter<T>(status);
}

// A server stream that writes a list of messages in order and then ends
// with a status. Start() may be called later, from any thread (after work
// done elsewhere); the reactor lives until then even if the client goes
// away, so Start() never touches a deleted reactor. Call Start() once.
template <typename T>
class QueueWriter final : public StreamWriter<T> {
 public:
  QueueWriter() : StreamWriter<T>(/*newest_only=*/false, /*hold_until_end=*/true) {}
  explicit QueueWriter(std::vector<T> messages) : QueueWriter() {
    Start(std::move(messages), absl::OkStatus());
  }

  void Start(std::vector<T> messages, const absl::Status& status) {
    absl::MutexLock lock(&this->mu_);
    for (T& message : messages) this->Do(this->state_.Push(std::move(message)));
    this->Do(this->state_.End(status));
  }
};

// A server stream fed from another thread: Push() queues a message; while a
// write is in flight only the newest non-final message is kept; a final
// message is always written and then the stream ends with final_status.
// A cancel finishes the stream at once (producers are unsubscribed in
// on_done, so none pushes after the reactor is gone).
template <typename T>
class PushWriter final : public StreamWriter<T> {
 public:
  PushWriter() : StreamWriter<T>(/*newest_only=*/true, /*hold_until_end=*/false) {}

  void Push(const T& message, bool final, const absl::Status& final_status = absl::OkStatus()) {
    absl::MutexLock lock(&this->mu_);
    this->Do(this->state_.Push(message));
    if (final) this->Do(this->state_.End(final_status));
  }
  // Ends the stream with `status` after what is queued.
  void FinishWith(const absl::Status& status) {
    absl::MutexLock lock(&this->mu_);
    this->Do(this->state_.End(status));
  }
};

}  // namespace metaadapt::service

#endif  // METAADAPT_SERVER_SERVICE_REACTORS_H_
