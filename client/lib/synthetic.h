// Synthetic demonstrations for the quickstart, tests and benchmarks: small
// rendered scenes whose content changes every step (so frames compress
// like camera frames do, not like flat colour), with an expert label that
// is a fixed function of the scene. Deterministic in (seed, step).
#ifndef METAADAPT_CLIENT_LIB_SYNTHETIC_H_
#define METAADAPT_CLIENT_LIB_SYNTHETIC_H_

#include <cstdint>
#include <random>
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "metaadapt/v1/demonstration.pb.h"

namespace metaadapt::client {

struct SyntheticScene {
  cv::Mat rgb;           // size x size CV_8UC3, RGB
  int expert_action = 0;  // in [0, 5): steer towards the target
};

// Renders step `step` of synthetic episode `seed` at size x size pixels.
SyntheticScene RenderSyntheticScene(uint64_t seed, int64_t step, int size = 64);

// A ready-to-send step with a PNG observation of RenderSyntheticScene.
v1::Step SyntheticPngStep(const std::string& episode_id, uint64_t seed, int64_t step, int size = 64);

// Task shift (PAPER.md section 6): labelling rule `rule` maps a feature
// vector x to the argmax over `actions` of M_rule x, M_rule a fixed random
// matrix (seeded by the rule). Rules overlap in their inputs and differ in
// their labels: tasks made from different rules look alike and disagree.
int SyntheticRuleLabel(int rule, const std::vector<float>& x, int actions = 5);

// A ready-to-send feature step for such a task: x of `dim` standard normal
// values drawn from rng, labelled by rule `rule`.
v1::Step SyntheticRuleStep(const std::string& episode_id, int64_t index, int rule, std::mt19937& rng, int dim = 8);

}  // namespace metaadapt::client

#endif  // METAADAPT_CLIENT_LIB_SYNTHETIC_H_
