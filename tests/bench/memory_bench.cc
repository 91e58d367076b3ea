// The server's resident memory around a burst of large frames: `--writers`
// Record streams at once, each sending `--frames` PNG frames of about
// `--frame_mib` MiB (random noise, so PNG cannot shrink it; the default is
// just under the server's 16 MiB message limit). Printed per server
// configuration: the resident set before the burst, its peak (VmHWM), and
// 2 s after the last stream closed, and how much of the burst's growth was
// returned.
//
// Two configurations on fresh servers, in one run:
//   baseline  --release_memory_after_streams=false: what glibc's allocator
//             keeps after the frames are freed
//   released  the default: the server hands free memory back to the system
//             (malloc_trim) once the last Record stream has closed
// and, with --tunable, a third server with glibc's mmap threshold fixed at
// 1 MiB (GLIBC_TUNABLES), which shows whether the retention is the
// allocator's: buffers that large then come from mmap and go back on free.
//
//   memory_bench [--writers=6] [--frames=8] [--frame_mib=15.5] [--tunable]
#include <sys/types.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include <grpcpp/grpcpp.h>
#include <opencv2/core.hpp>

#include "absl/strings/str_cat.h"
#include "client/lib/recorder.h"
#include "common/observation.h"
#include "metaadapt/v1/demonstration.grpc.pb.h"
#include "tests/testing/server_process.h"

