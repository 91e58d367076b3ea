// The World Models VAE sizes compose: 64x64x3 -> conv 32/64/128/256 k4 s2
// -> 2x2x256 = 1024; dense 1024 -> deconv 128 k5, 64 k5, 32 k6, 3 k6,
// stride 2 -> 64x64x3, by the arithmetic and by the layers themselves.
#include <random>
#include <vector>

#include <gtest/gtest.h>

#include "common/world_model/architecture.h"
#include "common/world_model/conv.h"
#include "common/world_model/dense.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::world_model {
namespace {

using ::metaadapt::testing::StatusIs;

TEST(VaeArchitectureTest, WorldModelsSizesCompose) {
  ASSERT_OK_AND_ASSIGN(const VaeShapes shapes, ComputeVaeShapes(VaeArchitecture{}));
  const std::vector<Shape3> encoder{{3, 64, 64}, {32, 31, 31}, {64, 14, 14}, {128, 6, 6}, {256, 2, 2}};
  EXPECT_EQ(shapes.encoder, encoder);
  EXPECT_EQ(shapes.encoder_features, 1024);
  const std::vector<Shape3> decoder{{1024, 1, 1}, {128, 5, 5}, {64, 13, 13}, {32, 30, 30}, {3, 64, 64}};
  EXPECT_EQ(shapes.decoder, decoder);
}

TEST(VaeArchitectureTest, FullSizeLayersProduceTheseShapes) {
  const VaeArchitecture arch;
  ASSERT_OK_AND_ASSIGN(const VaeShapes shapes, ComputeVaeShapes(arch));
  std::mt19937 rng(40);
  MatrixRM x = MatrixRM::Random(1, arch.input.size());
  for (size_t i = 0; i < arch.encoder_channels.size(); ++i) {
    ASSERT_OK_AND_ASSIGN(Conv2d conv, Conv2d::Create({shapes.encoder[i], arch.encoder_channels[i],
                                                      arch.encoder_kernel, arch.encoder_stride,
                                                      Activation::kRelu}));
    conv.Initialize(rng);
    EXPECT_EQ(conv.output(), shapes.encoder[i + 1]);
    x = conv.Forward(x);
    ASSERT_EQ(x.cols(), shapes.encoder[i + 1].size());
  }
  ASSERT_EQ(x.cols(), 1024);
  ASSERT_OK_AND_ASSIGN(Dense mu, Dense::Create({1024, arch.latent}));
  mu.Initialize(rng);
  MatrixRM z = mu.Forward(x);
  ASSERT_OK_AND_ASSIGN(Dense expand, Dense::Create({arch.latent, arch.decoder_dense}));
  expand.Initialize(rng);
  MatrixRM h = expand.Forward(z);  // viewed as 1024 x 1 x 1
  for (size_t i = 0; i < arch.decoder_channels.size(); ++i) {
    const bool last = i + 1 == arch.decoder_channels.size();
    ASSERT_OK_AND_ASSIGN(ConvTranspose2d deconv,
                         ConvTranspose2d::Create({shapes.decoder[i], arch.decoder_channels[i],
                                                  arch.decoder_kernels[i], arch.decoder_stride,
                                                  last ? Activation::kSigmoid : Activation::kRelu}));
    deconv.Initialize(rng);
    EXPECT_EQ(deconv.output(), shapes.decoder[i + 1]);
    h = deconv.Forward(h);
  }
  ASSERT_EQ(h.cols(), 3 * 64 * 64);
  EXPECT_GE(h.minCoeff(), 0.0f);
  EXPECT_LE(h.maxCoeff(), 1.0f);
}

TEST(VaeArchitectureTest, RejectsSizesThatDoNotCompose) {
  VaeArchitecture arch;
  arch.decoder_kernels = {5, 5, 6, 5};  // 63x63
  EXPECT_THAT(ComputeVaeShapes(arch).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, ::testing::HasSubstr("3x63x63")));
  arch = VaeArchitecture{};
  arch.input = {3, 16, 16};
  arch.encoder_channels = {8, 8, 8, 8};  // 16 -> 7 -> 2 -> no output
  EXPECT_THAT(ComputeVaeShapes(arch).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, ::testing::HasSubstr("encoder conv 2")));
  arch = VaeArchitecture{};
  arch.decoder_channels = {128, 3};
  EXPECT_THAT(ComputeVaeShapes(arch).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, ::testing::HasSubstr("one length")));
}

// A tiny configuration for tests of the full model: 16x16x3, two convs.
TEST(VaeArchitectureTest, TinyConfigurationComposes) {
  VaeArchitecture arch;
  arch.input = {3, 16, 16};
  arch.encoder_channels = {4, 8};  // 16 -> 7 -> 2
  arch.latent = 4;
  arch.decoder_dense = 32;
  arch.decoder_channels = {8, 3};
  arch.decoder_kernels = {6, 6};  // 1 -> 6 -> 16
  ASSERT_OK_AND_ASSIGN(const VaeShapes shapes, ComputeVaeShapes(arch));
  EXPECT_EQ(shapes.encoder_features, 8 * 2 * 2);
  EXPECT_EQ(shapes.decoder.back(), arch.input);
}

}  // namespace
}  // namespace metaadapt::world_model
