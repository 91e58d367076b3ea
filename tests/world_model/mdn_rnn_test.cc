// The MDN-RNN: the chunk gradient (LSTM BPTT + mixture head, with padded
// rows masked out) against finite differences; truncated BPTT carries the
// state so that chunking does not change the loss; and learning: on
// sequences whose next latent depends on the current one and the action,
// M's held-out NLL beats the same model trained with blank inputs
// (one that can only learn the marginal: it ignores the past).
#include <cmath>
#include <numeric>
#include <random>
#include <vector>

#include <gtest/gtest.h>

#include "common/world_model/gradient_check.h"
#include "common/world_model/mdn_rnn.h"
#include "common/world_model/training.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::world_model {
namespace {

using ::metaadapt::testing::StatusIs;
using ::testing::HasSubstr;

TEST(MdnRnnTest, ChunkGradientsMatchFiniteDifferencesWithMaskedRows) {
  constexpr int kSteps = 4, kStreams = 2;
  const MdnRnnArchitecture arch{/*latent=*/2, /*actions=*/3, /*hidden=*/5, /*components=*/3};
  ASSERT_OK_AND_ASSIGN(MdnRnn rnn, MdnRnn::Create(arch));
  std::mt19937 rng(1);
  rnn.Initialize(rng);
  const int64_t rows = kSteps * kStreams;
  MatrixRM x(rows, rnn.input_size());
  for (int64_t r = 0; r < rows; ++r) {
    const MatrixRM z = RandomMatrix(1, arch.latent, rng);
    rnn.MakeInput(z.data(), static_cast<int>(r % arch.actions), x.row(r).data());
  }
  const MatrixRM target = RandomMatrix(rows, arch.latent, rng);
  const MatrixRM h0 = RandomMatrix(kStreams, arch.hidden, rng, -0.5f, 0.5f);
  const MatrixRM c0 = RandomMatrix(kStreams, arch.hidden, rng, -0.5f, 0.5f);
  std::vector<uint8_t> mask(rows, 1);
  mask[5] = 0;  // stream 1 at step 2
  mask[7] = 0;  // stream 1 at step 3: its episode ended
  rnn.Chunk(x, kSteps, h0, c0, target, mask, /*gradients=*/true);
  std::vector<ParameterTensor> tensors = rnn.tensors();
  std::vector<VectorF> analytic;
  for (const ParameterTensor& t : tensors) analytic.push_back(*t.gradients);
  auto loss = [&] { return rnn.Chunk(x, kSteps, h0, c0, target, mask, false); };
  for (size_t b = 0; b < tensors.size(); ++b) {
    const std::vector<double> numeric =
        NumericalGradient(tensors[b].values->data(), tensors[b].values->size(), 1e-2, loss);
    const GradientError e = CompareGradients(analytic[b].data(), numeric, 1e-3, 1e-2);
    EXPECT_LE(e.max_error, 1.0) << tensors[b].name << " " << e.ToString();
  }
  // A masked row's target does not matter.
  MatrixRM other = target;
  other.row(7).setConstant(50.0f);
  EXPECT_DOUBLE_EQ(rnn.Chunk(x, kSteps, h0, c0, other, mask, false), loss());
}

// Sequences where z_{t+1} = 0.8 z_t + drift(a_t) + noise, actions random.
std::vector<LatentSequence> DriftSequences(int count, int length, int latent, int actions,
                                           uint32_t seed) {
  std::mt19937 rng(seed);
  std::normal_distribution<float> noise(0.0f, 0.1f);
  std::uniform_int_distribution<int> action(0, actions - 1);
  std::vector<LatentSequence> out(count);
  for (LatentSequence& s : out) {
    s.z.resize(length, latent);
    s.actions.resize(length);
    for (int d = 0; d < latent; ++d) s.z(0, d) = 2.0f * noise(rng) * 5.0f;
    for (int t = 0; t < length; ++t) {
      s.actions[t] = action(rng);
      if (t + 1 == length) break;
      for (int d = 0; d < latent; ++d) {
        const float drift = (s.actions[t] == d % actions) ? 0.6f : -0.15f;
        s.z(t + 1, d) = 0.8f * s.z(t, d) + drift + noise(rng);
      }
    }
  }
  return out;
}

TEST(MdnRnnTest, TruncatedBpttCarriesTheStateAcrossChunks) {
  const MdnRnnArchitecture arch{3, 2, 6, 2};
  ASSERT_OK_AND_ASSIGN(MdnRnn rnn, MdnRnn::Create(arch));
  std::mt19937 rng(2);
  rnn.Initialize(rng);
  const std::vector<LatentSequence> seqs = DriftSequences(3, 13, arch.latent, arch.actions, 3);
  // Same transitions, same carried state: the chunk length does not change
  // the mean NLL (up to float rounding).
  const double whole = EvaluateMdnRnn(rnn, seqs, 3, 12);
  const double chunked = EvaluateMdnRnn(rnn, seqs, 3, 5);
  const double one_stream = EvaluateMdnRnn(rnn, seqs, 1, 4);
  EXPECT_NEAR(whole, chunked, 1e-5 * std::abs(whole));
  EXPECT_NEAR(whole, one_stream, 1e-5 * std::abs(whole));
}

TEST(MdnRnnTest, HeldOutNllBeatsAModelThatIgnoresThePast) {
  const MdnRnnArchitecture arch{4, 3, 24, 3};
  const std::vector<LatentSequence> train = DriftSequences(40, 60, arch.latent, arch.actions, 4);
  const std::vector<LatentSequence> held_out = DriftSequences(10, 60, arch.latent, arch.actions, 5);
  MdnRnnTrainOptions options;
  options.epochs = 25;
  options.batch_size = 8;
  options.bptt_steps = 20;
  options.adam.learning_rate = 1e-2f;

  ASSERT_OK_AND_ASSIGN(MdnRnn model, MdnRnn::Create(arch));
  std::mt19937 rng(6);
  model.Initialize(rng);
  ASSERT_OK(TrainMdnRnn(model, train, options).status());
  const double nll = EvaluateMdnRnn(model, held_out, 8, 20);

  // The baseline ignores the past: the same model, but every transition
  // becomes its own 2-step sequence whose input is z = 0, a = 0 from a zero
  // state, with the real z_{t+1} as target. It can fit the marginal
  // distribution of z_{t+1}, nothing that depends on z_t or a_t.
  auto blind = [&](const std::vector<LatentSequence>& in) {
    std::vector<LatentSequence> out;
    for (const LatentSequence& s : in) {
      for (int64_t t = 0; t + 1 < s.z.rows(); ++t) {
        LatentSequence pair;
        pair.z.setZero(2, arch.latent);
        pair.z.row(1) = s.z.row(t + 1);
        pair.actions = {0, 0};
        out.push_back(std::move(pair));
      }
    }
    return out;
  };
  ASSERT_OK_AND_ASSIGN(MdnRnn baseline, MdnRnn::Create(arch));
  std::mt19937 rng2(6);
  baseline.Initialize(rng2);
  MdnRnnTrainOptions base_options = options;
  base_options.batch_size = 64;
  base_options.epochs = 10;
  ASSERT_OK(TrainMdnRnn(baseline, blind(train), base_options).status());
  const double baseline_nll = EvaluateMdnRnn(baseline, blind(held_out), 64, 20);
  std::printf("held-out NLL per dimension: M %.3f, past-ignoring %.3f\n", nll, baseline_nll);
  EXPECT_LT(nll, baseline_nll - 0.3);
}

TEST(MdnRnnTest, RefusesBadSequencesAndOptions) {
  const MdnRnnArchitecture arch{2, 2, 4, 2};
  ASSERT_OK_AND_ASSIGN(MdnRnn rnn, MdnRnn::Create(arch));
  std::vector<LatentSequence> seqs = DriftSequences(2, 5, 2, 2, 7);
  seqs[1].actions[3] = 2;
  EXPECT_THAT(TrainMdnRnn(rnn, seqs, {}).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("sequences[1]: action 2")));
  std::vector<LatentSequence> single(1);
  single[0].z.setZero(1, 2);
  single[0].actions = {0};
  EXPECT_THAT(TrainMdnRnn(rnn, single, {}).status(),
              StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("no transitions")));
  MdnRnnTrainOptions bad;
  bad.bptt_steps = 0;
  EXPECT_THAT(TrainMdnRnn(rnn, DriftSequences(2, 5, 2, 2, 8), bad).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("mdn_rnn.bptt_steps")));
  EXPECT_THAT(MdnRnn::Create({2, 2, 4, 0}).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("components")));
}

}  // namespace
}  // namespace metaadapt::world_model
