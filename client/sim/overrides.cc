#include "client/sim/overrides.h"

#include <cmath>

namespace metaadapt::sim {

const char* OverrideKindName(OverrideEvent::Kind kind) {
  return kind == OverrideEvent::Kind::kStart ? "START" : "END";
}

Supervisor::Supervisor(const SupervisorOptions& options, double road_half_width_m)
    : options_(options), half_width_m_(road_half_width_m) {}

void Supervisor::Reset() {
  in_control_ = false;
  override_count_ = 0;
  grass_run_ = 0;
  stall_run_ = 0;
  safe_run_ = 0;
}

std::string Supervisor::VulnerableReason(const TrueState& s) const {
  if (std::abs(s.heading_error_rad) > options_.max_heading_error_rad) return "heading_error";
  if (std::abs(s.lateral_offset_m) > options_.max_lateral_fraction * half_width_m_) {
    return "off_centreline";
  }
  if (grass_run_ >= options_.grass_steps) return "on_grass";
  if (stall_run_ >= options_.stall_steps) return "stalled";
  return "";
}

bool Supervisor::IsSafe(const TrueState& s) const {
  return std::abs(s.heading_error_rad) <= options_.safe_heading_error_rad &&
         std::abs(s.lateral_offset_m) <= options_.safe_lateral_fraction * half_width_m_ &&
         s.wheels_on_grass == 0 && s.speed_mps >= options_.safe_min_speed_mps;
}

Supervisor::Decision Supervisor::Update(int64_t step, const TrueState& s) {
  grass_run_ = s.wheels_on_grass >= options_.grass_wheels ? grass_run_ + 1 : 0;
  stall_run_ = s.speed_mps < options_.stall_speed_mps ? stall_run_ + 1 : 0;
  Decision d;
  if (!in_control_) {
    std::string reason = VulnerableReason(s);
    if (!reason.empty()) {
      in_control_ = true;
      safe_run_ = 0;
      ++override_count_;
      d.event = OverrideEvent{OverrideEvent::Kind::kStart, step, std::move(reason)};
    }
  } else {
    // safe_run_ counts the expert's safe steps before this one; control
    // returns once safe_steps of them are behind us and this state is safe.
    if (IsSafe(s)) {
      if (safe_run_ >= options_.safe_steps) {
        in_control_ = false;
        grass_run_ = 0;
        stall_run_ = 0;
        d.event = OverrideEvent{OverrideEvent::Kind::kEnd, step, "recovered"};
      } else {
        ++safe_run_;
      }
    } else {
      safe_run_ = 0;
    }
  }
  d.expert_in_control = in_control_;
  return d;
}

std::optional<OverrideEvent> Supervisor::Finish(int64_t step_count) {
  if (!in_control_) return std::nullopt;
  in_control_ = false;
  return OverrideEvent{OverrideEvent::Kind::kEnd, step_count, "episode_end"};
}

}  // namespace metaadapt::sim
