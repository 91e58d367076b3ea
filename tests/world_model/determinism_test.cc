// Every layer gives bitwise equal outputs and gradients with no pool, a
// pool of 1 worker (2 parts) and of 3 workers (4 parts), at sizes where
// both the per-sample work and the parameter-gradient GEMMs are split.
#include <cstring>
#include <memory>
#include <random>
#include <vector>

#include <gtest/gtest.h>

#include "common/thread_pool.h"
#include "common/world_model/conv.h"
#include "common/world_model/dense.h"
#include "common/world_model/lstm.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::world_model {
namespace {

MatrixRM Random(int64_t rows, int64_t cols, uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(-1.0f, 1.0f);
  MatrixRM m(rows, cols);
  for (int64_t i = 0; i < m.size(); ++i) m.data()[i] = u(rng);
  return m;
}

bool BitwiseEqual(const float* a, const float* b, int64_t n) {
  return std::memcmp(a, b, sizeof(float) * n) == 0;
}

struct LayerRun {
  MatrixRM y, dx;
  VectorF grads;
};

template <typename Layer, typename Options>
LayerRun RunLayer(const Options& options, ThreadPool* pool, const MatrixRM& x, uint32_t seed) {
  auto layer = Layer::Create(options, pool);
  // A helper that returns a value cannot ASSERT: fail the test, do not
  // dereference.
  if (!layer.ok()) {
    ADD_FAILURE() << layer.status();
    return {};
  }
  std::mt19937 rng(seed);
  layer->Initialize(rng);
  LayerRun run;
  run.y = layer->Forward(x);
  const MatrixRM dy = Random(run.y.rows(), run.y.cols(), seed + 1);
  layer->Backward(x, dy);
  run.dx = layer->dx();
  run.grads = layer->gradients();
  return run;
}

void ExpectSame(const LayerRun& a, const LayerRun& b, const char* what) {
  ASSERT_EQ(a.y.size(), b.y.size());
  EXPECT_TRUE(BitwiseEqual(a.y.data(), b.y.data(), a.y.size())) << what << ": y";
  EXPECT_TRUE(BitwiseEqual(a.dx.data(), b.dx.data(), a.dx.size())) << what << ": dx";
  EXPECT_TRUE(BitwiseEqual(a.grads.data(), b.grads.data(), a.grads.size())) << what << ": gradients";
}

TEST(DeterminismTest, LayersAreBitwiseEqualWithAnyThreadCount) {
  ThreadPool one(1), three(3);
  std::vector<ThreadPool*> pools{&one, &three};

  // Conv: dW is 20 x 16*4*4 = 256 columns, split in grains of 48.
  const ConvOptions conv{{16, 12, 11}, 20, 4, 2, Activation::kRelu};
  const MatrixRM xc = Random(7, conv.input.size(), 1);
  const LayerRun conv_ref = RunLayer<Conv2d>(conv, nullptr, xc, 2);
  // Deconv: dW is 16 x 12*4*4 = 192 columns.
  const ConvOptions deconv{{16, 3, 4}, 12, 4, 2, Activation::kSigmoid};
  const MatrixRM xd = Random(7, deconv.input.size(), 3);
  const LayerRun deconv_ref = RunLayer<ConvTranspose2d>(deconv, nullptr, xd, 4);
  // Dense: 230 samples and 200 outputs, neither a multiple of 48.
  const DenseOptions dense{70, 200, Activation::kTanh};
  const MatrixRM xn = Random(230, 70, 5);
  const LayerRun dense_ref = RunLayer<Dense>(dense, nullptr, xn, 6);

  for (ThreadPool* pool : pools) {
    SCOPED_TRACE(pool->size());
    ExpectSame(conv_ref, RunLayer<Conv2d>(conv, pool, xc, 2), "Conv2d");
    ExpectSame(deconv_ref, RunLayer<ConvTranspose2d>(deconv, pool, xd, 4), "ConvTranspose2d");
    ExpectSame(dense_ref, RunLayer<Dense>(dense, pool, xn, 6), "Dense");
  }
}

TEST(DeterminismTest, LstmIsBitwiseEqualWithAnyThreadCount) {
  constexpr int kSteps = 3, kBatch = 50, kInput = 10, kHidden = 64;  // 4H = 256
  const MatrixRM x = Random(kSteps * kBatch, kInput, 7);
  const MatrixRM h0 = Random(kBatch, kHidden, 8), c0 = Random(kBatch, kHidden, 9);
  const MatrixRM dh = Random(kSteps * kBatch, kHidden, 10), dc = Random(kBatch, kHidden, 11);
  auto run = [&](ThreadPool* pool) {
    auto lstm = Lstm::Create({kInput, kHidden}, pool);
    if (!lstm.ok()) {
      ADD_FAILURE() << lstm.status();
      return LayerRun();
    }
    std::mt19937 rng(12);
    lstm->Initialize(rng);
    LayerRun r;
    r.y = lstm->Forward(x, kSteps, h0, c0);
    lstm->Backward(x, dh, dc);
    r.dx = lstm->dx();
    r.grads = lstm->gradients();
    return r;
  };
  const LayerRun ref = run(nullptr);
  ThreadPool one(1), three(3);
  ExpectSame(ref, run(&one), "Lstm, 1 worker");
  ExpectSame(ref, run(&three), "Lstm, 3 workers");
}

}  // namespace
}  // namespace metaadapt::world_model
