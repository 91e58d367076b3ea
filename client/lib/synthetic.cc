#include "client/lib/synthetic.h"

#include <cmath>
#include <random>

#include <opencv2/imgproc.hpp>

#include "common/observation.h"

namespace metaadapt::client {

SyntheticScene RenderSyntheticScene(uint64_t seed, int64_t step, int size) {
  std::mt19937_64 rng(seed * 0x9E3779B97F4A7C15ULL + static_cast<uint64_t>(step));
  const double t = static_cast<double>(step) * 0.05;
  const int hue = static_cast<int>(seed % 7) * 30;
  SyntheticScene scene;
  scene.rgb.create(size, size, CV_8UC3);
  scene.rgb.setTo(cv::Scalar(60 + hue % 90, 140, 60));  // grass
  // A road that bends with time, seen from above.
  const double bend = std::sin(t + 0.3 * static_cast<double>(seed % 11));
  std::vector<cv::Point> road = {
      {static_cast<int>(size * (0.35 + 0.15 * bend)), 0},
      {static_cast<int>(size * (0.65 + 0.15 * bend)), 0},
      {static_cast<int>(size * 0.65), size - 1},
      {static_cast<int>(size * 0.35), size - 1}};
  cv::fillConvexPoly(scene.rgb, road, cv::Scalar(105, 105, 105), cv::LINE_AA);
  // The "car" and some texture noise, so frames differ step to step.
  cv::circle(scene.rgb, {size / 2, static_cast<int>(size * 0.8)}, std::max(2, size / 16),
             cv::Scalar(200, 30, 30), cv::FILLED, cv::LINE_AA);
  std::uniform_int_distribution<int> pixel(0, size - 1), shade(0, 40);
  for (int i = 0; i < size * size / 16; ++i) {
    cv::Vec3b& p = scene.rgb.at<cv::Vec3b>(pixel(rng), pixel(rng));
    const int d = shade(rng) - 20;
    for (int c = 0; c < 3; ++c) p[c] = cv::saturate_cast<uchar>(p[c] + d);
  }
  // Expert: steer towards the road's far centre; gas on straights.
  if (bend > 0.35) scene.expert_action = 2;        // right
  else if (bend < -0.35) scene.expert_action = 1;  // left
  else scene.expert_action = (step % 4 == 0) ? 4 : 3;  // brake now and then, else gas
  return scene;
}

v1::Step SyntheticPngStep(const std::string& episode_id, uint64_t seed, int64_t step, int size) {
  SyntheticScene scene = RenderSyntheticScene(seed, step, size);
  v1::Step out;
  out.set_episode_id(episode_id);
  out.set_index(step);
  out.set_timestamp_ns(1'700'000'000'000'000'000LL + step * 20'000'000LL);
  v1::EncodedImage* image = out.mutable_observation()->mutable_image();
  image->set_encoding(v1::IMAGE_ENCODING_PNG);
  image->set_data(EncodePngRgb(scene.rgb).value());
  out.set_expert_action(scene.expert_action);
  out.set_agent_action((scene.expert_action + (step % 9 == 0 ? 1 : 0)) % 5);
  out.set_expert_in_control(false);
  return out;
}

int SyntheticRuleLabel(int rule, const std::vector<float>& x, int actions) {
  std::mt19937 rng(1000 + rule);
  std::normal_distribution<float> n(0, 1);
  int best = 0;
  float best_score = -1e30f;
  for (int a = 0; a < actions; ++a) {
    float score = 0;
    for (float v : x) score += n(rng) * v;
    if (score > best_score) {
      best_score = score;
      best = a;
    }
  }
  return best;
}

v1::Step SyntheticRuleStep(const std::string& episode_id, int64_t index, int rule, std::mt19937& rng, int dim) {
  std::normal_distribution<float> n(0, 1);
  std::vector<float> x(dim);
  for (float& v : x) v = n(rng);
  v1::Step step;
  step.set_episode_id(episode_id);
  step.set_index(index);
  step.mutable_observation()->mutable_features()->mutable_values()->Assign(x.begin(), x.end());
  step.set_expert_action(SyntheticRuleLabel(rule, x));
  return step;
}

}  // namespace metaadapt::client
