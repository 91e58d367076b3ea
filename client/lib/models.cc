#include "client/lib/models.h"

#include <chrono>

#include "absl/strings/str_cat.h"
#include "common/grpc_status.h"
#include "common/hash.h"
#include "common/status.h"

namespace metaadapt::client {

absl::StatusOr<v1::WorldModel> FetchWorldModel(v1::ModelService::Stub& stub, int64_t version,
                                               std::string* sheet_png, int64_t timeout_ms) {
  grpc::ClientContext context;
  context.set_deadline(std::chrono::system_clock::now() + std::chrono::milliseconds(timeout_ms));
  v1::GetWorldModelRequest request;
  request.set_version(version);
  request.set_include_reconstruction_sheet(sheet_png != nullptr);
  std::unique_ptr<grpc::ClientReader<v1::WorldModelChunk>> reader = stub.GetWorldModel(&context, request);
  v1::WorldModelChunk chunk;
  std::string bytes;
  int64_t expected = -1;
  uint64_t expected_hash = 0;
  while (reader->Read(&chunk)) {
    if (chunk.has_header()) {
      expected = chunk.serialized_bytes();
      expected_hash = chunk.serialized_xxh64();
      bytes.reserve(static_cast<size_t>(expected));
    }
    bytes.append(chunk.data());
    if (sheet_png != nullptr && !chunk.reconstruction_sheet_png().empty()) {
      *sheet_png = chunk.reconstruction_sheet_png();
    }
  }
  RETURN_IF_ERROR(FromGrpcStatus(reader->Finish()));
  if (expected < 0 || static_cast<int64_t>(bytes.size()) != expected || Hash64(bytes) != expected_hash) {
    return absl::DataLossError(absl::StrCat("world model: received ", bytes.size(),
                                            " bytes, the server announced ", expected,
                                            " (or the hash differs)"));
  }
  v1::WorldModel model;
  if (!model.ParseFromString(bytes)) return absl::DataLossError("world model: does not parse");
  return model;
}

absl::StatusOr<v1::Policy> FetchPolicy(v1::ModelService::Stub& stub, const std::string& task,
                                       int64_t version, int64_t timeout_ms, bool metadata_only) {
  grpc::ClientContext context;
  context.set_deadline(std::chrono::system_clock::now() + std::chrono::milliseconds(timeout_ms));
  v1::GetPolicyRequest request;
  request.set_task(task);
  request.set_version(version);
  request.set_metadata_only(metadata_only);
  v1::Policy policy;
  RETURN_IF_ERROR(FromGrpcStatus(stub.GetPolicy(&context, request, &policy)));
  return policy;
}

}  // namespace metaadapt::client
