// The SQLite wrapper: statements, the statement cache, transactions and the
// mapping of result codes.
#include "common/sqlite/sqlite.h"

#include <filesystem>
#include <fstream>
#include <memory>
#include <string>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::storage {
namespace {

using ::metaadapt::testing::StatusIs;
using ::testing::HasSubstr;

class SqliteTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = metaadapt::testing::MakeTempDir("sqlite_test");
    ASSERT_FALSE(dir_.empty());
    path_ = dir_ + "/test.db";
    ASSERT_OK_AND_ASSIGN(db_, Database::Open(path_, OpenOptions()));
    ASSERT_OK(db_->Exec("CREATE TABLE t(id INTEGER PRIMARY KEY, v TEXT)"));
  }
  void TearDown() override {
    db_.reset();
    std::filesystem::remove_all(dir_);
  }
  int64_t Count(Database& db, const std::string& where = "1") {
    absl::StatusOr<int64_t> n = db.QueryInt("SELECT COUNT(*) FROM t WHERE " + where);
    EXPECT_TRUE(n.ok()) << n.status();
    return n.value_or(-1);
  }

  std::string dir_, path_;
  std::unique_ptr<Database> db_;
};

TEST_F(SqliteTest, OpenUsesWalAndForeignKeys) {
  ASSERT_OK_AND_ASSIGN(StatementLease mode, db_->Prepare("PRAGMA journal_mode"));
  ASSERT_OK_AND_ASSIGN(bool row, mode->Step());
  ASSERT_TRUE(row);
  EXPECT_EQ(mode->ColumnText(0), "wal");
  ASSERT_OK_AND_ASSIGN(int64_t fk, db_->QueryInt("PRAGMA foreign_keys"));
  EXPECT_EQ(fk, 1);
  ASSERT_OK_AND_ASSIGN(int64_t sync, db_->QueryInt("PRAGMA synchronous"));
  EXPECT_EQ(sync, 1);  // NORMAL
}

TEST_F(SqliteTest, SynchronousFullIsApplied) {
  OpenOptions options;
  options.synchronous = Synchronous::kFull;
  ASSERT_OK_AND_ASSIGN(std::unique_ptr<Database> db, Database::Open(path_, options));
  ASSERT_OK_AND_ASSIGN(int64_t sync, db->QueryInt("PRAGMA synchronous"));
  EXPECT_EQ(sync, 2);  // FULL
}

TEST_F(SqliteTest, TransactionRollsBackUnlessCommitted) {
  {
    ASSERT_OK_AND_ASSIGN(Transaction txn, Transaction::Begin(*db_));
    ASSERT_OK(db_->Exec("INSERT INTO t(id, v) VALUES(1, 'dropped')"));
    EXPECT_EQ(Count(*db_), 1);  // visible inside the transaction
  }
  EXPECT_EQ(Count(*db_), 0);
  {
    ASSERT_OK_AND_ASSIGN(Transaction txn, Transaction::Begin(*db_));
    ASSERT_OK(db_->Exec("INSERT INTO t(id, v) VALUES(2, 'kept')"));
    ASSERT_OK(txn.Commit());
  }
  EXPECT_EQ(Count(*db_), 1);
  EXPECT_EQ(Count(*db_, "id = 2"), 1);
  // And the committed row is in the file: another connection sees it.
  ASSERT_OK_AND_ASSIGN(std::unique_ptr<Database> other, Database::Open(path_, OpenOptions()));
  EXPECT_EQ(Count(*other, "v = 'kept'"), 1);
}

TEST_F(SqliteTest, MovedTransactionRollsBackOnce) {
  {
    ASSERT_OK_AND_ASSIGN(Transaction txn, Transaction::Begin(*db_));
    Transaction moved = std::move(txn);
    ASSERT_OK(db_->Exec("INSERT INTO t(id, v) VALUES(1, 'x')"));
  }
  EXPECT_EQ(Count(*db_), 0);
  // The connection is usable: no transaction was left open.
  ASSERT_OK_AND_ASSIGN(Transaction txn, Transaction::Begin(*db_));
  ASSERT_OK(txn.Commit());
}

