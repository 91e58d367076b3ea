// Bearer tokens with roles (metaadapt.v1.AuthService, auth.proto).
//
// A token is "mta_<id>_<secret>": the id (12 hex digits) finds its row, the
// secret (64 hex digits, 256 random bits) is checked against a salted
// SHA-256 in constant time. The server keeps no secret, and the bearer
// string is shown once, when the token is created. Every token is loaded
// into memory at start and kept there with its state, so a check costs
// one hash and no database read; a revocation takes effect for the next
// call and, on an open Record stream, for its next message.
//
// Thread safety: all methods are thread safe.
#ifndef METAADAPT_SERVER_SECURITY_TOKENS_H_
#define METAADAPT_SERVER_SECURITY_TOKENS_H_

#include <memory>
#include <string>
#include <vector>

#include "absl/base/thread_annotations.h"
#include "absl/container/flat_hash_map.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "absl/synchronization/mutex.h"
#include "metaadapt/v1/auth.pb.h"
#include "server/storage/store.h"
#include "server/storage/token_table.h"

namespace metaadapt::security {

// Who is calling: the token's id, role and bound tasks (empty: every task).
// Without required tokens every caller is an anonymous admin.
struct Caller {
  std::string token_id;  // empty: anonymous
  v1::Role role = v1::ROLE_UNSPECIFIED;
  std::vector<std::string> tasks;
};

class TokenRegistry {
 public:
  // required: calls need a token (TLS servers; --require_tokens).
  static absl::StatusOr<std::unique_ptr<TokenRegistry>> Load(storage::Store* store, bool required);

  bool required() const { return required_; }

  // A new token: INVALID_ARGUMENT naming `name` or `role`. The caller
  // checks that the tasks exist.
  absl::StatusOr<v1::CreateTokenResponse> Create(const std::string& name, v1::Role role,
                                                 const std::vector<std::string>& tasks)
      ABSL_LOCKS_EXCLUDED(mu_);
  // NOT_FOUND for an unknown id.
  absl::StatusOr<v1::Token> Revoke(const std::string& token_id) ABSL_LOCKS_EXCLUDED(mu_);
  std::vector<v1::Token> List() const ABSL_LOCKS_EXCLUDED(mu_);

  // The `authorization` metadata value ("Bearer mta_..."). UNAUTHENTICATED
  // (without echoing the value) if it is missing, malformed, unknown or
  // revoked. Not required: an anonymous admin.
  absl::StatusOr<Caller> Authenticate(absl::string_view authorization) const ABSL_LOCKS_EXCLUDED(mu_);
  // UNAUTHENTICATED once the caller's token has been revoked.
  absl::Status StillValid(const Caller& caller) const ABSL_LOCKS_EXCLUDED(mu_);

 private:
  TokenRegistry(storage::Store* store, bool required) : table_(store), required_(required) {}

  storage::TokenTable table_;
  const bool required_;
  mutable absl::Mutex mu_;  // guards tokens_ and order_
  absl::flat_hash_map<std::string, storage::TokenRecord> tokens_ ABSL_GUARDED_BY(mu_);
  std::vector<std::string> order_ ABSL_GUARDED_BY(mu_);  // creation order
};

// PERMISSION_DENIED naming the role `what` needs, unless the caller has it.
absl::Status RequireRole(const Caller& caller, v1::Role needed, absl::string_view what);
// PERMISSION_DENIED naming the task, unless the caller's token is bound to
// it or to no task.
absl::Status RequireTask(const Caller& caller, absl::string_view task, absl::string_view what);

}  // namespace metaadapt::security

#endif  // METAADAPT_SERVER_SECURITY_TOKENS_H_
