// The thread-safety build's own check (deploy/thread_safety.sh): a field
// guarded by an absl::Mutex, written with the lock held (compiles), and,
// with -DMETAADAPT_UNLOCKED, without it (must not compile under
// -Werror=thread-safety). So a clang that silently skipped the analysis
// would fail the stage instead of passing it.
#include "absl/base/thread_annotations.h"
#include "absl/synchronization/mutex.h"

class Counter {
 public:
  void Increment() ABSL_LOCKS_EXCLUDED(mu_) {
#ifndef METAADAPT_UNLOCKED
    absl::MutexLock lock(&mu_);
#endif
    ++count_;
  }

 private:
  absl::Mutex mu_;
  int count_ ABSL_GUARDED_BY(mu_) = 0;
};

int main() {
  Counter c;
  c.Increment();
  return 0;
}
