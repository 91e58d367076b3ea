#include "server/service/reflection_service.h"

#include <google/protobuf/descriptor.pb.h>

#include "absl/strings/str_cat.h"
#include "descriptor_set.h"

namespace metaadapt::service {
namespace {

// Every symbol a client may ask for by name: messages (nested too), enums,
// services and their methods, at their full names.
void IndexMessage(const google::protobuf::DescriptorProto& message, const std::string& scope, const std::string& file,
                  absl::flat_hash_map<std::string, std::string>* symbols) {
  const std::string name = absl::StrCat(scope, ".", message.name());
  (*symbols)[name] = file;
  for (const auto& nested : message.nested_type()) IndexMessage(nested, name, file, symbols);
  for (const auto& e : message.enum_type()) (*symbols)[absl::StrCat(name, ".", e.name())] = file;
  for (const auto& field : message.field()) (*symbols)[absl::StrCat(name, ".", field.name())] = file;
}

// One stream's reactor, for either version (their messages have the same
// fields): read a request, answer it, read the next.
template <typename Request, typename Response>
class Reactor final : public grpc::ServerBidiReactor<Request, Response> {
 public:
  explicit Reactor(std::shared_ptr<const DescriptorIndex> index) : index_(std::move(index)) {
    this->StartRead(&request_);
  }
  void OnReadDone(bool ok) override {
    if (!ok) {
      this->Finish(grpc::Status::OK);
      return;
    }
    Answer();
    this->StartWrite(&response_);
  }
  void OnWriteDone(bool ok) override {
    if (!ok) {
      this->Finish(grpc::Status(grpc::StatusCode::UNAVAILABLE, "reflection: the client went away"));
      return;
    }
    this->StartRead(&request_);
  }
  void OnDone() override { delete this; }

 private:
  void Error(grpc::StatusCode code, const std::string& message) {
    response_.mutable_error_response()->set_error_code(static_cast<int>(code));
    response_.mutable_error_response()->set_error_message(message);
  }
  void Files(const std::string& name) {
    auto* out = response_.mutable_file_descriptor_response();
    for (const std::string* file : index_->FileWithImports(name, &sent_)) out->add_file_descriptor_proto(*file);
  }
  void Answer() {
    response_.Clear();
    response_.set_valid_host(request_.host());
    *response_.mutable_original_request() = request_;
    switch (request_.message_request_case()) {
      case Request::kListServices:
        for (const std::string& s : index_->services()) {
          response_.mutable_list_services_response()->add_service()->set_name(s);
        }
        break;
      case Request::kFileByFilename:
        if (!index_->HasFile(request_.file_by_filename())) {
          Error(grpc::StatusCode::NOT_FOUND, absl::StrCat("file_by_filename: no file '", request_.file_by_filename(), "'"));
        } else {
          Files(request_.file_by_filename());
        }
        break;
      case Request::kFileContainingSymbol: {
        const std::string* file = index_->FileOfSymbol(request_.file_containing_symbol());
        if (file == nullptr) {
          Error(grpc::StatusCode::NOT_FOUND,
                absl::StrCat("file_containing_symbol: no symbol '", request_.file_containing_symbol(), "'"));
        } else {
          Files(*file);
        }
        break;
      }
      case Request::kFileContainingExtension:
        Error(grpc::StatusCode::NOT_FOUND, "file_containing_extension: the API defines no extensions");
        break;
      case Request::kAllExtensionNumbersOfType:
        if (index_->FileOfSymbol(request_.all_extension_numbers_of_type()) == nullptr) {
          Error(grpc::StatusCode::NOT_FOUND,
                absl::StrCat("all_extension_numbers_of_type: no type '", request_.all_extension_numbers_of_type(), "'"));
        } else {
          response_.mutable_all_extension_numbers_response()->set_base_type_name(
              request_.all_extension_numbers_of_type());
        }
        break;
      default:
        Error(grpc::StatusCode::INVALID_ARGUMENT, "message_request: not set");
    }
  }

