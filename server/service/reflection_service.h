// Server reflection (grpc.reflection.v1 and v1alpha) from the descriptor
// set protoc wrote at build time (proto/descriptor_set.h) instead of the
// generated code's descriptors, which carry neither json_name nor comments:
// so grpcurl prints lowerCamelCase JSON, as the proto3 JSON mapping has it,
// and `grpcurl describe` shows every RPC's and field's comment.
//
// Answers ListServices (the services the server registers), FileByFilename
// and FileContainingSymbol (the file with its transitive imports, each sent
// once per stream), FileContainingExtension and AllExtensionNumbersOfType
// (none: the API defines no extensions; NOT_FOUND and an empty list).
//
// Thread safety: the index is built once at construction and read only;
// each stream is its own reactor.
#ifndef METAADAPT_SERVER_SERVICE_REFLECTION_SERVICE_H_
#define METAADAPT_SERVER_SERVICE_REFLECTION_SERVICE_H_

#include <memory>
#include <string>
#include <vector>

#include "absl/container/flat_hash_map.h"
#include "absl/status/statusor.h"
#include "grpc/reflection/v1/reflection.grpc.pb.h"
#include "grpc/reflection/v1alpha/reflection.grpc.pb.h"

namespace metaadapt::service {

// The files and symbols of a FileDescriptorSet.
class DescriptorIndex {
 public:
  // INVALID_ARGUMENT if the bytes do not parse as a FileDescriptorSet.
  static absl::StatusOr<std::shared_ptr<const DescriptorIndex>> Create(const std::string& serialized_set,
                                                                       std::vector<std::string> services);

  const std::vector<std::string>& services() const { return services_; }
  // The file's name, or nullptr if unknown.
  const std::string* FileOfSymbol(const std::string& symbol) const;
  bool HasFile(const std::string& name) const { return files_.contains(name); }
  // `name` and its transitive imports, dependencies first, leaving out
  // those in *sent (which receives the ones returned).
  std::vector<const std::string*> FileWithImports(const std::string& name,
                                                  absl::flat_hash_map<std::string, bool>* sent) const;

 private:
  struct File {
    std::string serialized;  // FileDescriptorProto
    std::vector<std::string> imports;
  };
  std::vector<std::string> services_;
  absl::flat_hash_map<std::string, File> files_;
  absl::flat_hash_map<std::string, std::string> symbol_to_file_;
};

// The embedded descriptor set (proto/descriptor_set.h), indexed once.
absl::StatusOr<std::shared_ptr<const DescriptorIndex>> EmbeddedDescriptors(std::vector<std::string> services);

class ReflectionV1 final : public grpc::reflection::v1::ServerReflection::CallbackService {
 public:
  explicit ReflectionV1(std::shared_ptr<const DescriptorIndex> index) : index_(std::move(index)) {}
  grpc::ServerBidiReactor<grpc::reflection::v1::ServerReflectionRequest, grpc::reflection::v1::ServerReflectionResponse>*
  ServerReflectionInfo(grpc::CallbackServerContext* context) override;

 private:
  std::shared_ptr<const DescriptorIndex> index_;
};

class ReflectionV1Alpha final : public grpc::reflection::v1alpha::ServerReflection::CallbackService {
 public:
  explicit ReflectionV1Alpha(std::shared_ptr<const DescriptorIndex> index) : index_(std::move(index)) {}
  grpc::ServerBidiReactor<grpc::reflection::v1alpha::ServerReflectionRequest,
                          grpc::reflection::v1alpha::ServerReflectionResponse>*
  ServerReflectionInfo(grpc::CallbackServerContext* context) override;

 private:
  std::shared_ptr<const DescriptorIndex> index_;
};

}  // namespace metaadapt::service

#endif  // METAADAPT_SERVER_SERVICE_REFLECTION_SERVICE_H_
