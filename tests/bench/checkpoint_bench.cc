// Checkpoints off the writer: what a client waits for a step's
// commit, with the Store's checkpointer thread against SQLite's automatic
// checkpoint (inside the commit that crosses the threshold: the baseline),
// in the same run.
//
// `--clients` threads stand for simulator clients: each queues one 64x64
// PNG step every 1/fps s (episodes of 500 steps) straight into a Store on a
// fresh file of this machine's disk, and times it from InsertSteps to its
// callback (the commit: what a Record ack waits for). `--readers` threads
// read finished episodes back meanwhile (their snapshots hold checkpoints
// back, as the server's readers do). Printed for both: ack p50, p99, p99.9
// and max, the longest transaction, the checkpoints beside the writer and
// the RESTART checkpoints at the WAL's cap (which hold it), and the WAL's
// high-water mark; then the ratios. Medians over `--reps` interleaved runs
// of each.
//
// `--sync_delay_ms=N` makes every flush of the database file take N ms more
// (tests/testing/sync_gate_vfs.h): a slow or busy disk, where the
// difference shows; 0 measures this machine's disk as it is.
//
//   checkpoint_bench [--seconds=20] [--clients=16] [--fps=50] [--readers=2] [--reps=2]
//                    [--sync_delay_ms=0]
#include <atomic>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <future>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include "absl/strings/str_cat.h"
#include "absl/synchronization/mutex.h"
#include "client/lib/synthetic.h"
#include "common/hash.h"
#include "server/storage/store.h"
#include "tests/bench/bench_util.h"
#include "tests/testing/server_process.h"
#include "tests/testing/sync_gate_vfs.h"

namespace metaadapt::bench {
namespace {

using Clock = std::chrono::steady_clock;

struct Config {
  double seconds = 20;
  int clients = 16;
  double fps = 50;
  int readers = 2;
  int reps = 2;
  int sync_delay_ms = 0;
};

struct Result {
  std::vector<double> ack_ms;
  int64_t steps = 0;
  double commit_max_ms = 0;
  int64_t checkpoints = 0;
  double checkpoint_max_ms = 0;
  int64_t restarts = 0;
  double restart_max_ms = 0;
  int64_t wal_bytes = 0;
  int64_t read_rounds = 0;
  int errors = 0;
};

constexpr int kEpisodeSteps = 500;

Result RunOnce(const Config& config, bool background, const std::vector<std::string>& frames) {
  Result result;
  const std::string dir = testing::MakeTempDir("checkpoint-bench");
  storage::StoreOptions options;
  options.path = dir + "/bench.db";
  options.background_checkpoint = background;
  std::unique_ptr<storage::Store> store = storage::Store::Open(options).value();
  v1::Task task;
  task.set_name("track");
  task.set_split(v1::SPLIT_TRAIN);
  task.set_action_count(5);
  std::promise<absl::StatusOr<v1::Task>> created;
  store->CreateTask(task, [&](absl::StatusOr<v1::Task> t) { created.set_value(std::move(t)); });
  (void)created.get_future().get().value();
  const int64_t task_id = store->FindTask("track").value().id;

  absl::Mutex mu;
  std::vector<double> ack_ms;
  std::vector<std::string> finished;  // episode keys, for the readers
  std::atomic<int> errors{0};
  std::atomic<bool> stop{false};
  const Clock::time_point end = Clock::now() + std::chrono::duration_cast<Clock::duration>(
                                                   std::chrono::duration<double>(config.seconds));
  const auto period = std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(1.0 / config.fps));

