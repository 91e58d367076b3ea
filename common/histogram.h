// A fixed-bucket histogram of one quantity (latencies, batch sizes), as
// Prometheus histograms are kept: per bucket the count of observations at
// most its upper bound, plus their count and sum. Quantiles are estimated
// from the buckets (linear within the bucket that holds the rank), so they
// are exact only to a bucket's width: report them as such.
//
// Thread safety: thread compatible; the owner locks (the store's and the
// RPC metrics' mutexes do).
#ifndef METAADAPT_COMMON_HISTOGRAM_H_
#define METAADAPT_COMMON_HISTOGRAM_H_

#include <cstdint>
#include <vector>

namespace metaadapt {

class Histogram {
 public:
  // bounds: increasing upper bounds; an implicit +Inf bucket follows.
  explicit Histogram(std::vector<double> bounds);

  void Observe(double value);

  const std::vector<double>& bounds() const { return bounds_; }
  // Per bucket (bounds().size() + 1, the last is +Inf), not cumulative.
  const std::vector<int64_t>& counts() const { return counts_; }
  int64_t count() const { return count_; }
  double sum() const { return sum_; }
  double max() const { return max_; }
  // The q-quantile (0 < q <= 1) estimated from the buckets; 0 when empty.
  // In the +Inf bucket: the largest value observed.
  double Quantile(double q) const;

  // Bounds for milliseconds from 0.1 ms to 60 s, about three per decade.
  static std::vector<double> LatencyMsBounds();
  // 1, 2, 4, ... up to `max`.
  static std::vector<double> PowersOfTwo(double max);

 private:
  std::vector<double> bounds_;
  std::vector<int64_t> counts_;
  int64_t count_ = 0;
  double sum_ = 0;
  double max_ = 0;
};

}  // namespace metaadapt

#endif  // METAADAPT_COMMON_HISTOGRAM_H_
