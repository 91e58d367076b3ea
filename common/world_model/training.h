// Training loops of the world model (PAPER.md section 1, World Models'
// reference settings): V by Adam on minibatches of frames, then M by Adam
// with gradient clipping and truncated backpropagation through time over
// the recorded episodes' latent sequences.
//
// Both loops preallocate their batch buffers once; the steady state
// allocates nothing large. The pool (not owned) is the models'. Not thread
// safe: one loop per model at a time.
#ifndef METAADAPT_COMMON_WORLD_MODEL_TRAINING_H_
#define METAADAPT_COMMON_WORLD_MODEL_TRAINING_H_

#include <cstdint>
#include <functional>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "common/learning/optim.h"
#include "common/world_model/mdn_rnn.h"
#include "common/world_model/vae.h"

namespace metaadapt::world_model {

// Adam over a model's parameter blocks, one state per block.
class ModelOptimizer {
 public:
  ModelOptimizer(const std::vector<ParameterTensor>& tensors, const learning::AdamOptions& options);
  // Scales the gradients so that their global L2 norm is at most clip (if
  // clip > 0), then steps. Returns the norm before clipping.
  double Step(const std::vector<ParameterTensor>& tensors, float clip = 0.0f);

 private:
  std::vector<learning::Adam> adams_;
  VectorF scaled_;  // a clipped block's gradient
};

// Preprocessed frames in [0, 255], each one C x H x W (CHW, as tensor.h),
// count() * shape.size() bytes, frame i at pixels[i * shape.size()].
struct FrameSet {
  Shape3 shape;
  std::vector<uint8_t> pixels;
  int64_t count() const { return shape.size() == 0 ? 0 : static_cast<int64_t>(pixels.size()) / shape.size(); }
};

// dst[i] = src[i] / 255 for i < n: a preprocessed frame as V's input.
void ToUnitRange(const uint8_t* src, int64_t n, float* dst);

// Frames [begin, begin + rows) of `frames` (by index list), scaled to
// [0, 1] into x (rows x C H W).
void FramesToBatch(const FrameSet& frames, const int64_t* indices, int64_t rows, MatrixRef x);

struct TrainProgress {
  std::string phase;       // "vae" or "mdn_rnn"
  int epoch = 0;           // 1-based, the epoch in progress
  int epochs = 0;
  int64_t step = 0;        // optimiser steps so far in this phase
  double loss = 0.0;       // mean over the epoch so far
  double reconstruction = 0.0;  // vae
  double kl = 0.0;              // vae
  double items_per_second = 0.0;  // frames (vae) or transitions (mdn_rnn)
  bool epoch_end = false;
};
// Called after every optimiser step and at every epoch's end; returns
// false to stop (the loop then returns CANCELLED).
using TrainCallback = std::function<bool(const TrainProgress&)>;

struct VaeTrainOptions {
  int epochs = 10;
  int batch_size = 100;
  learning::AdamOptions adam{1e-4f};
  float free_bits = -1.0f;  // < 0: PAPER.md's 0.5 * latent
  uint32_t seed = 1;
  absl::Status Validate() const;
};

// Trains vae on frames (shape must be vae.architecture().input). Returns
// the final epoch's mean losses.
absl::StatusOr<VaeLosses> TrainVae(Vae& vae, const FrameSet& frames, const VaeTrainOptions& options,
                                   const TrainCallback& callback = {});

// A recorded episode for M: z_t (L x Z, the VAE means) and the action
// executed at each step.
struct LatentSequence {
  MatrixRM z;
  std::vector<int32_t> actions;
};

struct MdnRnnTrainOptions {
  int epochs = 20;
  int batch_size = 16;       // episodes advanced side by side
  int bptt_steps = 100;      // truncation length T
  learning::AdamOptions adam{1e-3f};
  float gradient_clip = 1.0f;  // global L2 norm; 0: none
  uint32_t seed = 1;
  absl::Status Validate() const;
};

// Trains M on the transitions (z_t, a_t) -> z_{t+1} of the sequences.
// Each of batch_size streams walks whole episodes in order, in chunks of
// bptt_steps, carrying (h, c) from chunk to chunk without gradient, and
// restarting from zero at each new episode. Returns the last epoch's mean
// NLL.
absl::StatusOr<double> TrainMdnRnn(MdnRnn& rnn, const std::vector<LatentSequence>& sequences,
                                   const MdnRnnTrainOptions& options,
                                   const TrainCallback& callback = {});

// Mean NLL of M over all transitions of the sequences (no training), by the
// same streaming as TrainMdnRnn (carried state, the same chunking).
double EvaluateMdnRnn(MdnRnn& rnn, const std::vector<LatentSequence>& sequences, int batch_size,
                      int bptt_steps);

}  // namespace metaadapt::world_model

#endif  // METAADAPT_COMMON_WORLD_MODEL_TRAINING_H_
