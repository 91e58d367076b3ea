// Online backup of a database through SQLite's backup API: a consistent
// copy of the database as of one moment, taken while the server keeps
// writing. The copy is read from its own read-only connection inside one
// read transaction (WAL lets the writer go on meanwhile), written to
// "<dest>.tmp", synced, checked (PRAGMA integrity_check) and renamed to
// dest, so dest is either absent or a whole, consistent copy.
//
// Thread safety: plain functions; run them off RPC threads (a large
// database takes seconds).
#ifndef METAADAPT_COMMON_SQLITE_BACKUP_H_
#define METAADAPT_COMMON_SQLITE_BACKUP_H_

#include <cstdint>
#include <string>

#include "absl/status/statusor.h"

namespace metaadapt::storage {

struct BackupResult {
  int64_t pages = 0;
  int64_t bytes = 0;   // of the copy
  int64_t steps = 0;   // rows of the steps table in the copy
  double seconds = 0;
};

// FAILED_PRECONDITION if dest exists (a backup never overwrites), NOT_FOUND
// if source does not, DATA_LOSS if the copy fails its integrity check.
absl::StatusOr<BackupResult> BackupDatabase(const std::string& source, const std::string& dest);

}  // namespace metaadapt::storage

#endif  // METAADAPT_COMMON_SQLITE_BACKUP_H_
