// Deterministic random numbers for the simulator.
//
// The simulator's output must be the same bit for bit on every run and
// every standard library, so it does not use std::*_distribution (their
// algorithms are implementation-defined). Engines are std::mt19937_64 (its
// output sequence is fixed by the standard); the distributions are here.
//
// Thread safety: the free functions are pure. GaussianNoise is not
// thread-safe (it owns an engine); use one per thread or environment.
#ifndef METAADAPT_CLIENT_SIM_RANDOM_H_
#define METAADAPT_CLIENT_SIM_RANDOM_H_

#include <array>
#include <cstdint>
#include <random>

#include <opencv2/core.hpp>

namespace metaadapt::sim {

// SplitMix64 finaliser of a ^ golden * b: a well-mixed 64-bit seed from two
// inputs (e.g. a task's salt and an episode seed).
uint64_t MixSeed(uint64_t a, uint64_t b);

// Uniform in [0, 1) with 53 random bits.
double Uniform01(std::mt19937_64& rng);

// Uniform in [lo, hi).
inline double UniformRange(std::mt19937_64& rng, double lo, double hi) {
  return lo + (hi - lo) * Uniform01(rng);
}

// The standard normal quantile function Phi^-1(p) for p in (0, 1), to about
// 1e-15 relative error (Acklam's rational approximation refined by one
// Halley step on std::erfc).
double NormalQuantile(double p);

// Adds i.i.d. Gaussian noise N(0, sigma^2) to every byte of an 8-bit image,
// rounding and saturating to [0, 255].
//
// Speed matters (12,288 samples per 64x64 RGB observation, every step): each
// sample is a 16-bit uniform index into a table of the 65,536 normal
// quantiles Phi^-1((k + 0.5) / 65536), pre-scaled to the integer pixel
// offsets round(sigma * 255 * z_k). Adding a rounded offset to an integer
// pixel equals rounding the noisy value, so the only approximation is the
// table's discretisation of the distribution (tails cut at 4.3 sigma).
class GaussianNoise {
 public:
  // sigma: standard deviation as a fraction of full scale (1.0 = 255).
  GaussianNoise(double sigma, uint64_t seed);

  // Restarts the stream: the same seed gives the same noise sequence.
  void Reseed(uint64_t seed) { rng_.seed(seed); }
  double sigma() const { return sigma_; }

  // image: CV_8U with any number of channels, modified in place. No-op when
  // sigma is 0.
  void AddTo(cv::Mat& image);

 private:
  double sigma_;
  std::mt19937_64 rng_;
  // offsets_[k] = round(sigma * 255 * Phi^-1((k + 0.5) / 65536)).
  std::array<int16_t, 65536> offsets_{};
};

}  // namespace metaadapt::sim

#endif  // METAADAPT_CLIENT_SIM_RANDOM_H_
