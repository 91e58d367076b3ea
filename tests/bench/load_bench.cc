// Load: simulator-like clients streaming for a while against one
// real server while readers read and an Adapt job runs.
//
// Each client is a Recorder sending 64x64 PNG steps at a car-racing
// simulator's control rate (50 Hz), episode after episode. Ack latency is
// from AddStep to the ack that covers the step. Two phases of the same
// length on one server: the baseline, the clients alone; then the load,
// with `--readers` threads reading steps back (ReadSteps of finished
// episodes, GetStats, ListEpisodes) and an Adapt job running the whole
// time. Printed: p50, p99 and max ack latency of both and the ratio; the
// server's resident memory at the start of the load phase, a quarter in,
// and at the end; errors; and whether every step sent is stored exactly
// once. Target: p99 under 50 ms with the load, memory flat.
//
//   load_bench [--clients=16] [--seconds=60] [--fps=50] [--readers=2] [--check]
//              [--server_flag=--job_nice=0 ...]
//
// --check exits 1 on any error, a lost or doubled step, or an Adapt job that
// did not keep running (never on a latency: ctest's smoke run uses it).
#include <atomic>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <queue>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include <grpcpp/grpcpp.h>

#include "absl/strings/str_cat.h"
#include "absl/synchronization/mutex.h"
#include "client/lib/recorder.h"
#include "client/lib/synthetic.h"
#include "metaadapt/v1/demonstration.grpc.pb.h"
#include "metaadapt/v1/ops.grpc.pb.h"
#include "metaadapt/v1/training.grpc.pb.h"
#include "tests/bench/bench_util.h"
#include "tests/testing/server_process.h"

