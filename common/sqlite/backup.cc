#include "common/sqlite/backup.h"

#include <fcntl.h>
#include <sqlite3.h>
#include <unistd.h>

#include <chrono>
#include <cstdio>
#include <filesystem>

#include "absl/strings/str_cat.h"
#include "common/status.h"
#include "common/sqlite/sqlite.h"

namespace metaadapt::storage {
namespace {

absl::Status SyncFile(const std::string& path) {
  const int fd = ::open(path.c_str(), O_RDONLY);
  if (fd < 0) return absl::InternalError(absl::StrCat("backup: cannot open '", path, "' to sync it"));
  const int rc = ::fsync(fd);
  ::close(fd);
  return rc == 0 ? absl::OkStatus() : absl::InternalError(absl::StrCat("backup: fsync '", path, "' failed"));
}

}  // namespace

absl::StatusOr<BackupResult> BackupDatabase(const std::string& source, const std::string& dest) {
  const auto started = std::chrono::steady_clock::now();
  std::error_code ec;
  if (!std::filesystem::exists(source, ec)) {
    return absl::NotFoundError(absl::StrCat("backup: no database at '", source, "'"));
  }
  if (std::filesystem::exists(dest, ec)) {
    return absl::FailedPreconditionError(absl::StrCat("backup: '", dest, "' exists; a backup never overwrites"));
  }
  const std::string tmp = dest + ".tmp";
  std::filesystem::remove(tmp, ec);
  OpenOptions read_only;
  read_only.read_only = true;
  ASSIGN_OR_RETURN(std::unique_ptr<Database> from, Database::Open(source, read_only));
  CreatePrivateFile(tmp);  // a backup holds what the database holds
  sqlite3* to = nullptr;
  int rc = sqlite3_open_v2(tmp.c_str(), &to, SQLITE_OPEN_READWRITE | SQLITE_OPEN_CREATE, nullptr);
  if (rc != SQLITE_OK) {
    absl::Status status = SqliteStatus(rc, to, absl::StrCat("backup: create '", tmp, "'"));
    sqlite3_close(to);
    return status;
  }
  BackupResult result;
  {
    // One step of all pages: one read transaction on the source, so the
    // copy is the database as of one commit, whatever the writer does.
    sqlite3_backup* backup = sqlite3_backup_init(to, "main", from->raw(), "main");
    if (backup == nullptr) {
      absl::Status status = SqliteStatus(sqlite3_errcode(to), to, "backup: init");
      sqlite3_close(to);
      return status;
    }
    rc = sqlite3_backup_step(backup, -1);
    result.pages = sqlite3_backup_pagecount(backup);
    sqlite3_backup_finish(backup);
    if (rc != SQLITE_DONE) {
      absl::Status status = SqliteStatus(rc, to, "backup: copy");
      sqlite3_close(to);
      std::filesystem::remove(tmp, ec);
      return status;
    }
  }
  // The copy in rollback-journal mode: one self-contained file.
  sqlite3_exec(to, "PRAGMA journal_mode=DELETE", nullptr, nullptr, nullptr);
  sqlite3_close(to);
  from.reset();
  {
    ASSIGN_OR_RETURN(std::unique_ptr<Database> copy, Database::Open(tmp, read_only));
    ASSIGN_OR_RETURN(StatementLease check, copy->Prepare("PRAGMA integrity_check"));
    ASSIGN_OR_RETURN(bool row, check->Step());
    if (!row || check->ColumnText(0) != "ok") {
      return absl::DataLossError(absl::StrCat("backup: the copy fails its integrity check: ",
                                              row ? std::string(check->ColumnText(0)) : "no answer"));
    }
    ASSIGN_OR_RETURN(result.steps, copy->QueryInt("SELECT COUNT(*) FROM steps"));
  }
  RETURN_IF_ERROR(SyncFile(tmp));
  if (std::rename(tmp.c_str(), dest.c_str()) != 0) {
    return absl::InternalError(absl::StrCat("backup: cannot rename '", tmp, "' to '", dest, "'"));
  }
  RETURN_IF_ERROR(SyncFile(std::filesystem::path(dest).parent_path().empty()
                               ? std::string(".")
                               : std::filesystem::path(dest).parent_path().string()));
  result.bytes = static_cast<int64_t>(std::filesystem::file_size(dest, ec));
  result.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - started).count();
  return result;
}

}  // namespace metaadapt::storage
