// Importance-weight benchmark (issue 3, PAPER.md section 3).
//
// N = 24,000 training rows, d = 288, A = 5 (Car Racing's sizes), random
// states, labels and policy. At 1 and 2 threads, in one run, interleaved:
//   - one inner p-step (J, grad_P J, grad_p J, p update): the factored fast
//     kernels vs the materialised reference (G: N x D formed once, then two
//     matrix-vector products per step, equally multithreaded);
//   - one outer iteration (g_test, r_n at phi, K = 10 p-steps, G^T P and
//     the phi step) fast vs materialised (which also re-forms G at phi);
//   - the memory floor: reading S twice (two passes of row sums of S with
//     the same kernels, so the same instruction set).
// Then a whole paper-scale Adapt (tau^ = 4000, K = 10) on 2 threads.
// Targets: fast p-step >= 5x faster than materialised, and within 2x of
// reading S twice; the paper-scale Adapt under 30 s on 2 cores.
// Medians over interleaved repetitions, each timing a few consecutive calls
// after an untimed one (see Millis).
//
//   adapt_bench [--smoke] [--reps=15] [--adapt_iterations=4000]
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <random>
#include <vector>

#include "common/learning/adapt.h"
#include "common/learning/importance_weights.h"
#include "common/learning/kernels.h"
#include "common/learning/policy.h"
#include "common/learning/reference.h"
#include "tests/bench/bench_util.h"

