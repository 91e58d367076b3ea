// The whole world model as servers and clients use it (PAPER.md section 1):
// V, optionally M, and the preprocessing, built from and saved to a
// metaadapt.v1.WorldModel message, so that a client computes exactly the
// states the server caches.
//
//   frame (RGB, frame_width x frame_height)
//     -> Preprocess: top crop_top_rows rows, area-resized to V's input,
//        CHW uint8 (scaled to [0, 1] when batched: training.h)
//     -> V: mu_t (the mean, not a sample: PAPER.md's choice)
//     -> s_t = [mu_t, h_{t-1}]  (STATE_KIND_Z_AND_H)  or  mu_t  (STATE_KIND_Z)
//     -> M: h_t from [mu_t, onehot(a_t)], a_t the action executed at t
//
// Not thread safe (the layers keep buffers): one caller at a time per
// object; the pool (not owned) parallelises the layers.
#ifndef METAADAPT_COMMON_WORLD_MODEL_WORLD_MODEL_H_
#define METAADAPT_COMMON_WORLD_MODEL_WORLD_MODEL_H_

#include <cstdint>
#include <optional>
#include <random>
#include <span>

#include <opencv2/core.hpp>

#include "absl/status/statusor.h"
#include "common/thread_pool.h"
#include "common/world_model/mdn_rnn.h"
#include "common/world_model/training.h"
#include "common/world_model/vae.h"
#include "metaadapt/v1/world_model.pb.h"

namespace metaadapt::world_model {

// v1 <-> library architecture. FromProto validates (INVALID_ARGUMENT naming
// the field).
v1::VaeArchitecture ToProto(const VaeArchitecture& arch);
absl::StatusOr<VaeArchitecture> FromProto(const v1::VaeArchitecture& arch);

// The preprocessing for frames of width x height into a V input of
// `input` (64 x 64): CarRacing's 96 x 96 renders drop their bottom 12 rows
// (the indicator bar, PAPER.md section 1); other sizes keep all rows.
v1::Preprocessing DefaultPreprocessing(int frame_width, int frame_height);

// rgb: CV_8UC3 (R, G, B). Writes input.size() bytes (CHW) to chw.
// INVALID_ARGUMENT if the frame is not frame_width x frame_height.
absl::Status Preprocess(const v1::Preprocessing& pre, const Shape3& input, const cv::Mat& rgb,
                        uint8_t* chw);

class WorldModel {
 public:
  // A new, randomly initialised model. mdn: nullopt for STATE_KIND_Z.
  static absl::StatusOr<WorldModel> Create(const VaeArchitecture& vae,
                                           const std::optional<MdnRnnArchitecture>& mdn,
                                           const v1::Preprocessing& pre, ThreadPool* pool = nullptr);
  // From a full message (parameters included); INVALID_ARGUMENT if the
  // parameters do not match the architecture (name and size named).
  static absl::StatusOr<WorldModel> FromProto(const v1::WorldModel& message,
                                              ThreadPool* pool = nullptr);

  WorldModel(WorldModel&&) = default;
  WorldModel& operator=(WorldModel&&) = default;

  void Initialize(std::mt19937& rng);

  // Architecture, preprocessing and parameters into `out` (its version and
  // provenance are left as they are).
  void ToProto(v1::WorldModel* out);

  v1::StateKind state_kind() const { return rnn_ ? v1::STATE_KIND_Z_AND_H : v1::STATE_KIND_Z; }
  int state_dim() const;
  const v1::Preprocessing& preprocessing() const { return pre_; }
  Vae& vae() { return vae_; }
  MdnRnn* rnn() { return rnn_ ? &*rnn_ : nullptr; }
  const Shape3& input() const { return vae_.architecture().input; }

  absl::Status Preprocess(const cv::Mat& rgb, uint8_t* chw) const {
    return world_model::Preprocess(pre_, input(), rgb, chw);
  }

  // States of one episode: frames (L preprocessed frames) and the action
  // executed at each step (L, in [0, A); the last is unused). states: L x
  // state_dim, row t = s_t. V runs in batches of `batch` frames; M one
  // step at a time, as the Agent does.
  absl::Status EpisodeStates(const FrameSet& frames, std::span<const int32_t> actions,
                             MatrixRM* states, int batch = 64);
  // The second half of EpisodeStates, for latent means already computed
  // (by the same batched encoding): mu (L x Z) and the actions -> states.
  absl::Status LatentStates(const ConstMatrixRef& mu, std::span<const int32_t> actions,
                            MatrixRM* states);
  // The first half: mu (count x Z) of frames [first, first + count), V in
  // batches of `batch` from `first` on (EpisodeStates' batching exactly, so
  // an episode encoded within a larger FrameSet gets the same means).
  void EncodeFrames(const FrameSet& frames, int64_t first, int64_t count, MatrixRM* mu,
                    int batch = 64);

 private:
  WorldModel(Vae vae, std::optional<MdnRnn> rnn, v1::Preprocessing pre)
      : vae_(std::move(vae)), rnn_(std::move(rnn)), pre_(std::move(pre)) {}

  Vae vae_;
  std::optional<MdnRnn> rnn_;
  v1::Preprocessing pre_;
  MatrixRM x_, mu_, input_row_, h_, c_;  // EpisodeStates' scratch
};

}  // namespace metaadapt::world_model

#endif  // METAADAPT_COMMON_WORLD_MODEL_WORLD_MODEL_H_