TEST_F(SqliteTest, TransactionTakesTheWriteLockUpFront) {
  // BEGIN IMMEDIATE: a second writer cannot even begin.
  OpenOptions impatient;
  impatient.busy_timeout_ms = 0;
  ASSERT_OK_AND_ASSIGN(std::unique_ptr<Database> other, Database::Open(path_, impatient));
  ASSERT_OK_AND_ASSIGN(Transaction txn, Transaction::Begin(*db_));
  EXPECT_THAT(Transaction::Begin(*other), StatusIs(absl::StatusCode::kUnavailable, HasSubstr("lock")));
  ASSERT_OK(txn.Commit());
  ASSERT_OK_AND_ASSIGN(Transaction second, Transaction::Begin(*other));
  ASSERT_OK(second.Commit());
}

TEST_F(SqliteTest, CachedStatementIsReusedWithItsBindingsCleared) {
  const char kSql[] = "SELECT ?1 IS NULL, ?1";
  Statement* first = nullptr;
  {
    ASSERT_OK_AND_ASSIGN(StatementLease q, db_->Prepare(kSql));
    first = &*q;
    q->BindInt(1, 42);
    ASSERT_OK_AND_ASSIGN(bool row, q->Step());
    ASSERT_TRUE(row);
    EXPECT_EQ(q->ColumnInt(0), 0);
    EXPECT_EQ(q->ColumnInt(1), 42);
  }
  ASSERT_OK_AND_ASSIGN(StatementLease q, db_->Prepare(kSql));
  EXPECT_EQ(&*q, first);  // the same prepared statement, from the cache
  ASSERT_OK_AND_ASSIGN(bool row, q->Step());
  ASSERT_TRUE(row);
  EXPECT_EQ(q->ColumnInt(0), 1) << "the binding of the previous use leaked";
  EXPECT_TRUE(q->ColumnIsNull(1));
}

TEST_F(SqliteTest, CachedStatementStartsFromTheFirstRowAfterAPartialRead) {
  ASSERT_OK(db_->Exec("INSERT INTO t(id, v) VALUES(1, 'a'), (2, 'b'), (3, 'c')"));
  const char kSql[] = "SELECT v FROM t ORDER BY id";
  {
    ASSERT_OK_AND_ASSIGN(StatementLease q, db_->Prepare(kSql));
    ASSERT_OK_AND_ASSIGN(bool row, q->Step());
    ASSERT_TRUE(row);
    EXPECT_EQ(q->ColumnText(0), "a");
  }  // released mid-scan
  ASSERT_OK_AND_ASSIGN(StatementLease q, db_->Prepare(kSql));
  ASSERT_OK_AND_ASSIGN(bool row, q->Step());
  ASSERT_TRUE(row);
  EXPECT_EQ(q->ColumnText(0), "a");
}

TEST_F(SqliteTest, ReleasedStatementDoesNotHoldAReadTransaction) {
  // A lease reset on release: a half-read SELECT must not keep a snapshot that
  // would hide later commits from this connection.
  ASSERT_OK(db_->Exec("INSERT INTO t(id, v) VALUES(1, 'a'), (2, 'b')"));
  {
    ASSERT_OK_AND_ASSIGN(StatementLease q, db_->Prepare("SELECT v FROM t"));
    ASSERT_OK_AND_ASSIGN(bool row, q->Step());
    ASSERT_TRUE(row);
  }
  ASSERT_OK_AND_ASSIGN(std::unique_ptr<Database> writer, Database::Open(path_, OpenOptions()));
  ASSERT_OK(writer->Exec("INSERT INTO t(id, v) VALUES(3, 'c')"));
  EXPECT_EQ(Count(*db_), 3);
}

TEST_F(SqliteTest, EmptyBlobIsBoundAsABlobNotNull) {
  ASSERT_OK_AND_ASSIGN(StatementLease q, db_->Prepare("SELECT typeof(?1), typeof(?2), length(?1)"));
  q->BindBlob(1, "");
  q->BindBlobNoCopy(2, "");
  ASSERT_OK_AND_ASSIGN(bool row, q->Step());
  ASSERT_TRUE(row);
  EXPECT_EQ(q->ColumnText(0), "blob");
  EXPECT_EQ(q->ColumnText(1), "blob");
  EXPECT_EQ(q->ColumnInt(2), 0);
}

