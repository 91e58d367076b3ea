// World-model benchmark (PAPER.md section 1): V training throughput against
// PyTorch on the CPU, and the client agent's per-frame latency.
//
// 1. VAE training, World Models' full-size architecture (VaeArchitecture{}:
//    3x64x64, conv 32/64/128/256 k4 s2, latent 32, dense 1024, deconv
//    128 k5, 64 k5, 32 k6, 3 k6). One step = Vae::TrainingGradients(x, eps,
//    free_bits = 16) + ModelOptimizer::Step (Adam, lr 1e-4), as TrainVae
//    does, on one fixed random batch in [0, 1] (compute, not data). For each
//    batch size, 1 thread (no pool) and 2 threads (ThreadPool(1): one worker
//    + the caller), interleaved repetitions; median images/s over --reps
//    repetitions of --steps steps, after --warmup untimed steps. Also the
//    split of a step (gradients vs Adam) and a forward-only pass.
// 2. Baseline, same run: tests/bench/vae_torch_bench.py (PyTorch CPU, the
//    same network, loss and optimiser) as a subprocess, same batch and
//    threads. Target: ours / PyTorch >= 1.0x.
// 2. Agent latency: client::Agent on a random full-size world model (V + M
//    with 256 hidden + C over 5 actions, state 288), no pool: Act(frame) +
//    Observe(a) per frame, p50 / p90 / p99 / max. Target p99 < 2 ms. The
//    in-run baseline is V's Encode alone on a 1-row batch (and M's step
//    alone, for the split), in interleaved blocks.
//
//   vae_bench [--smoke] [--reps=5] [--steps=5] [--warmup=1] [--batches=32,100]
//             [--torch=true] [--torch_script=path] [--python=python3]
//             [--torch_reps=3] [--torch_steps=1] [--torch_warmup=1]
//             [--agent_frames=2000]
//
// The PyTorch defaults are smaller than ours because Debian's torch uses
// the reference BLAS for its transposed convolutions and Linear layers
// (a few images/s); the repetitions it runs are printed with its figure.
#include <sched.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <memory>
#include <optional>
#include <random>
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "client/lib/agent.h"
#include "common/thread_pool.h"
#include "common/world_model/architecture.h"
#include "common/world_model/mdn_rnn.h"
#include "common/world_model/training.h"
#include "common/world_model/vae.h"
#include "common/world_model/world_model.h"
#include "tests/bench/bench_util.h"

#ifndef METAADAPT_SOURCE_DIR
#define METAADAPT_SOURCE_DIR "."
#endif