  std::shared_ptr<const DescriptorIndex> index_;
  Request request_;
  Response response_;
  absl::flat_hash_map<std::string, bool> sent_;  // files already sent on this stream
};

}  // namespace

absl::StatusOr<std::shared_ptr<const DescriptorIndex>> DescriptorIndex::Create(const std::string& serialized_set,
                                                                               std::vector<std::string> services) {
  google::protobuf::FileDescriptorSet set;
  if (!set.ParseFromString(serialized_set)) {
    return absl::InvalidArgumentError("reflection: the descriptor set does not parse");
  }
  auto index = std::make_shared<DescriptorIndex>();
  index->services_ = std::move(services);
  for (const google::protobuf::FileDescriptorProto& file : set.file()) {
    File& f = index->files_[file.name()];
    f.serialized = file.SerializeAsString();
    f.imports.assign(file.dependency().begin(), file.dependency().end());
    const std::string package = file.package();
    auto scoped = [&](const std::string& name) { return package.empty() ? name : absl::StrCat(package, ".", name); };
    for (const auto& message : file.message_type()) {
      if (package.empty()) {
        index->symbol_to_file_[message.name()] = file.name();
      }
      IndexMessage(message, package, file.name(), &index->symbol_to_file_);
    }
    for (const auto& e : file.enum_type()) index->symbol_to_file_[scoped(e.name())] = file.name();
    for (const auto& s : file.service()) {
      index->symbol_to_file_[scoped(s.name())] = file.name();
      for (const auto& m : s.method()) index->symbol_to_file_[absl::StrCat(scoped(s.name()), ".", m.name())] = file.name();
    }
  }
  for (const std::string& s : index->services_) {
    if (!index->symbol_to_file_.contains(s)) {
      return absl::InvalidArgumentError(absl::StrCat("reflection: service '", s, "' is not in the descriptor set"));
    }
  }
  return std::shared_ptr<const DescriptorIndex>(std::move(index));
}

const std::string* DescriptorIndex::FileOfSymbol(const std::string& symbol) const {
  auto it = symbol_to_file_.find(symbol);
  return it == symbol_to_file_.end() ? nullptr : &it->second;
}

std::vector<const std::string*> DescriptorIndex::FileWithImports(const std::string& name,
                                                                 absl::flat_hash_map<std::string, bool>* sent) const {
  std::vector<const std::string*> out;
  // Depth first, imports before the file that needs them.
  std::vector<std::pair<const std::string*, bool>> stack = {{&name, false}};
  while (!stack.empty()) {
    auto [file, expanded] = stack.back();
    stack.pop_back();
    auto it = files_.find(*file);
    if (it == files_.end()) continue;
    if (expanded) {
      if (!(*sent)[*file]) {
        (*sent)[*file] = true;
        out.push_back(&it->second.serialized);
      }
      continue;
    }
    if (sent->contains(*file) && (*sent)[*file]) continue;
    stack.push_back({file, true});
    for (const std::string& import : it->second.imports) {
      if (!sent->contains(import) || !(*sent)[import]) stack.push_back({&import, false});
    }
  }
  return out;
}

absl::StatusOr<std::shared_ptr<const DescriptorIndex>> EmbeddedDescriptors(std::vector<std::string> services) {
  return DescriptorIndex::Create(
      std::string(reinterpret_cast<const char*>(proto::kDescriptorSet), proto::kDescriptorSetSize),
      std::move(services));
}

grpc::ServerBidiReactor<grpc::reflection::v1::ServerReflectionRequest, grpc::reflection::v1::ServerReflectionResponse>*
ReflectionV1::ServerReflectionInfo(grpc::CallbackServerContext*) {
  return new Reactor<grpc::reflection::v1::ServerReflectionRequest, grpc::reflection::v1::ServerReflectionResponse>(
      index_);
}

grpc::ServerBidiReactor<grpc::reflection::v1alpha::ServerReflectionRequest,
                        grpc::reflection::v1alpha::ServerReflectionResponse>*
ReflectionV1Alpha::ServerReflectionInfo(grpc::CallbackServerContext*) {
  return new Reactor<grpc::reflection::v1alpha::ServerReflectionRequest,
                     grpc::reflection::v1alpha::ServerReflectionResponse>(index_);
}

}  // namespace metaadapt::service
