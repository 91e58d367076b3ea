// Fetching the messages an Agent (agent.h) is made from, through
// ModelService: the world model, reassembled from its chunks, and a
// policy. Thread safe as the stub is (gRPC stubs are).
#ifndef METAADAPT_CLIENT_LIB_MODELS_H_
#define METAADAPT_CLIENT_LIB_MODELS_H_

#include <cstdint>
#include <string>

#include <grpcpp/grpcpp.h>

#include "absl/status/statusor.h"
#include "metaadapt/v1/model.grpc.pb.h"

namespace metaadapt::client {

// The world model `version` (0: the latest) through ModelService.
// GetWorldModel, reassembled from its chunks and checked against the size
// and XXH64 the server sent. sheet_png, if given, receives the
// reconstruction sheet. Deadline: `timeout_ms`.
absl::StatusOr<v1::WorldModel> FetchWorldModel(v1::ModelService::Stub& stub, int64_t version,
                                               std::string* sheet_png = nullptr,
                                               int64_t timeout_ms = 60000);
// A task's policy ("" for the global theta*), version 0: the latest;
// metadata_only leaves the parameters out (provenance only).
absl::StatusOr<v1::Policy> FetchPolicy(v1::ModelService::Stub& stub, const std::string& task,
                                       int64_t version, int64_t timeout_ms = 10000,
                                       bool metadata_only = false);

}  // namespace metaadapt::client

#endif  // METAADAPT_CLIENT_LIB_MODELS_H_
