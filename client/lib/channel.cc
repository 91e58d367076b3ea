#include "client/lib/channel.h"

#include <algorithm>
#include <cstdlib>
#include <fstream>
#include <sstream>
#include <limits>

#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include <grpcpp/support/client_interceptor.h>
#include "common/grpc_status.h"
#include "common/status.h"
#include "metaadapt/v1/demonstration.grpc.pb.h"

namespace metaadapt::client {
namespace {

// A step read back carries its frame plus a few fields of its own.
constexpr int64_t kFramingHeadroomBytes = 64 << 10;

std::shared_ptr<grpc::ChannelCredentials> CredentialsOf(const ChannelOptions& options) {
  return options.credentials ? options.credentials : grpc::InsecureChannelCredentials();
}

// Adds the bearer token to every call's initial metadata. An interceptor,
// not call credentials: gRPC sends call credentials only over TLS, and a
// loopback server with --require_tokens wants them in plaintext too.
class BearerInterceptor : public grpc::experimental::Interceptor {
 public:
  explicit BearerInterceptor(const std::string* value) : value_(value) {}
  void Intercept(grpc::experimental::InterceptorBatchMethods* methods) override {
    if (methods->QueryInterceptionHookPoint(grpc::experimental::InterceptionHookPoints::PRE_SEND_INITIAL_METADATA)) {
      methods->GetSendInitialMetadata()->insert({"authorization", *value_});
    }
    methods->Proceed();
  }

 private:
  const std::string* value_;
};

class BearerInterceptorFactory : public grpc::experimental::ClientInterceptorFactoryInterface {
 public:
  explicit BearerInterceptorFactory(const std::string& token) : value_(absl::StrCat("Bearer ", token)) {}
  grpc::experimental::Interceptor* CreateClientInterceptor(grpc::experimental::ClientRpcInfo* info) override {
    return new BearerInterceptor(&value_);
  }

 private:
  const std::string value_;  // outlives the channel's interceptors (owned by the channel)
};

absl::StatusOr<std::string> ReadPem(const std::string& path, const char* flag) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return absl::InvalidArgumentError(absl::StrCat(flag, ": cannot read '", path, "'"));
  std::stringstream bytes;
  bytes << in.rdbuf();
  return bytes.str();
}

}  // namespace

absl::StatusOr<std::shared_ptr<grpc::ChannelCredentials>> ClientCredentials(const TlsClientFiles& files) {
  if (files.ca_path.empty() && files.cert_path.empty() && files.key_path.empty()) return nullptr;
  if (files.cert_path.empty() != files.key_path.empty()) {
    return absl::InvalidArgumentError(absl::StrCat(files.cert_path.empty() ? "--tls_cert" : "--tls_key",
                                                   ": --tls_cert and --tls_key go together"));
  }
  grpc::SslCredentialsOptions ssl;
  // Without --tls_ca the system's roots verify the server.
  if (!files.ca_path.empty()) {
    ASSIGN_OR_RETURN(ssl.pem_root_certs, ReadPem(files.ca_path, "--tls_ca"));
  }
  if (!files.cert_path.empty()) {
    ASSIGN_OR_RETURN(ssl.pem_cert_chain, ReadPem(files.cert_path, "--tls_cert"));
    ASSIGN_OR_RETURN(ssl.pem_private_key, ReadPem(files.key_path, "--tls_key"));
  }
  return grpc::SslCredentials(ssl);
}

std::shared_ptr<grpc::Channel> MakeChannel(const std::string& target, const ChannelOptions& options,
                                           const grpc::ChannelArguments& base_args) {
  grpc::ChannelArguments args = base_args;
  if (options.keepalive > absl::ZeroDuration()) {
    args.SetInt(GRPC_ARG_KEEPALIVE_TIME_MS, static_cast<int>(absl::ToInt64Milliseconds(options.keepalive)));
    args.SetInt(GRPC_ARG_KEEPALIVE_TIMEOUT_MS, static_cast<int>(absl::ToInt64Milliseconds(options.keepalive_timeout)));
    args.SetInt(GRPC_ARG_HTTP2_MAX_PINGS_WITHOUT_DATA, 0);
  }
  if (options.token.empty()) return grpc::CreateCustomChannel(target, CredentialsOf(options), args);
  std::vector<std::unique_ptr<grpc::experimental::ClientInterceptorFactoryInterface>> factories;
  factories.push_back(std::make_unique<BearerInterceptorFactory>(options.token));
  return grpc::experimental::CreateCustomChannelWithInterceptors(target, CredentialsOf(options), args,
                                                                 std::move(factories));
}

absl::StatusOr<std::string> TokenFromFlags(const std::string& token, const std::string& token_file) {
  if (!token.empty()) return token;
  if (!token_file.empty()) {
    ASSIGN_OR_RETURN(std::string text, ReadPem(token_file, "--token_file"));
    return std::string(absl::StripAsciiWhitespace(text));
  }
  const char* env = std::getenv("METAADAPT_TOKEN");
  return env != nullptr ? std::string(absl::StripAsciiWhitespace(env)) : std::string();
}

absl::StatusOr<v1::ServerInfo> GetServerInfo(const std::string& target,
                                             const ChannelOptions& options) {
  auto stub = v1::DemonstrationService::NewStub(MakeChannel(target, options));
  grpc::ClientContext context;
  context.set_deadline(absl::ToChronoTime(absl::Now() + options.timeout));
  context.set_wait_for_ready(true);  // a server still starting is waited for
  v1::ServerInfo info;
  const grpc::Status status = stub->GetServerInfo(&context, v1::GetServerInfoRequest(), &info);
  if (!status.ok()) {
    return Annotate(FromGrpcStatus(status), absl::StrCat("GetServerInfo from ", target));
  }
  if (info.max_message_bytes() <= 0) {
    return absl::FailedPreconditionError(absl::StrCat(
        "GetServerInfo from ", target, ": max_message_bytes ", info.max_message_bytes(),
        " is not positive"));
  }
  return info;
}

grpc::ChannelArguments ServerChannelArguments(int64_t max_message_bytes) {
  const int limit = static_cast<int>(std::min<int64_t>(std::numeric_limits<int>::max(),
                                                       max_message_bytes + kFramingHeadroomBytes));
  grpc::ChannelArguments args;
  args.SetMaxReceiveMessageSize(limit);
  args.SetMaxSendMessageSize(limit);
  return args;
}

absl::StatusOr<std::shared_ptr<grpc::Channel>> ConnectToServer(const std::string& target,
                                                               const ChannelOptions& options) {
  ASSIGN_OR_RETURN(const v1::ServerInfo info, GetServerInfo(target, options));
  return MakeChannel(target, options, ServerChannelArguments(info.max_message_bytes()));
}

}  // namespace metaadapt::client
