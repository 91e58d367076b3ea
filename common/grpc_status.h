// The one place where absl::Status and grpc::Status are converted.
//
//   return ToGrpcStatus(status);                  // in an RPC handler
//   RETURN_IF_ERROR(FromGrpcStatus(reader->Finish()));  // in a client
#ifndef METAADAPT_COMMON_GRPC_STATUS_H_
#define METAADAPT_COMMON_GRPC_STATUS_H_

#include <cstddef>

#include <grpcpp/support/status.h>

#include "absl/status/status.h"
#include "common/status.h"

namespace metaadapt {

// Messages longer than this are cut before they cross the wire, so that a
// client's bad input cannot make the server echo megabytes back.
inline constexpr size_t kMaxStatusMessageBytes = 1024;

// absl -> gRPC, same canonical code, message cut to kMaxStatusMessageBytes.
grpc::Status ToGrpcStatus(const absl::Status& status);

// gRPC -> absl, same canonical code and message.
absl::Status FromGrpcStatus(const grpc::Status& status);

}  // namespace metaadapt

#endif  // METAADAPT_COMMON_GRPC_STATUS_H_
