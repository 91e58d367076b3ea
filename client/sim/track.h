// Procedural closed race tracks in the manner of gym's CarRacing.
//
// A track is a closed centreline sampled every ~tile_length_m metres. Point i
// and point i+1 bound tile i, a quadrilateral of the road's full width; the
// car earns reward for each tile it visits (env.h). Geometry is in world
// metres, x east, y north, headings in radians counter-clockwise from +x.
// Tracks run counter-clockwise around the origin.
//
// Generation (Track::Generate): `checkpoints` points on a circle at jittered
// angles and random radii in [radius_min_fraction, 1] * radius_m, joined by a
// closed centripetal Catmull-Rom spline, smoothed along its length by a
// Gaussian of 2 + 14 * (1 - turn_sharpness) m, with bends still tighter than
// min_turn_radius_m opened by local fairing, resampled at equal arc length. A candidate that fails the validity check (closed, no
// part of the road overlapping another, no bend tighter than
// min_turn_radius_m) is drawn again from the same random stream, so a seed
// always yields the same track.
//
// Kerbs mark sharp turns: runs of at least kerb_min_tiles tiles whose
// curvature exceeds kerb_min_curvature get a kerb on the outside of the bend.
//
// Thread safety: a Track is immutable after construction; concurrent const
// use is safe.
#ifndef METAADAPT_CLIENT_SIM_TRACK_H_
#define METAADAPT_CLIENT_SIM_TRACK_H_

#include <cstdint>
#include <vector>

#include <Eigen/Core>

#include "absl/status/status.h"
#include "absl/status/statusor.h"

namespace metaadapt::sim {

using Vec2 = Eigen::Vector2d;

// The parameters of a family of tracks. Defaults give CarRacing-like tracks
// of about 270 to 340 m, 80 to 95 tiles: a lap the expert drives in about
// 17 s of the episode's 20.
struct TrackParams {
  int checkpoints = 12;
  // Largest checkpoint radius, m.
  double radius_m = 68.0;
  // Smallest checkpoint radius as a fraction of radius_m.
  double radius_min_fraction = 0.4;
  // How far a checkpoint's angle may move within its sector, 0 to 1.
  double angle_jitter = 1.0;
  // 0: bends rounded over ~16 m; 1: the spline's turns at the checkpoints
  // kept nearly as sharp as they are (Gaussian smoothing of 2 m).
  double turn_sharpness = 0.5;
  // Validity: no bend of the centreline tighter than this radius, m.
  double min_turn_radius_m = 14.0;
  // Half the road's width, m (gym: 40 / 6).
  double road_half_width_m = 20.0 / 3.0;
  // Target tile length along the centreline, m (gym: 21 / 6).
  double tile_length_m = 3.5;
  // Kerbs: width beyond the road edge, the curvature that counts as sharp
  // (1/m), and the shortest run of sharp tiles that gets one.
  double kerb_width_m = 1.3;
  double kerb_min_curvature = 1.0 / 32.0;
  int kerb_min_tiles = 4;
  // Half the side of the square playfield centred on the origin, m; leaving
  // it ends the episode. 0: 2.2 * radius_m (gym's ratio).
  double playfield_half_m = 0.0;
  // Validity: clearance between road edges of different parts of the
  // track, m, so that a car on one part never touches another.
  double min_clearance_m = 4.0;
  // Candidates drawn before Generate gives up.
  int max_attempts = 200;
};

// Checks that `params` are usable: counts and lengths positive, fractions in
// range, min_turn_radius_m >= 1.5 * road_half_width_m (else the inner road
// edge folds over itself).
absl::Status ValidateTrackParams(const TrackParams& params);

// The nearest point of the centreline to a query point.
struct TrackProjection {
  // Segment (tile) index i: the nearest point lies between point i and i+1.
  int segment = 0;
  // Arc length of the nearest point from point 0, in [0, length), m.
  double s_m = 0.0;
  // Signed distance to the centreline, positive to the left of the
  // direction of travel, m.
  double lateral_m = 0.0;
  // Heading of the centreline at the nearest point, rad.
  double heading_rad = 0.0;
};

class Track {
 public:
  // Draws a valid track of the family from `seed`. Deterministic: the same
  // params and seed give the same track, bit for bit. RESOURCE_EXHAUSTED if
  // no valid candidate appears in params.max_attempts draws;
  // INVALID_ARGUMENT if the params are not valid.
  static absl::StatusOr<Track> Generate(const TrackParams& params,
                                        uint64_t seed);

