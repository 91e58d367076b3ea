// The flags every metaadapt client binary connects with, declared once:
// --tls_ca, --tls_cert, --tls_key (TLS and mutual TLS) and --token,
// --token_file (the bearer token; else $METAADAPT_TOKEN). Each binary keeps
// its own --server, whose default differs (the tools default to the local
// server, metaadapt-sim asks for one).
//
// Linking metaadapt::channel_flags defines the flags; a binary reads them
// after absl::ParseCommandLine with ChannelOptionsFromFlags().
#ifndef METAADAPT_CLIENT_LIB_CHANNEL_FLAGS_H_
#define METAADAPT_CLIENT_LIB_CHANNEL_FLAGS_H_

#include <string>

#include "absl/flags/declare.h"
#include "absl/status/statusor.h"
#include "client/lib/channel.h"

ABSL_DECLARE_FLAG(std::string, tls_ca);
ABSL_DECLARE_FLAG(std::string, tls_cert);
ABSL_DECLARE_FLAG(std::string, tls_key);
ABSL_DECLARE_FLAG(std::string, token);
ABSL_DECLARE_FLAG(std::string, token_file);

namespace metaadapt::client {

// Credentials and token from the flags. INVALID_ARGUMENT naming --tls_ca,
// --tls_cert, --tls_key or --token_file when a file cannot be read, or a
// certificate comes without its key.
absl::StatusOr<ChannelOptions> ChannelOptionsFromFlags();

}  // namespace metaadapt::client

#endif  // METAADAPT_CLIENT_LIB_CHANNEL_FLAGS_H_
