// A thin, move-only C++ layer over the SQLite C API: connections with cached
// prepared statements, statements that reset and clear their bindings when
// released, transactions that roll back unless committed, and SQLite result
// codes mapped to absl::StatusCode.
//
// Thread safety: a Database and its statements belong to one thread at a
// time (the store opens one connection per thread: one writer, a pool of
// readers). Nothing here locks.
#ifndef METAADAPT_COMMON_SQLITE_SQLITE_H_
#define METAADAPT_COMMON_SQLITE_SQLITE_H_

#include <cstdint>
#include <memory>
#include <string>
#include "absl/strings/string_view.h"

#include "absl/container/flat_hash_map.h"
#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/types/span.h"
#include "common/sqlite/synchronous.h"

struct sqlite3;
struct sqlite3_stmt;

namespace metaadapt::storage {

// SQLite result code -> canonical status, with the connection's message.
absl::Status SqliteStatus(int code, sqlite3* db, absl::string_view context);

class Statement {
 public:
  Statement() = default;
  Statement(sqlite3_stmt* stmt, sqlite3* db) : stmt_(stmt), db_(db) {}
  Statement(Statement&& other) noexcept;
  Statement& operator=(Statement&& other) noexcept;
  Statement(const Statement&) = delete;
  Statement& operator=(const Statement&) = delete;
  ~Statement();

  // Parameters are 1-based, as in SQLite. Text and blobs are copied
  // (SQLITE_TRANSIENT) unless BindBlobNoCopy is used, whose bytes must stay
  // alive until the next Step or Reset.
  void BindInt(int index, int64_t value);
  void BindDouble(int index, double value);
  void BindText(int index, absl::string_view value);
  void BindBlob(int index, absl::string_view value);
  void BindBlobNoCopy(int index, absl::string_view value);
  void BindNull(int index);
  // Binds a list of integers as a JSON array, for SQL of the form
  // `x IN (SELECT value FROM json_each(?N))`: one statement text for every
  // list, so that the connection's statement cache stays bounded.
  void BindIntList(int index, absl::Span<const int64_t> values);

  // Advances: true when a row is ready, false when done.
  absl::StatusOr<bool> Step();
  // Steps once and expects no row (INSERT, UPDATE, DELETE).
  absl::Status Run();

  // Columns are 0-based. Views stay valid until the next Step or Reset.
  int64_t ColumnInt(int column) const;
  double ColumnDouble(int column) const;
  absl::string_view ColumnText(int column) const;
  absl::string_view ColumnBlob(int column) const;
  bool ColumnIsNull(int column) const;

  // Resets and clears the bindings, so a reused statement starts clean.
  void Reset();
  bool valid() const { return stmt_ != nullptr; }

 private:
  sqlite3_stmt* stmt_ = nullptr;
  sqlite3* db_ = nullptr;
};

// A cached statement on loan; resets it when it goes out of scope.
class StatementLease {
 public:
  explicit StatementLease(Statement* statement) : statement_(statement) {}
  StatementLease(StatementLease&& other) noexcept : statement_(other.statement_) {
    other.statement_ = nullptr;
  }
  StatementLease(const StatementLease&) = delete;
  StatementLease& operator=(const StatementLease&) = delete;
  ~StatementLease() {
    if (statement_ != nullptr) statement_->Reset();
  }
  Statement* operator->() const { return statement_; }
  Statement& operator*() const { return *statement_; }

 private:
  Statement* statement_;
};

struct OpenOptions {
  bool read_only = false;
  Synchronous synchronous = Synchronous::kNormal;
  // How long a connection waits for another's lock before SQLITE_BUSY.
  int busy_timeout_ms = 10000;
};

// Creates `path` empty with mode 0600 (owner read and write; the umask
// can only remove bits) unless it exists, whose mode is then left alone.
// SQLite creates files 0644 & ~umask, so a database is made this way
// first. A path SQLite does not take as a file (":memory:", "", a "file:"
// URI) is left to it, and so is one that cannot be created: SQLite's open
// then fails too, and says why.
void CreatePrivateFile(const std::string& path);

class Database {
 public:
  // Opens (creating unless read_only) the file, with WAL, foreign keys on and
  // the requested synchronous level. A file it creates is mode 0600 whatever
  // the umask (CreatePrivateFile), and SQLite gives its -wal and -shm the
  // database's mode: demonstrations and token hashes are the owner's alone.
  static absl::StatusOr<std::unique_ptr<Database>> Open(const std::string& path,
                                                        const OpenOptions& options);
  ~Database();
  Database(const Database&) = delete;
  Database& operator=(const Database&) = delete;

  // Runs one or more statements without results.
  absl::Status Exec(absl::string_view sql);
  // A fresh statement owned by the caller.
  absl::StatusOr<Statement> PrepareUncached(absl::string_view sql);
  // A statement prepared once per connection and cached by its SQL text.
  absl::StatusOr<StatementLease> Prepare(absl::string_view sql);

  // Statements in the cache (tests: it stays bounded).
  int64_t cached_statements() const { return static_cast<int64_t>(cache_.size()); }

  int64_t LastInsertRowId() const;
  int64_t Changes() const;
  absl::StatusOr<int64_t> QueryInt(absl::string_view sql);
  sqlite3* raw() const { return db_; }
  const std::string& path() const { return path_; }

 private:
  Database(sqlite3* db, std::string path) : db_(db), path_(std::move(path)) {}
  sqlite3* db_;
  std::string path_;
  absl::flat_hash_map<std::string, std::unique_ptr<Statement>> cache_;
};

// BEGIN IMMEDIATE on construction (so that the write lock is taken up
// front), ROLLBACK on destruction unless Commit() succeeded.
class Transaction {
 public:
  static absl::StatusOr<Transaction> Begin(Database& db);
  Transaction(Transaction&& other) noexcept : db_(other.db_) { other.db_ = nullptr; }
  Transaction(const Transaction&) = delete;
  ~Transaction();
  absl::Status Commit();

 private:
  explicit Transaction(Database* db) : db_(db) {}
  Database* db_;
};

// BEGIN (deferred) on construction, COMMIT on destruction: the
// statements between see one commit, and no lock is taken beyond WAL's
// read mark, so the writer is never kept waiting. For consistent
// multi-statement reads; never writes inside (use Transaction).
class ReadTransaction {
 public:
  static absl::StatusOr<ReadTransaction> Begin(Database& db);
  ReadTransaction(ReadTransaction&& other) noexcept : db_(other.db_) { other.db_ = nullptr; }
  ReadTransaction(const ReadTransaction&) = delete;
  ReadTransaction& operator=(const ReadTransaction&) = delete;
  ~ReadTransaction();

 private:
  explicit ReadTransaction(Database* db) : db_(db) {}
  Database* db_;
};

}  // namespace metaadapt::storage

#endif  // METAADAPT_COMMON_SQLITE_SQLITE_H_
