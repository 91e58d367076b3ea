// End-to-end ingest benchmark (Foundation issue).
//
// Clients stream 64x64 RGB PNG frames with labels over loopback to the real
// metaadapt-server (a child process, fresh SQLite file per run) through the
// client library's Recorder; the figure is frames committed per second,
// from the first send to the last ack. Beside it, in the same run, a bare
// SQLite insert of the same blobs into the same schema with the same
// statement and pragmas:
//   - "same batching": transactions of the size the server's writer
//     actually formed in the matching end-to-end run (GetStats'
//     mean_steps_per_transaction) - the target's baseline;
//   - "batch 512": the writer's upper bound, the best bare SQLite does.
// Targets: 1 client >= 70 %, 4 clients together >= 90 % of the same-batching
// rate. Medians over interleaved repetitions.
//
//   ingest_bench [--reps=5] [--frames=40000] [--batch_steps=64] [--profile_clients=N]
#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <string>
#include <thread>
#include <vector>

#include <grpcpp/grpcpp.h>
#include <opencv2/imgcodecs.hpp>

#include "absl/strings/str_cat.h"
#include "absl/synchronization/mutex.h"

#include "client/lib/recorder.h"
#include "client/lib/synthetic.h"
#include "common/observation.h"
#include "metaadapt/v1/demonstration.grpc.pb.h"
#include "server/storage/schema.h"
#include "common/sqlite/sqlite.h"
#include "tests/bench/bench_util.h"
#include "tests/testing/server_process.h"

