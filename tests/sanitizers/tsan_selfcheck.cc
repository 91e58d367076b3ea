// deploy/sanitize.sh tsan runs this before the tests, to show that the
// set-up sees what it must:
//   tsan_selfcheck locked     two threads add to a counter under an
//                             absl::Mutex: must be clean (with Debian's
//                             uninstrumented Abseil it reports a race)
//   tsan_selfcheck unlocked   the same without the lock: must report one
#include <cstdio>
#include <cstring>
#include <thread>

#include "absl/synchronization/mutex.h"

int main(int argc, char** argv) {
  const bool locked = argc > 1 && std::strcmp(argv[1], "locked") == 0;
  absl::Mutex mu;
  long counter = 0;
  auto add = [&] {
    for (int i = 0; i < 10000; ++i) {
      if (locked) mu.Lock();
      ++counter;
      if (locked) mu.Unlock();
    }
  };
  std::thread a(add), b(add);
  a.join();
  b.join();
  std::printf("counter %ld\n", counter);
  return 0;
}
