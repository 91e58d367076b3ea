#include "client/sim/track.h"

#include <algorithm>
#include <cmath>
#include <random>
#include <utility>

#include "absl/strings/str_format.h"
#include "client/sim/random.h"

namespace metaadapt::sim {
namespace {

constexpr double kTwoPi = 2.0 * M_PI;
// Samples per spline segment before resampling at equal arc length: ~0.5 m
// apart for a 50 m segment, so linear interpolation between them is far
// below a pixel.
constexpr int kDenseSamplesPerSegment = 96;
constexpr int kMinPoints = 16;
// Gaussian smoothing of the spline along its length, m: kMinSmoothing at
// turn_sharpness 1, kMinSmoothing + kExtraSmoothing at 0.
constexpr double kMinSmoothing = 2.0;
constexpr double kExtraSmoothing = 14.0;

// Resamples a closed polyline (last point joins the first) into n points at
// equal arc length, starting at polyline[0].
std::vector<Vec2> ResampleClosed(const std::vector<Vec2>& polyline,
                                 int n_override = 0, double spacing = 0.0) {
  const int m = static_cast<int>(polyline.size());
  std::vector<double> cum(m + 1, 0.0);
  for (int i = 0; i < m; ++i) {
    cum[i + 1] = cum[i] + (polyline[(i + 1) % m] - polyline[i]).norm();
  }
  const double length = cum[m];
  int n = n_override;
  if (n <= 0) n = std::max(kMinPoints, static_cast<int>(std::lround(length / spacing)));
  std::vector<Vec2> out;
  out.reserve(n);
  int j = 0;
  for (int k = 0; k < n; ++k) {
    const double s = length * k / n;
    while (j + 1 < m && cum[j + 1] <= s) ++j;
    const double seg = cum[j + 1] - cum[j];
    const double t = seg > 0.0 ? (s - cum[j]) / seg : 0.0;
    out.push_back(polyline[j] + t * (polyline[(j + 1) % m] - polyline[j]));
  }
  return out;
}

// Closes a polyline sampled ~1 m apart by circular Gaussian smoothing of
// its points: sigma_m along the curve, in samples of spacing_m.
std::vector<Vec2> SmoothClosed(const std::vector<Vec2>& pts, double sigma_m, double spacing_m) {
  const int n = static_cast<int>(pts.size());
  const double sigma = sigma_m / spacing_m;
  if (sigma < 0.5) return pts;
  const int half = std::min(n / 2 - 1, static_cast<int>(std::ceil(3.0 * sigma)));
  std::vector<double> kernel(2 * half + 1);
  double total = 0.0;
  for (int k = -half; k <= half; ++k) {
    kernel[k + half] = std::exp(-0.5 * k * k / (sigma * sigma));
    total += kernel[k + half];
  }
  std::vector<Vec2> out(n, Vec2::Zero());
  for (int i = 0; i < n; ++i) {
    Vec2 acc = Vec2::Zero();
    for (int k = -half; k <= half; ++k) acc += kernel[k + half] * pts[((i + k) % n + n) % n];
    out[i] = acc / total;
  }
  return out;
}

// Curve fairing: where the curvature of a closed polyline (respaced at
// spacing_m, measured over +-3 points) exceeds max_curvature, Laplacian steps
// p <- p / 2 + (p- + p+) / 4 open the bend there (and 4 points either side),
// until no bend is too tight or the iterations run out. Random checkpoints
// often make one or two hairpins far tighter than the rest; fairing opens
// just those instead of rejecting the whole track.
void FairBends(std::vector<Vec2>& pts, double max_curvature, double spacing_m) {
  constexpr int kIterations = 400;
  constexpr int kReach = 3;
  constexpr int kSpread = 4;
  std::vector<uint8_t> mark;
  std::vector<Vec2> next;
  for (int it = 0; it < kIterations; ++it) {
    // Laplacian steps bunch points up at a bend's apex, where +-kReach
    // points would then span too little arc to measure it: respace first.
    pts = ResampleClosed(pts, 0, spacing_m);
    const int n = static_cast<int>(pts.size());
    mark.assign(n, 0);
    bool any = false;
    for (int i = 0; i < n; ++i) {
      const Vec2& a = pts[(i - kReach + n) % n];
      const Vec2& b = pts[i];
      const Vec2& c = pts[(i + kReach) % n];
      const Vec2 ab = b - a, bc = c - b, ac = c - a;
      const double cross = ab.x() * bc.y() - ab.y() * bc.x();
      const double denom = ab.norm() * bc.norm() * ac.norm();
      // Circumcircle curvature 2 sin(turn) / |ac|.
      if (denom > 0.0 && std::abs(2.0 * cross / denom) > max_curvature) {
        any = true;
        for (int d = -kSpread; d <= kSpread; ++d) mark[(i + d + n) % n] = 1;
      }
    }
    if (!any) return;
    next = pts;
    for (int i = 0; i < n; ++i) {
      if (mark[i]) next[i] = 0.5 * pts[i] + 0.25 * (pts[(i + n - 1) % n] + pts[(i + 1) % n]);
    }
    pts.swap(next);
  }
}

// One candidate centreline: checkpoints around the circle joined by a closed
// centripetal Catmull-Rom spline (Barry-Goldman form, alpha = 1/2, which
// has no cusps or loops within a segment however uneven the checkpoints),
// smoothed with a Gaussian whose width falls as turn_sharpness rises, then
// resampled at the tile length.
std::vector<Vec2> DrawCandidate(const TrackParams& p, std::mt19937_64& rng) {
  const int n = p.checkpoints;
  std::vector<Vec2> cp(n);
  for (int c = 0; c < n; ++c) {
    // The jitter stays inside the checkpoint's sector, so the checkpoints
    // keep their angular order and the curve winds once around the origin.
    const double u = Uniform01(rng) - 0.5;
    const double angle = kTwoPi * (c + 0.5 + p.angle_jitter * 0.9 * u) / n;
    const double radius = p.radius_m * UniformRange(rng, p.radius_min_fraction, 1.0);
    cp[c] = radius * Vec2(std::cos(angle), std::sin(angle));
  }
  std::vector<Vec2> dense;
  dense.reserve(static_cast<size_t>(n) * kDenseSamplesPerSegment);
  for (int c = 0; c < n; ++c) {
    const Vec2& p0 = cp[(c + n - 1) % n];
    const Vec2& p1 = cp[c];
    const Vec2& p2 = cp[(c + 1) % n];
    const Vec2& p3 = cp[(c + 2) % n];
    const double t0 = 0.0;
    const double t1 = t0 + std::sqrt((p1 - p0).norm());
    const double t2 = t1 + std::sqrt((p2 - p1).norm());
    const double t3 = t2 + std::sqrt((p3 - p2).norm());
    for (int k = 0; k < kDenseSamplesPerSegment; ++k) {
      const double t = t1 + (t2 - t1) * k / kDenseSamplesPerSegment;
      const Vec2 a1 = ((t1 - t) * p0 + (t - t0) * p1) / (t1 - t0);
      const Vec2 a2 = ((t2 - t) * p1 + (t - t1) * p2) / (t2 - t1);
      const Vec2 a3 = ((t3 - t) * p2 + (t - t2) * p3) / (t3 - t2);
      const Vec2 b1 = ((t2 - t) * a1 + (t - t0) * a2) / (t2 - t0);
      const Vec2 b2 = ((t3 - t) * a2 + (t - t1) * a3) / (t3 - t1);
      dense.push_back(((t2 - t) * b1 + (t - t1) * b2) / (t2 - t1));
    }
  }
  constexpr double kFine = 1.0;
  const double sigma_m = kMinSmoothing + (1.0 - p.turn_sharpness) * kExtraSmoothing;
  std::vector<Vec2> fine = SmoothClosed(ResampleClosed(dense, 0, kFine), sigma_m, kFine);
  FairBends(fine, 1.0 / (1.1 * p.min_turn_radius_m), kFine);
  return ResampleClosed(fine, 0, p.tile_length_m);
}

// Chord headings theta_i = direction of point i -> i+1.
std::vector<double> ChordHeadings(const std::vector<Vec2>& c) {
  const int n = static_cast<int>(c.size());
  std::vector<double> theta(n);
  for (int i = 0; i < n; ++i) {
    const Vec2 d = c[(i + 1) % n] - c[i];
    theta[i] = std::atan2(d.y(), d.x());
  }
  return theta;
}

// Discrete curvature at point i: turning angle between the chords into and
// out of it over the mean chord length.
std::vector<double> Curvatures(const std::vector<Vec2>& c) {
  const int n = static_cast<int>(c.size());
  const std::vector<double> theta = ChordHeadings(c);
  std::vector<double> k(n);
  for (int i = 0; i < n; ++i) {
    const int prev = (i + n - 1) % n;
    const double ds =
        0.5 * ((c[i] - c[prev]).norm() + (c[(i + 1) % n] - c[i]).norm());
    k[i] = ds > 0.0 ? WrapAngle(theta[i] - theta[prev]) / ds : 0.0;
  }
  return k;
}

}  // namespace

double WrapAngle(double a) {
  a = std::fmod(a + M_PI, kTwoPi);
  if (a <= 0.0) a += kTwoPi;
  return a - M_PI;
}

absl::Status ValidateTrackParams(const TrackParams& p) {
  auto bad = [](const char* what) {
    return absl::InvalidArgumentError(absl::StrFormat("track params: %s", what));
  };
  if (p.checkpoints < 5 || p.checkpoints > 40) return bad("checkpoints must be in [5, 40]");
  if (!(p.radius_m > 10.0 && p.radius_m < 5000.0)) return bad("radius_m must be in (10, 5000)");
  if (!(p.radius_min_fraction >= 0.1 && p.radius_min_fraction <= 1.0))
    return bad("radius_min_fraction must be in [0.1, 1]");
  if (!(p.angle_jitter >= 0.0 && p.angle_jitter <= 1.0)) return bad("angle_jitter must be in [0, 1]");
  if (!(p.turn_sharpness >= 0.0 && p.turn_sharpness <= 1.0))
    return bad("turn_sharpness must be in [0, 1]");
  if (!(p.road_half_width_m > 1.0 && p.road_half_width_m < 50.0))
    return bad("road_half_width_m must be in (1, 50)");
  if (!(p.min_turn_radius_m >= 1.5 * p.road_half_width_m))
    return bad("min_turn_radius_m must be at least 1.5 * road_half_width_m");
  if (!(p.tile_length_m > 0.5 && p.tile_length_m < 50.0)) return bad("tile_length_m must be in (0.5, 50)");
  if (!(p.kerb_width_m >= 0.0) || !(p.kerb_min_curvature > 0.0) || p.kerb_min_tiles < 1)
    return bad("kerb parameters must be positive");
  if (!(p.playfield_half_m >= 0.0)) return bad("playfield_half_m must be >= 0");
  if (!(p.min_clearance_m >= 0.0)) return bad("min_clearance_m must be >= 0");
  if (p.max_attempts < 1) return bad("max_attempts must be >= 1");
  return absl::OkStatus();
}

absl::Status CheckTrackGeometry(const std::vector<Vec2>& centre,
                                const std::vector<double>& curvature,
                                const TrackParams& params) {
  const int n = static_cast<int>(centre.size());
  if (n < kMinPoints) {
    return absl::InvalidArgumentError(
        absl::StrFormat("track has %d points, fewer than %d", n, kMinPoints));
  }
  std::vector<double> s(n + 1, 0.0);
  for (int i = 0; i < n; ++i) {
    const double len = (centre[(i + 1) % n] - centre[i]).norm();
    if (!(len > 1e-6) || len > 2.0 * params.tile_length_m) {
      return absl::InvalidArgumentError(absl::StrFormat(
          "track is not closed or not evenly sampled: segment %d has length "
          "%.3f m (tile length %.3f m)",
          i, len, params.tile_length_m));
    }
    s[i + 1] = s[i] + len;
  }
  const double length = s[n];
  const double max_curvature = 1.0 / params.min_turn_radius_m;
  for (int i = 0; i < n; ++i) {
    if (!(std::abs(curvature[i]) <= max_curvature)) {
      return absl::InvalidArgumentError(absl::StrFormat(
          "bend at point %d has radius %.1f m, tighter than %.1f m", i,
          1.0 / std::abs(curvature[i]), params.min_turn_radius_m));
    }
  }
  // Two parts of the road must keep apart unless they are neighbours along
  // the track. Within an arc distance of (road width + clearance) * pi / 2 a
  // bend of the smallest allowed radius brings points closer than that
  // legitimately, so only farther pairs are checked.
  const double min_dist = 2.0 * params.road_half_width_m + params.min_clearance_m;
  const double min_arc = min_dist * M_PI / 2.0;
  const double min_dist2 = min_dist * min_dist;
  for (int i = 0; i < n; ++i) {
    for (int j = i + 1; j < n; ++j) {
      const double d_arc = std::min(s[j] - s[i], length - (s[j] - s[i]));
      if (d_arc <= min_arc) continue;
      if ((centre[i] - centre[j]).squaredNorm() < min_dist2) {
        return absl::InvalidArgumentError(absl::StrFormat(
            "road overlaps itself: points %d and %d are %.1f m apart (need "
            "%.1f m)",
            i, j, (centre[i] - centre[j]).norm(), min_dist));
      }
    }
  }
  return absl::OkStatus();
}

absl::StatusOr<Track> Track::Generate(const TrackParams& params, uint64_t seed) {
  if (absl::Status st = ValidateTrackParams(params); !st.ok()) return st;
  std::mt19937_64 rng(seed);
  absl::Status last;
  for (int attempt = 1; attempt <= params.max_attempts; ++attempt) {
    Track track;
    last = track.Build(DrawCandidate(params, rng), params);
    if (last.ok()) {
      track.attempts_ = attempt;
      return track;
    }
  }
  return absl::ResourceExhaustedError(absl::StrFormat(
      "no valid track for seed %d in %d attempts; last: %s", seed,
      params.max_attempts, last.message()));
}

absl::StatusOr<Track> Track::FromCentreline(const std::vector<Vec2>& points,
                                            const TrackParams& params) {
  if (absl::Status st = ValidateTrackParams(params); !st.ok()) return st;
  if (points.size() < 3) {
    return absl::InvalidArgumentError("a centreline needs at least 3 points");
  }
  Track track;
  absl::Status st =
      track.Build(ResampleClosed(points, 0, params.tile_length_m), params);
  if (!st.ok()) return st;
  return track;
}

absl::Status Track::Build(std::vector<Vec2> centre, const TrackParams& params) {
  params_ = params;
  const std::vector<double> curvature = Curvatures(centre);
  if (absl::Status st = CheckTrackGeometry(centre, curvature, params); !st.ok()) {
    return st;
  }
  const int n = static_cast<int>(centre.size());
  centre_ = std::move(centre);
  curvature_ = curvature;
  const std::vector<double> theta = ChordHeadings(centre_);
  s_.assign(n, 0.0);
  seg_len_.assign(n, 0.0);
  heading_.assign(n, 0.0);
  left_.assign(n, Vec2::Zero());
  right_.assign(n, Vec2::Zero());
  double s = 0.0;
  for (int i = 0; i < n; ++i) {
    s_[i] = s;
    seg_len_[i] = (centre_[(i + 1) % n] - centre_[i]).norm();
    s += seg_len_[i];
    // The point's heading bisects its two chords, so tile i-1 and tile i
    // share the edge through point i and the road has no gaps or overlaps.
    const double prev = theta[(i + n - 1) % n];
    heading_[i] = WrapAngle(prev + 0.5 * WrapAngle(theta[i] - prev));
    const Vec2 normal(-std::sin(heading_[i]), std::cos(heading_[i]));
    left_[i] = centre_[i] + params.road_half_width_m * normal;
    right_[i] = centre_[i] - params.road_half_width_m * normal;
  }
  length_m_ = s;
  playfield_half_m_ =
      params.playfield_half_m > 0.0 ? params.playfield_half_m : 2.2 * params.radius_m;
  double extent = 0.0;
  for (const Vec2& c : centre_) extent = std::max(extent, c.cwiseAbs().maxCoeff());
  if (extent + params.road_half_width_m + 10.0 > playfield_half_m_) {
    return absl::InvalidArgumentError(absl::StrFormat(
        "track reaches %.1f m from the origin, too close to the playfield "
        "edge at %.1f m",
        extent, playfield_half_m_));
  }

  // Kerbs: circular runs of sharp tiles turning the same way, on the
  // outside of the bend (kerb_side = -sign(curvature)).
  kerb_side_.assign(n, 0);
  auto sharp_sign = [&](int i) -> int {
    if (std::abs(curvature_[i]) <= params.kerb_min_curvature) return 0;
    return curvature_[i] > 0.0 ? 1 : -1;
  };
  // Start the scan at a tile that begins a run, so no run is split in two
  // by the wrap-around (if every tile is sharp the same way, any start works).
  int start = 0;
  for (int i = 0; i < n; ++i) {
    if (sharp_sign(i) != sharp_sign((i + n - 1) % n)) {
      start = i;
      break;
    }
  }
  for (int k = 0; k < n;) {
    const int i = (start + k) % n;
    const int sign = sharp_sign(i);
    int len = 1;
    while (k + len < n && sharp_sign((start + k + len) % n) == sign) ++len;
    if (sign != 0 && len >= params.kerb_min_tiles) {
      for (int t = 0; t < len; ++t) kerb_side_[(start + k + t) % n] = static_cast<int8_t>(-sign);
    }
    k += len;
  }
  return absl::OkStatus();
}

TrackProjection Track::Project(const Vec2& p, int hint) const {
  const int n = tile_count();
  auto project_segment = [&](int i, double* dist2, double* t_out) {
    const Vec2& a = centre_[i];
    const Vec2 ab = centre_[(i + 1) % n] - a;
    const double t = std::clamp((p - a).dot(ab) / ab.squaredNorm(), 0.0, 1.0);
    *t_out = t;
    *dist2 = (a + t * ab - p).squaredNorm();
  };
  int best = -1;
  double best_d2 = 0.0, best_t = 0.0;
  auto consider = [&](int i) {
    double d2, t;
    project_segment(i, &d2, &t);
    if (best < 0 || d2 < best_d2) {
      best = i;
      best_d2 = d2;
      best_t = t;
    }
  };
  constexpr int kWindow = 8;
  if (hint >= 0 && hint < n) {
    for (int k = -kWindow; k <= kWindow; ++k) consider((hint + k + n) % n);
  }
  const double local_limit = params_.road_half_width_m + 2.0;
  if (best < 0 || best_d2 > local_limit * local_limit) {
    for (int i = 0; i < n; ++i) consider(i);
  }
  const Vec2& a = centre_[best];
  const Vec2 ab = centre_[(best + 1) % n] - a;
  const Vec2 q = a + best_t * ab;
  const Vec2 d = p - q;
  TrackProjection out;
  out.segment = best;
  out.s_m = WrapS(s_[best] + best_t * seg_len_[best]);
  // Sign from the chord's left normal; magnitude is the distance.
  const double cross = ab.x() * d.y() - ab.y() * d.x();
  out.lateral_m = (cross >= 0.0 ? 1.0 : -1.0) * d.norm();
  const double h0 = heading_[best];
  out.heading_rad = WrapAngle(h0 + best_t * WrapAngle(heading_[(best + 1) % n] - h0));
  return out;
}

double Track::WrapS(double s_m) const {
  double s = std::fmod(s_m, length_m_);
  if (s < 0.0) s += length_m_;
  if (s >= length_m_) s = 0.0;
  return s;
}

int Track::SegmentAt(double s_m) const {
  const double s = WrapS(s_m);
  auto it = std::upper_bound(s_.begin(), s_.end(), s);
  return static_cast<int>(it - s_.begin()) - 1;
}

Vec2 Track::PointAt(double s_m) const {
  const double s = WrapS(s_m);
  const int i = SegmentAt(s);
  const double t = (s - s_[i]) / seg_len_[i];
  return centre_[i] + t * (centre_[(i + 1) % tile_count()] - centre_[i]);
}

double Track::HeadingAt(double s_m) const {
  const double s = WrapS(s_m);
  const int i = SegmentAt(s);
  const double t = (s - s_[i]) / seg_len_[i];
  const double h0 = heading_[i];
  return WrapAngle(h0 + t * WrapAngle(heading_[(i + 1) % tile_count()] - h0));
}

double Track::CurvatureAt(double s_m) const {
  const double s = WrapS(s_m);
  const int i = SegmentAt(s);
  const double t = (s - s_[i]) / seg_len_[i];
  return (1.0 - t) * curvature_[i] + t * curvature_[(i + 1) % tile_count()];
}

}  // namespace metaadapt::sim
