#include "client/lib/channel_flags.h"

#include "absl/flags/flag.h"
#include "common/status.h"

ABSL_FLAG(std::string, tls_ca, "", "PEM CA bundle that signed the server's certificate (TLS)");
ABSL_FLAG(std::string, tls_cert, "", "PEM client certificate chain (mutual TLS)");
ABSL_FLAG(std::string, tls_key, "", "PEM private key of --tls_cert (mutual TLS)");
ABSL_FLAG(std::string, token, "",
          "bearer token (mta_...); never logged. Default: --token_file, then $METAADAPT_TOKEN");
ABSL_FLAG(std::string, token_file, "", "a file holding the bearer token");

namespace metaadapt::client {

absl::StatusOr<ChannelOptions> ChannelOptionsFromFlags() {
  ChannelOptions channel;
  ASSIGN_OR_RETURN(channel.credentials,
                   ClientCredentials({absl::GetFlag(FLAGS_tls_ca), absl::GetFlag(FLAGS_tls_cert),
                                      absl::GetFlag(FLAGS_tls_key)}));
  ASSIGN_OR_RETURN(channel.token, TokenFromFlags(absl::GetFlag(FLAGS_token), absl::GetFlag(FLAGS_token_file)));
  return channel;
}

}  // namespace metaadapt::client
