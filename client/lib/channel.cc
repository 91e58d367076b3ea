#include "client/lib/channel.h"

#include <algorithm>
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

}  // namespace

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
