#include "server/storage/token_table.h"

#include "absl/strings/str_cat.h"
#include "common/status.h"
#include "common/time.h"

namespace metaadapt::storage {
namespace {

constexpr char kColumns[] =
    "SELECT id, name, role, tasks, salt, hash, create_time_ns, revoke_time_ns FROM tokens ";

TokenRecord FromRow(Statement& q) {
  TokenRecord r;
  const absl::string_view tasks = q.ColumnBlob(3);
  r.token.ParseFromArray(tasks.data(), static_cast<int>(tasks.size()));  // tasks only
  r.token.set_token_id(std::string(q.ColumnText(0)));
  r.token.set_name(std::string(q.ColumnText(1)));
  r.token.set_role(static_cast<v1::Role>(q.ColumnInt(2)));
  r.salt = std::string(q.ColumnBlob(4));
  r.hash = std::string(q.ColumnBlob(5));
  *r.token.mutable_create_time() = ToTimestamp(q.ColumnInt(6));
  if (!q.ColumnIsNull(7)) *r.token.mutable_revoke_time() = ToTimestamp(q.ColumnInt(7));
  return r;
}

}  // namespace

absl::Status TokenTable::Insert(const TokenRecord& record) {
  auto copy = std::make_shared<TokenRecord>(record);
  return WriteAndWait([copy](Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(StatementLease q, db.Prepare(
        "INSERT INTO tokens(id, name, role, tasks, salt, hash, create_time_ns) VALUES(?, ?, ?, ?, ?, ?, ?)"));
    v1::Token tasks;
    *tasks.mutable_tasks() = copy->token.tasks();
    q->BindText(1, copy->token.token_id());
    q->BindText(2, copy->token.name());
    q->BindInt(3, copy->token.role());
    q->BindBlob(4, tasks.SerializeAsString());
    q->BindBlob(5, copy->salt);
    q->BindBlob(6, copy->hash);
    q->BindInt(7, copy->token.create_time().seconds() * 1000000000LL + copy->token.create_time().nanos());
    return q->Run();
  });
}

absl::StatusOr<std::optional<v1::Token>> TokenTable::Revoke(const std::string& token_id, int64_t now_ns) {
  RETURN_IF_ERROR(WriteAndWait([token_id, now_ns](Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(StatementLease q, db.Prepare(
        "UPDATE tokens SET revoke_time_ns = ?2 WHERE id = ?1 AND revoke_time_ns IS NULL"));
    q->BindText(1, token_id);
    q->BindInt(2, now_ns);
    return q->Run();
  }));
  std::optional<v1::Token> out;
  RETURN_IF_ERROR(Read([&](Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(StatementLease q, db.Prepare(absl::StrCat(kColumns, "WHERE id = ?")));
    q->BindText(1, token_id);
    ASSIGN_OR_RETURN(bool row, q->Step());
    if (row) out = FromRow(*q).token;
    return absl::OkStatus();
  }));
  return out;
}

absl::StatusOr<std::vector<TokenRecord>> TokenTable::LoadAll() {
  std::vector<TokenRecord> out;
  RETURN_IF_ERROR(Read([&](Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(StatementLease q, db.Prepare(absl::StrCat(kColumns, "ORDER BY create_time_ns, id")));
    while (true) {
      ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      out.push_back(FromRow(*q));
    }
    return absl::OkStatus();
  }));
  return out;
}

}  // namespace metaadapt::storage
