// A fixed-size pool of worker threads.
//
// Schedule() queues a task for any worker. ParallelFor() splits a range into
// contiguous chunks, runs them on the workers and the calling thread, and
// returns when all are done: the form the numerical kernels use (one chunk
// per thread over the rows of S, say).
//
// Thread safety: all methods are thread safe. ParallelFor may be called
// from several threads at once; it must not be called from inside a task
// of the same pool (the caller would wait on work queued behind itself).
// The destructor runs the tasks already queued, then joins.
#ifndef METAADAPT_COMMON_THREAD_POOL_H_
#define METAADAPT_COMMON_THREAD_POOL_H_

#include <cstdint>
#include <deque>
#include <functional>
#include <string>
#include <thread>
#include <vector>

#include "absl/base/thread_annotations.h"
#include "absl/synchronization/mutex.h"

namespace metaadapt {

class ThreadPool {
 public:
  // threads >= 1 workers, named `name` (visible in top -H and gdb). nice:
  // each worker's scheduling niceness (Linux sets it per thread; 0 leaves
  // it as inherited, a positive value lets latency-bound threads go first,
  // as batch work should).
  explicit ThreadPool(int threads, std::string name = "metaadapt-pool", int nice = 0);
  ~ThreadPool();
  ThreadPool(const ThreadPool&) = delete;
  ThreadPool& operator=(const ThreadPool&) = delete;

  void Schedule(std::function<void()> task) ABSL_LOCKS_EXCLUDED(mu_);

  // Calls fn(begin, end) over [0, n) in at most max_parts contiguous
  // chunks of at least min_chunk items (max_parts <= 0: workers + 1).
  // The calling thread runs the first chunk itself.
  void ParallelFor(int64_t n, int64_t min_chunk,
                   const std::function<void(int64_t begin, int64_t end)>& fn, int max_parts = 0);

  int size() const { return static_cast<int>(workers_.size()); }

 private:
  void WorkerLoop();

  std::vector<std::thread> workers_;
  absl::Mutex mu_;  // guards tasks_ and stopping_
  std::deque<std::function<void()>> tasks_ ABSL_GUARDED_BY(mu_);
  bool stopping_ ABSL_GUARDED_BY(mu_) = false;
};

}  // namespace metaadapt

#endif  // METAADAPT_COMMON_THREAD_POOL_H_
