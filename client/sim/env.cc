#include "client/sim/env.h"

#include <cmath>
#include <utility>

#include "absl/strings/str_format.h"

namespace metaadapt::sim {
namespace {

// Where on tile 0 the car starts, m from point 0: inside the tile, so the
// lap ends when the car comes back onto it from tile N-1.
constexpr double kStartS = 1.0;
// Salt of the observation-noise stream, distinct from the track's.
constexpr uint64_t kNoiseSalt = 0x6f62732d6e6f6973ULL;

}  // namespace

const char* TerminationName(Termination t) {
  switch (t) {
    case Termination::kNone: return "running";
    case Termination::kTimeLimit: return "time_limit";
    case Termination::kLapComplete: return "lap_complete";
    case Termination::kOffPlayfield: return "off_playfield";
  }
  return "unknown";
}

CarRacingEnv::CarRacingEnv(const TaskSpec& task, const EnvOptions& options)
    : task_(task),
      options_(options),
      car_(task.car),
      renderer_(task.theme, options.view),
      noise_(task.observation_noise_sigma, 0) {
  // Touch the image buffers once here, not in the first steps.
  frame_ = cv::Mat::zeros(kFrameSize, kFrameSize, CV_8UC3);
  observation_.rgb = cv::Mat::zeros(kObservationSize, kObservationSize, CV_8UC3);
}

absl::StatusOr<std::unique_ptr<CarRacingEnv>> CarRacingEnv::Create(
    const TaskSpec& task, const EnvOptions& options) {
  if (options.max_steps < 1) return absl::InvalidArgumentError("max_steps must be >= 1");
  if (!(options.lap_complete_fraction > 0.0 && options.lap_complete_fraction <= 1.0)) {
    return absl::InvalidArgumentError("lap_complete_fraction must be in (0, 1]");
  }
  if (!(options.view.pixels_per_m > 0.0) || !(options.view.grass_patch_m > 0.0)) {
    return absl::InvalidArgumentError("view scales must be positive");
  }
  if (absl::Status st = ValidateTrackParams(task.track); !st.ok()) return st;
  return std::unique_ptr<CarRacingEnv>(new CarRacingEnv(task, options));
}

absl::Status CarRacingEnv::Reset(uint64_t seed) {
  const uint64_t track_seed = MixSeed(task_.seed_salt, seed);
  absl::StatusOr<Track> track = Track::Generate(task_.track, track_seed);
  if (!track.ok()) return track.status();
  // Drop the renderer's pointer into the old track before replacing it.
  renderer_.SetTrack(nullptr, 0);
  track_ = *std::move(track);
  renderer_.SetTrack(&*track_, track_seed);
  noise_.Reseed(MixSeed(track_seed, kNoiseSalt));
  seed_ = seed;
  ++episode_count_;
  running_ = true;
  done_ = false;
  termination_ = Termination::kNone;
  episode_reward_ = 0.0;
  visited_.assign(track_->tile_count(), 0);

  CarState start;
  const Vec2 p = track_->PointAt(kStartS);
  start.x_m = p.x();
  start.y_m = p.y();
  start.heading_rad = track_->HeadingAt(kStartS);
  car_.set_state(start);
  state_ = TrueState();
  last_segment_ = 0;
  UpdateState(/*mark_tiles=*/false);
  last_segment_ = state_.segment;
  RenderCurrent();
  return absl::OkStatus();
}

absl::Status CarRacingEnv::ResetWithCarState(uint64_t seed, const CarState& car) {
  if (absl::Status st = Reset(seed); !st.ok()) return st;
  car_.set_state(car);
  state_.segment = -1;  // no hint: the car may be anywhere
  UpdateState(/*mark_tiles=*/false);
  last_segment_ = state_.segment;
  RenderCurrent();
  return absl::OkStatus();
}

double CarRacingEnv::UpdateState(bool mark_tiles) {
  const Track& track = *track_;
  const CarState& cs = car_.state();
  const TrackProjection proj = track.Project(Vec2(cs.x_m, cs.y_m), state_.segment);
  state_.x_m = cs.x_m;
  state_.y_m = cs.y_m;
  state_.heading_rad = WrapAngle(cs.heading_rad);
  state_.vx_mps = cs.vx_mps;
  state_.vy_mps = cs.vy_mps;
  state_.speed_mps = car_.speed_mps();
  state_.yaw_rate_rps = cs.yaw_rate_rps;
  state_.sideslip_rad = car_.sideslip_rad();
  state_.steer_rad = cs.steer_rad;
  state_.throttle = cs.throttle;
  state_.brake = cs.brake;
  state_.segment = proj.segment;
  state_.progress_m = proj.s_m;
  state_.progress_fraction = proj.s_m / track.length_m();
  state_.lateral_offset_m = proj.lateral_m;
  state_.heading_error_rad = WrapAngle(cs.heading_rad - proj.heading_rad);
  state_.tile_count = track.tile_count();
  const double half = track.playfield_half_m();
  state_.in_playfield = std::abs(cs.x_m) <= half && std::abs(cs.y_m) <= half;

  // The road surface includes kerbs; beyond them is grass.
  const double hw = track.half_width_m();
  const double kerb = track.params().kerb_width_m;
  auto on_road = [&](const TrackProjection& q) {
    const int side = track.kerb_side()[q.segment];
    const double limit = hw + ((side != 0 && side * q.lateral_m > 0.0) ? kerb : 0.0);
    return std::abs(q.lateral_m) <= limit;
  };
  const std::array<Eigen::Vector2d, 4> wheels = car_.WheelPositions();
  int grass = 0;
  for (int w = 0; w < 4; ++w) {
    wheel_on_grass_[w] = !on_road(track.Project(wheels[w], proj.segment));
    grass += wheel_on_grass_[w];
  }
  state_.wheels_on_grass = grass;
  state_.on_grass = grass > 0;

  double reward = 0.0;
  if (mark_tiles && on_road(proj) && !visited_[proj.segment]) {
    visited_[proj.segment] = 1;
    ++state_.tiles_visited;
    reward = 1000.0 / track.tile_count();
  }
  return reward;
}

absl::StatusOr<StepResult> CarRacingEnv::Step(int action) {
  if (action < 0 || action >= kNumActions) {
    return absl::InvalidArgumentError(
        absl::StrFormat("action %d is not in [0, %d)", action, kNumActions));
  }
  if (!running_) {
    return absl::FailedPreconditionError(
        done_ ? "the episode is over; call Reset" : "no episode; call Reset first");
  }
  car_.Step(action, wheel_on_grass_);
  ++state_.step;
  StepResult result;
  result.reward = UpdateState(/*mark_tiles=*/true) - 0.1;

  const int n = track_->tile_count();
  const bool entered_start = state_.segment == 0 && last_segment_ != 0;
  last_segment_ = state_.segment;
  if (state_.tiles_visited == n ||
      (entered_start && state_.tiles_visited >= options_.lap_complete_fraction * n)) {
    result.termination = Termination::kLapComplete;
  } else if (!state_.in_playfield) {
    result.reward += options_.off_playfield_reward;
    result.termination = Termination::kOffPlayfield;
  } else if (state_.step >= options_.max_steps) {
    result.termination = Termination::kTimeLimit;
  }
  result.done = result.termination != Termination::kNone;
  episode_reward_ += result.reward;
  if (result.done) {
    running_ = false;
    done_ = true;
    termination_ = result.termination;
  }
  if (options_.render) RenderCurrent();
  return result;
}

void CarRacingEnv::RenderCurrent() {
  Indicators ind;
  ind.speed_mps = state_.speed_mps;
  ind.throttle = state_.throttle;
  ind.brake = state_.brake;
  ind.steer_fraction = state_.steer_rad / task_.car.max_steer_rad;
  ind.yaw_rate_rps = state_.yaw_rate_rps;
  renderer_.Render(car_.state(), task_.car, ind, frame_);
  MakeObservation(frame_, observation_);
  noise_.AddTo(observation_.rgb);
}

}  // namespace metaadapt::sim