namespace metaadapt::bench {
namespace {

using Clock = std::chrono::steady_clock;

struct Frames {
  std::vector<v1::Step> steps;  // pre-encoded PNG steps (episode id, index set per use)
  double mean_png_bytes = 0;
};

bool g_raw = false;
bool g_features = false;  // --features: 64-float vectors, the pipeline without images  // --raw: RAW_RGB8 frames (no decode), to isolate the pipeline

Frames MakeFrames(int count) {
  Frames frames;
  double bytes = 0;
  for (int i = 0; i < count; ++i) {
    frames.steps.push_back(client::SyntheticPngStep("x", 11, i));
    if (g_features) frames.steps.back().clear_observation();
    if (g_features) {
      v1::FeatureVector* f = frames.steps.back().mutable_observation()->mutable_features();
      for (int k = 0; k < 64; ++k) f->add_values(0.01f * k + i);
    } else if (g_raw) {
      client::SyntheticScene scene = client::RenderSyntheticScene(11, i, 64);
      *frames.steps.back().mutable_observation()->mutable_image() = MakeRawRgb8(scene.rgb);
    }
    bytes += frames.steps.back().observation().image().data().size();
  }
  frames.mean_png_bytes = bytes / count;
  return frames;
}

// Bare SQLite: same schema (Migrate), same insert statement, same pragmas
// (WAL, synchronous NORMAL), `batch` inserts per transaction.
double BareSqliteRate(const std::string& dir, const Frames& frames, int total, int batch,
                      bool decode = false) {
  const std::string path = dir + "/bare.db";
  std::filesystem::remove(path);
  std::filesystem::remove(path + "-wal");
  std::filesystem::remove(path + "-shm");
  auto db = storage::Database::Open(path, storage::OpenOptions{}).value();
  if (!storage::Migrate(*db).ok()) std::abort();
  (void)db->Exec("INSERT INTO tasks(id, name, split, action_count, labels, create_time_ns) "
                 "VALUES(1, 'bench', 1, 5, x'', 0)");
  const int episodes = (total + 999) / 1000;
  for (int e = 1; e <= episodes; ++e) {
    (void)db->Exec("INSERT INTO episodes(id, episode_key, task_id, trial, source, policy_version, "
                   "labels, start_time_ns) VALUES(" + std::to_string(e) + ", 'e" + std::to_string(e) +
                   "', 1, 0, 1, 0, x'', 0)");
  }
  const Clock::time_point start = Clock::now();
  int done = 0;
  while (done < total) {
    if (!db->Exec("BEGIN IMMEDIATE").ok()) std::abort();
    for (int k = 0; k < batch && done < total; ++k, ++done) {
      const v1::Step& step = frames.steps[done % frames.steps.size()];
      if (decode && !ValidateImage(step.observation().image()).ok()) std::abort();
      auto q = db->Prepare(storage::kInsertStepSql).value();
      q->BindInt(1, 1 + done / 1000);
      q->BindInt(2, done % 1000);
      q->BindInt(3, step.timestamp_ns());
      q->BindInt(4, step.expert_action());
      q->BindInt(5, step.agent_action());
      q->BindInt(6, 0);
      q->BindInt(7, 12345 + done);
      q->BindInt(8, static_cast<int>(storage::ObsKind::kPng));
      q->BindInt(9, 0);
      q->BindInt(10, 0);
      q->BindBlobNoCopy(11, step.observation().image().data());
      if (!q->Run().ok()) std::abort();
    }
    if (!db->Exec("COMMIT").ok()) std::abort();
  }
  const double seconds = Seconds(Clock::now() - start);
  db.reset();
  return total / seconds;
}

struct EndToEnd {
  double rate = 0;
  double mean_batch = 0;
};

int g_batch_steps = 64;

EndToEnd EndToEndRate(const std::string& dir, const Frames& frames, int total, int clients) {
  const std::string path = dir + "/server.db";
  for (const char* suffix : {"", "-wal", "-shm"}) std::filesystem::remove(path + suffix);
  testing::ServerProcess server(METAADAPT_SERVER_BINARY, path, {"--log_level=warning"});
  if (!server.Start().ok()) {
    std::fprintf(stderr, "server did not start: %s\n", server.ReadLog().c_str());
    std::abort();
  }
  auto stub = v1::DemonstrationService::NewStub(
      grpc::CreateChannel(server.address(), grpc::InsecureChannelCredentials()));
  {
    grpc::ClientContext context;
    v1::CreateTaskRequest request;
    request.mutable_task()->set_name("bench");
    request.mutable_task()->set_split(v1::SPLIT_TRAIN);
    request.mutable_task()->set_action_count(5);
    v1::Task task;
    if (!stub->CreateTask(&context, request, &task).ok()) std::abort();
  }
  // Connect every client before the clock starts.
  std::vector<std::unique_ptr<client::Recorder>> recorders;
  for (int c = 0; c < clients; ++c) {
    client::RecorderOptions options;
    options.target = server.address();
    options.max_batch_steps = g_batch_steps;
    recorders.push_back(client::Recorder::Create(options).value());
  }
  const int per_client = total / clients;
  const Clock::time_point start = Clock::now();
  std::vector<std::thread> threads;
  for (int c = 0; c < clients; ++c) {
    threads.emplace_back([&, c] {
      client::Recorder& recorder = *recorders[c];
      int sent = 0;
      for (int e = 0; sent < per_client; ++e) {
        v1::EpisodeStart episode;
        episode.set_episode_id(absl::StrCat("c", c, "-e", e));
        episode.set_task("bench");
        episode.set_source(v1::SOURCE_EXPERT);
        if (!recorder.StartEpisode(episode).ok()) std::abort();
        for (int i = 0; i < 1000 && sent < per_client; ++i, ++sent) {
          v1::Step step = frames.steps[(c * 7919 + sent) % frames.steps.size()];
          step.set_episode_id(episode.episode_id());
          step.set_index(i);
          if (!recorder.AddStep(std::move(step)).ok()) std::abort();
        }
        if (!recorder.EndEpisode(episode.episode_id()).ok()) std::abort();
      }
      absl::Status flushed = recorder.Flush(absl::Seconds(300));
      if (!flushed.ok()) {
        std::fprintf(stderr, "flush: %s\n", flushed.ToString().c_str());
        std::abort();
      }
    });
  }
  for (std::thread& t : threads) t.join();
  const double seconds = Seconds(Clock::now() - start);
  EndToEnd result;
  result.rate = per_client * clients / seconds;
  grpc::ClientContext context;
  v1::GetStatsResponse stats;
  if (stub->GetStats(&context, v1::GetStatsRequest(), &stats).ok()) {
    result.mean_batch = stats.mean_steps_per_transaction();
    if (stats.train_steps() != per_client * clients) {
      std::fprintf(stderr, "server holds %lld steps, expected %d\n",
                   static_cast<long long>(stats.train_steps()), per_client * clients);
      std::abort();
    }
  }
  recorders.clear();
  (void)server.Stop();
  return result;
}

}  // namespace
}  // namespace metaadapt::bench

