// Bearer tokens (schema v5): each row's public id, label, role, bound
// tasks, salt and salted hash of the secret, and when it was revoked.
//
// Thread safety: thread safe (table.h).
#ifndef METAADAPT_SERVER_STORAGE_TOKEN_TABLE_H_
#define METAADAPT_SERVER_STORAGE_TOKEN_TABLE_H_

#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "metaadapt/v1/auth.pb.h"
#include "server/storage/table.h"

namespace metaadapt::storage {

struct TokenRecord {
  v1::Token token;   // id, name, role, tasks, create and revoke times
  std::string salt;  // bytes
  std::string hash;  // SHA-256(salt || secret), bytes
};

class TokenTable : public Table {
 public:
  explicit TokenTable(Store* store) : Table(store) {}

  // Blocks until committed. ALREADY_EXISTS if the id is taken.
  absl::Status Insert(const TokenRecord& record);
  // Sets the revoke time unless already revoked; blocks until committed.
  // nullopt if there is no such token; else the token as stored after.
  absl::StatusOr<std::optional<v1::Token>> Revoke(const std::string& token_id, int64_t now_ns);
  // Every token, oldest first.
  absl::StatusOr<std::vector<TokenRecord>> LoadAll();
};

}  // namespace metaadapt::storage

#endif  // METAADAPT_SERVER_STORAGE_TOKEN_TABLE_H_
