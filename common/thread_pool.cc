#include "common/thread_pool.h"

#include <pthread.h>
#include <sys/resource.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <memory>

namespace metaadapt {

ThreadPool::ThreadPool(int threads, std::string name, int nice) {
  threads = std::max(1, threads);
  workers_.reserve(threads);
  for (int i = 0; i < threads; ++i) {
    workers_.emplace_back([this, nice] {
      // On Linux, PRIO_PROCESS with a thread id sets that thread's nice
      // value alone. Failure (a sandbox that forbids it) leaves the default.
      if (nice != 0) (void)::setpriority(PRIO_PROCESS, static_cast<id_t>(::gettid()), nice);
      WorkerLoop();
    });
    pthread_setname_np(workers_.back().native_handle(), name.substr(0, 15).c_str());
  }
}

ThreadPool::~ThreadPool() {
  {
    absl::MutexLock lock(&mu_);
    stopping_ = true;
  }
  for (std::thread& t : workers_) t.join();
}

void ThreadPool::Schedule(std::function<void()> task) {
  absl::MutexLock lock(&mu_);
  tasks_.push_back(std::move(task));
}

void ThreadPool::WorkerLoop() {
  while (true) {
    std::function<void()> task;
    {
      absl::MutexLock lock(&mu_);
      mu_.Await(absl::Condition(
          +[](ThreadPool* p) ABSL_EXCLUSIVE_LOCKS_REQUIRED(p->mu_) {
            return !p->tasks_.empty() || p->stopping_;
          },
          this));
      if (tasks_.empty()) return;  // stopping, and nothing left to run
      task = std::move(tasks_.front());
      tasks_.pop_front();
    }
    task();
  }
}

void ThreadPool::ParallelFor(int64_t n, int64_t min_chunk,
                             const std::function<void(int64_t, int64_t)>& fn, int max_parts) {
  if (n <= 0) return;
  if (max_parts <= 0) max_parts = size() + 1;
  min_chunk = std::max<int64_t>(1, min_chunk);
  const int64_t parts = std::max<int64_t>(1, std::min<int64_t>(max_parts, n / min_chunk));
  if (parts == 1) {
    fn(0, n);
    return;
  }
  // Chunk p covers [p * n / parts, (p + 1) * n / parts). The completion
  // count lives in shared state so that a worker finishing last may still
  // be unlocking it while the caller returns.
  struct Done {
    absl::Mutex mu;
    int64_t remaining;
  };
  auto done = std::make_shared<Done>();
  done->remaining = parts - 1;
  for (int64_t p = 1; p < parts; ++p) {
    Schedule([done, &fn, p, n, parts] {
      fn(p * n / parts, (p + 1) * n / parts);
      absl::MutexLock lock(&done->mu);
      --done->remaining;
    });
  }
  fn(0, n / parts);
  absl::MutexLock lock(&done->mu);
  done->mu.Await(absl::Condition(+[](int64_t* r) { return *r == 0; }, &done->remaining));
}

}  // namespace metaadapt