namespace metaadapt::bench {
namespace {

struct Flags {
  int writers = 6;
  int frames = 8;
  double frame_mib = 15.5;
  bool tunable = false;
};

// A /proc/<pid>/status field (kB) in MiB; -1 if unreadable.
double StatusMiB(pid_t pid, const char* field) {
  std::ifstream status(absl::StrCat("/proc/", pid, "/status"));
  std::string line;
  while (std::getline(status, line)) {
    if (line.rfind(field, 0) == 0) return std::atof(line.c_str() + std::strlen(field)) / 1024.0;
  }
  return -1;
}

// A PNG of random noise of about `mib` MiB (RGB, fastest compression).
std::string NoisePng(double mib) {
  const int side = static_cast<int>(std::sqrt(mib * (1 << 20) / 3.0));
  cv::Mat rgb(side, side, CV_8UC3);
  cv::randu(rgb, cv::Scalar::all(0), cv::Scalar::all(256));
  return EncodePngRgb(rgb).value();
}

struct Figures {
  double before = 0, peak = 0, after = 0;
  bool ok = true;
};

Figures Burst(const std::string& label, const std::vector<std::string>& server_flags, const std::string& png,
              const Flags& f) {
  Figures out;
  const std::string dir = testing::MakeTempDir("memory_bench");
  testing::ServerProcess server(METAADAPT_SERVER_BINARY, dir + "/db.sqlite", server_flags);
  if (absl::Status s = server.Start(); !s.ok()) {
    std::fprintf(stderr, "%s: server: %s\n", label.c_str(), s.ToString().c_str());
    out.ok = false;
    return out;
  }
  {
    auto demos = v1::DemonstrationService::NewStub(
        grpc::CreateChannel(server.address(), grpc::InsecureChannelCredentials()));
    grpc::ClientContext context;
    v1::CreateTaskRequest request;
    request.mutable_task()->set_name("large");
    request.mutable_task()->set_split(v1::SPLIT_TRAIN);
    request.mutable_task()->set_action_count(5);
    v1::Task task;
    out.ok = demos->CreateTask(&context, request, &task).ok();
  }
  std::this_thread::sleep_for(std::chrono::milliseconds(500));
  out.before = StatusMiB(server.pid(), "VmRSS:");
  std::vector<std::thread> writers;
  std::vector<int> failed(f.writers, 0);
  for (int w = 0; w < f.writers; ++w) {
    writers.emplace_back([&, w] {
      client::RecorderOptions options;
      options.target = server.address();
      options.max_batch_steps = 1;
      absl::StatusOr<std::unique_ptr<client::Recorder>> recorder = client::Recorder::Create(options);
      if (!recorder.ok()) {
        failed[w] = 1;
        return;
      }
      v1::EpisodeStart start;
      start.set_episode_id(absl::StrCat("large-", w));
      start.set_task("large");
      start.set_source(v1::SOURCE_EXPERT);
      bool ok = (*recorder)->StartEpisode(start).ok();
      for (int i = 0; ok && i < f.frames; ++i) {
        v1::Step step;
        step.set_episode_id(start.episode_id());
        step.set_index(i);
        step.set_timestamp_ns(1000 + i);
        step.mutable_observation()->mutable_image()->set_encoding(v1::IMAGE_ENCODING_PNG);
        step.mutable_observation()->mutable_image()->set_data(png);
        step.set_expert_action(i % 5);
        ok = (*recorder)->AddStep(step).ok();
      }
      ok = ok && (*recorder)->EndEpisode(start.episode_id()).ok();
      ok = ok && (*recorder)->Close(absl::Seconds(300)).ok();
      failed[w] = ok ? 0 : 1;
    });
  }
  for (std::thread& t : writers) t.join();
  for (int w : failed) out.ok = out.ok && w == 0;
  std::this_thread::sleep_for(std::chrono::seconds(2));
  out.after = StatusMiB(server.pid(), "VmRSS:");
  out.peak = StatusMiB(server.pid(), "VmHWM:");
  (void)server.Stop();
  std::filesystem::remove_all(dir);
  const double growth = out.peak - out.before;
  std::printf("%-10s RSS before %7.0f MiB   peak %7.0f MiB   after %7.0f MiB   returned %5.1f %% of the growth%s\n",
              label.c_str(), out.before, out.peak, out.after,
              growth > 0 ? 100.0 * (out.peak - out.after) / growth : 0.0, out.ok ? "" : "   (ERRORS)");
  std::fflush(stdout);
  return out;
}

int Main(int argc, char** argv) {
  Flags f;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto value = [&](const char* name) -> const char* {
      const std::string prefix = absl::StrCat("--", name, "=");
      return a.rfind(prefix, 0) == 0 ? argv[i] + prefix.size() : nullptr;
    };
    if (const char* v = value("writers")) {
      f.writers = std::atoi(v);
    } else if (const char* v = value("frames")) {
      f.frames = std::atoi(v);
    } else if (const char* v = value("frame_mib")) {
      f.frame_mib = std::atof(v);
    } else if (a == "--tunable") {
      f.tunable = true;
    } else {
      std::fprintf(stderr, "usage: memory_bench [--writers=6] [--frames=8] [--frame_mib=15.5] [--tunable]\n");
      return 2;
    }
  }
  const std::string png = NoisePng(f.frame_mib);
  std::printf("memory_bench: %d writers x %d PNG frames of %.1f MiB (%.0f MiB in all)\n", f.writers, f.frames,
              png.size() / double(1 << 20), f.writers * f.frames * png.size() / double(1 << 20));
  const Figures baseline = Burst("baseline", {"--release_memory_after_streams=false"}, png, f);
  const Figures released = Burst("released", {}, png, f);
  bool ok = baseline.ok && released.ok;
  if (f.tunable) {
    // The child inherits the environment: glibc reads its tunables at start.
    setenv("GLIBC_TUNABLES", "glibc.malloc.mmap_threshold=1048576", 1);
    ok = Burst("mmap 1 MiB", {"--release_memory_after_streams=false"}, png, f).ok && ok;
    unsetenv("GLIBC_TUNABLES");
  }
  if (baseline.after > 0 && released.after > 0) {
    std::printf("kept after the burst: baseline %.0f MiB above its start, released %.0f MiB: ratio %.2f\n",
                baseline.after - baseline.before, released.after - released.before,
                (released.after - released.before) / std::max(1.0, baseline.after - baseline.before));
  }
  return ok ? 0 : 1;
}

}  // namespace
}  // namespace metaadapt::bench

int main(int argc, char** argv) { return metaadapt::bench::Main(argc, argv); }