  std::vector<std::thread> clients;
  for (int c = 0; c < config.clients; ++c) {
    clients.emplace_back([&, c] {
      std::atomic<int64_t> outstanding{0};
      int64_t episode_id = 0;
      std::string key;
      int64_t index = kEpisodeSteps;
      Clock::time_point next = Clock::now() + period * c / config.clients;
      while (Clock::now() < end) {
        std::this_thread::sleep_until(next);
        next += period;
        if (index == kEpisodeSteps) {
          if (!key.empty()) {
            absl::MutexLock lock(&mu);
            finished.push_back(key);
          }
          storage::EpisodeRow row;
          row.id = episode_id = store->AllocateEpisodeId();
          key = absl::StrCat("c", c, "-", episode_id);
          row.task_id = task_id;
          row.start.set_episode_id(key);
          row.start.set_task("track");
          row.start.set_source(v1::SOURCE_EXPERT);
          store->InsertEpisode(row, [&](const absl::Status& s) { errors += s.ok() ? 0 : 1; });
          index = 0;
        }
        storage::StepRow step;
        step.episode_id = episode_id;
        step.index = index;
        step.timestamp_ns = index * 20'000'000;
        step.expert_action = static_cast<int32_t>(index % 5);
        step.expert_in_control = true;
        step.obs_kind = storage::ObsKind::kPng;
        step.obs_width = step.obs_height = 64;
        step.obs = frames[(c * 7919 + index) % frames.size()];
        step.content_hash = Hash64(absl::StrCat(key, ":", index));
        if (index == 0) step.sets_shape = storage::EpisodeShape{storage::ObsKind::kPng, 64, 64, 3, 0};
        ++index;
        const Clock::time_point sent = Clock::now();
        outstanding += 1;
        store->InsertSteps({std::move(step)}, [&, sent](const absl::Status& s) {
          const double ms = std::chrono::duration<double, std::milli>(Clock::now() - sent).count();
          if (!s.ok()) errors += 1;
          {
            absl::MutexLock lock(&mu);
            ack_ms.push_back(ms);
          }
          outstanding -= 1;
        });
      }
      // The callbacks use this frame's `outstanding`: wait for the last.
      for (int i = 0; i < 60000 && outstanding.load() > 0; ++i) std::this_thread::sleep_for(std::chrono::milliseconds(1));
    });
  }
  std::vector<std::thread> readers;
  std::atomic<int64_t> rounds{0};
  for (int r = 0; r < config.readers; ++r) {
    readers.emplace_back([&, r] {
      int64_t k = r;
      while (!stop.load()) {
        std::string key;
        {
          absl::MutexLock lock(&mu);
          if (!finished.empty()) key = finished[static_cast<size_t>(k++) % finished.size()];
        }
        if (key.empty()) {
          std::this_thread::sleep_for(std::chrono::milliseconds(10));
          continue;
        }
        if (!store->ReadSteps(key, (k * 100) % kEpisodeSteps, 100, false).ok()) errors += 1;
        rounds += 1;
      }
    });
  }
  for (std::thread& t : clients) t.join();
  stop = true;
  for (std::thread& t : readers) t.join();
  if (!store->Flush().ok()) errors += 1;
  const storage::WriterStats stats = store->writer_stats();
  std::error_code ec;
  result.wal_bytes = static_cast<int64_t>(std::filesystem::file_size(options.path + "-wal", ec));
  store.reset();
  std::filesystem::remove_all(dir);
  result.ack_ms = std::move(ack_ms);
  result.steps = static_cast<int64_t>(result.ack_ms.size());
  result.commit_max_ms = stats.commit_ms.max();
  result.checkpoints = stats.checkpoint_ms.count();
  result.checkpoint_max_ms = stats.checkpoint_ms.max();
  result.restarts = stats.restart_checkpoint_ms.count();
  result.restart_max_ms = stats.restart_checkpoint_ms.max();
  result.read_rounds = rounds.load();
  result.errors = errors.load();
  return result;
}

int Main(const Config& config) {
  if (config.sync_delay_ms > 0) {
    testing::SyncGate::Install().SetDelay(absl::Milliseconds(config.sync_delay_ms));
  }
  std::vector<std::string> frames;
  for (int i = 0; i < 64; ++i) frames.push_back(client::SyntheticPngStep("x", 11, i).observation().image().data());
  double png_bytes = 0;
  for (const std::string& f : frames) png_bytes += static_cast<double>(f.size()) / frames.size();
  std::printf("checkpoint_bench: %d clients at %.0f Hz (64x64 PNG, %.0f bytes), %d readers, %.0f s per run, "
              "%d reps, database-file flush delay %d ms\n",
              config.clients, config.fps, png_bytes, config.readers, config.seconds, config.reps, config.sync_delay_ms);
  struct Row {
    const char* name;
    bool background;
    std::vector<Result> runs;
  };
  Row rows[2] = {{"automatic (inline, baseline)", false, {}}, {"checkpointer thread", true, {}}};
  for (int rep = 0; rep < config.reps; ++rep) {
    for (Row& row : rows) row.runs.push_back(RunOnce(config, row.background, frames));
  }
  auto median = [](const std::vector<Result>& runs, auto figure) {
    std::vector<double> v;
    for (const Result& r : runs) v.push_back(figure(r));
    return Median(v);
  };
  std::printf("\n%-30s %8s %8s %8s %9s %9s %10s %8s %9s %6s %9s %8s\n", "checkpoints", "steps", "p50 ms", "p99 ms",
              "p99.9 ms", "max ms", "txn max", "ckpts", "ckpt max", "rstrts", "rstrt max", "WAL MB");
  int errors = 0;
  for (const Row& row : rows) {
    for (const Result& r : row.runs) errors += r.errors;
    std::printf("%-30s %8.0f %8.2f %8.2f %9.2f %9.1f %10.1f %8.0f %9.1f %6.0f %9.1f %8.1f\n", row.name,
                median(row.runs, [](const Result& r) { return static_cast<double>(r.steps); }),
                median(row.runs, [](const Result& r) { return Percentile(r.ack_ms, 0.5); }),
                median(row.runs, [](const Result& r) { return Percentile(r.ack_ms, 0.99); }),
                median(row.runs, [](const Result& r) { return Percentile(r.ack_ms, 0.999); }),
                median(row.runs, [](const Result& r) { return Percentile(r.ack_ms, 1.0); }),
                median(row.runs, [](const Result& r) { return r.commit_max_ms; }),
                median(row.runs, [](const Result& r) { return static_cast<double>(r.checkpoints); }),
                median(row.runs, [](const Result& r) { return r.checkpoint_max_ms; }),
                median(row.runs, [](const Result& r) { return static_cast<double>(r.restarts); }),
                median(row.runs, [](const Result& r) { return r.restart_max_ms; }),
                median(row.runs, [](const Result& r) { return r.wal_bytes / 1048576.0; }));
  }
  auto ratio = [&](double q) {
    const double inline_q = median(rows[0].runs, [q](const Result& r) { return Percentile(r.ack_ms, q); });
    const double thread_q = median(rows[1].runs, [q](const Result& r) { return Percentile(r.ack_ms, q); });
    return inline_q / std::max(1e-9, thread_q);
  };
  std::printf("ack latency, automatic / checkpointer thread: p99 %.2f, p99.9 %.2f, max %.2f\n", ratio(0.99),
              ratio(0.999), ratio(1.0));
  std::printf("per run, max ms: automatic %s; checkpointer thread %s\n",
              Join([&] { std::vector<double> v; for (const Result& r : rows[0].runs) v.push_back(Percentile(r.ack_ms, 1.0)); return v; }(), "%.1f").c_str(),
              Join([&] { std::vector<double> v; for (const Result& r : rows[1].runs) v.push_back(Percentile(r.ack_ms, 1.0)); return v; }(), "%.1f").c_str());
  std::printf("errors: %d\n", errors);
  return errors == 0 ? 0 : 1;
}

}  // namespace
}  // namespace metaadapt::bench