namespace metaadapt::bench {
namespace {

using namespace ::metaadapt::world_model;  // NOLINT: a benchmark's main file
using Clock = std::chrono::steady_clock;

constexpr float kFreeBits = 16.0f;  // 0.5 * latent 32 (PAPER.md section 1)
constexpr double kTargetRatio = 1.0;
constexpr double kTargetP99Ms = 2.0;

struct Config {
  std::vector<int> batches{32, 100};
  int reps = 5;
  int steps = 5;
  int warmup = 1;
  bool torch = true;
  std::string torch_script = std::string(METAADAPT_SOURCE_DIR) + "/tests/bench/vae_torch_bench.py";
  std::string python = "python3";
  int torch_reps = 3;
  int torch_steps = 1;
  int torch_warmup = 1;
  int agent_frames = 2000;
  int agent_warmup = 100;
  bool smoke = false;
};

// CPU seconds of the process or of the calling thread: against wall time,
// they show how much of the machine a measurement got (these machines are
// shared; a niced benchmark loses its core to other work).
double CpuSeconds(clockid_t clock) {
  timespec ts;
  clock_gettime(clock, &ts);
  return static_cast<double>(ts.tv_sec) + 1e-9 * static_cast<double>(ts.tv_nsec);
}

bool g_judge = true;  // false in --smoke: the workload is too small to judge
const char* Verdict(bool met) { return !g_judge ? "n/a (smoke)" : met ? "met" : "NOT met"; }

// ------------------------------------------------------------ the machine

std::string CpuModel() {
  std::ifstream in("/proc/cpuinfo");
  std::string line;
  while (std::getline(in, line)) {
    if (line.rfind("model name", 0) == 0) {
      const size_t colon = line.find(':');
      if (colon != std::string::npos) {
        size_t b = colon + 1;
        while (b < line.size() && line[b] == ' ') ++b;
        return line.substr(b);
      }
    }
  }
  return "unknown";
}

std::string LoadAverage() {
  std::ifstream in("/proc/loadavg");
  std::string a, b, c;
  in >> a >> b >> c;
  return a + " " + b + " " + c;
}

void PrintMachine() {
  cpu_set_t cpus;
  CPU_ZERO(&cpus);
  const int allowed = sched_getaffinity(0, sizeof(cpus), &cpus) == 0 ? CPU_COUNT(&cpus) : -1;
  std::printf("machine: nproc %ld (affinity allows %d), CPU \"%s\", load average %s\n",
              sysconf(_SC_NPROCESSORS_ONLN), allowed, CpuModel().c_str(), LoadAverage().c_str());
  std::printf("Eigen %d.%d.%d, SIMD in use: %s\n", EIGEN_WORLD_VERSION, EIGEN_MAJOR_VERSION,
              EIGEN_MINOR_VERSION, Eigen::SimdInstructionSetsInUse());
}

// ------------------------------------------------------- PyTorch baseline

struct TorchResult {
  bool available = false;
  std::string reason;  // when not available
  double images_per_second = 0.0;
  double min = 0.0, max = 0.0;
  std::string version, blas, mkldnn;
};

TorchResult RunTorch(const Config& config, int batch, int threads) {
  TorchResult result;
  if (!std::filesystem::exists(config.torch_script)) {
    result.reason = "script " + config.torch_script + " not found";
    return result;
  }
  const ScriptRun run = RunScript(
      ShellQuote(config.python) + " " + ShellQuote(config.torch_script) + " --batch " +
      std::to_string(batch) + " --threads " + std::to_string(threads) + " --steps " +
      std::to_string(config.torch_steps) + " --warmup " + std::to_string(config.torch_warmup) +
      " --reps " + std::to_string(config.torch_reps) + " --json");
  const int code = run.exit_code;
  if (code == 3) {
    result.reason = "torch not installed (script exit 3)";
    return result;
  }
  const std::string& json = run.json;
  const std::optional<std::string> rate = JsonField(json, "images_per_second_median");
  if (code != 0 || !rate) {
    result.reason = "script exited with " + std::to_string(code) + ": " + run.Tail();
    return result;
  }
  result.available = true;
  result.images_per_second = std::atof(rate->c_str());
  result.min = std::atof(JsonField(json, "images_per_second_min").value_or("0").c_str());
  result.max = std::atof(JsonField(json, "images_per_second_max").value_or("0").c_str());
  result.version = JsonField(json, "torch_version").value_or("?");
  result.blas = JsonField(json, "blas").value_or("?");
  result.mkldnn = JsonField(json, "mkldnn").value_or("?");
  return result;
}

// ------------------------------------------------------ 1. VAE training

struct Trainer {
  std::unique_ptr<ThreadPool> pool;
  std::optional<Vae> vae;
  std::vector<ParameterTensor> tensors;
  std::unique_ptr<ModelOptimizer> optimizer;
  MatrixRM x, eps;
  // Per repetition.
  std::vector<double> images_per_second, gradient_ms, adam_ms, forward_ms, cores;
  double last_loss = 0.0;
};

bool MakeTrainer(int batch, int threads, Trainer* t) {
  const VaeArchitecture arch;
  t->pool = threads > 1 ? std::make_unique<ThreadPool>(threads - 1, "vae-bench") : nullptr;
  absl::StatusOr<Vae> vae = Vae::Create(arch, t->pool.get());
  if (!vae.ok()) {
    std::printf("Vae::Create failed: %s\n", vae.status().ToString().c_str());
    return false;
  }
  t->vae.emplace(std::move(*vae));
  std::mt19937 rng(1);
  t->vae->Initialize(rng);
  t->tensors = t->vae->tensors();
  t->optimizer = std::make_unique<ModelOptimizer>(t->tensors, learning::AdamOptions{1e-4f});
  std::mt19937 data_rng(2);  // the same data for every configuration
  std::uniform_real_distribution<float> uniform(0.0f, 1.0f);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  t->x.resize(batch, t->vae->input_size());
  t->eps.resize(batch, t->vae->latent());
  for (int64_t i = 0; i < t->x.size(); ++i) t->x.data()[i] = uniform(data_rng);
  for (int64_t i = 0; i < t->eps.size(); ++i) t->eps.data()[i] = normal(data_rng);
  return true;
}

// One repetition of `steps` timed steps (gradients and Adam timed apart),
// then one untimed-in-the-rate forward-only pass (Evaluate).
void TrainRep(Trainer* t, int steps) {
  double gradient_s = 0.0, adam_s = 0.0;
  const double cpu_start = CpuSeconds(CLOCK_PROCESS_CPUTIME_ID);
  const Clock::time_point start = Clock::now();
  for (int s = 0; s < steps; ++s) {
    const Clock::time_point t0 = Clock::now();
    const VaeLosses losses = t->vae->TrainingGradients(t->x, t->eps, kFreeBits);
    const Clock::time_point t1 = Clock::now();
    t->optimizer->Step(t->tensors);
    const Clock::time_point t2 = Clock::now();
    gradient_s += Seconds(t1 - t0);
    adam_s += Seconds(t2 - t1);
    t->last_loss = losses.total();
  }
  const double seconds = Seconds(Clock::now() - start);
  t->cores.push_back((CpuSeconds(CLOCK_PROCESS_CPUTIME_ID) - cpu_start) / seconds);
  t->images_per_second.push_back(static_cast<double>(t->x.rows()) * steps / seconds);
  t->gradient_ms.push_back(1e3 * gradient_s / steps);
  t->adam_ms.push_back(1e3 * adam_s / steps);
  const Clock::time_point f0 = Clock::now();
  t->vae->Evaluate(t->x, t->eps, kFreeBits);
  t->forward_ms.push_back(1e3 * Seconds(Clock::now() - f0));
}

struct TrainRow {
  int batch = 0;
  int threads = 0;
  double ours = 0.0;
  TorchResult torch;
};

bool RunTraining(const Config& config, std::vector<TrainRow>* rows, std::string* torch_version,
                 std::string* torch_blas) {
  {
    Vae probe = *Vae::Create(VaeArchitecture{});
    const VaeShapes& shapes = probe.shapes();
    std::string enc, dec;
    for (const Shape3& s : shapes.encoder) enc += (enc.empty() ? "" : " -> ") + s.ToString();
    for (const Shape3& s : shapes.decoder) dec += (dec.empty() ? "" : " -> ") + s.ToString();
    std::printf("\n1. VAE training (Adam lr 1e-4, free bits %.0f), %lld parameters\n", kFreeBits,
                static_cast<long long>(probe.parameter_count()));
    std::printf("   encoder %s (%lld features); decoder %s\n", enc.c_str(),
                static_cast<long long>(shapes.encoder_features), dec.c_str());
    std::printf("   ours: %d warmup steps, then median of %d reps x %d steps, 1 and 2 threads"
                " interleaved\n",
                config.warmup, config.reps, config.steps);
  }
  for (int batch : config.batches) {
    std::vector<Trainer> trainers(2);
    for (int i = 0; i < 2; ++i) {
      if (!MakeTrainer(batch, i + 1, &trainers[i])) return false;
    }
    for (Trainer& t : trainers) {
      for (int s = 0; s < config.warmup; ++s) {
        t.vae->TrainingGradients(t.x, t.eps, kFreeBits);
        t.optimizer->Step(t.tensors);
      }
    }
    for (int rep = 0; rep < config.reps; ++rep) {
      for (Trainer& t : trainers) TrainRep(&t, config.steps);
    }
    for (int i = 0; i < 2; ++i) {
      Trainer& t = trainers[i];
      const double rate = Median(t.images_per_second);
      std::printf(
          "   batch %3d, %d thread%s: %7.1f images/s  (step %.1f ms = gradients %.1f + Adam %.1f;"
          " forward only %.1f ms; loss %.1f; CPU busy %.2f cores)\n",
          batch, i + 1, i == 0 ? " " : "s", rate, 1e3 * batch / rate, Median(t.gradient_ms),
          Median(t.adam_ms), Median(t.forward_ms), t.last_loss, Median(t.cores));
      std::printf("      raw images/s: %s\n", Join(t.images_per_second, "%.1f").c_str());
      rows->push_back(TrainRow{batch, i + 1, rate, {}});
    }
    trainers.clear();  // the pool's worker gone before PyTorch runs
    for (int threads : {1, 2}) {
      TrainRow& row = (*rows)[rows->size() - 2 + (threads - 1)];
      if (!config.torch) {
        row.torch.reason = "skipped (--torch=false)";
        continue;
      }
      row.torch = RunTorch(config, batch, threads);
      if (row.torch.available) {
        std::printf(
            "   PyTorch batch %3d, %d thread%s: %7.1f images/s  (min %.1f, max %.1f; %d reps x %d"
            " steps, %d warmup)\n",
            batch, threads, threads == 1 ? " " : "s", row.torch.images_per_second, row.torch.min,
            row.torch.max, config.torch_reps, config.torch_steps, config.torch_warmup);
        *torch_version = row.torch.version + " (mkldnn " + row.torch.mkldnn + ")";
        *torch_blas = row.torch.blas;
      } else {
        std::printf("   PyTorch batch %3d, %d thread%s: %s\n", batch, threads,
                    threads == 1 ? " " : "s", row.torch.reason.c_str());
      }
    }
  }
  return true;
}

void PrintTrainingTable(const std::vector<TrainRow>& rows, const std::string& torch_version,
                        const std::string& torch_blas) {
  std::printf("\n   batch  threads  ours img/s  PyTorch img/s  ours/PyTorch  target >= %.1fx\n",
              kTargetRatio);
  bool any_torch = false;
  for (const TrainRow& row : rows) {
    if (row.torch.available) {
      any_torch = true;
      const double ratio = row.ours / row.torch.images_per_second;
      std::printf("   %5d  %7d  %10.1f  %13.1f  %11.2fx  %s\n", row.batch, row.threads, row.ours,
                  row.torch.images_per_second, ratio, Verdict(ratio >= kTargetRatio));
    } else {
      std::printf("   %5d  %7d  %10.1f  %13s  %12s  %s\n", row.batch, row.threads, row.ours, "-",
                  "-", "n/a (no baseline)");
    }
  }
  if (any_torch) {
    std::printf("   PyTorch %s\n   BLAS: %s\n", torch_version.c_str(), torch_blas.c_str());
    if (torch_blas.find("netlib") != std::string::npos) {
      std::printf(
          "   note: this torch runs its transposed convolutions and Linear layers on the"
          " reference (netlib) BLAS: a weak baseline, not an optimised PyTorch\n");
    }
  } else {
    bool skipped = !rows.empty() && rows[0].torch.reason.rfind("skipped", 0) == 0;
    std::printf("   PyTorch baseline: %s\n",
                skipped ? "skipped (--torch=false)"
                        : "not available (apt-get install python3-torch)");
    if (!skipped && !rows.empty()) std::printf("   (%s)\n", rows[0].torch.reason.c_str());
  }
}

// ------------------------------------------------------ 3. agent latency

double Percentile(std::vector<double> values, double p) {
  if (values.empty()) return 0.0;
  std::sort(values.begin(), values.end());
  size_t rank = static_cast<size_t>(std::ceil(p * values.size()));
  rank = std::clamp<size_t>(rank, 1, values.size());
  return values[rank - 1];
}

bool RunAgent(const Config& config) {
  std::printf("\n2. Agent latency (V encode + M step + C, one core, no pool)\n");
  const v1::Preprocessing pre = DefaultPreprocessing(64, 64);
  absl::StatusOr<WorldModel> created = WorldModel::Create(VaeArchitecture{}, MdnRnnArchitecture{}, pre);
  if (!created.ok()) {
    std::printf("WorldModel::Create failed: %s\n", created.status().ToString().c_str());
    return false;
  }
  WorldModel model = std::move(*created);
  std::mt19937 rng(7);
  model.Initialize(rng);
  v1::WorldModel message;
  model.ToProto(&message);
  message.set_version(1);
  const int state_dim = model.state_dim();
  constexpr int kActions = 5;
  v1::Policy policy;
  policy.set_version(1);
  policy.set_action_count(kActions);
  policy.set_state_dim(state_dim);
  std::normal_distribution<float> normal(0.0f, 0.05f);
  for (int i = 0; i < kActions * (state_dim + 1); ++i) policy.add_parameters(normal(rng));
  policy.mutable_provenance()->set_world_model_version(1);
  absl::StatusOr<std::unique_ptr<client::Agent>> agent_or = client::Agent::Create(message, policy);
  if (!agent_or.ok()) {
    std::printf("Agent::Create failed: %s\n", agent_or.status().ToString().c_str());
    return false;
  }
  client::Agent& agent = **agent_or;

  // 64 random frames, cycled; their V inputs for the encode-only baseline.
  constexpr int kFrames = 64;
  std::vector<cv::Mat> frames(kFrames);
  cv::RNG cv_rng(11);
  const int64_t d = model.input().size();
  MatrixRM inputs(kFrames, d);
  std::vector<uint8_t> chw(static_cast<size_t>(d));
  for (int i = 0; i < kFrames; ++i) {
    frames[i].create(64, 64, CV_8UC3);
    cv_rng.fill(frames[i], cv::RNG::UNIFORM, 0, 256);
    if (absl::Status s = model.Preprocess(frames[i], chw.data()); !s.ok()) {
      std::printf("Preprocess failed: %s\n", s.ToString().c_str());
      return false;
    }
    for (int64_t j = 0; j < d; ++j) inputs(i, j) = chw[j] / 255.0f;
  }
  std::printf("   world model: state_dim %d (z %d + h %d), V %lld + M %lld parameters\n",
              state_dim, model.vae().latent(), model.rnn()->architecture().hidden,
              static_cast<long long>(model.vae().parameter_count()),
              static_cast<long long>(model.rnn()->parameter_count()));

  Vae& vae = model.vae();
  MdnRnn& rnn = *model.rnn();
  MatrixRM x(1, d), m_input(1, rnn.input_size()), h = MatrixRM::Zero(1, rnn.architecture().hidden),
      c = MatrixRM::Zero(1, rnn.architecture().hidden);
  int frame = 0, encode_frame = 0, m_action = 0;
  bool failed = false;
  std::vector<double> agent_cpu_ms;  // the thread's CPU time per frame
  auto act = [&]() -> double {
    const cv::Mat& rgb = frames[frame++ % kFrames];
    const double cpu0 = CpuSeconds(CLOCK_THREAD_CPUTIME_ID);
    const Clock::time_point t0 = Clock::now();
    absl::StatusOr<int> a = agent.Act(rgb);
    if (a.ok()) agent.Observe(*a);
    const double ms = 1e3 * Seconds(Clock::now() - t0);
    agent_cpu_ms.push_back(1e3 * (CpuSeconds(CLOCK_THREAD_CPUTIME_ID) - cpu0));
    if (!a.ok()) failed = true;
    return ms;
  };
  auto encode = [&]() -> double {
    x.row(0) = inputs.row(encode_frame++ % kFrames);
    const Clock::time_point t0 = Clock::now();
    vae.Encode(x);
    return 1e3 * Seconds(Clock::now() - t0);
  };
  auto m_step = [&]() -> double {
    rnn.MakeInput(vae.mu().data(), m_action++ % kActions, m_input.data());
    const Clock::time_point t0 = Clock::now();
    rnn.Step(m_input, h, c);
    return 1e3 * Seconds(Clock::now() - t0);
  };
  for (int i = 0; i < config.agent_warmup; ++i) {
    act();
    encode();
    m_step();
  }
  agent_cpu_ms.clear();
  // Interleaved blocks, so that all three see the same machine.
  std::vector<double> agent_ms, encode_ms, m_ms;
  constexpr int kBlock = 100;
  while (static_cast<int>(agent_ms.size()) < config.agent_frames) {
    const int n = std::min(kBlock, config.agent_frames - static_cast<int>(agent_ms.size()));
    for (int i = 0; i < n; ++i) agent_ms.push_back(act());
    for (int i = 0; i < n; ++i) encode_ms.push_back(encode());
    for (int i = 0; i < n; ++i) m_ms.push_back(m_step());
  }
  if (failed) {
    std::printf("Agent::Act failed\n");
    return false;
  }
  const double p50 = Percentile(agent_ms, 0.5), p99 = Percentile(agent_ms, 0.99);
  const double e50 = Percentile(encode_ms, 0.5), e99 = Percentile(encode_ms, 0.99);
  std::printf("   %d frames after %d warmup (64 random 64x64 frames, cycled)\n",
              config.agent_frames, config.agent_warmup);
  std::printf("   agent Act + Observe:  p50 %.3f  p90 %.3f  p99 %.3f  max %.3f ms"
              "   target p99 < %.0f ms: %s\n",
              p50, Percentile(agent_ms, 0.9), p99, Percentile(agent_ms, 1.0), kTargetP99Ms,
              Verdict(p99 < kTargetP99Ms));
  std::printf("   agent, thread CPU time per frame: p50 %.3f  p90 %.3f  p99 %.3f  max %.3f ms"
              " (wall minus time preempted)\n",
              Percentile(agent_cpu_ms, 0.5), Percentile(agent_cpu_ms, 0.9),
              Percentile(agent_cpu_ms, 0.99), Percentile(agent_cpu_ms, 1.0));
  std::printf("   baseline V Encode alone (1 row): p50 %.3f  p90 %.3f  p99 %.3f  max %.3f ms\n",
              e50, Percentile(encode_ms, 0.9), e99, Percentile(encode_ms, 1.0));
  std::printf("   M step alone (1 row):            p50 %.3f  p99 %.3f ms\n", Percentile(m_ms, 0.5),
              Percentile(m_ms, 0.99));
  std::printf("   ratio agent / encode-only: p50 %.2fx, p99 %.2fx\n", p50 / e50, p99 / e99);
  return true;
}

// ------------------------------------------------------------------ main

int Run(const Config& config) {
  std::printf("vae_bench%s\n", config.smoke ? " (smoke)" : "");
  PrintMachine();
  std::printf("PyTorch script: %s (%s)\n", config.torch_script.c_str(),
              !config.torch                                   ? "skipped: --torch=false"
              : std::filesystem::exists(config.torch_script) ? "present"
                                                              : "missing");
  cv::setNumThreads(1);
  const Clock::time_point start = Clock::now();
  std::vector<TrainRow> rows;
  std::string torch_version, torch_blas;
  if (!RunTraining(config, &rows, &torch_version, &torch_blas)) return 1;
  PrintTrainingTable(rows, torch_version, torch_blas);
  if (!RunAgent(config)) return 1;
  std::printf("\ntotal %.1f s; load average now %s\n", Seconds(Clock::now() - start),
              LoadAverage().c_str());
  return 0;
}

std::vector<int> ParseList(const char* text) {
  std::vector<int> out;
  for (const char* p = text; *p;) {
    const int v = std::atoi(p);
    if (v > 0) out.push_back(v);
    while (*p && *p != ',') ++p;
    if (*p == ',') ++p;
  }
  return out;
}

bool ParseBool(const char* text) {
  return std::strcmp(text, "false") != 0 && std::strcmp(text, "0") != 0 &&
         std::strcmp(text, "no") != 0;
}

}  // namespace
}  // namespace metaadapt::bench

