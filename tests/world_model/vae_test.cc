// The assembled VAE: the gradient of the whole loss (reconstruction + KL
// with free bits, through the reparameterisation) against finite
// differences for every parameter block; independence from the thread
// count; and learning on synthetic disc scenes: the reconstruction error
// falls by a large factor and ends below the best constant image.
#include <cmath>
#include <cstring>
#include <memory>
#include <numeric>
#include <random>

#include <gtest/gtest.h>

#include "common/thread_pool.h"
#include "common/world_model/gradient_check.h"
#include "common/world_model/training.h"
#include "common/world_model/vae.h"
#include "tests/testing/status_matchers.h"
#include "tests/world_model/model_testing.h"

namespace metaadapt::world_model {
namespace {

using ::metaadapt::testing::StatusIs;
using ::testing::HasSubstr;

// Checks every entry of small blocks and a random sample of large ones.
void CheckVaeGradients(float free_bits, uint32_t seed) {
  std::mt19937 rng(seed);
  ASSERT_OK_AND_ASSIGN(Vae vae, Vae::Create(MicroVae()));
  vae.Initialize(rng);
  const int n = 3;
  // Targets near the model's own decoding keep the loss small, so that the
  // float rounding of the forward pass stays far below the differences.
  const MatrixRM eps = RandomMatrix(n, vae.latent(), rng);
  MatrixRM x = RandomMatrix(n, vae.input_size(), rng, 0.0f, 1.0f);
  vae.Encode(x);
  const MatrixRM mu = vae.mu();
  x = (vae.Decode(mu) + RandomMatrix(n, vae.input_size(), rng, -0.1f, 0.1f)).cwiseMax(0.0f).cwiseMin(1.0f);
  vae.TrainingGradients(x, eps, free_bits);
  std::vector<ParameterTensor> tensors = vae.tensors();
  std::vector<VectorF> analytic;
  for (const ParameterTensor& t : tensors) analytic.push_back(*t.gradients);
  auto loss = [&] { return vae.Evaluate(x, eps, free_bits).total(); };
  for (size_t b = 0; b < tensors.size(); ++b) {
    VectorF& values = *tensors[b].values;
    const int64_t size = values.size();
    std::vector<int64_t> entries(size);
    std::iota(entries.begin(), entries.end(), int64_t{0});
    std::shuffle(entries.begin(), entries.end(), rng);
    entries.resize(std::min<int64_t>(size, 40));
    for (int64_t i : entries) {
      const std::vector<double> numeric = NumericalGradient(values.data() + i, 1, 2e-3, loss);
      const GradientError e = CompareGradients(analytic[b].data() + i, numeric, 2e-3, 2e-2);
      EXPECT_LE(e.max_error, 1.0) << tensors[b].name << "[" << i << "] " << e.ToString();
    }
  }
}

TEST(VaeTest, GradientsMatchFiniteDifferencesWithKlAboveFreeBits) {
  CheckVaeGradients(/*free_bits=*/0.0f, 1);
}

TEST(VaeTest, GradientsMatchFiniteDifferencesWithFreeBitsActive) {
  // A large floor: KL contributes a constant and no gradient.
  CheckVaeGradients(/*free_bits=*/1e6f, 2);
}

TEST(VaeTest, FreeBitsFloorTheKlTerm) {
  std::mt19937 rng(3);
  ASSERT_OK_AND_ASSIGN(Vae vae, Vae::Create(MicroVae()));
  vae.Initialize(rng);
  const MatrixRM x = RandomMatrix(2, vae.input_size(), rng, 0.0f, 1.0f);
  const MatrixRM eps = RandomMatrix(2, vae.latent(), rng);
  EXPECT_DOUBLE_EQ(vae.Evaluate(x, eps, 1e3f).kl, 1e3);
  EXPECT_LT(vae.Evaluate(x, eps, 0.0f).kl, 1e3);
}

TEST(VaeTest, GradientsDoNotDependOnTheThreadCount) {
  std::mt19937 rng(4);
  ASSERT_OK_AND_ASSIGN(Vae single, Vae::Create(SmallVae()));
  single.Initialize(rng);
  ThreadPool pool(3);
  ASSERT_OK_AND_ASSIGN(Vae threaded, Vae::Create(SmallVae(), &pool));
  std::vector<ParameterTensor> a = single.tensors(), b = threaded.tensors();
  for (size_t i = 0; i < a.size(); ++i) *b[i].values = *a[i].values;
  const MatrixRM x = RandomMatrix(9, single.input_size(), rng, 0.0f, 1.0f);
  const MatrixRM eps = RandomMatrix(9, single.latent(), rng);
  const VaeLosses la = single.TrainingGradients(x, eps, 4.0f);
  const VaeLosses lb = threaded.TrainingGradients(x, eps, 4.0f);
  EXPECT_EQ(la.reconstruction, lb.reconstruction);
  EXPECT_EQ(la.kl, lb.kl);
  for (size_t i = 0; i < a.size(); ++i) {
    EXPECT_EQ(0, std::memcmp(a[i].gradients->data(), b[i].gradients->data(),
                             sizeof(float) * a[i].gradients->size()))
        << a[i].name;
  }
}

// Mean over frames of the summed squared error of the best constant image
// (the per-pixel mean): what a VAE that ignored its input would reach.
double ConstantImageError(const FrameSet& frames) {
  const int64_t d = frames.shape.size();
  std::vector<double> mean(d, 0.0);
  for (int64_t i = 0; i < frames.count(); ++i) {
    for (int64_t j = 0; j < d; ++j) mean[j] += frames.pixels[i * d + j] / 255.0;
  }
  for (double& m : mean) m /= frames.count();
  double err = 0.0;
  for (int64_t i = 0; i < frames.count(); ++i) {
    for (int64_t j = 0; j < d; ++j) {
      const double e = frames.pixels[i * d + j] / 255.0 - mean[j];
      err += e * e;
    }
  }
  return err / frames.count();
}

double HeldOutReconstruction(Vae& vae, const FrameSet& frames) {
  std::vector<int64_t> idx(frames.count());
  std::iota(idx.begin(), idx.end(), int64_t{0});
  MatrixRM x(frames.count(), vae.input_size());
  FramesToBatch(frames, idx.data(), frames.count(), x);
  vae.Encode(x);
  const MatrixRM mu = vae.mu();
  const MatrixRM& x_hat = vae.Decode(mu);
  return (x_hat - x).squaredNorm() / frames.count();
}

TEST(VaeTest, LearnsSyntheticScenes) {
  const FrameSet train = RandomDiscFrames(600, 32, 10);
  const FrameSet held_out = RandomDiscFrames(100, 32, 11);
  ThreadPool pool(1);
  ASSERT_OK_AND_ASSIGN(Vae vae, Vae::Create(SmallVae(), &pool));
  std::mt19937 rng(12);
  vae.Initialize(rng);
  const double before = HeldOutReconstruction(vae, held_out);
  VaeTrainOptions options;
  options.epochs = 40;
  options.batch_size = 32;
  options.adam.learning_rate = 4e-3f;
  options.free_bits = 0.5f * vae.latent();
  int reports = 0;
  ASSERT_OK_AND_ASSIGN(VaeLosses final_losses,
                       TrainVae(vae, train, options, [&](const TrainProgress& p) {
                         ++reports;
                         EXPECT_EQ(p.phase, "vae");
                         EXPECT_GT(p.items_per_second, 0.0);
                         return true;
                       }));
  const double after = HeldOutReconstruction(vae, held_out);
  const double constant = ConstantImageError(held_out);
  std::printf("held-out reconstruction: %.2f -> %.2f (constant image %.2f), train %.2f + KL %.2f\n",
              before, after, constant, final_losses.reconstruction, final_losses.kl);
  EXPECT_GT(reports, options.epochs);
  EXPECT_LT(after, before / 5.0);
  EXPECT_LT(after, 0.65 * constant);
}

TEST(VaeTest, TrainingStopsWhenTheCallbackSaysSo) {
  const FrameSet frames = RandomDiscFrames(64, 16, 13);
  ASSERT_OK_AND_ASSIGN(Vae vae, Vae::Create(MicroVae()));
  std::mt19937 rng(14);
  vae.Initialize(rng);
  int calls = 0;
  EXPECT_THAT(TrainVae(vae, frames, {}, [&](const TrainProgress&) { return ++calls < 3; }).status(),
              StatusIs(absl::StatusCode::kCancelled, HasSubstr("cancelled")));
  EXPECT_EQ(calls, 3);
}

TEST(VaeTest, RefusesFramesOfAnotherShapeAndBadOptions) {
  const FrameSet frames = RandomDiscFrames(8, 32, 15);
  ASSERT_OK_AND_ASSIGN(Vae vae, Vae::Create(MicroVae()));
  EXPECT_THAT(TrainVae(vae, frames, {}).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("frames: shape 3x32x32")));
  VaeTrainOptions bad;
  bad.batch_size = 0;
  EXPECT_THAT(TrainVae(vae, RandomDiscFrames(8, 16, 16), bad).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("vae.batch_size")));
  VaeArchitecture wrong = MicroVae();
  wrong.decoder_kernels = {5, 7};  // decodes to 15 x 15
  EXPECT_THAT(Vae::Create(wrong).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("decoder output")));
}

}  // namespace
}  // namespace metaadapt::world_model
