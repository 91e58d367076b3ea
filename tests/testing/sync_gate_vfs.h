// A SQLite VFS over the process's default one that can hold the flush
// (xSync) of database files: tests and benchmarks stand in for a disk whose
// flush takes long, which is what makes a checkpoint slow. Every other call
// goes to the default VFS unchanged, so WAL, locking and shared memory
// behave as they do in production.
//
// Only main database files are gated (SQLITE_OPEN_MAIN_DB), not the WAL: in
// WAL mode a main database file is flushed only by a checkpoint, after it
// has copied the WAL's pages in, so a held flush holds exactly the
// checkpoints.
//
// Install() registers the VFS as the default, once per process; connections
// opened after it use it. Thread safe.
#ifndef METAADAPT_TESTS_TESTING_SYNC_GATE_VFS_H_
#define METAADAPT_TESTS_TESTING_SYNC_GATE_VFS_H_

#include <cstdint>

#include "absl/synchronization/mutex.h"
#include "absl/time/time.h"

namespace metaadapt::testing {

class SyncGate {
 public:
  // The process's gate, registered as SQLite's default VFS on first call.
  static SyncGate& Install();

  // From now on, flushes of main database files wait until Release().
  void Hold();
  void Release();
  // Every flush of a main database file from now on sleeps `delay` first
  // (zero: none): a slow disk, for benchmarks.
  void SetDelay(absl::Duration delay);

  // True once a flush is waiting at the gate; false after `timeout`.
  bool AwaitWaiting(absl::Duration timeout);
  // Flushes of main database files since Install(), finished or waiting.
  int64_t syncs() const;

  // The VFS's file methods call this before each flush of a main database.
  void BeforeSync();

 private:
  SyncGate() = default;

  mutable absl::Mutex mu_;
  bool held_ ABSL_GUARDED_BY(mu_) = false;
  int waiting_ ABSL_GUARDED_BY(mu_) = 0;
  int64_t syncs_ ABSL_GUARDED_BY(mu_) = 0;
  absl::Duration delay_ ABSL_GUARDED_BY(mu_) = absl::ZeroDuration();
};

}  // namespace metaadapt::testing

#endif  // METAADAPT_TESTS_TESTING_SYNC_GATE_VFS_H_
