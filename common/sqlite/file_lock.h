// An exclusive, advisory lock on a database, held for as long as the lock
// object lives: a second Store (in this or another process) on the same
// database file is refused instead of serving a stale copy of its tables.
//
// The lock is flock(2) on a separate file, "<db>.lock", never on the
// database itself: closing any descriptor of the database file would drop
// the POSIX locks SQLite holds on it. The kernel releases a flock when its
// holder dies, so a SIGKILLed server never leaves a stale lock; the pid
// written into the file only names the holder in the refusal.
//
// Thread safety: a FileLock is owned by one object; it is move-only.
#ifndef METAADAPT_COMMON_SQLITE_FILE_LOCK_H_
#define METAADAPT_COMMON_SQLITE_FILE_LOCK_H_

#include <string>

#include "absl/status/statusor.h"

namespace metaadapt::storage {

class FileLock {
 public:
  // Takes the lock on `path` (created if absent). FAILED_PRECONDITION naming
  // the holder's pid if another holder has it; the error of open(2) if the
  // file cannot be created.
  static absl::StatusOr<FileLock> Acquire(const std::string& path);

  FileLock(FileLock&& other) noexcept;
  FileLock& operator=(FileLock&& other) noexcept;
  FileLock(const FileLock&) = delete;
  FileLock& operator=(const FileLock&) = delete;
  ~FileLock();  // releases the lock (the file stays)

  const std::string& path() const { return path_; }

 private:
  FileLock(std::string path, int fd) : path_(std::move(path)), fd_(fd) {}
  std::string path_;
  int fd_ = -1;
};

}  // namespace metaadapt::storage

#endif  // METAADAPT_COMMON_SQLITE_FILE_LOCK_H_
