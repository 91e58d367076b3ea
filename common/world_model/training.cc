#include "common/world_model/training.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <numeric>
#include <random>

#include "absl/strings/str_cat.h"
#include "common/status.h"

namespace metaadapt::world_model {

ModelOptimizer::ModelOptimizer(const std::vector<ParameterTensor>& tensors,
                               const learning::AdamOptions& options) {
  adams_.reserve(tensors.size());
  for (const ParameterTensor& t : tensors) adams_.emplace_back(t.values->size(), options);
}

double ModelOptimizer::Step(const std::vector<ParameterTensor>& tensors, float clip) {
  METAADAPT_WM_CHECK(tensors.size() == adams_.size(), "ModelOptimizer: tensors changed");
  double sq = 0.0;
  for (const ParameterTensor& t : tensors) sq += t.gradients->cast<double>().squaredNorm();
  const double norm = std::sqrt(sq);
  const bool scale = clip > 0.0f && norm > clip;
  for (size_t i = 0; i < tensors.size(); ++i) {
    if (scale) {
      scaled_ = *tensors[i].gradients * static_cast<float>(clip / norm);
      adams_[i].Step(*tensors[i].values, scaled_);
    } else {
      adams_[i].Step(*tensors[i].values, *tensors[i].gradients);
    }
  }
  return norm;
}

void ToUnitRange(const uint8_t* src, int64_t n, float* dst) {
  constexpr float kScale = 1.0f / 255.0f;
  for (int64_t i = 0; i < n; ++i) dst[i] = static_cast<float>(src[i]) * kScale;
}

void FramesToBatch(const FrameSet& frames, const int64_t* indices, int64_t rows, MatrixRef x) {
  const int64_t d = frames.shape.size();
  METAADAPT_WM_CHECK(x.rows() == rows && x.cols() == d, "FramesToBatch: x must be rows x C H W");
  for (int64_t r = 0; r < rows; ++r) {
    ToUnitRange(frames.pixels.data() + indices[r] * d, d, x.row(r).data());
  }
}

absl::Status VaeTrainOptions::Validate() const {
  if (epochs < 1) return absl::InvalidArgumentError(absl::StrCat("vae.epochs: must be >= 1, got ", epochs));
  if (batch_size < 1) {
    return absl::InvalidArgumentError(absl::StrCat("vae.batch_size: must be >= 1, got ", batch_size));
  }
  return Annotate(adam.Validate(), "vae.adam");
}

absl::Status MdnRnnTrainOptions::Validate() const {
  if (epochs < 1) {
    return absl::InvalidArgumentError(absl::StrCat("mdn_rnn.epochs: must be >= 1, got ", epochs));
  }
  if (batch_size < 1) {
    return absl::InvalidArgumentError(absl::StrCat("mdn_rnn.batch_size: must be >= 1, got ", batch_size));
  }
  if (bptt_steps < 1) {
    return absl::InvalidArgumentError(absl::StrCat("mdn_rnn.bptt_steps: must be >= 1, got ", bptt_steps));
  }
  if (!(gradient_clip >= 0.0f)) {
    return absl::InvalidArgumentError(
        absl::StrCat("mdn_rnn.gradient_clip: must be >= 0, got ", gradient_clip));
  }
  return Annotate(adam.Validate(), "mdn_rnn.adam");
}

namespace {

using Clock = std::chrono::steady_clock;

double Seconds(Clock::time_point since) {
  return std::chrono::duration<double>(Clock::now() - since).count();
}

void FillNormal(MatrixRM& m, std::mt19937& rng) {
  std::normal_distribution<float> normal(0.0f, 1.0f);
  for (int64_t i = 0; i < m.size(); ++i) m.data()[i] = normal(rng);
}

}  // namespace

absl::StatusOr<VaeLosses> TrainVae(Vae& vae, const FrameSet& frames, const VaeTrainOptions& options,
                                   const TrainCallback& callback) {
  RETURN_IF_ERROR(options.Validate());
  if (!(frames.shape == vae.architecture().input)) {
    return absl::InvalidArgumentError(absl::StrCat("frames: shape ", frames.shape.ToString(),
                                                   ", the VAE takes ",
                                                   vae.architecture().input.ToString()));
  }
  const int64_t count = frames.count();
  if (count < 1) return absl::FailedPreconditionError("frames: none to train on");
  const float free_bits = options.free_bits < 0.0f ? 0.5f * vae.latent() : options.free_bits;
  const int64_t batch = std::min<int64_t>(options.batch_size, count);

  std::mt19937 rng(options.seed);
  std::vector<int64_t> order(count);
  std::iota(order.begin(), order.end(), int64_t{0});
  std::vector<ParameterTensor> tensors = vae.tensors();
  ModelOptimizer optimizer(tensors, options.adam);
  MatrixRM x(batch, vae.input_size());
  MatrixRM eps(batch, vae.latent());
  MatrixRM x_tail, eps_tail;  // the epoch's last, smaller batch

  TrainProgress progress;
  progress.phase = "vae";
  progress.epochs = options.epochs;
  VaeLosses last;
  for (int epoch = 1; epoch <= options.epochs; ++epoch) {
    std::shuffle(order.begin(), order.end(), rng);
    progress.epoch = epoch;
    progress.epoch_end = false;
    double recon_sum = 0.0, kl_sum = 0.0;
    int64_t seen = 0;
    const Clock::time_point start = Clock::now();
    for (int64_t begin = 0; begin < count; begin += batch) {
      const int64_t rows = std::min(batch, count - begin);
      MatrixRM& xb = rows == batch ? x : x_tail;
      MatrixRM& eb = rows == batch ? eps : eps_tail;
      xb.resize(rows, vae.input_size());
      eb.resize(rows, vae.latent());
      FramesToBatch(frames, order.data() + begin, rows, xb);
      FillNormal(eb, rng);
      const VaeLosses losses = vae.TrainingGradients(xb, eb, free_bits);
      if (!std::isfinite(losses.total())) {
        return absl::InternalError(absl::StrCat("vae: loss is not finite at epoch ", epoch,
                                                " (learning rate too high?)"));
      }
      optimizer.Step(tensors);
      recon_sum += losses.reconstruction * rows;
      kl_sum += losses.kl * rows;
      seen += rows;
      ++progress.step;
      progress.reconstruction = recon_sum / seen;
      progress.kl = kl_sum / seen;
      progress.loss = progress.reconstruction + progress.kl;
      progress.items_per_second = seen / std::max(1e-9, Seconds(start));
      if (callback && !callback(progress)) return absl::CancelledError("vae training cancelled");
    }
    last.reconstruction = progress.reconstruction;
    last.kl = progress.kl;
    progress.epoch_end = true;
    if (callback && !callback(progress)) return absl::CancelledError("vae training cancelled");
  }
  return last;
}

namespace {

// Walks the sequences' transitions in `streams` parallel streams, in chunks
// of `steps` steps (truncated BPTT): fills one chunk's inputs, targets and
// mask, and keeps each stream's LSTM state between chunks.
class TransitionStreamer {
 public:
  TransitionStreamer(const MdnRnn& rnn, const std::vector<LatentSequence>& sequences,
                     std::vector<int64_t> order, int streams, int steps)
      : rnn_(rnn), sequences_(sequences), order_(std::move(order)), steps_(steps) {
    const MdnRnnArchitecture& a = rnn.architecture();
    streams_.resize(streams);
    x_.resize(int64_t{steps} * streams, rnn.input_size());
    target_.resize(int64_t{steps} * streams, a.latent);
    mask_.resize(static_cast<size_t>(steps) * streams);
    h_.setZero(streams, a.hidden);
    c_.setZero(streams, a.hidden);
    for (Stream& s : streams_) Assign(s);
  }

