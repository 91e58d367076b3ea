// Channels to a metaadapt server whose message limits match the server's.
//
// gRPC clients refuse, by default, to receive a message over 4 MiB, while
// the server accepts frames up to its --max_message_bytes (16 MiB by
// default) and sends them back in ReadSteps. A channel from ConnectToServer
// asks the server for that limit once (GetServerInfo) and sets its own
// receive and send limits to match, so that every frame the server took can
// be read back.
//
//   ASSIGN_OR_RETURN(std::shared_ptr<grpc::Channel> channel, client::ConnectToServer(target));
//   auto demos = v1::DemonstrationService::NewStub(channel);
//
// Thread safety: the functions keep no state; the channel is gRPC's (thread
// safe).
#ifndef METAADAPT_CLIENT_LIB_CHANNEL_H_
#define METAADAPT_CLIENT_LIB_CHANNEL_H_

#include <memory>
#include <string>

#include <grpcpp/grpcpp.h>

#include "absl/status/statusor.h"
#include "absl/time/time.h"
#include "metaadapt/v1/demonstration.pb.h"

namespace metaadapt::client {

struct ChannelOptions {
  // nullptr: plaintext (InsecureChannelCredentials).
  std::shared_ptr<grpc::ChannelCredentials> credentials;
  // A bearer token ("mta_..."), sent as "authorization: Bearer <token>" on
  // every call (empty: none).
  std::string token;
  // How long the GetServerInfo call may take, connecting included.
  absl::Duration timeout = absl::Seconds(10);
  // HTTP/2 keepalive while a call is open: a ping this often, and the
  // connection is given up (its calls fail UNAVAILABLE, a Recorder
  // reconnects) when one goes unanswered for keepalive_timeout. Without it
  // a link that dies silently leaves a stream waiting for acks until TCP
  // gives up, many minutes later. The server accepts pings every 10 s by
  // default (--keepalive_min_client_interval_s); 0 turns them off.
  absl::Duration keepalive = absl::Seconds(20);
  absl::Duration keepalive_timeout = absl::Seconds(10);
};

// A client's TLS files: the CA bundle that signed the server's certificate,
// and for mutual TLS the client's own certificate chain and key. All empty:
// plaintext.
struct TlsClientFiles {
  std::string ca_path;
  std::string cert_path;
  std::string key_path;
};

// Credentials from the files (nullptr when all are empty: plaintext).
// INVALID_ARGUMENT naming --tls_ca, --tls_cert or --tls_key when a file
// cannot be read, or a certificate comes without its key.
absl::StatusOr<std::shared_ptr<grpc::ChannelCredentials>> ClientCredentials(const TlsClientFiles& files);

// The bearer token of a client tool: --token, else the file --token_file
// names (trimmed), else $METAADAPT_TOKEN; empty if none is given.
// INVALID_ARGUMENT naming --token_file if it cannot be read. The token is
// never logged.
absl::StatusOr<std::string> TokenFromFlags(const std::string& token, const std::string& token_file);

// A channel with the options' credentials and token, and `args`.
std::shared_ptr<grpc::Channel> MakeChannel(const std::string& target, const ChannelOptions& options,
                                           const grpc::ChannelArguments& args = grpc::ChannelArguments());

// The server's ServerInfo, over a short-lived channel.
absl::StatusOr<v1::ServerInfo> GetServerInfo(const std::string& target,
                                             const ChannelOptions& options = {});

// Arguments for a channel to a server whose limit is max_message_bytes:
// receive and send limits at that size plus gRPC's framing.
grpc::ChannelArguments ServerChannelArguments(int64_t max_message_bytes);

// A channel sized from the server's GetServerInfo. UNAVAILABLE (naming the
// target) if the server does not answer within options.timeout.
absl::StatusOr<std::shared_ptr<grpc::Channel>> ConnectToServer(const std::string& target,
                                                               const ChannelOptions& options = {});

}  // namespace metaadapt::client

#endif  // METAADAPT_CLIENT_LIB_CHANNEL_H_
