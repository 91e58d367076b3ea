// The world model as clients and servers share it: preprocessing (crop,
// resize, channel order; wrong sizes refused), the protobuf round trip
// (same states after FromProto(ToProto)), refusal of parameters that do not
// match the architecture, and EpisodeStates against a plain reference
// (V on one frame at a time, M as one LSTM sequence forward).
#include <numeric>
#include <random>

#include <gtest/gtest.h>
#include <opencv2/imgproc.hpp>

#include "common/world_model/lstm.h"
#include "common/world_model/world_model.h"
#include "tests/testing/status_matchers.h"
#include "tests/world_model/model_testing.h"

namespace metaadapt::world_model {
namespace {

using ::metaadapt::testing::StatusIs;
using ::testing::HasSubstr;

TEST(PreprocessTest, DropsTheIndicatorBarOfCarRacingFrames) {
  const v1::Preprocessing pre = DefaultPreprocessing(96, 96);
  EXPECT_EQ(pre.crop_top_rows(), 84);
  // Top 84 rows red (R = 200), the bar blue: no blue may survive.
  cv::Mat frame(96, 96, CV_8UC3, cv::Scalar(200, 0, 0));
  frame.rowRange(84, 96).setTo(cv::Scalar(0, 0, 255));
  frame.at<cv::Vec3b>(0, 0) = cv::Vec3b(200, 0, 90);  // a marker in the top-left corner
  std::vector<uint8_t> chw(3 * 64 * 64);
  ASSERT_OK(Preprocess(pre, {3, 64, 64}, frame, chw.data()));
  const int plane = 64 * 64;
  for (int i = 0; i < plane; ++i) {
    ASSERT_EQ(chw[2 * plane + i] > 0, i == 0) << "blue at " << i;  // channel B
    ASSERT_EQ(chw[i], 200) << "red at " << i;                         // channel R
  }
  EXPECT_GT(chw[2 * plane + 0], 10);  // the marker, area-averaged into pixel 0
}

TEST(PreprocessTest, KeepsFramesOfTheInputSizeAsTheyAre) {
  const v1::Preprocessing pre = DefaultPreprocessing(16, 16);
  std::mt19937 rng(1);
  const cv::Mat frame = RandomDiscScene(16, rng);
  std::vector<uint8_t> chw(3 * 16 * 16);
  ASSERT_OK(Preprocess(pre, {3, 16, 16}, frame, chw.data()));
  for (int y = 0; y < 16; ++y) {
    for (int x = 0; x < 16; ++x) {
      for (int c = 0; c < 3; ++c) ASSERT_EQ(chw[(c * 16 + y) * 16 + x], frame.at<cv::Vec3b>(y, x)[c]);
    }
  }
}

TEST(PreprocessTest, RefusesFramesOfAnotherSize) {
  const v1::Preprocessing pre = DefaultPreprocessing(96, 96);
  std::vector<uint8_t> chw(3 * 64 * 64);
  EXPECT_THAT(Preprocess(pre, {3, 64, 64}, cv::Mat(64, 64, CV_8UC3), chw.data()),
              StatusIs(absl::StatusCode::kInvalidArgument,
                       HasSubstr("frame is 64x64, the world model takes 96x96")));
}

// Callers ASSERT_OK_AND_ASSIGN it: a model that cannot be made fails the
// test instead of being dereferenced.
absl::StatusOr<WorldModel> MakeModel(uint32_t seed) {
  const MdnRnnArchitecture mdn{MicroVae().latent, 5, 7, 2};
  absl::StatusOr<WorldModel> model = WorldModel::Create(MicroVae(), mdn, DefaultPreprocessing(16, 16));
  if (!model.ok()) return model.status();
  std::mt19937 rng(seed);
  model->Initialize(rng);
  return model;
}

TEST(WorldModelTest, EpisodeStatesMatchAPlainReference) {
  ASSERT_OK_AND_ASSIGN(WorldModel model, MakeModel(2));
  const FrameSet frames = RandomDiscFrames(9, 16, 3);
  const std::vector<int32_t> actions = {0, 4, 1, 1, 3, 2, 0, 4, 2};
  MatrixRM states;
  ASSERT_OK(model.EpisodeStates(frames, actions, &states, /*batch=*/4));
  ASSERT_EQ(states.rows(), 9);
  ASSERT_EQ(states.cols(), model.state_dim());
  const int z = model.vae().latent();
  // V: each frame alone.
  MatrixRM mu(9, z);
  for (int64_t t = 0; t < 9; ++t) {
    MatrixRM x(1, model.vae().input_size());
    FramesToBatch(frames, &t, 1, x);
    model.vae().Encode(x);
    mu.row(t) = model.vae().mu();
  }
  EXPECT_LT((states.leftCols(z) - mu).cwiseAbs().maxCoeff(), 1e-5f);
  // M: the sequence forward of a fresh LSTM with M's parameters;
  // s_t carries h_{t-1}, h_{-1} = 0.
  MdnRnn& rnn = *model.rnn();
  ASSERT_OK_AND_ASSIGN(Lstm lstm, Lstm::Create({rnn.input_size(), rnn.architecture().hidden}));
  lstm.parameters() = *rnn.tensors()[0].values;
  MatrixRM x(9, rnn.input_size());
  for (int t = 0; t < 9; ++t) rnn.MakeInput(mu.row(t).data(), actions[t], x.row(t).data());
  const MatrixRM zero = MatrixRM::Zero(1, rnn.architecture().hidden);
  const MatrixRM h = lstm.Forward(x, 9, zero, zero);
  EXPECT_LT(states.block(0, z, 1, h.cols()).cwiseAbs().maxCoeff(), 0.0f + 1e-30f);
  EXPECT_LT((states.block(1, z, 8, h.cols()) - h.topRows(8)).cwiseAbs().maxCoeff(), 1e-5f);
}

TEST(WorldModelTest, ProtoRoundTripGivesTheSameStates) {
  ASSERT_OK_AND_ASSIGN(WorldModel model, MakeModel(4));
  v1::WorldModel message;
  model.ToProto(&message);
  EXPECT_EQ(message.state_kind(), v1::STATE_KIND_Z_AND_H);
  EXPECT_EQ(message.state_dim(), model.state_dim());
  // Through bytes, as GetWorldModel sends it.
  v1::WorldModel parsed;
  ASSERT_TRUE(parsed.ParseFromString(message.SerializeAsString()));
  ASSERT_OK_AND_ASSIGN(WorldModel copy, WorldModel::FromProto(parsed));
  const FrameSet frames = RandomDiscFrames(5, 16, 5);
  const std::vector<int32_t> actions = {1, 2, 3, 4, 0};
  MatrixRM a, b;
  ASSERT_OK(model.EpisodeStates(frames, actions, &a));
  ASSERT_OK(copy.EpisodeStates(frames, actions, &b));
  EXPECT_EQ(a, b);
}

TEST(WorldModelTest, ModelFreeStatesAreTheLatentMeans) {
  ASSERT_OK_AND_ASSIGN(WorldModel model,
                       WorldModel::Create(MicroVae(), std::nullopt, DefaultPreprocessing(16, 16)));
  EXPECT_EQ(model.state_kind(), v1::STATE_KIND_Z);
  EXPECT_EQ(model.state_dim(), MicroVae().latent);
  v1::WorldModel message;
  model.ToProto(&message);
  ASSERT_OK_AND_ASSIGN(WorldModel copy, WorldModel::FromProto(message));
  EXPECT_EQ(copy.rnn(), nullptr);
}

TEST(WorldModelTest, RefusesParametersThatDoNotMatch) {
  ASSERT_OK_AND_ASSIGN(WorldModel model, MakeModel(6));
  v1::WorldModel message;
  model.ToProto(&message);
  v1::WorldModel short_block = message;
  short_block.mutable_parameters(2)->mutable_values()->RemoveLast();
  EXPECT_THAT(WorldModel::FromProto(short_block).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("parameters[2]")));
  v1::WorldModel missing = message;
  missing.mutable_parameters()->RemoveLast();
  EXPECT_THAT(WorldModel::FromProto(missing).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("blocks")));
  v1::WorldModel bad_arch = message;
  bad_arch.mutable_vae()->set_decoder_kernels(1, 7);
  EXPECT_THAT(WorldModel::FromProto(bad_arch).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("vae")));
  MatrixRM scratch_states;
  EXPECT_THAT(model.EpisodeStates(RandomDiscFrames(2, 16, 7), std::vector<int32_t>{0, 9},
                                  &scratch_states),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("actions[1]")));
}

}  // namespace
}  // namespace metaadapt::world_model