int main(int argc, char** argv) {
  using namespace metaadapt::bench;
  absl::SetMutexDeadlockDetectionMode(absl::OnDeadlockCycle::kIgnore);  // as the server does
  int reps = 5, total = 40000;
  for (int i = 1; i < argc; ++i) {
    if (std::strncmp(argv[i], "--reps=", 7) == 0) reps = std::atoi(argv[i] + 7);
    if (std::strncmp(argv[i], "--frames=", 9) == 0) total = std::atoi(argv[i] + 9);
    if (std::strncmp(argv[i], "--batch_steps=", 14) == 0) g_batch_steps = std::atoi(argv[i] + 14);
    if (std::strcmp(argv[i], "--raw") == 0) g_raw = true;
    if (std::strcmp(argv[i], "--features") == 0) g_features = true;
    if (std::strncmp(argv[i], "--profile_clients=", 18) == 0) {
      // One end-to-end run only, for profilers.
      const std::string dir = metaadapt::testing::MakeTempDir("metaadapt-ingest-profile");
      const EndToEnd r = EndToEndRate(dir, MakeFrames(512), total, std::atoi(argv[i] + 18));
      std::printf("%.0f frames/s, writer batch %.1f\n", r.rate, r.mean_batch);
      std::filesystem::remove_all(dir);
      return 0;
    }
  }
  const std::string dir = metaadapt::testing::MakeTempDir("metaadapt-ingest-bench");
  const Frames frames = MakeFrames(512);
  std::printf("ingest benchmark: %d frames of 64x64 RGB PNG (mean %.0f bytes) per run, %d repetitions, "
              "%u hardware threads\n", total, frames.mean_png_bytes, reps,
              std::thread::hardware_concurrency());
  if (!g_raw && !g_features) {
    // Validation's PNG decoder against the one it replaced, on the same
    // frames, one thread: microseconds per frame (median of reps).
    std::vector<double> opencv_us, spng_us;
    for (int r = 0; r < std::max(3, reps); ++r) {
      const Clock::time_point a = Clock::now();
      for (int k = 0; k < 4; ++k) {
        for (const metaadapt::v1::Step& step : frames.steps) {
          const std::string& data = step.observation().image().data();
          const cv::Mat decoded = cv::imdecode(
              cv::Mat(1, static_cast<int>(data.size()), CV_8U, const_cast<char*>(data.data())),
              cv::IMREAD_UNCHANGED);
          if (decoded.empty()) std::abort();
        }
      }
      const Clock::time_point b = Clock::now();
      for (int k = 0; k < 4; ++k) {
        for (const metaadapt::v1::Step& step : frames.steps) {
          if (!metaadapt::ValidateImage(step.observation().image()).ok()) std::abort();
        }
      }
      const Clock::time_point c = Clock::now();
      const double n = 4.0 * frames.steps.size();
      opencv_us.push_back(1e6 * Seconds(b - a) / n);
      spng_us.push_back(1e6 * Seconds(c - b) / n);
    }
    std::printf("PNG decode per frame, one thread: OpenCV (libpng) %.1f us, ValidateImage (libspng, with "
                "the header checks) %.1f us: %.2fx faster\n",
                Median(opencv_us), Median(spng_us), Median(opencv_us) / Median(spng_us));
  }
  std::vector<double> e2e1, e2e4, same1, same4, bare512, batch1, batch4, decode_insert;
  for (int r = 0; r < reps; ++r) {
    const EndToEnd one = EndToEndRate(dir, frames, total, 1);
    const EndToEnd four = EndToEndRate(dir, frames, total, 4);
    e2e1.push_back(one.rate);
    e2e4.push_back(four.rate);
    batch1.push_back(one.mean_batch);
    batch4.push_back(four.mean_batch);
    same1.push_back(BareSqliteRate(dir, frames, total, std::max(1, static_cast<int>(std::lround(one.mean_batch)))));
    same4.push_back(BareSqliteRate(dir, frames, total, std::max(1, static_cast<int>(std::lround(four.mean_batch)))));
    bare512.push_back(BareSqliteRate(dir, frames, total, 512));
    decode_insert.push_back(BareSqliteRate(dir, frames, total, 512, /*decode=*/true));
    std::printf("  rep %d: 1 client %.0f/s (batch %.1f), 4 clients %.0f/s (batch %.1f), bare same-batch %.0f / %.0f, bare 512 %.0f\n",
                r + 1, one.rate, one.mean_batch, four.rate, four.mean_batch, same1.back(), same4.back(),
                bare512.back());
  }
  std::filesystem::remove_all(dir);
  const double m1 = Median(e2e1), m4 = Median(e2e4), s1 = Median(same1), s4 = Median(same4),
               b = Median(bare512);
  std::printf("\n%-44s %12s %10s %10s\n", "figure (median of reps)", "frames/s", "ratio", "target");
  std::printf("%-44s %12.0f\n", "bare SQLite, server's batching (1-client run)", s1);
  std::printf("%-44s %12.0f\n", "bare SQLite, server's batching (4-client run)", s4);
  std::printf("%-44s %12.0f\n", "bare SQLite, batch 512", b);
  std::printf("%-44s %12.0f\n", "  + validation of each frame, one thread", Median(decode_insert));
  std::printf("%-44s %12.0f %9.0f%% %9s\n", "end to end, 1 client", m1, 100 * m1 / s1, ">= 70%");
  std::printf("%-44s %12.0f %9.0f%% %9s\n", "end to end, 4 clients together", m4, 100 * m4 / s4, ">= 90%");
  std::printf("%-44s %12s %9.0f%% / %.0f%%\n", "  (vs bare SQLite batch 512: 1 / 4 clients)", "",
              100 * m1 / b, 100 * m4 / b);
  std::printf("%-44s %12s %9.0f%% / %.0f%%\n", "  (vs decode + insert on one thread: 1 / 4)", "",
              100 * m1 / Median(decode_insert), 100 * m4 / Median(decode_insert));
  std::printf("writer's mean batch: %.1f steps (1 client), %.1f (4 clients)\n", Median(batch1), Median(batch4));
  const bool pass = m1 >= 0.7 * s1 && m4 >= 0.9 * s4;
  std::printf("targets %s\n", pass ? "met" : "NOT met");
  return 0;
}