  // Fills the next chunk; false when every transition was served.
  bool Next() {
    bool any = false;
    for (size_t s = 0; s < streams_.size(); ++s) {
      if (streams_[s].done) {  // its episode ended in the last chunk
        h_.row(s).setZero();
        c_.row(s).setZero();
        Assign(streams_[s]);
      }
      if (streams_[s].sequence >= 0) any = true;
    }
    if (!any) return false;
    const int64_t n = static_cast<int64_t>(streams_.size());
    for (int t = 0; t < steps_; ++t) {
      for (int64_t s = 0; s < n; ++s) {
        const int64_t row = t * n + s;
        Stream& st = streams_[s];
        if (st.sequence < 0 || st.done) {
          x_.row(row).setZero();
          target_.row(row).setZero();
          mask_[row] = 0;
          continue;
        }
        const LatentSequence& seq = sequences_[st.sequence];
        rnn_.MakeInput(seq.z.row(st.position).data(), seq.actions[st.position], x_.row(row).data());
        target_.row(row) = seq.z.row(st.position + 1);
        mask_[row] = 1;
        ++valid_;
        if (++st.position + 1 >= seq.z.rows()) st.done = true;
      }
    }
    return true;
  }

  // Carries the LSTM state after the chunk into the next one.
  void Carry(const ConstMatrixRef& h, const ConstMatrixRef& c) {
    h_ = h;
    c_ = c;
  }

  const MatrixRM& x() const { return x_; }
  const MatrixRM& target() const { return target_; }
  const std::vector<uint8_t>& mask() const { return mask_; }
  const MatrixRM& h() const { return h_; }
  const MatrixRM& c() const { return c_; }
  int64_t valid_in_chunk(int64_t before) const { return valid_ - before; }
  int64_t valid() const { return valid_; }

 private:
  struct Stream {
    int64_t sequence = -1;  // index into sequences_, -1: idle
    int64_t position = 0;   // the next transition's source step
    bool done = false;
  };

  void Assign(Stream& s) {
    s = Stream{};
    while (next_ < order_.size()) {
      const int64_t i = order_[next_++];
      if (sequences_[i].z.rows() >= 2) {  // at least one transition
        s.sequence = i;
        return;
      }
    }
  }