TEST_F(SqliteTest, ValuesRoundTripThroughBindAndColumn) {
  const std::string blob("\x00\x01\xff\x00z", 5);  // embedded NULs
  ASSERT_OK_AND_ASSIGN(StatementLease q, db_->Prepare("SELECT ?1, ?2, ?3, ?4, ?5"));
  q->BindInt(1, INT64_MIN);
  q->BindDouble(2, 0.1);
  q->BindText(3, absl::string_view("text\0more", 9));
  q->BindBlob(4, blob);
  q->BindNull(5);
  ASSERT_OK_AND_ASSIGN(bool row, q->Step());
  ASSERT_TRUE(row);
  EXPECT_EQ(q->ColumnInt(0), INT64_MIN);
  EXPECT_EQ(q->ColumnDouble(1), 0.1);
  EXPECT_EQ(q->ColumnText(2), absl::string_view("text\0more", 9));
  EXPECT_EQ(q->ColumnBlob(3), blob);
  EXPECT_TRUE(q->ColumnIsNull(4));
  EXPECT_FALSE(q->ColumnIsNull(3));
  ASSERT_OK_AND_ASSIGN(bool more, q->Step());
  EXPECT_FALSE(more);
}

TEST_F(SqliteTest, BlobBoundWithoutCopyIsReadAtStep) {
  std::string bytes = "original";
  ASSERT_OK_AND_ASSIGN(StatementLease q, db_->Prepare("INSERT INTO t(id, v) VALUES(1, ?)"));
  q->BindBlobNoCopy(1, bytes);
  ASSERT_OK(q->Run());
  ASSERT_OK_AND_ASSIGN(StatementLease r, db_->Prepare("SELECT v FROM t WHERE id = 1"));
  ASSERT_OK_AND_ASSIGN(bool row, r->Step());
  ASSERT_TRUE(row);
  EXPECT_EQ(r->ColumnBlob(0), "original");
}

TEST_F(SqliteTest, UniqueViolationIsAlreadyExists) {
  ASSERT_OK(db_->Exec("INSERT INTO t(id, v) VALUES(1, 'a')"));
  ASSERT_OK_AND_ASSIGN(StatementLease q, db_->Prepare("INSERT INTO t(id, v) VALUES(?, 'b')"));
  q->BindInt(1, 1);
  EXPECT_THAT(q->Run(), StatusIs(absl::StatusCode::kAlreadyExists, HasSubstr("UNIQUE")));
  EXPECT_THAT(db_->Exec("INSERT INTO t(id, v) VALUES(1, 'c')"),
              StatusIs(absl::StatusCode::kAlreadyExists, ::testing::_));
}

TEST_F(SqliteTest, RunOnAStatementThatReturnsRowsIsAnError) {
  ASSERT_OK_AND_ASSIGN(StatementLease q, db_->Prepare("SELECT 1"));
  EXPECT_THAT(q->Run(), StatusIs(absl::StatusCode::kInternal, HasSubstr("returned a row")));
}

TEST_F(SqliteTest, QueryIntWithoutARowIsNotFound) {
  EXPECT_THAT(db_->QueryInt("SELECT id FROM t"),
              StatusIs(absl::StatusCode::kNotFound, HasSubstr("SELECT id FROM t")));
}

TEST_F(SqliteTest, BadSqlIsAnErrorNamingTheStatement) {
  EXPECT_THAT(db_->Prepare("SELEKT 1"), StatusIs(absl::StatusCode::kUnknown, HasSubstr("SELEKT 1")));
  EXPECT_THAT(db_->Exec("DROP TABLE nonexistent"),
              StatusIs(absl::StatusCode::kUnknown, HasSubstr("nonexistent")));
}

TEST_F(SqliteTest, FailedPrepareIsNotCached) {
  EXPECT_FALSE(db_->Prepare("SELECT v FROM later").ok());
  ASSERT_OK(db_->Exec("CREATE TABLE later(v INTEGER); INSERT INTO later VALUES(7)"));
  ASSERT_OK_AND_ASSIGN(int64_t v, db_->QueryInt("SELECT v FROM later"));
  EXPECT_EQ(v, 7);
}

TEST_F(SqliteTest, LastInsertRowIdAndChangesReportTheLastWrite) {
  ASSERT_OK(db_->Exec("INSERT INTO t(v) VALUES('a'), ('b'), ('c')"));
  EXPECT_EQ(db_->LastInsertRowId(), 3);
  ASSERT_OK(db_->Exec("UPDATE t SET v = 'z' WHERE id >= 2"));
  EXPECT_EQ(db_->Changes(), 2);
}

