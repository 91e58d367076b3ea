// CarRacingEnv: one car on one procedural track of a task, stepped at 50 Hz.
//
// Episode (as gym's CarRacing): Reset(seed) draws the track (track.h) from
// the seed mixed with the task's salt and puts the car at rest on tile 0,
// facing along the track. Each Step(action), action in [0, 5) (car.h:
// noop, left, right, gas, brake), moves the car 20 ms and returns
//   reward = 1000 / N for each tile visited for the first time
//            - 0.1 per step (- 100 more if the car leaves the playfield),
// N the track's tile count. A tile is visited when the car's centre is on
// it (within the road's half width plus kerb of the centreline). The episode
// ends after max_steps (1000) steps, when the lap is complete (the car is
// back on tile 0 having visited at least 95 % of the tiles), or when the car
// leaves the square playfield.
//
// Every step renders the 96 x 96 camera frame and makes the 64 x 64
// observation (render.h); on a test task (observation_noise_sigma > 0) the
// observation then carries Gaussian noise from a stream seeded by the
// episode seed, so a seed reproduces the episode's frames bit for bit.
//
// The true state (TrueState) is exposed for the privileged expert, the
// override supervisor and tests; agents should see only the observation.
//
// Ownership: the env owns its track, car, renderer and image buffers;
// references returned by accessors stay valid until the next Reset (frame
// and observation: until the next Step). Thread safety: not thread-safe;
// use one env per thread. Distinct envs share nothing.
#ifndef METAADAPT_CLIENT_SIM_ENV_H_
#define METAADAPT_CLIENT_SIM_ENV_H_

#include <cstdint>
#include <memory>
#include <optional>

#include <opencv2/core.hpp>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "client/sim/car.h"
#include "client/sim/random.h"
#include "client/sim/render.h"
#include "client/sim/tasks.h"
#include "client/sim/track.h"

namespace metaadapt::sim {

// The simulator's ground truth at the current step (after the last Step).
struct TrueState {
  // Steps taken in this episode (0 right after Reset).
  int64_t step = 0;
  // Pose: world position (m) and heading (rad, counter-clockwise from +x).
  double x_m = 0.0;
  double y_m = 0.0;
  double heading_rad = 0.0;
  // Body-frame velocity (forward, left), m/s; |velocity|; yaw rate, rad/s;
  // sideslip atan2(vy, |vx|), rad.
  double vx_mps = 0.0;
  double vy_mps = 0.0;
  double speed_mps = 0.0;
  double yaw_rate_rps = 0.0;
  double sideslip_rad = 0.0;
  // Controls: steering angle (rad, + left), throttle and brake in [0, 1].
  double steer_rad = 0.0;
  double throttle = 0.0;
  double brake = 0.0;
  // Relation to the centreline (track.h TrackProjection): nearest segment,
  // arc length s of the nearest point (m), s / track length, signed lateral
  // offset (m, + left), heading error = heading - centreline heading
  // wrapped to (-pi, pi].
  int segment = 0;
  double progress_m = 0.0;
  double progress_fraction = 0.0;
  double lateral_offset_m = 0.0;
  double heading_error_rad = 0.0;
  // Wheels whose contact point is off the road surface (0 to 4), and
  // whether any is.
  int wheels_on_grass = 0;
  bool on_grass = false;
  // Tiles visited so far and the track's tile count N.
  int tiles_visited = 0;
  int tile_count = 0;
  // Whether the car is inside the playfield.
  bool in_playfield = true;
};

enum class Termination {
  kNone = 0,
  kTimeLimit,
  kLapComplete,
  kOffPlayfield,
};
const char* TerminationName(Termination t);

struct StepResult {
  double reward = 0.0;
  bool done = false;
  Termination termination = Termination::kNone;
};

struct EnvOptions {
  // Episode length limit (gym: 1000 steps = 20 s).
  int max_steps = 1000;
  // Fraction of tiles visited that, back on tile 0, completes the lap.
  double lap_complete_fraction = 0.95;
  // Reward on leaving the playfield (gym: -100).
  double off_playfield_reward = -100.0;
  // Render and make observations each step. Off: physics and rewards only,
  // for fast evaluation of the expert; frame() and observation() are then
  // those of Reset.
  bool render = true;
  ViewParams view;
};

class CarRacingEnv {
 public:
  // INVALID_ARGUMENT if the options are out of range. The env is ready for
  // Reset; calling Step before the first Reset is FAILED_PRECONDITION.
  static absl::StatusOr<std::unique_ptr<CarRacingEnv>> Create(
      const TaskSpec& task, const EnvOptions& options = {});

  CarRacingEnv(const CarRacingEnv&) = delete;
  CarRacingEnv& operator=(const CarRacingEnv&) = delete;

  // Starts an episode on the track of `seed` (mixed with the task's salt),
  // car at rest at the start of tile 0. Errors only if no valid track can
  // be drawn (RESOURCE_EXHAUSTED).
  absl::Status Reset(uint64_t seed);
  // As Reset, then places the car in `car` instead (tests, tools,
  // curricula). Tiles under the car are not marked visited until a Step.
  absl::Status ResetWithCarState(uint64_t seed, const CarState& car);

  // Applies `action` for one step. INVALID_ARGUMENT if action is not in
  // [0, 5); FAILED_PRECONDITION if no episode is running (before Reset or
  // after done).
  absl::StatusOr<StepResult> Step(int action);

  const TaskSpec& task() const { return task_; }
  const EnvOptions& options() const { return options_; }
  // The episode's seed as given to Reset.
  uint64_t seed() const { return seed_; }
  // Episodes started so far (1 after the first Reset).
  int64_t episode_count() const { return episode_count_; }
  bool done() const { return done_; }
  Termination termination() const { return termination_; }
  double episode_reward() const { return episode_reward_; }

  const TrueState& state() const { return state_; }
  const Track& track() const { return *track_; }
  const Car& car() const { return car_; }
  const CarParams& car_params() const { return task_.car; }
  // The 96 x 96 RGB frame and the 64 x 64 observation of the current state.
  const cv::Mat& frame() const { return frame_; }
  const Observation64& observation() const { return observation_; }
  // visited()[i]: tile i has been visited this episode.
  const std::vector<uint8_t>& visited() const { return visited_; }

 private:
  CarRacingEnv(const TaskSpec& task, const EnvOptions& options);
  // Recomputes state_ from the car and the track; marks tiles visited and
  // returns the tile reward earned.
  double UpdateState(bool mark_tiles);
  void RenderCurrent();

  TaskSpec task_;
  EnvOptions options_;
  std::optional<Track> track_;
  Car car_;
  Renderer renderer_;
  GaussianNoise noise_;
  cv::Mat frame_;
  Observation64 observation_;
  std::vector<uint8_t> visited_;
  TrueState state_;
  uint64_t seed_ = 0;
  int64_t episode_count_ = 0;
  bool running_ = false;
  bool done_ = false;
  Termination termination_ = Termination::kNone;
  double episode_reward_ = 0.0;
  // The tile the car was on at the previous step (lap detection).
  int last_segment_ = 0;
  std::array<bool, 4> wheel_on_grass_{};
};

}  // namespace metaadapt::sim

#endif  // METAADAPT_CLIENT_SIM_ENV_H_
