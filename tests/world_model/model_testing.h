// Tiny world-model architectures and synthetic frames for the model tests:
// sizes that compose (checked by ComputeVaeShapes) and train in seconds.
#ifndef METAADAPT_TESTS_WORLD_MODEL_MODEL_TESTING_H_
#define METAADAPT_TESTS_WORLD_MODEL_MODEL_TESTING_H_

#include <cstdint>
#include <random>

#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

#include "common/world_model/architecture.h"
#include "common/world_model/training.h"

namespace metaadapt::world_model {

// 3 x 16 x 16: encoder 4, 8 channels (16 -> 7 -> 2), latent 3, decoder
// 1 -> 5 -> 16 (kernels 5, 8). For finite differences.
inline VaeArchitecture MicroVae() {
  VaeArchitecture a;
  a.input = {3, 16, 16};
  a.encoder_channels = {4, 8};
  a.latent = 3;
  a.decoder_dense = 6;
  a.decoder_channels = {4, 3};
  a.decoder_kernels = {5, 8};
  return a;
}

// 3 x 32 x 32: encoder 8, 16, 32 (32 -> 15 -> 6 -> 2), latent 8, decoder
// 1 -> 5 -> 14 -> 32 (kernels 5, 6, 6). For learning tests.
inline VaeArchitecture SmallVae() {
  VaeArchitecture a;
  a.input = {3, 32, 32};
  a.encoder_channels = {8, 16, 32};
  a.latent = 8;
  a.decoder_dense = 64;
  a.decoder_channels = {16, 8, 3};
  a.decoder_kernels = {5, 6, 6};
  return a;
}

// An RGB scene of size x size: a coloured background and one filled disc
// whose centre, radius and colour come from rng. Anti-aliased.
inline cv::Mat RandomDiscScene(int size, std::mt19937& rng) {
  std::uniform_int_distribution<int> colour(30, 225);
  std::uniform_real_distribution<double> pos(0.2, 0.8);
  cv::Mat img(size, size, CV_8UC3, cv::Scalar(colour(rng) / 3, colour(rng) / 3 + 60, colour(rng) / 3));
  const cv::Point centre(static_cast<int>(pos(rng) * size), static_cast<int>(pos(rng) * size));
  const int radius = std::max(2, static_cast<int>(size * std::uniform_real_distribution<double>(0.12, 0.3)(rng)));
  cv::circle(img, centre, radius, cv::Scalar(colour(rng), colour(rng), colour(rng)), cv::FILLED,
             cv::LINE_AA);
  return img;
}

// `count` disc scenes as a FrameSet of 3 x size x size (CHW).
inline FrameSet RandomDiscFrames(int count, int size, uint32_t seed) {
  std::mt19937 rng(seed);
  FrameSet frames;
  frames.shape = {3, size, size};
  frames.pixels.resize(static_cast<size_t>(count) * frames.shape.size());
  for (int i = 0; i < count; ++i) {
    const cv::Mat img = RandomDiscScene(size, rng);
    uint8_t* dst = frames.pixels.data() + static_cast<int64_t>(i) * frames.shape.size();
    for (int y = 0; y < size; ++y) {
      for (int x = 0; x < size; ++x) {
        const cv::Vec3b p = img.at<cv::Vec3b>(y, x);
        for (int c = 0; c < 3; ++c) dst[(c * size + y) * size + x] = p[c];
      }
    }
  }
  return frames;
}

}  // namespace metaadapt::world_model

#endif  // METAADAPT_TESTS_WORLD_MODEL_MODEL_TESTING_H_
