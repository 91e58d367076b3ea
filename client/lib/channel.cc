#include "client/lib/channel.h"

#include <algorithm>
#include <fstream>
#include <sstream>
#include <limits>

#include "absl/strings/str_cat.h"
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

absl::StatusOr<v1::ServerInfo> GetServerInfo(const std::string& target,
                                             const ChannelOptions& options) {
  auto stub = v1::DemonstrationService::NewStub(grpc::CreateChannel(target, CredentialsOf(options)));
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
  return grpc::CreateCustomChannel(target, CredentialsOf(options),
                                   ServerChannelArguments(info.max_message_bytes()));
}

}  // namespace metaadapt::client