namespace metaadapt::bench {
namespace {

using namespace ::metaadapt::learning;  // NOLINT: a benchmark's main file
using Clock = std::chrono::steady_clock;

struct Config {
  int64_t N = 24000;
  int d = 288;
  int A = 5;
  int64_t test_rows = 1000;
  int K = 10;
  int reps = 15;
  int64_t adapt_iterations = 4000;
};

// Milliseconds per call of fn: one untimed call (so that the figure is not
// charged for the previous measurement evicting S or G from the caches, as
// the Adapt loop, which reads S 2K + 2 times in a row, is not), then the
// mean of `calls` timed calls.
template <typename Fn>
double Millis(Fn&& fn, int calls = 4) {
  fn();
  const Clock::time_point start = Clock::now();
  for (int i = 0; i < calls; ++i) fn();
  return 1e3 * Seconds(Clock::now() - start) / calls;
}

bool g_judge = true;  // false in --smoke: the sizes are too small to judge
const char* Verdict(bool met) { return !g_judge ? "n/a (smoke)" : met ? "MET" : "NOT MET"; }

int Run(const Config& config) {
  std::printf("adapt_bench: N = %lld, d = %d, A = %d, D = %lld, K = %d, reps = %d, kernels: %s\n",
              static_cast<long long>(config.N), config.d, config.A,
              static_cast<long long>(config.A) * (config.d + 1), config.K, config.reps,
              internal::IsaName(internal::CurrentIsa()));
  std::mt19937_64 rng(1);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  std::uniform_int_distribution<int32_t> action(0, config.A - 1);
  MatrixRM S(config.N, config.d), S_test(config.test_rows, config.d);
  for (int64_t i = 0; i < S.size(); ++i) S.data()[i] = normal(rng);
  for (int64_t i = 0; i < S_test.size(); ++i) S_test.data()[i] = normal(rng);
  VectorI a(config.N), a_test(config.test_rows);
  for (auto& x : a) x = action(rng);
  for (auto& x : a_test) x = action(rng);
  const SoftmaxPolicy theta = SoftmaxPolicy::Random(config.A, config.d, 0.05f, 2);

  bool all_met = true;
  double fast_step_2 = 0, fast_iteration_2 = 0;
  for (int threads : {1, 2}) {
    std::unique_ptr<ThreadPool> pool_owner =
        threads > 1 ? std::make_unique<ThreadPool>(threads - 1, "adapt-bench") : nullptr;
    ThreadPool* pool = pool_owner.get();
    Workspace workspace;
    GradientMatcher matcher(pool, &workspace);
    MatrixRM R, R_test;
    VectorF g_test, loss, step;
    ComputeResiduals(theta, S_test, a_test, &R_test, nullptr, pool);
    WeightedGradient(S_test, R_test, nullptr, 1.0f / config.test_rows, &g_test, &workspace, pool);
    ComputeResiduals(theta, S, a, &R, nullptr, pool);
    reference::MaterializedWeights materialized;
    materialized.Form(theta, S, a);
    VectorF p_fast = VectorF::Zero(config.N), p_mat = VectorF::Zero(config.N);
    const float gamma = 0.05f * config.N;
    // The floor: two passes reading S (row sums through the same kernels).
    VectorF ones = VectorF::Ones(config.d), row_sums(config.N);
    auto read_S = [&] {
      internal::ForEachBlock(pool, config.N, [&](int64_t, int64_t begin, int64_t end) {
        internal::RowDots(S.data() + begin * config.d, config.d, end - begin, config.d, ones.data(),
                          1, row_sums.data() + begin, 1);
      });
    };
    SoftmaxPolicy phi_fast = theta, phi_mat = theta;
    auto fast_iteration = [&] {
      ComputeResiduals(phi_fast, S_test, a_test, &R_test, nullptr, pool);
      WeightedGradient(S_test, R_test, nullptr, 1.0f / config.test_rows, &g_test, &workspace, pool);
      ComputeResiduals(phi_fast, S, a, &R, &loss, pool);
      for (int k = 0; k < config.K; ++k) {
        matcher.Evaluate(S, R, g_test, nullptr, nullptr, p_fast, 0.0f, true);
        p_fast -= gamma * matcher.grad_p();
      }
      matcher.Evaluate(S, R, g_test, nullptr, nullptr, p_fast, 0.0f, false);
      phi_fast.mutable_parameters() -= 0.01f * matcher.GtP();
    };
    auto materialized_iteration = [&] {
      ComputeResiduals(phi_mat, S_test, a_test, &R_test, nullptr, pool);
      WeightedGradient(S_test, R_test, nullptr, 1.0f / config.test_rows, &g_test, &workspace, pool);
      materialized.Form(phi_mat, S, a);
      for (int k = 0; k < config.K; ++k) materialized.Step(g_test, gamma, &p_mat, pool);
      phi_mat.mutable_parameters() -= 0.01f * materialized.WeightedGradient(p_mat, pool);
    };
    // Warm up (page faults, caches), then interleaved repetitions.
    read_S();
    matcher.Evaluate(S, R, g_test, nullptr, nullptr, p_fast, 0.0f, true);
    materialized.Step(g_test, gamma, &p_mat, pool);
    std::vector<double> floor_ms, fast_ms, mat_ms, fast_it_ms, mat_it_ms;
    for (int rep = 0; rep < config.reps; ++rep) {
      floor_ms.push_back(Millis([&] {
        read_S();
        read_S();
      }));
      fast_ms.push_back(Millis([&] {
        matcher.Evaluate(S, R, g_test, nullptr, nullptr, p_fast, 0.0f, true);
        p_fast -= gamma * matcher.grad_p();
      }));
      mat_ms.push_back(Millis([&] { materialized.Step(g_test, gamma, &p_mat, pool); }));
    }
    for (int rep = 0; rep < std::max(3, config.reps / 3); ++rep) {
      fast_it_ms.push_back(Millis(fast_iteration, 2));
      mat_it_ms.push_back(Millis(materialized_iteration, 1));
    }
    const double floor = Median(floor_ms), fast = Median(fast_ms), mat = Median(mat_ms);
    const double fast_it = Median(fast_it_ms), mat_it = Median(mat_it_ms);
    const bool speedup_met = mat / fast >= 5.0;
    const bool floor_met = fast / floor <= 2.0;
    std::printf("\n%d thread%s\n", threads, threads > 1 ? "s" : "");
    std::printf("  read S twice (floor)          %8.3f ms\n", floor);
    std::printf("  p-step, fast (factored)       %8.3f ms   %.2fx the floor   target <= 2x: %s\n",
                fast, fast / floor, Verdict(floor_met));
    std::printf(
        "  p-step, materialised G        %8.3f ms   fast is %.1fx faster   target >= 5x: %s\n", mat,
        mat / fast, Verdict(speedup_met));
    std::printf("  outer iteration (K = %d), fast          %8.2f ms\n", config.K, fast_it);
    std::printf("  outer iteration (K = %d), materialised  %8.2f ms   ratio %.1fx\n", config.K,
                mat_it, mat_it / fast_it);
    std::printf("  raw p-step ms, fast: %s\n", Join(fast_ms, "%.3f").c_str());
    if (threads == 2) {
      fast_step_2 = fast;
      fast_iteration_2 = fast_it;
      all_met = all_met && speedup_met && floor_met;
    }
  }

  // A whole adaptation at the paper's settings, through the public API.
  if (config.adapt_iterations > 0) {
    ThreadPool pool(1, "adapt-bench");
    AdaptOptions options;
    options.iterations = config.adapt_iterations;
    options.inner_steps = config.K;
    options.scale_free_gamma = true;
    options.progress_every = config.adapt_iterations;
    ImportanceWeights weights;
    RunContext context;
    context.pool = &pool;
    const Clock::time_point start = Clock::now();
    absl::StatusOr<AdaptResult> result =
        Adapt(theta, Demonstrations::Of(S, a), Demonstrations::Of(S_test, a_test), options,
              &weights, context);
    const double seconds = Seconds(Clock::now() - start);
    if (!result.ok()) {
      std::printf("Adapt failed: %s\n", result.status().ToString().c_str());
      return 1;
    }
    const bool met = seconds < 30.0;
    all_met = all_met && (config.adapt_iterations < 4000 || met);
    std::printf(
        "\nAdapt, WEIGHTED, tau^ = %lld, K = %d, 2 threads: %.2f s (%.2f ms/iteration;"
        " the per-iteration loop above predicts %.2f s)   target < 30 s: %s\n",
        static_cast<long long>(config.adapt_iterations), config.K, seconds,
        1e3 * seconds / config.adapt_iterations, fast_iteration_2 * config.adapt_iterations / 1e3,
        config.adapt_iterations >= 4000 ? Verdict(met) : "(not paper scale)");
    std::printf("  final J %.4g, ESS %.1f of %lld\n", result->final_progress.J,
                result->final_progress.effective_sample_size, static_cast<long long>(config.N));
  }
  std::printf("\n2-thread p-step %.3f ms; all targets %s\n", fast_step_2,
              !g_judge  ? "n/a (smoke)"
              : all_met ? "met"
                        : "NOT all met");
  return 0;
}

}  // namespace
}  // namespace metaadapt::bench

int main(int argc, char** argv) {
  std::setvbuf(stdout, nullptr, _IOLBF, 0);  // figures appear as they are measured
  metaadapt::bench::Config config;
  for (int i = 1; i < argc; ++i) {
    if (std::strcmp(argv[i], "--smoke") == 0) {
      config.N = 3000;
      config.d = 40;
      config.test_rows = 200;
      config.reps = 3;
      config.adapt_iterations = 20;
      metaadapt::bench::g_judge = false;
    } else if (std::strncmp(argv[i], "--reps=", 7) == 0) {
      config.reps = std::max(1, std::atoi(argv[i] + 7));
    } else if (std::strncmp(argv[i], "--adapt_iterations=", 19) == 0) {
      config.adapt_iterations = std::atoll(argv[i] + 19);
    } else {
      std::fprintf(stderr, "usage: adapt_bench [--smoke] [--reps=N] [--adapt_iterations=N]\n");
      return 2;
    }
  }
  return metaadapt::bench::Run(config);
}
