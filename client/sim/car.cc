#include "client/sim/car.h"

#include <algorithm>
#include <cmath>

namespace metaadapt::sim {
namespace {

double MoveToward(double value, double target, double max_delta) {
  if (value < target) return std::min(target, value + max_delta);
  return std::max(target, value - max_delta);
}

// Lateral tyre force of the simplified magic formula for an axle with
// normal load fz, cornering stiffness k * fz, and lateral capacity d left
// after the longitudinal force: Fy = d sin(C atan(B alpha)), B = k fz / (C d).
double TyreLateral(double alpha, double fz, double k, double shape, double d) {
  const double b = k * fz / (shape * d);
  return d * std::sin(shape * std::atan(b * alpha));
}

}  // namespace

const char* ActionName(int action) {
  switch (action) {
    case kNoop: return "noop";
    case kLeft: return "left";
    case kRight: return "right";
    case kGas: return "gas";
    case kBrake: return "brake";
    default: return "invalid";
  }
}

Controls NextControls(const CarParams& p, const CarState& s, int action) {
  Controls c;
  const double target = action == kLeft ? p.max_steer_rad
                        : action == kRight ? -p.max_steer_rad
                                           : 0.0;
  // Slower steering at speed, as a driver and most racing games do: full
  // lock at 30 m/s would ask for several g.
  const double rate =
      p.steer_rate_rps / (1.0 + std::abs(s.vx_mps) / p.steer_rate_speed_mps);
  c.steer_rad = MoveToward(s.steer_rad, target, rate * kStepSeconds);
  if (action == kGas) {
    c.throttle = std::min(1.0, s.throttle + p.throttle_rise_per_s * kStepSeconds);
  } else if (action == kBrake) {
    c.throttle = 0.0;
  } else {
    c.throttle = std::max(0.0, s.throttle - p.throttle_fall_per_s * kStepSeconds);
  }
  c.brake = action == kBrake
                ? std::min(1.0, s.brake + p.brake_rise_per_s * kStepSeconds)
                : std::max(0.0, s.brake - p.brake_fall_per_s * kStepSeconds);
  return c;
}

void Car::Step(int action, const std::array<bool, 4>& on_grass) {
  const Controls c = NextControls(params_, state_, action);
  state_.steer_rad = c.steer_rad;
  state_.throttle = c.throttle;
  state_.brake = c.brake;
  // Each axle's surface is the mean of its two wheels.
  const double grass_front = 0.5 * (on_grass[kFrontLeft] + on_grass[kFrontRight]);
  const double grass_rear = 0.5 * (on_grass[kRearLeft] + on_grass[kRearRight]);
  const double mu_front =
      params_.grip * (1.0 - grass_front * (1.0 - params_.grass_friction));
  const double mu_rear =
      params_.grip * (1.0 - grass_rear * (1.0 - params_.grass_friction));
  const double rr_road = params_.road_rolling_resistance;
  const double rr_grass = params_.grass_rolling_resistance;
  const double rr_front = rr_road + grass_front * (rr_grass - rr_road);
  const double rr_rear = rr_road + grass_rear * (rr_grass - rr_road);
  const double h = kStepSeconds / params_.substeps;
  for (int i = 0; i < params_.substeps; ++i) {
    Integrate(h, mu_front, mu_rear, rr_front, rr_rear);
  }
}

void Car::Integrate(double h, double mu_front, double mu_rear, double rr_front,
                    double rr_rear) {
  const CarParams& p = params_;
  CarState& s = state_;
  const double m = p.mass_kg;
  const double lf = p.cg_to_front_m;
  const double lr = p.cg_to_rear_m;
  const double wheelbase = lf + lr;
  // Static axle loads (no load transfer).
  const double fz_front = m * kGravity * lr / wheelbase;
  const double fz_rear = m * kGravity * lf / wheelbase;
  const double cap_front = mu_front * fz_front;
  const double cap_rear = mu_rear * fz_rear;
  const double delta = s.steer_rad;

  // Longitudinal tyre forces that act through the friction ellipse: drive
  // and brakes. Drive force is power / speed, split between the axles, and
  // traction control keeps each axle's share below traction_control of its
  // friction: full power at the traction limit would leave no lateral grip
  // and spin the car on every straight.
  const double drive_total = s.throttle * p.engine_power_w / std::max(s.vx_mps, 1.0);
  const double drive_front = std::min(p.drive_front_share * drive_total, p.traction_control * cap_front);
  const double drive_rear =
      std::min((1.0 - p.drive_front_share) * drive_total, p.traction_control * cap_rear);
  const double brake_total = s.brake * p.brake_decel_mps2 * m;
  const double brake_front = std::min(0.6 * brake_total, cap_front);
  const double brake_rear = std::min(0.4 * brake_total, cap_rear);
  const double moving = s.vx_mps > 0.05 ? 1.0 : (s.vx_mps < -0.05 ? -1.0 : 0.0);
  const double fx_front = std::clamp(drive_front - brake_front * moving, -cap_front, cap_front);
  const double fx_rear = std::clamp(drive_rear - brake_rear * moving, -cap_rear, cap_rear);
  const double drive = drive_front + drive_rear;

  // Lateral forces with what friction the longitudinal forces leave; a
  // tenth of the capacity always remains so the formula stays defined.
  const double d_front = std::sqrt(
      std::max(cap_front * cap_front - fx_front * fx_front, 0.01 * cap_front * cap_front));
  const double d_rear = std::sqrt(
      std::max(cap_rear * cap_rear - fx_rear * fx_rear, 0.01 * cap_rear * cap_rear));
  const double vx_eff = std::max(std::abs(s.vx_mps), 1.0);
  const double alpha_front = delta - std::atan2(s.vy_mps + lf * s.yaw_rate_rps, vx_eff);
  const double alpha_rear = -std::atan2(s.vy_mps - lr * s.yaw_rate_rps, vx_eff);
  const double fy_front =
      TyreLateral(alpha_front, fz_front, p.stiffness_front, p.shape, d_front);
  const double fy_rear =
      TyreLateral(alpha_rear, fz_rear, p.stiffness_rear, p.shape, d_rear);

  const double cos_d = std::cos(delta), sin_d = std::sin(delta);
  const double ax =
      (fx_rear + fx_front * cos_d - fy_front * sin_d) / m + s.vy_mps * s.yaw_rate_rps;
  const double ay =
      (fy_rear + fy_front * cos_d + fx_front * sin_d) / m - s.vx_mps * s.yaw_rate_rps;
  const double yaw_accel =
      (lf * (fy_front * cos_d + fx_front * sin_d) - lr * fy_rear) / p.yaw_inertia_kgm2;

  // Below walking speed the slip angles, and so the lateral forces, are
  // artefacts of the vx floor: the kinematic limit keeps only the
  // longitudinal forces (blended by w below).
  const double w = std::clamp((std::abs(s.vx_mps) - 1.5) / 1.5, 0.0, 1.0);
  const double ax_kin = (fx_front + fx_rear) / m;
  double vx = s.vx_mps + (w * ax + (1.0 - w) * ax_kin) * h;
  double vy = s.vy_mps + ay * h;
  double r = s.yaw_rate_rps + yaw_accel * h;

  // Resistances (rolling, aerodynamic) slow the car toward rest but never
  // push it backwards, so they are applied as a bounded step toward 0.
  const double drag_coeff = p.engine_power_w / (p.top_speed_mps * p.top_speed_mps * p.top_speed_mps);
  const double resist = rr_front * fz_front + rr_rear * fz_rear + drag_coeff * vx * vx;
  vx = MoveToward(vx, 0.0, resist / m * h);
  // Brakes hold a stopped car rather than reversing it.
  if (moving == 0.0 && s.brake > 0.0 && drive <= 0.0) vx = 0.0;

  // Kinematic bicycle model below 1.5 m/s, blended up to 3 m/s: at walking
  // speed slip angles are meaningless and the dynamic model is stiff.
  if (w < 1.0) {
    const double r_kin = vx * std::tan(delta) / wheelbase;
    const double vy_kin = r_kin * lr;
    vy = w * vy + (1.0 - w) * vy_kin;
    r = w * r + (1.0 - w) * r_kin;
  }

  s.vx_mps = vx;
  s.vy_mps = vy;
  s.yaw_rate_rps = r;
  s.heading_rad += r * h;
  const double c = std::cos(s.heading_rad), sn = std::sin(s.heading_rad);
  s.x_m += (vx * c - vy * sn) * h;
  s.y_m += (vx * sn + vy * c) * h;
}

std::array<Eigen::Vector2d, 4> Car::WheelPositions() const {
  const double c = std::cos(state_.heading_rad), s = std::sin(state_.heading_rad);
  const Eigen::Vector2d pos(state_.x_m, state_.y_m);
  const Eigen::Vector2d fwd(c, s), left(-s, c);
  const double half_track = 0.5 * params_.track_width_m;
  return {pos + params_.cg_to_front_m * fwd + half_track * left,
          pos + params_.cg_to_front_m * fwd - half_track * left,
          pos - params_.cg_to_rear_m * fwd + half_track * left,
          pos - params_.cg_to_rear_m * fwd - half_track * left};
}

double Car::speed_mps() const { return std::hypot(state_.vx_mps, state_.vy_mps); }

double Car::sideslip_rad() const {
  if (speed_mps() < 1.0) return 0.0;
  return std::atan2(state_.vy_mps, std::abs(state_.vx_mps));
}

}  // namespace metaadapt::sim
