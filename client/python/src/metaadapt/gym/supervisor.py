"""The override supervisor: the expert takes control in a vulnerable state.

A port of client/sim/overrides.{h,cc} (same options, defaults, reasons and
event protocol), on the CarRacing true state of env.py (PAPER.md section 5:
the number of overrides is the primary measure).

Vulnerable (checked in this order; the first that holds is the reason):
  "heading_error"   |heading error| > max_heading_error
  "off_centreline"  |lateral offset| > max_lateral_fraction * half width
  "on_grass"        >= grass_wheels wheels on grass for grass_steps
                    consecutive steps
  "stalled"         speed < stall_speed for stall_steps consecutive steps
                    (an agent that will not drive)
Safe: |heading error| <= safe_heading_error, |lateral offset| <=
safe_lateral_fraction * half width, no wheel on grass, and speed >=
safe_min_speed. The bands between vulnerable and safe are hysteresis, so
control does not flicker at a threshold.

CarRacing's quantities: the heading error and lateral offset are measured
against the track's centreline (env.Centreline), the half width is
CarRacing's TRACK_WIDTH (6.67 world units, about metres: the car is about
5 units long), and a wheel is on grass when it touches no road tile (its
Box2D `tiles` set is empty). Speeds are world units per second; the sim's
m/s thresholds carry over unchanged because the two cars are of a size.

Protocol per step k, with the state s_k the agent is about to act in:
update(k, s_k) -> who controls step k. A takeover that starts at k emits
START(k) (step k is the expert's); one that ends at k emits END(k) (step k
is the agent's again) after the car has been safe at safe_steps
consecutive expert steps. finish(n) at the end of an n-step episode emits
END(n) if the expert still has control. So events alternate START, END,
..., each START's index is below its END's, and expert_in_control holds
exactly on the steps of [START, END).

Not thread-safe; one per episode stream.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from metaadapt.gym.env import ROAD_HALF_WIDTH, TrueState

OverrideKind = Literal["START", "END"]


@dataclasses.dataclass(frozen=True)
class SupervisorOptions:
    """Thresholds, as client/sim/overrides.h SupervisorOptions."""

    max_heading_error: float = 0.8  # rad
    max_lateral_fraction: float = 0.9
    grass_wheels: int = 2
    grass_steps: int = 5
    stall_speed: float = 1.0  # units/s
    stall_steps: int = 150
    safe_heading_error: float = 0.3  # rad
    safe_lateral_fraction: float = 0.5
    safe_min_speed: float = 5.0  # units/s
    # Consecutive safe steps under the expert before the agent gets control
    # back (0.4 s).
    safe_steps: int = 20


@dataclasses.dataclass(frozen=True)
class OverrideEvent:
    """A change of hands at step_index (see the protocol in the module doc)."""

    kind: OverrideKind
    step_index: int
    # START: "heading_error", "off_centreline", "on_grass" or "stalled".
    # END: "recovered", or "episode_end" if the episode ended first.
    reason: str


@dataclasses.dataclass(frozen=True)
class Decision:
    expert_in_control: bool
    # Set when control changes hands at this step.
    event: OverrideEvent | None = None


class Supervisor:
    """Decides, step by step, whether the agent or the expert drives."""

    def __init__(self, options: SupervisorOptions = SupervisorOptions(), road_half_width: float = ROAD_HALF_WIDTH):
        self.options = options
        self.half_width = road_half_width
        self.reset()

    def reset(self) -> None:
        """Starts a new episode (no takeover, counters cleared)."""
        self.expert_in_control = False
        # Takeovers started this episode.
        self.override_count = 0
        # Consecutive steps on grass, stalled, and safe under the expert,
        # counting the current state.
        self._grass_run = 0
        self._stall_run = 0
        self._safe_run = 0

    def is_safe(self, s: TrueState) -> bool:
        o = self.options
        return (
            abs(s.heading_error) <= o.safe_heading_error
            and abs(s.lateral_offset) <= o.safe_lateral_fraction * self.half_width
            and s.wheels_on_grass == 0
            and s.speed >= o.safe_min_speed
        )

    def _vulnerable_reason(self, s: TrueState) -> str:
        o = self.options
        if abs(s.heading_error) > o.max_heading_error:
            return "heading_error"
        if abs(s.lateral_offset) > o.max_lateral_fraction * self.half_width:
            return "off_centreline"
        if self._grass_run >= o.grass_steps:
            return "on_grass"
        if self._stall_run >= o.stall_steps:
            return "stalled"
        return ""

    def update(self, step: int, s: TrueState) -> Decision:
        """Who controls step `step`, from the state before it. Steps go 0, 1, 2, ..."""
        o = self.options
        self._grass_run = self._grass_run + 1 if s.wheels_on_grass >= o.grass_wheels else 0
        self._stall_run = self._stall_run + 1 if s.speed < o.stall_speed else 0
        event = None
        if not self.expert_in_control:
            reason = self._vulnerable_reason(s)
            if reason:
                self.expert_in_control = True
                self._safe_run = 0
                self.override_count += 1
                event = OverrideEvent("START", step, reason)
        elif self.is_safe(s):
            # _safe_run counts the expert's safe steps before this one;
            # control returns once safe_steps of them are behind us and this
            # state is safe.
            if self._safe_run >= o.safe_steps:
                self.expert_in_control = False
                self._grass_run = 0
                self._stall_run = 0
                event = OverrideEvent("END", step, "recovered")
            else:
                self._safe_run += 1
        else:
            self._safe_run = 0
        return Decision(self.expert_in_control, event)

    def finish(self, step_count: int) -> OverrideEvent | None:
        """Ends the episode: END(step_count, "episode_end") if a takeover still runs."""
        if not self.expert_in_control:
            return None
        self.expert_in_control = False
        return OverrideEvent("END", step_count, "episode_end")
