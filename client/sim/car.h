// Top-down car physics: a dynamic bicycle model with a friction limit.
//
// State (world frame x east, y north; body frame x forward, y left):
//   position (x, y) m, heading psi rad, body velocity (vx, vy) m/s, yaw rate
//   r rad/s, and the driver controls: steering angle delta rad, throttle and
//   brake in [0, 1].
// Forces: each axle's tyre gives a longitudinal force Fx (all-wheel drive
// with traction control, brakes) and a lateral force from the
// simplified Pacejka magic formula
//   Fy = D sin(C atan(B alpha)),  B C D = k * Fz (cornering stiffness),
// where alpha is the axle's slip angle (front: delta - atan((vy + lf r) / vx),
// rear: -atan((vy - lr r) / vx)) and D the friction left over by Fx on the
// friction ellipse, D = sqrt((mu Fz)^2 - Fx^2). Past the peak slip the
// force falls off to about 0.85 D: a car cornering faster than
// sqrt(mu g R) slides wide (understeer) or spins (oversteer). Grass scales
// mu by grass_friction and adds rolling resistance, per axle. Aerodynamic
// drag c v^2 with c chosen so that engine power is absorbed at top speed.
// Below 3 m/s the velocity state blends into the kinematic bicycle model,
// where slip angles are undefined.
//
// Controls (one of the 5 discrete actions per 20 ms step, as in CarRacing):
// left / right turn the wheels toward full lock at a rate that falls with
// speed, and every other action lets them return toward centre at that
// rate; gas raises the throttle, anything else lets it fall; brake raises
// the brake and cuts the throttle. Controls update once per step, then the
// dynamics integrate in `substeps` semi-implicit Euler substeps.
//
// Thread safety: Car is a value type, not synchronised.
#ifndef METAADAPT_CLIENT_SIM_CAR_H_
#define METAADAPT_CLIENT_SIM_CAR_H_

#include <array>

#include <Eigen/Core>

namespace metaadapt::sim {

// The 5 discrete actions (A = 5, PAPER.md section 1).
enum Action : int {
  kNoop = 0,
  kLeft = 1,
  kRight = 2,
  kGas = 3,
  kBrake = 4,
};
inline constexpr int kNumActions = 5;
// "noop", "left", "right", "gas", "brake"; "invalid" otherwise.
const char* ActionName(int action);

// 50 steps per second, as CarRacing.
inline constexpr double kStepSeconds = 0.02;
inline constexpr double kGravity = 9.81;

struct CarParams {
  // Body.
  double mass_kg = 1100.0;
  double yaw_inertia_kgm2 = 1700.0;
  // Centre of mass to front and rear axle, m.
  double cg_to_front_m = 1.2;
  double cg_to_rear_m = 1.5;
  // Drawn outline and wheel positions (track width), m.
  double length_m = 4.6;
  double width_m = 2.0;
  double track_width_m = 1.7;
  // Tyres: road friction mu, cornering stiffness per unit load (1/rad; the
  // front a little softer, for a stable, slightly understeering car) and the
  // magic formula's shape factor C.
  double grip = 1.6;
  double stiffness_front = 24.0;
  double stiffness_rear = 28.0;
  double shape = 1.35;
  // Surface: friction on grass as a fraction of the road's, and
  // rolling-resistance coefficients.
  double grass_friction = 0.45;
  double road_rolling_resistance = 0.015;
  double grass_rolling_resistance = 0.25;
  // Power train and brakes. Engine force is power / speed at full throttle,
  // drive_front_share of it on the front axle, each axle's share limited to
  // traction_control times its friction (traction control). Brake force at full brake is
  // brake_decel * mass, 60 % front, each axle limited to its friction (ABS).
  double engine_power_w = 150e3;
  double drive_front_share = 0.5;
  double traction_control = 0.7;
  double top_speed_mps = 50.0;
  double brake_decel_mps2 = 10.0;
  // Steering: full lock, and the rate toward the target at standstill,
  // falling as rate / (1 + v / steer_rate_speed_mps).
  double max_steer_rad = 0.42;
  double steer_rate_rps = 2.4;
  double steer_rate_speed_mps = 18.0;
  // Throttle and brake rates, 1/s.
  double throttle_rise_per_s = 6.0;
  double throttle_fall_per_s = 3.0;
  double brake_rise_per_s = 10.0;
  double brake_fall_per_s = 10.0;
  int substeps = 5;

  double wheelbase_m() const { return cg_to_front_m + cg_to_rear_m; }
};

struct CarState {
  double x_m = 0.0;
  double y_m = 0.0;
  double heading_rad = 0.0;
  double vx_mps = 0.0;
  double vy_mps = 0.0;
  double yaw_rate_rps = 0.0;
  double steer_rad = 0.0;
  double throttle = 0.0;
  double brake = 0.0;
};

// The controls after one step of `action` from `state`: what Car::Step sets
// before integrating. Exposed so that the expert can plan exactly.
struct Controls {
  double steer_rad = 0.0;
  double throttle = 0.0;
  double brake = 0.0;
};
Controls NextControls(const CarParams& params, const CarState& state, int action);

// Wheel order for positions and surfaces.
enum Wheel : int { kFrontLeft = 0, kFrontRight = 1, kRearLeft = 2, kRearRight = 3 };

class Car {
 public:
  explicit Car(const CarParams& params) : params_(params) {}

  const CarParams& params() const { return params_; }
  const CarState& state() const { return state_; }
  void set_state(const CarState& state) { state_ = state; }

  // Advances one step of kStepSeconds under `action` (an Action; others
  // act as kNoop). on_grass[w] says whether wheel w is on grass now; the
  // surface is held for the step (the car moves at most ~1.2 m in it).
  void Step(int action, const std::array<bool, 4>& on_grass);

  // World positions of the four wheel contact points.
  std::array<Eigen::Vector2d, 4> WheelPositions() const;
  double speed_mps() const;
  // Body sideslip angle atan2(vy, vx), rad; 0 below 1 m/s.
  double sideslip_rad() const;

 private:
  void Integrate(double h, double mu_front, double mu_rear, double rr_front,
                 double rr_rear);

  CarParams params_;
  CarState state_;
};

}  // namespace metaadapt::sim

#endif  // METAADAPT_CLIENT_SIM_CAR_H_
