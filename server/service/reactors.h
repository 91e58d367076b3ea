// Small reactor helpers shared by the gRPC services.
//
//   return FinishNow(context, status);          // a unary RPC answered at once
//   return new RefusedWriter<v1::Step>(status);  // a server stream refused before it starts
#ifndef METAADAPT_SERVER_SERVICE_REACTORS_H_
#define METAADAPT_SERVER_SERVICE_REACTORS_H_

#include <grpcpp/support/server_callback.h>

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

}  // namespace metaadapt::service

#endif  // METAADAPT_SERVER_SERVICE_REACTORS_H_