  // Builds a track from a closed centreline given as points in travel order
  // (the last point connects back to the first; do not repeat it). The
  // points are resampled at equal arc length. INVALID_ARGUMENT if the track
  // fails the validity check, with the reason.
  static absl::StatusOr<Track> FromCentreline(const std::vector<Vec2>& points,
                                              const TrackParams& params);

  const TrackParams& params() const { return params_; }
  // N: number of centreline points, which is also the number of tiles.
  int tile_count() const { return static_cast<int>(centre_.size()); }
  // Closed length of the centreline, m.
  double length_m() const { return length_m_; }
  double half_width_m() const { return params_.road_half_width_m; }
  double playfield_half_m() const { return playfield_half_m_; }
  // Candidates drawn to find this track (1 for FromCentreline).
  int attempts() const { return attempts_; }

  // Per-point data, index i in [0, N): centreline point, arc length from
  // point 0 (m), heading of the centreline (rad), signed curvature (1/m,
  // positive turning left), and the left and right road edge points.
  const std::vector<Vec2>& centre() const { return centre_; }
  const std::vector<double>& arc_length() const { return s_; }
  const std::vector<double>& heading() const { return heading_; }
  const std::vector<double>& curvature() const { return curvature_; }
  const std::vector<Vec2>& left_edge() const { return left_; }
  const std::vector<Vec2>& right_edge() const { return right_; }
  // Per tile: 0 no kerb, +1 kerb along the left edge, -1 along the right.
  const std::vector<int8_t>& kerb_side() const { return kerb_side_; }

  // Nearest point of the centreline to `p`. `hint` is the segment found
  // last time (or -1): the search looks near it first and falls back to all
  // segments when the local answer is farther than the road's half width
  // plus 2 m. O(1) with a good hint, O(N) otherwise.
  TrackProjection Project(const Vec2& p, int hint = -1) const;

  // Centreline point, heading and curvature at arc length s (any real s;
  // wrapped onto the loop), linearly interpolated between points.
  Vec2 PointAt(double s_m) const;
  double HeadingAt(double s_m) const;
  double CurvatureAt(double s_m) const;
  // The point index whose tile contains arc length s.
  int SegmentAt(double s_m) const;
  // s wrapped into [0, length).
  double WrapS(double s_m) const;

 private:
  Track() = default;
  // Fills every derived array from centre_ (already resampled) and checks
  // validity.
  absl::Status Build(std::vector<Vec2> centre, const TrackParams& params);

  TrackParams params_;
  double length_m_ = 0.0;
  double playfield_half_m_ = 0.0;
  int attempts_ = 1;
  std::vector<Vec2> centre_;
  std::vector<double> s_;
  std::vector<double> seg_len_;
  std::vector<double> heading_;
  std::vector<double> curvature_;
  std::vector<Vec2> left_;
  std::vector<Vec2> right_;
  std::vector<int8_t> kerb_side_;
};

// The validity check Generate and FromCentreline apply, on an equal-spaced
// closed centreline: at least 16 points; consecutive points no farther than
// 2 tile lengths apart, including the closing segment (closed); no bend
// tighter than min_turn_radius_m; and any two points more than a road width
// apart along the track are at least 2 * half width + min_clearance_m apart
// in the plane (the road does not overlap or touch itself, which excludes
// self-intersection). OK or INVALID_ARGUMENT naming the first violation.
absl::Status CheckTrackGeometry(const std::vector<Vec2>& centre,
                                const std::vector<double>& curvature,
                                const TrackParams& params);

// Wraps an angle into (-pi, pi].
double WrapAngle(double a);

}  // namespace metaadapt::sim

#endif  // METAADAPT_CLIENT_SIM_TRACK_H_
