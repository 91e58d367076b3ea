#include "client/sim/car.h"

#include <cmath>

#include <gtest/gtest.h>

namespace metaadapt::sim {
namespace {

constexpr std::array<bool, 4> kRoad = {false, false, false, false};
constexpr std::array<bool, 4> kGrass = {true, true, true, true};

double WrapAngleForTest(double a) { return std::atan2(std::sin(a), std::cos(a)); }

Car MovingCar(double speed) {
  Car car{CarParams()};
  CarState s;
  s.vx_mps = speed;
  car.set_state(s);
  return car;
}

void Drive(Car& car, int action, int steps, const std::array<bool, 4>& surface = kRoad) {
  for (int i = 0; i < steps; ++i) car.Step(action, surface);
}

TEST(CarTest, GasAcceleratesFromRestAlongHeading) {
  Car car{CarParams()};
  Drive(car, kGas, 150);  // 3 s
  EXPECT_GT(car.state().vx_mps, 15.0);
  EXPECT_LT(car.state().vx_mps, 40.0);
  EXPECT_GT(car.state().x_m, 20.0);
  EXPECT_NEAR(car.state().y_m, 0.0, 1e-9);
  EXPECT_NEAR(car.state().throttle, 1.0, 1e-12);
}

TEST(CarTest, TopSpeedIsBoundedByDrag) {
  Car car{CarParams()};
  Drive(car, kGas, 50 * 60);
  EXPECT_LT(car.state().vx_mps, car.params().top_speed_mps);
  EXPECT_GT(car.state().vx_mps, 0.8 * car.params().top_speed_mps);
}

TEST(CarTest, BrakeStopsWithoutReversing) {
  Car car = MovingCar(20.0);
  Drive(car, kBrake, 60);
  EXPECT_LT(car.state().vx_mps, 10.0);
  Drive(car, kBrake, 200);
  EXPECT_EQ(car.state().vx_mps, 0.0);
  EXPECT_LT(car.state().x_m, 40.0);  // ~20^2 / (2 * 10) plus the brake ramp
}

TEST(CarTest, GrassSlowsTheCarMoreThanRoad) {
  Car road = MovingCar(20.0);
  Car grass = MovingCar(20.0);
  Drive(road, kNoop, 100, kRoad);
  Drive(grass, kNoop, 100, kGrass);
  EXPECT_LT(grass.state().vx_mps, road.state().vx_mps - 3.0);
  // And full throttle on grass accelerates less.
  Car road_gas{CarParams()}, grass_gas{CarParams()};
  Drive(road_gas, kGas, 100, kRoad);
  Drive(grass_gas, kGas, 100, kGrass);
  EXPECT_LT(grass_gas.state().vx_mps, 0.8 * road_gas.state().vx_mps);
}

TEST(CarTest, LeftTurnsLeftRightTurnsRight) {
  Car left = MovingCar(10.0), right = MovingCar(10.0);
  Drive(left, kLeft, 25);
  Drive(right, kRight, 25);
  EXPECT_GT(left.state().yaw_rate_rps, 0.2);
  EXPECT_GT(left.state().y_m, 0.5);
  EXPECT_LT(right.state().yaw_rate_rps, -0.2);
  EXPECT_LT(right.state().y_m, -0.5);
  // Releasing the key lets the wheels return to centre.
  Drive(left, kNoop, 25);
  EXPECT_NEAR(left.state().steer_rad, 0.0, 1e-12);
}

// Course angle: direction of the velocity in the world frame.
double Course(const CarState& s) { return s.heading_rad + std::atan2(s.vy_mps, s.vx_mps); }

TEST(CarTest, SlowCorneringFollowsKinematicRadiusFastCorneringSlides) {
  // Hold a steering angle (placed before every step; Step then lets the
  // wheels return by one quantum, so the angle integrated is the state's).
  // At low speed the path curvature is the kinematic tan(delta) / L; far
  // above sqrt(mu g R) the tyres saturate: the body slides and the car's
  // acceleration stays within the friction limit mu g.
  const CarParams p;
  struct Result {
    double path_curvature, kinematic, max_sideslip, max_accel;
  };
  auto hold = [&](double speed, double delta) {
    Car car{p};
    CarState s;
    s.vx_mps = speed;
    car.set_state(s);
    Result r{0.0, 0.0, 0.0, 0.0};
    for (int i = 0; i < 100; ++i) {
      CarState cs = car.state();
      cs.steer_rad = delta;
      cs.throttle = 0.3;
      car.set_state(cs);
      const CarState before = car.state();
      car.Step(kGas, kRoad);
      const CarState& after = car.state();
      const Eigen::Vector2d v0(before.vx_mps * std::cos(before.heading_rad) -
                                   before.vy_mps * std::sin(before.heading_rad),
                               before.vx_mps * std::sin(before.heading_rad) +
                                   before.vy_mps * std::cos(before.heading_rad));
      const Eigen::Vector2d v1(after.vx_mps * std::cos(after.heading_rad) -
                                   after.vy_mps * std::sin(after.heading_rad),
                               after.vx_mps * std::sin(after.heading_rad) +
                                   after.vy_mps * std::cos(after.heading_rad));
      r.max_accel = std::max(r.max_accel, (v1 - v0).norm() / kStepSeconds);
      r.max_sideslip = std::max(r.max_sideslip, std::abs(car.sideslip_rad()));
      if (i == 99) {
        r.path_curvature = WrapAngleForTest(Course(after) - Course(before)) /
                           (car.speed_mps() * kStepSeconds);
        r.kinematic = std::tan(after.steer_rad) / p.wheelbase_m();
      }
    }
    return r;
  };
  const Result slow = hold(6.0, 0.15);
  EXPECT_NEAR(slow.path_curvature, slow.kinematic, 0.15 * slow.kinematic);
  EXPECT_LT(slow.max_sideslip, 0.1);

  const Result fast = hold(30.0, 0.15);
  EXPECT_GT(fast.max_sideslip, 0.15) << "at 30 m/s the tyres should lose grip";
  EXPECT_LT(fast.max_accel, 1.02 * p.grip * kGravity + 1.0) << "beyond the friction limit";
}

TEST(CarTest, NextControlsMatchesStep) {
  Car car = MovingCar(12.0);
  for (int action : {kLeft, kLeft, kGas, kRight, kBrake, kNoop}) {
    const Controls c = NextControls(car.params(), car.state(), action);
    car.Step(action, kRoad);
    EXPECT_EQ(c.steer_rad, car.state().steer_rad);
    EXPECT_EQ(c.throttle, car.state().throttle);
    EXPECT_EQ(c.brake, car.state().brake);
  }
}

}  // namespace
}  // namespace metaadapt::sim