int main(int argc, char** argv) {
  std::setvbuf(stdout, nullptr, _IOLBF, 0);  // figures appear as they are measured
  metaadapt::bench::Config config;
  auto value = [](const char* arg, const char* name) -> const char* {
    const size_t n = std::strlen(name);
    return std::strncmp(arg, name, n) == 0 && arg[n] == '=' ? arg + n + 1 : nullptr;
  };
  for (int i = 1; i < argc; ++i) {
    const char* a = argv[i];
    const char* v = nullptr;
    if (std::strcmp(a, "--smoke") == 0) {
      config.smoke = true;
      config.batches = {4};
      config.reps = 1;
      config.steps = 1;
      config.warmup = 1;
      config.torch = false;
      config.agent_frames = 50;
      config.agent_warmup = 5;
      metaadapt::bench::g_judge = false;
    } else if ((v = value(a, "--reps"))) {
      config.reps = std::max(1, std::atoi(v));
    } else if ((v = value(a, "--steps"))) {
      config.steps = std::max(1, std::atoi(v));
    } else if ((v = value(a, "--warmup"))) {
      config.warmup = std::max(0, std::atoi(v));
    } else if ((v = value(a, "--batches"))) {
      config.batches = metaadapt::bench::ParseList(v);
    } else if (std::strcmp(a, "--torch") == 0) {
      config.torch = true;
    } else if ((v = value(a, "--torch"))) {
      config.torch = metaadapt::bench::ParseBool(v);
    } else if ((v = value(a, "--torch_script"))) {
      config.torch_script = v;
    } else if ((v = value(a, "--python"))) {
      config.python = v;
    } else if ((v = value(a, "--torch_reps"))) {
      config.torch_reps = std::max(1, std::atoi(v));
    } else if ((v = value(a, "--torch_steps"))) {
      config.torch_steps = std::max(1, std::atoi(v));
    } else if ((v = value(a, "--torch_warmup"))) {
      config.torch_warmup = std::max(0, std::atoi(v));
    } else if ((v = value(a, "--agent_frames"))) {
      config.agent_frames = std::max(1, std::atoi(v));
    } else {
      std::fprintf(stderr,
                   "usage: vae_bench [--smoke] [--reps=5] [--steps=5] [--warmup=1]"
                   " [--batches=32,100] [--torch=true|false] [--torch_script=path]"
                   " [--python=python3] [--torch_reps=3] [--torch_steps=1] [--torch_warmup=1]"
                   " [--agent_frames=2000]\n");
      return 2;
    }
  }
  if (config.batches.empty()) {
    std::fprintf(stderr, "--batches: need at least one batch size > 0\n");
    return 2;
  }
  return metaadapt::bench::Run(config);
}