int main(int argc, char** argv) {
  metaadapt::bench::Config config;
  for (int i = 1; i < argc; ++i) {
    const char* a = argv[i];
    if (std::strncmp(a, "--seconds=", 10) == 0) {
      config.seconds = std::atof(a + 10);
    } else if (std::strncmp(a, "--clients=", 10) == 0) {
      config.clients = std::atoi(a + 10);
    } else if (std::strncmp(a, "--fps=", 6) == 0) {
      config.fps = std::atof(a + 6);
    } else if (std::strncmp(a, "--readers=", 10) == 0) {
      config.readers = std::atoi(a + 10);
    } else if (std::strncmp(a, "--reps=", 7) == 0) {
      config.reps = std::atoi(a + 7);
    } else if (std::strncmp(a, "--sync_delay_ms=", 16) == 0) {
      config.sync_delay_ms = std::atoi(a + 16);
    } else {
      std::fprintf(stderr,
                   "usage: checkpoint_bench [--seconds=20] [--clients=16] [--fps=50] [--readers=2] [--reps=2] "
                   "[--sync_delay_ms=0]\n");
      return 2;
    }
  }
  if (config.seconds <= 0 || config.clients <= 0 || config.fps <= 0 || config.readers < 0 || config.reps <= 0 ||
      config.sync_delay_ms < 0) {
    std::fprintf(stderr, "checkpoint_bench: --seconds, --clients, --fps and --reps must be positive\n");
    return 2;
  }
  return metaadapt::bench::Main(config);
}
