// Small reactor helpers shared by the gRPC services.
//
//   return FinishNow(context, status);          // a unary RPC answered at once
//   return new RefusedWriter<v1::Step>(status);  // a server stream refused before it starts
//   auto* w = new QueueWriter<T>();  ...  w->Start(chunks, status);  // written in order, maybe later
#ifndef METAADAPT_SERVER_SERVICE_REACTORS_H_
#define METAADAPT_SERVER_SERVICE_REACTORS_H_

#include <vector>

#include <grpcpp/support/server_callback.h>

#include "absl/base/thread_annotations.h"
#include "absl/synchronization/mutex.h"

#include "absl/status/status.h"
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

// A server stream that writes a list of messages in order and then ends
// with a status. Start() may be called later, from any thread (after work
// done elsewhere); the reactor lives until then even if the client goes
// away, so Start() never touches a deleted reactor. Call Start() once.
template <typename T>
class QueueWriter final : public grpc::ServerWriteReactor<T> {
 public:
  QueueWriter() = default;
  explicit QueueWriter(std::vector<T> messages) { Start(std::move(messages), absl::OkStatus()); }

  void Start(std::vector<T> messages, const absl::Status& status) {
    absl::MutexLock lock(&mu_);
    messages_ = std::move(messages);
    status_ = status;
    started_ = true;
    NextLocked();
  }
  void OnWriteDone(bool ok) override {
    absl::MutexLock lock(&mu_);
    writing_ = false;
    if (!ok) cancelled_ = true;
    NextLocked();
  }
  void OnCancel() override {
    absl::MutexLock lock(&mu_);
    cancelled_ = true;
    NextLocked();
  }
  void OnDone() override { delete this; }

 private:
  void NextLocked() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_) {
    if (!started_ || writing_ || finished_) return;
    if (cancelled_) {
      finished_ = true;
      this->Finish(grpc::Status(grpc::StatusCode::CANCELLED, "cancelled by the client"));
    } else if (next_ < messages_.size()) {
      writing_ = true;
      this->StartWrite(&messages_[next_++]);
    } else {
      finished_ = true;
      this->Finish(ToGrpcStatus(status_));
    }
  }

  absl::Mutex mu_;
  std::vector<T> messages_ ABSL_GUARDED_BY(mu_);
  absl::Status status_ ABSL_GUARDED_BY(mu_);
  size_t next_ ABSL_GUARDED_BY(mu_) = 0;
  bool started_ ABSL_GUARDED_BY(mu_) = false;
  bool writing_ ABSL_GUARDED_BY(mu_) = false;
  bool cancelled_ ABSL_GUARDED_BY(mu_) = false;
  bool finished_ ABSL_GUARDED_BY(mu_) = false;
};

}  // namespace metaadapt::service

#endif  // METAADAPT_SERVER_SERVICE_REACTORS_H_
