#include "client/sim/expert.h"

#include <algorithm>
#include <cmath>

namespace metaadapt::sim {

namespace {

// Circular Gaussian smoothing of per-point values, sigma in points.
std::vector<double> SmoothCircular(const std::vector<double>& x, double sigma) {
  const int n = static_cast<int>(x.size());
  const int half = std::min(n / 2 - 1, static_cast<int>(std::ceil(3.0 * sigma)));
  std::vector<double> out(n, 0.0);
  double total = 0.0;
  for (int k = -half; k <= half; ++k) total += std::exp(-0.5 * k * k / (sigma * sigma));
  for (int i = 0; i < n; ++i) {
    double acc = 0.0;
    for (int k = -half; k <= half; ++k) {
      acc += std::exp(-0.5 * k * k / (sigma * sigma)) * x[((i + k) % n + n) % n];
    }
    out[i] = acc / total;
  }
  return out;
}

}  // namespace

Expert::Expert(const Track* track, const CarParams& car, const ExpertOptions& options)
    : track_(track), car_(car), options_(options) {
  max_speed_mps_ = options.max_speed_mps > 0.0 ? options.max_speed_mps : 0.9 * car.top_speed_mps;
  const int n = track->tile_count();
  const double tile = track->params().tile_length_m;

  // Racing line: toward the inside of each bend, in proportion to its
  // curvature up to line_offset_fraction of the half width, smoothed so the
  // line moves across gradually (entry wide, apex inside, exit wide).
  const std::vector<double> kappa_smooth = SmoothCircular(track->curvature(), 4.0 / tile);
  std::vector<double> offset(n);
  const double d_max = options.line_offset_fraction * track->half_width_m();
  for (int i = 0; i < n; ++i) {
    offset[i] = d_max * std::clamp(kappa_smooth[i] * options.line_gain_m, -1.0, 1.0);
  }
  offset = SmoothCircular(offset, options.line_smoothing_m / tile);
  line_.resize(n);
  for (int i = 0; i < n; ++i) {
    const double h = track->heading()[i];
    line_[i] = track->centre()[i] + offset[i] * Vec2(-std::sin(h), std::cos(h));
  }
  // Curvature of the line: turning angle of its chords over their mean
  // length.
  std::vector<double> line_kappa(n);
  for (int i = 0; i < n; ++i) {
    const Vec2 a = line_[i] - line_[(i + n - 1) % n];
    const Vec2 b = line_[(i + 1) % n] - line_[i];
    const double turn = std::atan2(a.x() * b.y() - a.y() * b.x(), a.dot(b));
    line_kappa[i] = turn / std::max(0.5 * (a.norm() + b.norm()), 1e-6);
  }

  const double a_lat = options.lateral_accel_fraction * car.grip * kGravity;
  const double a_brake = options.brake_accel_fraction * car.grip * kGravity;
  // The car spans a few points; take the sharpest under it.
  const int window = std::max(1, static_cast<int>(std::ceil(0.5 * car.length_m / tile)));
  profile_.assign(n, max_speed_mps_);
  for (int i = 0; i < n; ++i) {
    double k = 0.0;
    for (int d = -window; d <= window; ++d) k = std::max(k, std::abs(line_kappa[(i + d + n) % n]));
    if (k > 1e-9) profile_[i] = std::min(max_speed_mps_, std::sqrt(a_lat / k));
  }
  // Backward pass, twice around the loop so the constraint wraps past the
  // start: v_i <= sqrt(v_{i+1}^2 + 2 a_brake ds).
  const std::vector<double>& s = track->arc_length();
  for (int pass = 2 * n - 1; pass >= 0; --pass) {
    const int i = pass % n;
    const int next = (i + 1) % n;
    const double ds = next == 0 ? track->length_m() - s[i] : s[next] - s[i];
    profile_[i] = std::min(profile_[i], std::sqrt(profile_[next] * profile_[next] + 2.0 * a_brake * ds));
  }
}

Vec2 Expert::LineAt(double s_m) const {
  const double s = track_->WrapS(s_m);
  const int i = track_->SegmentAt(s);
  const int n = track_->tile_count();
  const double s0 = track_->arc_length()[i];
  const double s1 = i + 1 < n ? track_->arc_length()[i + 1] : track_->length_m();
  const double t = (s - s0) / std::max(s1 - s0, 1e-9);
  return line_[i] + t * (line_[(i + 1) % n] - line_[i]);
}

double Expert::DesiredSteer(const TrueState& st) const {
  const double c = std::cos(st.heading_rad), sn = std::sin(st.heading_rad);
  const Vec2 rear(st.x_m - car_.cg_to_rear_m * c, st.y_m - car_.cg_to_rear_m * sn);
  const double ld = std::clamp(options_.lookahead_min_m + options_.lookahead_time_s * st.speed_mps,
                               options_.lookahead_min_m, options_.lookahead_max_m);
  // The aim point is on the racing line Ld ahead of the car's projection on
  // the centreline (less the rear-axle offset: Ld is from the rear axle).
  const Vec2 aim = LineAt(st.progress_m + ld - car_.cg_to_rear_m);
  const Vec2 d = aim - rear;
  const double fwd = d.x() * c + d.y() * sn;
  const double left = -d.x() * sn + d.y() * c;
  const double alpha = std::atan2(left, fwd);
  const double max_steer = car_.max_steer_rad;
  // Aim point behind the car: pure pursuit degenerates; turn hard toward it.
  if (std::abs(alpha) > 0.5 * M_PI) return alpha > 0.0 ? max_steer : -max_steer;
  const double dist = std::max(d.norm(), 1e-3);
  const double delta = std::atan(2.0 * car_.wheelbase_m() * std::sin(alpha) / dist);
  return std::clamp(delta, -max_steer, max_steer);
}

double Expert::TargetSpeed(const TrueState& st) const {
  const int n = track_->tile_count();
  const double horizon_m = std::max(st.speed_mps, 0.0) * options_.reaction_time_s;
  const int steps = 1 + static_cast<int>(horizon_m / track_->params().tile_length_m);
  double v = max_speed_mps_;
  for (int k = 0; k <= steps; ++k) v = std::min(v, profile_[(st.segment + k) % n]);
  // Grass grips less: corner speed scales with sqrt(mu).
  if (st.wheels_on_grass >= 2) v *= std::sqrt(car_.grass_friction);
  if (std::abs(st.lateral_offset_m) > track_->half_width_m() ||
      std::abs(st.heading_error_rad) > options_.recovery_heading_rad) {
    v = std::min(v, options_.recovery_speed_mps);
  }
  return v;
}

int Expert::Label(const TrueState& st) const {
  const double target = TargetSpeed(st);
  const double v = st.vx_mps;
  if (v > target + options_.hard_brake_margin_mps) return kBrake;
  // Steering moves in quanta q (one step of the steering rate) and returns
  // toward centre by q under any other action. Steer when letting it return
  // would leave the wheels more than q off delta*: holding a bend then
  // alternates steering with the longitudinal actions, the error staying
  // within (-q, q), instead of steering every step and never accelerating.
  CarState cs;
  cs.vx_mps = st.vx_mps;
  cs.steer_rad = st.steer_rad;
  const double desired = DesiredSteer(st);
  const double q = car_.steer_rate_rps / (1.0 + std::abs(v) / car_.steer_rate_speed_mps) * kStepSeconds;
  const double e_free = std::abs(desired - NextControls(car_, cs, kNoop).steer_rad);
  const double e_left = std::abs(desired - NextControls(car_, cs, kLeft).steer_rad);
  const double e_right = std::abs(desired - NextControls(car_, cs, kRight).steer_rad);
  if (e_free > q + options_.steer_deadband_rad &&
      std::min(e_left, e_right) + options_.steer_deadband_rad < e_free) {
    return e_left < e_right ? kLeft : kRight;
  }
  // Sliding (the body slip beyond what cornering needs): power would break
  // the rear loose; roll until the tyres grip again.
  // Measured against the sideslip of rolling without slip, which is large
  // at low speed in tight turns.
  const double rolling_sideslip =
      std::atan(car_.cg_to_rear_m * std::tan(st.steer_rad) / car_.wheelbase_m());
  const bool sliding = st.speed_mps > 5.0 &&
                       std::abs(st.sideslip_rad - rolling_sideslip) > options_.slide_sideslip_rad;
  if (v < target && !sliding) return kGas;
  if (v > target + options_.brake_margin_mps) return kBrake;
  return kNoop;
}
}  // namespace metaadapt::sim
