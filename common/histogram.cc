#include "common/histogram.h"

#include <algorithm>
#include <cmath>

namespace metaadapt {

Histogram::Histogram(std::vector<double> bounds) : bounds_(std::move(bounds)), counts_(bounds_.size() + 1, 0) {}

void Histogram::Observe(double value) {
  const size_t bucket = static_cast<size_t>(std::lower_bound(bounds_.begin(), bounds_.end(), value) - bounds_.begin());
  ++counts_[bucket];
  ++count_;
  sum_ += value;
  max_ = count_ == 1 ? value : std::max(max_, value);
}

double Histogram::Quantile(double q) const {
  if (count_ == 0) return 0.0;
  const double rank = std::clamp(q, 0.0, 1.0) * static_cast<double>(count_);
  int64_t below = 0;
  for (size_t b = 0; b < counts_.size(); ++b) {
    if (counts_[b] == 0 || static_cast<double>(below + counts_[b]) < rank) {
      below += counts_[b];
      continue;
    }
    if (b == bounds_.size()) return max_;  // the +Inf bucket
    const double lower = b == 0 ? 0.0 : bounds_[b - 1];
    const double upper = std::min(bounds_[b], max_);
    const double fraction = (rank - static_cast<double>(below)) / static_cast<double>(counts_[b]);
    return lower + (std::max(upper, lower) - lower) * fraction;
  }
  return max_;
}

std::vector<double> Histogram::LatencyMsBounds() {
  return {0.1, 0.25, 0.5, 1, 2.5, 5, 10, 25, 50, 100, 250, 500, 1000, 2500, 5000, 10000, 30000, 60000};
}

std::vector<double> Histogram::PowersOfTwo(double max) {
  std::vector<double> out;
  for (double b = 1; b <= max; b *= 2) out.push_back(b);
  return out;
}

}  // namespace metaadapt
