// The privileged expert: drives from the true state, not from pixels.
//
// Line: a racing line that moves toward the inside of each bend in
// proportion to its curvature (up to line_offset_fraction of the half
// width), smoothed along the track so that the car enters wide, clips the
// apex and exits wide; it opens tight bends by a few metres of radius.
//
// Steering is pure pursuit (Coulter 1992): aim the rear axle at the line's
// point a speed-dependent lookahead Ld ahead, which asks for the
// steering angle delta* = atan(2 L sin(alpha) / Ld), alpha the bearing of
// that point from the car's heading and L the wheelbase.
//
// Speed is curvature-aware: per point i of the line the corner speed
// v_i = sqrt(a_lat / |kappa_i|), a_lat = lateral_accel_fraction * mu * g,
// with kappa the line's largest curvature within half a car length; then a
// backward pass around the loop, v_i = min(v_i, sqrt(v_{i+1}^2 + 2 a_brake
// ds)), so that the car can brake in time for every bend. The target speed
// is the profile's minimum over the next reaction_time_s of travel.
//
// The 5 discrete actions express one control at a time, so the expert picks
// by priority: brake if far too fast; else steer (left/right) if letting
// the wheels return toward centre (car.h: they do under any other action)
// would leave them more than one steering quantum off delta*; else gas if
// below the target and not sliding; else brake if above it by the margin;
// else noop. Holding a bend so alternates steering and throttle. Recovery: off the road or
// pointing away from the track it slows to recovery_speed_mps, and with the
// aim point behind it, it steers to full lock toward it.
//
// Labels depend only on the state (and the track), not on history, so the
// expert labels any state the same way wherever the agent drove it (DAgger).
//
// Thread safety: an Expert is immutable after construction; Label is const
// and safe to call concurrently. It keeps a pointer to the track, which must
// outlive it (an env's track lives until its next Reset).
#ifndef METAADAPT_CLIENT_SIM_EXPERT_H_
#define METAADAPT_CLIENT_SIM_EXPERT_H_

#include <vector>

#include "client/sim/car.h"
#include "client/sim/env.h"
#include "client/sim/track.h"

namespace metaadapt::sim {

struct ExpertOptions {
  // Pure pursuit lookahead Ld = clamp(min + time * speed, min, max), m.
  double lookahead_min_m = 7.0;
  double lookahead_time_s = 0.45;
  double lookahead_max_m = 24.0;
  // Racing line: largest offset toward the inside, as a fraction of the
  // half width; curvature (1/m) times line_gain_m that takes the full
  // offset; smoothing of the offset along the track, m.
  double line_offset_fraction = 0.45;
  double line_gain_m = 40.0;
  double line_smoothing_m = 9.0;
  // Fractions of the road friction mu * g used for cornering and braking.
  double lateral_accel_fraction = 0.8;
  double brake_accel_fraction = 0.65;
  // Cap on the target speed, m/s (0: the car's top speed).
  double max_speed_mps = 0.0;
  // How far ahead the target speed looks, s of travel.
  double reaction_time_s = 0.3;
  // Tolerance added to the steering quantum before steering, rad.
  double steer_deadband_rad = 0.002;
  // Body sideslip beyond which the expert does not open the throttle, rad.
  double slide_sideslip_rad = 0.1;
  // Above target by this much: brake, even before steering, m/s.
  double hard_brake_margin_mps = 3.0;
  // Above target by this much: brake when the steering is on target, m/s.
  double brake_margin_mps = 1.0;
  // Off the road (lateral beyond the half width) or heading error above
  // recovery_heading_rad: target at most this speed, m/s.
  double recovery_speed_mps = 12.0;
  double recovery_heading_rad = 0.9;
};

class Expert {
 public:
  // Plans the speed profile of `track` (not owned) for a car with `car`.
  Expert(const Track* track, const CarParams& car, const ExpertOptions& options = {});

  // The expert's action in `state`, in [0, 5).
  int Label(const TrueState& state) const;

  // The steering angle pure pursuit asks for in `state`, rad.
  double DesiredSteer(const TrueState& state) const;
  // The target speed in `state`, m/s.
  double TargetSpeed(const TrueState& state) const;
  // The planned speed profile, one entry per centreline point, m/s.
  const std::vector<double>& speed_profile() const { return profile_; }
  // The racing line, one point per centreline point.
  const std::vector<Vec2>& line() const { return line_; }

 private:
  const Track* track_;
  CarParams car_;
  ExpertOptions options_;
  // The line's point at centreline arc length s (interpolated).
  Vec2 LineAt(double s_m) const;

  double max_speed_mps_;
  std::vector<Vec2> line_;
  std::vector<double> profile_;
};

}  // namespace metaadapt::sim

#endif  // METAADAPT_CLIENT_SIM_EXPERT_H_
