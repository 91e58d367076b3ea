// Authorization of RPCs: the caller from the `authorization` metadata
// (security/tokens.h) and the role a call needs. Every handler but health
// and reflection calls Authorize first; a refusal is the RPC's status
// (UNAUTHENTICATED, or PERMISSION_DENIED naming the role needed) and
// nothing is read or stored for it.
#ifndef METAADAPT_SERVER_SERVICE_AUTH_H_
#define METAADAPT_SERVER_SERVICE_AUTH_H_

#include <grpcpp/server_context.h>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "server/security/tokens.h"

namespace metaadapt::service {

// tokens may be null (no authorization: an anonymous admin).
inline absl::StatusOr<security::Caller> Authorize(const grpc::CallbackServerContext* context,
                                                  const security::TokenRegistry* tokens, v1::Role needed,
                                                  absl::string_view what) {
  if (tokens == nullptr) return security::Caller{"", v1::ROLE_ADMIN, {}};
  absl::string_view authorization;
  const auto& metadata = context->client_metadata();
  if (auto it = metadata.find("authorization"); it != metadata.end()) {
    authorization = absl::string_view(it->second.data(), it->second.size());
  }
  absl::StatusOr<security::Caller> caller = tokens->Authenticate(authorization);
  if (!caller.ok()) return caller.status();
  if (absl::Status s = security::RequireRole(*caller, needed, what); !s.ok()) return s;
  return caller;
}

}  // namespace metaadapt::service

#endif  // METAADAPT_SERVER_SERVICE_AUTH_H_