TEST_F(SqliteTest, MovedStatementIsFinalisedOnce) {
  ASSERT_OK_AND_ASSIGN(Statement a, db_->PrepareUncached("SELECT 5"));
  Statement b = std::move(a);
  EXPECT_FALSE(a.valid());
  ASSERT_TRUE(b.valid());
  ASSERT_OK_AND_ASSIGN(Statement c, db_->PrepareUncached("SELECT 6"));
  c = std::move(b);  // finalises SELECT 6, takes SELECT 5
  ASSERT_OK_AND_ASSIGN(bool row, c.Step());
  ASSERT_TRUE(row);
  EXPECT_EQ(c.ColumnInt(0), 5);
}

TEST_F(SqliteTest, OpeningAMissingFileReadOnlyIsNotFound) {
  OpenOptions options;
  options.read_only = true;
  EXPECT_THAT(Database::Open(dir_ + "/missing.db", options),
              StatusIs(absl::StatusCode::kNotFound, HasSubstr("missing.db")));
  EXPECT_FALSE(std::filesystem::exists(dir_ + "/missing.db"));
}

TEST_F(SqliteTest, OpeningAFileThatIsNotADatabaseIsDataLoss) {
  const std::string garbage = dir_ + "/garbage.db";
  {
    std::ofstream out(garbage, std::ios::binary);
    out << std::string(4096, 'x');
  }
  EXPECT_THAT(Database::Open(garbage, OpenOptions()),
              StatusIs(absl::StatusCode::kDataLoss, ::testing::_));
}

TEST_F(SqliteTest, ReadOnlyConnectionRefusesWrites) {
  OpenOptions options;
  options.read_only = true;
  ASSERT_OK_AND_ASSIGN(std::unique_ptr<Database> reader, Database::Open(path_, options));
  EXPECT_EQ(Count(*reader), 0);
  EXPECT_THAT(reader->Exec("INSERT INTO t(v) VALUES('x')"),
              StatusIs(absl::StatusCode::kPermissionDenied, ::testing::_));
}

TEST(SqliteStatusTest, MapsResultCodesToCanonicalCodes) {
  // Codes from sqlite3.h, spelled out so the test does not share the header's
  // names with the code under test.
  EXPECT_OK(SqliteStatus(0, nullptr, "ok"));      // SQLITE_OK
  EXPECT_OK(SqliteStatus(100, nullptr, "row"));   // SQLITE_ROW
  EXPECT_OK(SqliteStatus(101, nullptr, "done"));  // SQLITE_DONE
  EXPECT_THAT(SqliteStatus(5, nullptr, "ctx"), StatusIs(absl::StatusCode::kUnavailable, HasSubstr("ctx: sqlite: ")));
  EXPECT_THAT(SqliteStatus(6, nullptr, "ctx"), StatusIs(absl::StatusCode::kUnavailable, ::testing::_));
  EXPECT_THAT(SqliteStatus(7, nullptr, "ctx"), StatusIs(absl::StatusCode::kResourceExhausted, ::testing::_));
  EXPECT_THAT(SqliteStatus(13, nullptr, "ctx"), StatusIs(absl::StatusCode::kResourceExhausted, ::testing::_));
  EXPECT_THAT(SqliteStatus(11, nullptr, "ctx"), StatusIs(absl::StatusCode::kDataLoss, ::testing::_));
  EXPECT_THAT(SqliteStatus(26, nullptr, "ctx"), StatusIs(absl::StatusCode::kDataLoss, ::testing::_));
  EXPECT_THAT(SqliteStatus(8, nullptr, "ctx"), StatusIs(absl::StatusCode::kPermissionDenied, ::testing::_));
  EXPECT_THAT(SqliteStatus(14, nullptr, "ctx"), StatusIs(absl::StatusCode::kNotFound, ::testing::_));
  EXPECT_THAT(SqliteStatus(19, nullptr, "ctx"), StatusIs(absl::StatusCode::kAlreadyExists, ::testing::_));
  // Extended codes map by their primary code: SQLITE_CONSTRAINT_UNIQUE, SQLITE_BUSY_SNAPSHOT.
  EXPECT_THAT(SqliteStatus(19 | (8 << 8), nullptr, "ctx"), StatusIs(absl::StatusCode::kAlreadyExists, ::testing::_));
  EXPECT_THAT(SqliteStatus(5 | (2 << 8), nullptr, "ctx"), StatusIs(absl::StatusCode::kUnavailable, ::testing::_));
  EXPECT_THAT(SqliteStatus(1, nullptr, "ctx"), StatusIs(absl::StatusCode::kUnknown, ::testing::_));
}

}  // namespace
}  // namespace metaadapt::storage
