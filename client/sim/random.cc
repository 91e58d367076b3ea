#include "client/sim/random.h"

#include <algorithm>
#include <cmath>

namespace metaadapt::sim {

uint64_t MixSeed(uint64_t a, uint64_t b) {
  uint64_t z = a ^ (b * 0x9e3779b97f4a7c15ULL + 0x632be59bd9b4e019ULL);
  z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
  z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
  return z ^ (z >> 31);
}

double Uniform01(std::mt19937_64& rng) {
  return static_cast<double>(rng() >> 11) * 0x1.0p-53;
}

double NormalQuantile(double p) {
  // P. J. Acklam, "An algorithm for computing the inverse normal cumulative
  // distribution function" (2003): relative error 1.15e-9, then one Halley
  // step brings it to machine precision.
  static constexpr double a[] = {-3.969683028665376e+01, 2.209460984245205e+02,
                                 -2.759285104469687e+02, 1.383577518672690e+02,
                                 -3.066479806614716e+01, 2.506628277459239e+00};
  static constexpr double b[] = {-5.447609879822406e+01, 1.615858368580409e+02,
                                 -1.556989798598866e+02, 6.680131188771972e+01,
                                 -1.328068155288572e+01};
  static constexpr double c[] = {-7.784894002430293e-03, -3.223964580411365e-01,
                                 -2.400758277161838e+00, -2.549732539343734e+00,
                                 4.374664141464968e+00,  2.938163982698783e+00};
  static constexpr double d[] = {7.784695709041462e-03, 3.224671290700398e-01,
                                 2.445134137142996e+00, 3.754408661907416e+00};
  constexpr double kLow = 0.02425;
  double x;
  if (p < kLow) {
    const double q = std::sqrt(-2.0 * std::log(p));
    x = (((((c[0] * q + c[1]) * q + c[2]) * q + c[3]) * q + c[4]) * q + c[5]) /
        ((((d[0] * q + d[1]) * q + d[2]) * q + d[3]) * q + 1.0);
  } else if (p <= 1.0 - kLow) {
    const double q = p - 0.5;
    const double r = q * q;
    x = (((((a[0] * r + a[1]) * r + a[2]) * r + a[3]) * r + a[4]) * r + a[5]) *
        q /
        (((((b[0] * r + b[1]) * r + b[2]) * r + b[3]) * r + b[4]) * r + 1.0);
  } else {
    const double q = std::sqrt(-2.0 * std::log(1.0 - p));
    x = -(((((c[0] * q + c[1]) * q + c[2]) * q + c[3]) * q + c[4]) * q + c[5]) /
        ((((d[0] * q + d[1]) * q + d[2]) * q + d[3]) * q + 1.0);
  }
  const double e = 0.5 * std::erfc(-x / std::sqrt(2.0)) - p;
  const double u = e * std::sqrt(2.0 * M_PI) * std::exp(x * x / 2.0);
  return x - u / (1.0 + x * u / 2.0);
}

GaussianNoise::GaussianNoise(double sigma, uint64_t seed)
    : sigma_(sigma), rng_(seed) {
  const double scale = sigma * 255.0;
  for (int k = 0; k < 65536; ++k) {
    const double z = NormalQuantile((k + 0.5) / 65536.0);
    const double v = std::clamp(std::round(scale * z), -32767.0, 32767.0);
    offsets_[k] = static_cast<int16_t>(v);
  }
}

void GaussianNoise::AddTo(cv::Mat& image) {
  if (sigma_ <= 0.0) return;
  CV_Assert(image.depth() == CV_8U);
  const int row_bytes = image.cols * image.channels();
  for (int r = 0; r < image.rows; ++r) {
    uint8_t* p = image.ptr<uint8_t>(r);
    int i = 0;
    // One engine call yields four 16-bit table indices.
    for (; i + 4 <= row_bytes; i += 4) {
      const uint64_t bits = rng_();
      for (int k = 0; k < 4; ++k) {
        const int v = p[i + k] + offsets_[(bits >> (16 * k)) & 0xffff];
        p[i + k] = static_cast<uint8_t>(std::clamp(v, 0, 255));
      }
    }
    if (i < row_bytes) {
      uint64_t bits = rng_();
      for (; i < row_bytes; ++i, bits >>= 16) {
        const int v = p[i] + offsets_[bits & 0xffff];
        p[i] = static_cast<uint8_t>(std::clamp(v, 0, 255));
      }
    }
  }
}

}  // namespace metaadapt::sim