namespace metaadapt::bench {
namespace {

using Clock = std::chrono::steady_clock;

struct Flags {
  int clients = 16;
  double seconds = 60;
  int fps = 50;
  int readers = 2;
  int episode_steps = 1000;  // 20 s at 50 Hz, a car-racing episode
  bool check = false;
  std::vector<std::string> server_flags;  // --server_flag=..., passed on
};

double Ms(Clock::duration d) { return std::chrono::duration<double, std::milli>(d).count(); }

double Pct(const std::vector<double>& values, double q) { return Percentile(values, q); }

// Resident set of a process, from /proc (kB -> MiB); -1 if unreadable.
double RssMiB(pid_t pid) {
  std::ifstream status(absl::StrCat("/proc/", pid, "/status"));
  std::string line;
  while (std::getline(status, line)) {
    if (line.rfind("VmRSS:", 0) == 0) return std::atof(line.c_str() + 6) / 1024.0;
  }
  return -1;
}

bool CreateTask(v1::DemonstrationService::Stub& demos, const std::string& name, v1::Split split) {
  grpc::ClientContext context;
  v1::CreateTaskRequest request;
  request.mutable_task()->set_name(name);
  request.mutable_task()->set_split(split);
  request.mutable_task()->set_action_count(5);
  v1::Task task;
  return demos.CreateTask(&context, request, &task).ok();
}

// One simulated client: episodes of episode_steps steps, one after another.
struct Client {
  std::unique_ptr<client::Recorder> recorder;
  int id = 0;
  int episode = 0;           // the current episode's number
  int64_t index = 0;         // next step of it
  // Per step sent (preallocated): when it was added, by episode.
  std::vector<std::vector<Clock::time_point>> sent;
  std::unique_ptr<std::atomic<int64_t>[]> added;  // steps added, by episode
  std::vector<int64_t> acked;               // the ack thread's
  std::vector<double> latency_ms;           // the ack thread's
  std::string Episode(int e) const { return absl::StrCat("load-", id, "-", e); }
};

struct Phase {
  std::vector<double> latency_ms;
  int64_t steps_sent = 0;
  int errors = 0;
  std::vector<std::string> episodes;  // every episode with its steps sent
  std::vector<int64_t> episode_steps;
};

// Runs f.clients paced clients for f.seconds on `task`, their episode ids
// starting with `prefix`.
Phase RunClients(const std::string& address, const std::string& task, const std::string& prefix, const Flags& f,
                 const std::vector<v1::Step>& frames) {
  const int per_client = static_cast<int>(std::lround(f.fps * f.seconds));
  const int episodes = (per_client + f.episode_steps - 1) / f.episode_steps;
  std::vector<std::unique_ptr<Client>> clients;
  Phase phase;
  for (int c = 0; c < f.clients; ++c) {
    auto client = std::make_unique<Client>();
    Client* self = client.get();
    client->id = c;
    client->sent.assign(episodes, std::vector<Clock::time_point>(f.episode_steps));
    client->added.reset(new std::atomic<int64_t>[episodes]());
    client->acked.assign(episodes, 0);
    client->latency_ms.reserve(per_client);
    client::RecorderOptions options;
    options.target = address;
    const std::string episode_prefix = absl::StrCat(prefix, "load-", c, "-");
    options.on_ack = [self, episode_prefix](const std::string& episode, const client::EpisodeProgress& progress) {
      const Clock::time_point now = Clock::now();
      const int e = std::atoi(episode.c_str() + episode_prefix.size());
      if (e < 0 || e >= static_cast<int>(self->acked.size())) return;
      const int64_t committed = std::min<int64_t>(progress.committed_steps, self->added[e].load());
      int64_t k = self->acked[e];
      for (; k < committed; ++k) self->latency_ms.push_back(Ms(now - self->sent[e][k]));
      self->acked[e] = k;
    };
    client->recorder = client::Recorder::Create(options).value();
    clients.push_back(std::move(client));
  }
  auto start_episode = [&](Client& c) {
    v1::EpisodeStart start;
    start.set_episode_id(absl::StrCat(prefix, c.Episode(c.episode)));
    start.set_task(task);
    start.set_source(v1::SOURCE_EXPERT);
    if (!c.recorder->StartEpisode(start).ok()) ++phase.errors;
  };
  for (auto& c : clients) start_episode(*c);
  for (auto& c : clients) {
    if (!c->recorder->Flush(absl::Seconds(30)).ok()) ++phase.errors;  // connected before the clock starts
  }
  // One pacing thread: client c's step k is due at t0 + phase_c + k / fps.
  const auto period = std::chrono::nanoseconds(1'000'000'000 / f.fps);
  std::mt19937 rng(5);
  std::uniform_int_distribution<int64_t> offset(0, period.count() - 1);
  using Due = std::pair<Clock::time_point, int>;
  std::priority_queue<Due, std::vector<Due>, std::greater<>> due;
  const Clock::time_point t0 = Clock::now() + std::chrono::milliseconds(50);
  std::vector<int> sent(f.clients, 0);
  for (int c = 0; c < f.clients; ++c) due.push({t0 + std::chrono::nanoseconds(offset(rng)), c});
  while (!due.empty()) {
    auto [when, c] = due.top();
    due.pop();
    std::this_thread::sleep_until(when);
    Client& client = *clients[c];
    if (client.index == f.episode_steps) {
      if (!client.recorder->EndEpisode(absl::StrCat(prefix, client.Episode(client.episode))).ok()) ++phase.errors;
      ++client.episode;
      client.index = 0;
      start_episode(client);
    }
    v1::Step step = frames[(c * 7 + sent[c]) % frames.size()];
    step.set_episode_id(absl::StrCat(prefix, client.Episode(client.episode)));
    step.set_index(client.index);
    client.sent[client.episode][client.index] = Clock::now();
    client.added[client.episode].store(client.index + 1);
    if (!client.recorder->AddStep(std::move(step)).ok()) ++phase.errors;
    ++client.index;
    ++phase.steps_sent;
    if (++sent[c] < per_client) due.push({when + period, c});
  }
  for (auto& c : clients) {
    if (!c->recorder->EndEpisode(absl::StrCat(prefix, c->Episode(c->episode))).ok()) ++phase.errors;
    if (!c->recorder->Close(absl::Seconds(30)).ok()) ++phase.errors;
    phase.latency_ms.insert(phase.latency_ms.end(), c->latency_ms.begin(), c->latency_ms.end());
    for (int e = 0; e <= c->episode; ++e) {
      phase.episodes.push_back(absl::StrCat(prefix, c->Episode(e)));
      phase.episode_steps.push_back(c->added[e].load());
    }
  }
  return phase;
}

// Every episode holds exactly the steps sent, with indices 0..n-1.
int64_t CountMismatches(v1::DemonstrationService::Stub& demos, const Phase& phase) {
  int64_t bad = 0;
  for (size_t i = 0; i < phase.episodes.size(); ++i) {
    grpc::ClientContext context;
    v1::GetEpisodeRequest request;
    request.set_episode_id(phase.episodes[i]);
    v1::GetEpisodeResponse response;
    if (!demos.GetEpisode(&context, request, &response).ok() ||
        response.episode().step_count() != phase.episode_steps[i] || !response.episode().ended()) {
      ++bad;
    }
  }
  return bad;
}

// Feature-vector tasks, theta* on them, and an Adapt job that runs until
// cancelled; returns its id (empty on failure).
std::string StartAdapt(const std::string& address) {
  auto channel = grpc::CreateChannel(address, grpc::InsecureChannelCredentials());
  auto demos = v1::DemonstrationService::NewStub(channel);
  auto training = v1::TrainingService::NewStub(channel);
  const std::vector<std::string> train = {"rule-0", "rule-1"};
  for (const std::string& t : train) CreateTask(*demos, t, v1::SPLIT_TRAIN);
  CreateTask(*demos, "follows-rule-0", v1::SPLIT_TEST);
  client::RecorderOptions options;
  options.target = address;
  auto recorder = client::Recorder::Create(options).value();
  std::mt19937 rng(42);
  auto record = [&](const std::string& task, int rule, int steps) {
    v1::EpisodeStart start;
    start.set_episode_id(task + "-ep");
    start.set_task(task);
    start.set_source(v1::SOURCE_EXPERT);
    (void)recorder->StartEpisode(start);
    for (int i = 0; i < steps; ++i) (void)recorder->AddStep(client::SyntheticRuleStep(start.episode_id(), i, rule, rng));
    (void)recorder->EndEpisode(start.episode_id());
  };
  record("rule-0", 0, 2000);
  record("rule-1", 1, 2000);
  record("follows-rule-0", 0, 300);
  if (absl::Status closed = recorder->Close(absl::Seconds(60)); !closed.ok()) {
    std::fprintf(stderr, "load_bench: recording the Adapt job's data: %s\n", closed.ToString().c_str());
    return "";
  }
  {
    grpc::ClientContext context;
    v1::TrainPolicyRequest request;
    for (const std::string& t : train) request.add_train_tasks(t);
    request.mutable_parameters()->set_steps(200);
    auto reader = training->TrainPolicy(&context, request);
    v1::JobProgress p;
    while (reader->Read(&p)) {
    }
    if (grpc::Status s = reader->Finish(); !s.ok()) {
      std::fprintf(stderr, "load_bench: TrainPolicy: %s\n", s.error_message().c_str());
      return "";
    }
  }
  grpc::ClientContext context;
  v1::AdaptRequest request;
  request.set_test_task("follows-rule-0");
  for (const std::string& t : train) request.add_train_tasks(t);
  request.mutable_parameters()->set_iterations(10'000'000);  // the most allowed: hours here
  auto reader = training->Adapt(&context, request);
  v1::JobProgress progress;
  std::string id = reader->Read(&progress) ? progress.job_id() : "";
  if (!id.empty()) context.TryCancel();  // leave the stream; the job runs on
  const grpc::Status finished = reader->Finish();
  if (id.empty()) std::fprintf(stderr, "load_bench: Adapt: code %d: %s\n", finished.error_code(), finished.error_message().c_str());
  return id;
}

v1::JobState JobState(v1::TrainingService::Stub& training, const std::string& id) {
  grpc::ClientContext context;
  v1::GetJobRequest request;
  request.set_job_id(id);
  v1::Job job;
  return training.GetJob(&context, request, &job).ok() ? job.state() : v1::JOB_STATE_UNSPECIFIED;
}

int Main(const Flags& f) {
  const std::string root = testing::MakeTempDir("metaadapt-load-bench");
  std::vector<std::string> server_flags = {"--job_threads=1"};
  server_flags.insert(server_flags.end(), f.server_flags.begin(), f.server_flags.end());
  testing::ServerProcess server(METAADAPT_SERVER_BINARY, root + "/db.sqlite", server_flags);
  if (!server.Start().ok()) {
    std::fprintf(stderr, "load_bench: the server did not start: %s\n", server.ReadLog().c_str());
    return 1;
  }
  auto channel = grpc::CreateChannel(server.address(), grpc::InsecureChannelCredentials());
  auto demos = v1::DemonstrationService::NewStub(channel);
  auto training = v1::TrainingService::NewStub(channel);
  CreateTask(*demos, "sim", v1::SPLIT_TRAIN);
  std::vector<v1::Step> frames;
  for (int i = 0; i < 256; ++i) frames.push_back(client::SyntheticPngStep("x", 3, i));
  std::printf("load_bench: %d clients at %d Hz (64x64 PNG, %d-step episodes), %.0f s per phase, %d readers\n",
              f.clients, f.fps, f.episode_steps, f.seconds, f.readers);

  const Phase baseline = RunClients(server.address(), "sim", "base-", f, frames);
  if (baseline.episodes.empty()) return 1;

  const std::string job = StartAdapt(server.address());
  // A job is queued until a worker takes it (at nice 10, a moment later on
  // a busy machine): wait for it to run, bounded.
  v1::JobState state = job.empty() ? v1::JOB_STATE_UNSPECIFIED : JobState(*training, job);
  for (int i = 0; i < 200 && state == v1::JOB_STATE_QUEUED; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(25));
    state = JobState(*training, job);
  }
  const bool adapt_started = state == v1::JOB_STATE_RUNNING;
  if (!adapt_started) std::fprintf(stderr, "load_bench: the Adapt job did not start; the server's log:\n%s\n", server.ReadLog().c_str());
  std::atomic<bool> stop{false};
  std::atomic<int> reader_errors{0};
  std::atomic<int64_t> reads{0}, read_steps{0};
  std::vector<std::thread> readers;
  for (int r = 0; r < f.readers; ++r) {
    readers.emplace_back([&, r] {
      std::mt19937 rng(r);
      auto stub = v1::DemonstrationService::NewStub(channel);
      // Bounded by the phase: it ends when the clients' phase ends.
      while (!stop.load()) {
        {
          grpc::ClientContext context;
          v1::ReadStepsRequest request;
          request.set_episode_id(baseline.episodes[rng() % baseline.episodes.size()]);
          request.set_start_index(rng() % 900);
          request.set_limit(100);
          auto reader = stub->ReadSteps(&context, request);
          v1::Step step;
          while (reader->Read(&step)) read_steps.fetch_add(1);
          if (!reader->Finish().ok()) reader_errors.fetch_add(1);
        }
        {
          grpc::ClientContext context;
          v1::GetStatsResponse stats;
          if (!stub->GetStats(&context, v1::GetStatsRequest(), &stats).ok()) reader_errors.fetch_add(1);
        }
        {
          grpc::ClientContext context;
          v1::ListEpisodesRequest request;
          request.set_task("sim");
          v1::ListEpisodesResponse response;
          if (!stub->ListEpisodes(&context, request, &response).ok()) reader_errors.fetch_add(1);
        }
        reads.fetch_add(1);
      }
    });
  }
  // Memory: at the start, a quarter in, at the end.
  const double rss_start = RssMiB(server.pid());
  std::atomic<double> rss_quarter{-1};
  std::thread sampler([&] {
    const Clock::time_point at = Clock::now() + std::chrono::milliseconds(static_cast<int64_t>(f.seconds * 250));
    while (!stop.load() && Clock::now() < at) std::this_thread::sleep_for(std::chrono::milliseconds(20));
    rss_quarter.store(RssMiB(server.pid()));
  });
  const Phase load = RunClients(server.address(), "sim", "busy-", f, frames);
  const double rss_end = RssMiB(server.pid());
  const bool adapt_running = adapt_started && JobState(*training, job) == v1::JOB_STATE_RUNNING;
  stop.store(true);
  for (std::thread& t : readers) t.join();
  sampler.join();
  {
    grpc::ClientContext context;
    v1::CancelJobRequest request;
    request.set_job_id(job);
    v1::Job cancelled;
    (void)training->CancelJob(&context, request, &cancelled);
  }
  const int64_t lost = CountMismatches(*demos, baseline) + CountMismatches(*demos, load);
  int64_t stored = 0;
  {
    grpc::ClientContext context;
    v1::GetStatsResponse stats;
    if (demos->GetStats(&context, v1::GetStatsRequest(), &stats).ok()) {
      for (const v1::TaskStats& t : stats.tasks()) {
        if (t.task() == "sim") stored = t.steps();
      }
    }
  }
  const int64_t sent = baseline.steps_sent + load.steps_sent;

  std::printf("\n%-34s %10s %10s %10s %10s\n", "phase", "steps", "p50 ms", "p99 ms", "max ms");
  auto row = [&](const char* name, const Phase& p) {
    std::printf("%-34s %10lld %10.2f %10.2f %10.2f\n", name, static_cast<long long>(p.steps_sent),
                Pct(p.latency_ms, 0.5), Pct(p.latency_ms, 0.99), Pct(p.latency_ms, 1.0));
  };
  row("baseline: clients alone", baseline);
  row("load: + readers + Adapt job", load);
  std::printf("p99 ratio load / baseline: %.2f\n", Pct(load.latency_ms, 0.99) / std::max(1e-9, Pct(baseline.latency_ms, 0.99)));
  std::printf("readers: %lld rounds (ReadSteps of 100 + GetStats + ListEpisodes), %lld steps read, %d errors\n",
              static_cast<long long>(reads.load()), static_cast<long long>(read_steps.load()), reader_errors.load());
  std::printf("Adapt job %s: %s during the whole load phase\n", job.c_str(), adapt_running ? "running" : "NOT running");
  std::printf("server RSS: %.1f MiB at the load's start, %.1f MiB a quarter in, %.1f MiB at its end\n", rss_start,
              rss_quarter.load(), rss_end);
  std::printf("steps: %lld sent, %lld stored, %lld episodes not exactly as sent; client errors %d\n",
              static_cast<long long>(sent), static_cast<long long>(stored), static_cast<long long>(lost),
              baseline.errors + load.errors);
  {
    // The server's side of the latency: its longest write transaction and
    // its checkpoints (beside the writer, and the restarts that hold it).
    auto ops = v1::OpsService::NewStub(channel);
    grpc::ClientContext context;
    v1::GetMetricsResponse m;
    if (ops->GetMetrics(&context, v1::GetMetricsRequest(), &m).ok()) {
      std::printf("server: write transactions %lld, p99 %.1f ms, max %.1f ms; checkpoints %lld, p99 %.1f ms, max %.1f "
                  "ms, %lld failed; restarts of the WAL at its cap %lld, max %.1f ms\n",
                  static_cast<long long>(m.writer_commit_ms().count()), m.writer_commit_ms().p99(),
                  m.writer_commit_ms().max(), static_cast<long long>(m.checkpoint_ms().count()), m.checkpoint_ms().p99(),
                  m.checkpoint_ms().max(), static_cast<long long>(m.checkpoint_failures()),
                  static_cast<long long>(m.restart_checkpoint_ms().count()), m.restart_checkpoint_ms().max());
    }
  }
  (void)server.Stop();
  std::filesystem::remove_all(root);
  if (!f.check) return 0;
  const bool ok = baseline.errors + load.errors == 0 && reader_errors.load() == 0 && lost == 0 && stored == sent &&
                  adapt_running;
  std::printf("check: %s\n", ok ? "ok" : "FAILED");
  return ok ? 0 : 1;
}

}  // namespace
}  // namespace metaadapt::bench