  const MdnRnn& rnn_;
  const std::vector<LatentSequence>& sequences_;
  std::vector<int64_t> order_;
  size_t next_ = 0;
  int steps_;
  std::vector<Stream> streams_;
  MatrixRM x_, target_, h_, c_;
  std::vector<uint8_t> mask_;
  int64_t valid_ = 0;
};

absl::Status CheckSequences(const MdnRnn& rnn, const std::vector<LatentSequence>& sequences) {
  const MdnRnnArchitecture& a = rnn.architecture();
  int64_t transitions = 0;
  for (size_t i = 0; i < sequences.size(); ++i) {
    const LatentSequence& s = sequences[i];
    if (s.z.cols() != a.latent || static_cast<int64_t>(s.actions.size()) != s.z.rows()) {
      return absl::InvalidArgumentError(absl::StrCat("sequences[", i, "]: z must be L x ", a.latent,
                                                     " with L actions"));
    }
    for (int32_t action : s.actions) {
      if (action < 0 || action >= a.actions) {
        return absl::InvalidArgumentError(
            absl::StrCat("sequences[", i, "]: action ", action, " not in [0, ", a.actions, ")"));
      }
    }
    transitions += std::max<int64_t>(0, s.z.rows() - 1);
  }
  if (transitions == 0) return absl::FailedPreconditionError("sequences: no transitions to train on");
  return absl::OkStatus();
}

}  // namespace

absl::StatusOr<double> TrainMdnRnn(MdnRnn& rnn, const std::vector<LatentSequence>& sequences,
                                   const MdnRnnTrainOptions& options,
                                   const TrainCallback& callback) {
  RETURN_IF_ERROR(options.Validate());
  RETURN_IF_ERROR(CheckSequences(rnn, sequences));
  std::mt19937 rng(options.seed);
  std::vector<ParameterTensor> tensors = rnn.tensors();
  ModelOptimizer optimizer(tensors, options.adam);
  std::vector<int64_t> order(sequences.size());
  std::iota(order.begin(), order.end(), int64_t{0});
  const int streams = static_cast<int>(std::min<size_t>(options.batch_size, sequences.size()));

  TrainProgress progress;
  progress.phase = "mdn_rnn";
  progress.epochs = options.epochs;
  double last = 0.0;
  for (int epoch = 1; epoch <= options.epochs; ++epoch) {
    std::shuffle(order.begin(), order.end(), rng);
    progress.epoch = epoch;
    progress.epoch_end = false;
    TransitionStreamer streamer(rnn, sequences, order, streams, options.bptt_steps);
    double nll_sum = 0.0;
    const Clock::time_point start = Clock::now();
    while (true) {
      const int64_t before = streamer.valid();
      if (!streamer.Next()) break;
      const int64_t valid = streamer.valid_in_chunk(before);
      const double nll = rnn.Chunk(streamer.x(), options.bptt_steps, streamer.h(), streamer.c(),
                                   streamer.target(), streamer.mask(), /*gradients=*/true);
      if (!std::isfinite(nll)) {
        return absl::InternalError(absl::StrCat("mdn_rnn: loss is not finite at epoch ", epoch));
      }
      streamer.Carry(rnn.final_hidden(), rnn.final_cell());
      optimizer.Step(tensors, options.gradient_clip);
      nll_sum += nll * valid;
      ++progress.step;
      progress.loss = nll_sum / std::max<int64_t>(1, streamer.valid());
      progress.items_per_second = streamer.valid() / std::max(1e-9, Seconds(start));
      if (callback && !callback(progress)) return absl::CancelledError("mdn_rnn training cancelled");
    }
    last = progress.loss;
    progress.epoch_end = true;
    if (callback && !callback(progress)) return absl::CancelledError("mdn_rnn training cancelled");
  }
  return last;
}

double EvaluateMdnRnn(MdnRnn& rnn, const std::vector<LatentSequence>& sequences, int batch_size,
                      int bptt_steps) {
  if (!CheckSequences(rnn, sequences).ok() || batch_size < 1 || bptt_steps < 1) return 0.0;
  std::vector<int64_t> order(sequences.size());
  std::iota(order.begin(), order.end(), int64_t{0});
  const int streams = static_cast<int>(std::min<size_t>(batch_size, sequences.size()));
  TransitionStreamer streamer(rnn, sequences, order, streams, bptt_steps);
  double nll_sum = 0.0;
  while (true) {
    const int64_t before = streamer.valid();
    if (!streamer.Next()) break;
    const int64_t valid = streamer.valid_in_chunk(before);
    nll_sum += valid * rnn.Chunk(streamer.x(), bptt_steps, streamer.h(), streamer.c(),
                                 streamer.target(), streamer.mask(), /*gradients=*/false);
    streamer.Carry(rnn.final_hidden(), rnn.final_cell());
  }
  return nll_sum / std::max<int64_t>(1, streamer.valid());
}

}  // namespace metaadapt::world_model
