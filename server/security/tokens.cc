#include "server/security/tokens.h"

#include <algorithm>

#include <openssl/crypto.h>
#include <openssl/rand.h>
#include <openssl/sha.h>

#include "absl/strings/escaping.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "common/status.h"
#include "common/time.h"

namespace metaadapt::security {
namespace {

constexpr absl::string_view kPrefix = "mta";
constexpr size_t kIdBytes = 6;       // 12 hex digits
constexpr size_t kSecretBytes = 32;  // 64 hex digits
constexpr size_t kSaltBytes = 16;

absl::StatusOr<std::string> RandomBytes(size_t n) {
  std::string bytes(n, '\0');
  if (RAND_bytes(reinterpret_cast<unsigned char*>(bytes.data()), static_cast<int>(n)) != 1) {
    return absl::InternalError("tokens: the random generator failed");
  }
  return bytes;
}

std::string Hash(absl::string_view salt, absl::string_view secret) {
  std::string input = absl::StrCat(salt, secret);
  std::string digest(SHA256_DIGEST_LENGTH, '\0');
  SHA256(reinterpret_cast<const unsigned char*>(input.data()), input.size(),
         reinterpret_cast<unsigned char*>(digest.data()));
  OPENSSL_cleanse(input.data(), input.size());
  return digest;
}

absl::string_view RoleName(v1::Role role) {
  switch (role) {
    case v1::ROLE_ROBOT: return "robot";
    case v1::ROLE_OPERATOR: return "operator";
    case v1::ROLE_ADMIN: return "admin";
    default: return "none";
  }
}

absl::Status Unauthenticated(absl::string_view why) {
  return absl::UnauthenticatedError(absl::StrCat(
      "authorization: ", why, "; send \"authorization: Bearer mta_<id>_<secret>\" metadata"));
}

}  // namespace

absl::StatusOr<std::unique_ptr<TokenRegistry>> TokenRegistry::Load(storage::Store* store, bool required) {
  std::unique_ptr<TokenRegistry> registry(new TokenRegistry(store, required));
  ASSIGN_OR_RETURN(std::vector<storage::TokenRecord> all, registry->table_.LoadAll());
  absl::MutexLock lock(&registry->mu_);
  for (storage::TokenRecord& r : all) {
    registry->order_.push_back(r.token.token_id());
    registry->tokens_[r.token.token_id()] = std::move(r);
  }
  return registry;
}

absl::StatusOr<v1::CreateTokenResponse> TokenRegistry::Create(const std::string& name, v1::Role role,
                                                              const std::vector<std::string>& tasks) {
  if (name.empty()) return absl::InvalidArgumentError("name: empty; label the token (e.g. robot-7)");
  if (role != v1::ROLE_ROBOT && role != v1::ROLE_OPERATOR && role != v1::ROLE_ADMIN) {
    return absl::InvalidArgumentError("role: must be ROLE_ROBOT, ROLE_OPERATOR or ROLE_ADMIN");
  }
  ASSIGN_OR_RETURN(const std::string id_bytes, RandomBytes(kIdBytes));
  ASSIGN_OR_RETURN(std::string secret_bytes, RandomBytes(kSecretBytes));
  storage::TokenRecord record;
  record.token.set_token_id(absl::BytesToHexString(id_bytes));
  record.token.set_name(name);
  record.token.set_role(role);
  for (const std::string& t : tasks) record.token.add_tasks(t);
  *record.token.mutable_create_time() = ToTimestamp(NowNs());
  ASSIGN_OR_RETURN(record.salt, RandomBytes(kSaltBytes));
  const std::string secret = absl::BytesToHexString(secret_bytes);
  OPENSSL_cleanse(secret_bytes.data(), secret_bytes.size());
  record.hash = Hash(record.salt, secret);
  RETURN_IF_ERROR(table_.Insert(record));
  v1::CreateTokenResponse response;
  *response.mutable_token() = record.token;
  response.set_bearer(absl::StrCat(kPrefix, "_", record.token.token_id(), "_", secret));
  absl::MutexLock lock(&mu_);
  order_.push_back(record.token.token_id());
  tokens_[record.token.token_id()] = std::move(record);
  return response;
}

absl::StatusOr<v1::Token> TokenRegistry::Revoke(const std::string& token_id) {
  ASSIGN_OR_RETURN(std::optional<v1::Token> stored, table_.Revoke(token_id, NowNs()));
  if (!stored.has_value()) return absl::NotFoundError(absl::StrCat("token_id: no token '", token_id, "'"));
  absl::MutexLock lock(&mu_);
  *tokens_[token_id].token.mutable_revoke_time() = stored->revoke_time();
  return *stored;
}

std::vector<v1::Token> TokenRegistry::List() const {
  absl::MutexLock lock(&mu_);
  std::vector<v1::Token> out;
  for (const std::string& id : order_) out.push_back(tokens_.at(id).token);
  return out;
}

absl::StatusOr<Caller> TokenRegistry::Authenticate(absl::string_view authorization) const {
  if (!required_) return Caller{"", v1::ROLE_ADMIN, {}};
  if (authorization.empty()) return Unauthenticated("no token");
  if (!absl::StartsWithIgnoreCase(authorization, "bearer ")) return Unauthenticated("not a bearer token");
  const absl::string_view bearer = authorization.substr(7);
  const std::vector<absl::string_view> parts = absl::StrSplit(bearer, '_');
  if (parts.size() != 3 || parts[0] != kPrefix || parts[1].size() != 2 * kIdBytes ||
      parts[2].size() != 2 * kSecretBytes) {
    return Unauthenticated("malformed token");
  }
  absl::MutexLock lock(&mu_);
  auto it = tokens_.find(parts[1]);
  if (it == tokens_.end()) return Unauthenticated("unknown token");
  const storage::TokenRecord& record = it->second;
  const std::string hash = Hash(record.salt, parts[2]);
  if (hash.size() != record.hash.size() ||
      CRYPTO_memcmp(hash.data(), record.hash.data(), hash.size()) != 0) {
    return Unauthenticated("unknown token");
  }
  if (record.token.has_revoke_time()) return Unauthenticated("the token was revoked");
  return Caller{record.token.token_id(), record.token.role(),
                std::vector<std::string>(record.token.tasks().begin(), record.token.tasks().end())};
}

absl::Status TokenRegistry::StillValid(const Caller& caller) const {
  if (caller.token_id.empty()) return absl::OkStatus();
  absl::MutexLock lock(&mu_);
  auto it = tokens_.find(caller.token_id);
  if (it == tokens_.end() || it->second.token.has_revoke_time()) return Unauthenticated("the token was revoked");
  return absl::OkStatus();
}

absl::Status RequireRole(const Caller& caller, v1::Role needed, absl::string_view what) {
  if (caller.role >= needed) return absl::OkStatus();
  return absl::PermissionDeniedError(absl::StrCat(what, " needs the ", RoleName(needed), " role; token '",
                                                  caller.token_id, "' has ", RoleName(caller.role)));
}

absl::Status RequireTask(const Caller& caller, absl::string_view task, absl::string_view what) {
  if (caller.tasks.empty() || std::find(caller.tasks.begin(), caller.tasks.end(), task) != caller.tasks.end()) {
    return absl::OkStatus();
  }
  return absl::PermissionDeniedError(absl::StrCat(what, ": token '", caller.token_id, "' is not bound to task '",
                                                  task, "'"));
}

}  // namespace metaadapt::security