int main(int argc, char** argv) {
  metaadapt::bench::Flags f;
  for (int i = 1; i < argc; ++i) {
    const char* a = argv[i];
    if (std::strncmp(a, "--clients=", 10) == 0) {
      f.clients = std::atoi(a + 10);
    } else if (std::strncmp(a, "--seconds=", 10) == 0) {
      f.seconds = std::atof(a + 10);
    } else if (std::strncmp(a, "--fps=", 6) == 0) {
      f.fps = std::atoi(a + 6);
    } else if (std::strncmp(a, "--readers=", 10) == 0) {
      f.readers = std::atoi(a + 10);
    } else if (std::strncmp(a, "--server_flag=", 14) == 0) {
      f.server_flags.emplace_back(a + 14);
    } else if (std::strcmp(a, "--check") == 0) {
      f.check = true;
    } else {
      std::fprintf(stderr,
                   "usage: load_bench [--clients=16] [--seconds=60] [--fps=50] [--readers=2] [--check] "
                   "[--server_flag=FLAG ...]\n");
      return 2;
    }
  }
  if (f.clients < 1 || f.seconds <= 0 || f.fps < 1 || f.readers < 0) {
    std::fprintf(stderr, "load_bench: --clients, --seconds and --fps must be positive, --readers >= 0\n");
    return 2;
  }
  return metaadapt::bench::Main(f);
}
