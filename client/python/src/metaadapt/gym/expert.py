"""The privileged expert for CarRacing-v3: drives from the true state, not pixels.

A port of client/sim/expert.{h,cc} to CarRacing's car and its five discrete
actions (server numbering, env.py):

Steering is pure pursuit (Coulter 1992): aim the rear axle at the
centreline's point a speed-dependent lookahead Ld ahead, which asks for
the steering angle delta* = atan(2 L sin(alpha) / Ld), alpha the bearing of
that point from the car's heading and L the wheelbase.

Speed is curvature-aware: per centreline point i the corner speed
v_i = sqrt(a_lat / |kappa_i|), kappa the sharpest curvature within a few
points, then a backward pass around the loop, v_i = min(v_i,
sqrt(v_{i+1}^2 + 2 a_brake ds)), so the car can brake in time for every
bend. The target speed is the profile's minimum over the next
reaction_time_s of travel.

CarRacing's controls (car_dynamics.py) shape the action choice. A discrete
step sets one control and releases the others: left / right turn the front
wheels toward full lock (0.4 rad) at up to 3 rad/s, i.e. 0.06 rad a step,
and every other action turns them back toward straight as fast; gas ramps
the rear wheels' throttle by 0.1 a step up to 0.2 and any other action cuts
it at once; brake 0.8 slows the wheels by 12 rad/s a step. So, by priority:
brake if far too fast; else steer (left / right) if letting the wheels
return toward straight would leave them more than one steering quantum off
delta*; else gas if below the target speed and not sliding; else brake if
above it by the margin; else noop. Recovery: off the road or pointing away
from the track, the target drops to recovery_speed.

What differs from the sim's expert, and why: CarRacing's car is
power-limited (the discrete gas is a 0.2 throttle, and the four wheels'
spin holds about three times the hull's kinetic energy, so the car gains
speed slowly: 0 to 50 units/s in about 2.5 s, 50 to 70 in 2.4 s more),
while a lap in CarRacing-v3's 1000 steps needs 45 to 60 units/s on
average. Speed lost is dear, so the expert brakes late (brake_margin),
corners near the tyres' limit (lateral_accel; they hold about 220 units/s^2
on the road) and recovers at a brisk recovery_speed. The sim expert's
racing line (toward the inside of bends) was tried and made laps slower
here: CarRacing's road is narrow for its car and the line's extra steering
costs throttle steps.

Labels depend only on the state and the track, not on history, so the
expert labels any state the same way wherever the agent drove it (DAgger).

Units: world units (about metres, env.py) and seconds. The defaults were
tuned on the shipped task file's demonstration and trial seeds (tile
fractions: `python -m metaadapt.gym rollout --driver expert`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from metaadapt.gym.env import (
    BRAKE,
    GAS,
    LEFT,
    NOOP,
    RIGHT,
    ROAD_HALF_WIDTH,
    STEP_SECONDS,
    Centreline,
    TrueState,
)

# car_dynamics.py: wheel positions (x, y) * SIZE, y forward; the steering
# joints' limit; the steering motor's top speed and the targets the
# discrete actions set (car_racing.py: steer(+-0.6)).
_SIZE = 0.02
WHEELBASE = (80 + 82) * _SIZE  # 3.24
REAR_AXLE_OFFSET = 82 * _SIZE  # behind the hull's origin, 1.64
MAX_STEER = 0.4
STEER_QUANTUM = 3.0 * STEP_SECONDS  # 0.06 rad a step
_STEER_TARGET = {LEFT: 0.6, RIGHT: -0.6}


@dataclasses.dataclass(frozen=True)
class ExpertOptions:
    """Tuning of the expert (units: world units, seconds, radians)."""

    # Pure pursuit lookahead Ld = clamp(min + time * speed, min, max).
    lookahead_min: float = 6.0
    lookahead_time: float = 0.3
    lookahead_max: float = 20.0
    # Cornering and braking accelerations the speed profile plans with,
    # units/s^2. Cornering is planned slightly beyond the steady-state grip:
    # the profile's minimum over the reaction horizon is a bend's tightest
    # point, held only briefly.
    lateral_accel: float = 250.0
    brake_accel: float = 120.0
    # Cap on the target speed, units/s.
    max_speed: float = 100.0
    # How far ahead the target speed looks, seconds of travel.
    reaction_time: float = 0.3
    # Tolerance added to the steering quantum before steering, rad.
    steer_deadband: float = 0.002
    # Sideslip (velocity's angle to the heading) beyond which the expert
    # does not open the throttle, rad.
    slide_sideslip: float = 0.15
    # Above target by this much: brake, even before steering, units/s.
    hard_brake_margin: float = 15.0
    # Above target by this much: brake when the steering is on target.
    brake_margin: float = 6.0
    # Off the road or heading error above recovery_heading: target at most
    # recovery_speed.
    recovery_speed: float = 45.0
    recovery_heading: float = 0.9


def _next_steer(steer: float, action: int) -> float:
    """The front wheels' angle after one step of `action` (car_dynamics.py)."""
    target = _STEER_TARGET.get(action, 0.0)
    moved = steer + float(np.clip(target - steer, -STEER_QUANTUM, STEER_QUANTUM))
    return float(np.clip(moved, -MAX_STEER, MAX_STEER))


class Expert:
    """Pure pursuit with a curvature-aware speed profile, on one track.

    Immutable after construction; label() is a pure function of the state.
    """

    def __init__(self, centreline: Centreline, options: ExpertOptions = ExpertOptions()):
        self.centreline = centreline
        self.options = options
        n = centreline.n
        kappa = np.abs(centreline.curvature)
        # The car spans a few centreline points; take the sharpest under it.
        window = 2
        sharpest = np.max([np.roll(kappa, d) for d in range(-window, window + 1)], axis=0)
        profile = np.minimum(options.max_speed, np.sqrt(options.lateral_accel / np.maximum(sharpest, 1e-9)))
        # Backward pass, twice around the loop so the constraint wraps past
        # the start: v_i <= sqrt(v_{i+1}^2 + 2 a_brake ds).
        seg_len = np.diff(np.append(centreline.arc_length, centreline.length))
        for k in range(2 * n - 1, -1, -1):
            i = k % n
            nxt = (i + 1) % n
            profile[i] = min(profile[i], math.sqrt(profile[nxt] ** 2 + 2.0 * options.brake_accel * seg_len[i]))
        # speed_profile: N, the planned speed at centreline point i, units/s.
        self.speed_profile = profile
        self._mean_segment = centreline.length / n

    def desired_steer(self, st: TrueState) -> float:
        """The steering angle pure pursuit asks for in `st`, rad (+ left)."""
        o = self.options
        c, s = math.cos(st.heading), math.sin(st.heading)
        rear_x = st.x - REAR_AXLE_OFFSET * c
        rear_y = st.y - REAR_AXLE_OFFSET * s
        ld = min(max(o.lookahead_min + o.lookahead_time * st.speed, o.lookahead_min), o.lookahead_max)
        # The aim point is Ld ahead of the car's projection on the centreline
        # (less the rear-axle offset: Ld is measured from the rear axle).
        aim_x, aim_y = self.centreline.point_at(st.progress + ld - REAR_AXLE_OFFSET)
        dx, dy = aim_x - rear_x, aim_y - rear_y
        forward = dx * c + dy * s
        left = -dx * s + dy * c
        alpha = math.atan2(left, forward)
        # Aim point behind the car: pure pursuit degenerates; turn hard toward it.
        if abs(alpha) > 0.5 * math.pi:
            return MAX_STEER if alpha > 0 else -MAX_STEER
        dist = max(math.hypot(dx, dy), 1e-3)
        delta = math.atan(2.0 * WHEELBASE * math.sin(alpha) / dist)
        return min(max(delta, -MAX_STEER), MAX_STEER)

    def target_speed(self, st: TrueState) -> float:
        """The speed the expert aims for in `st`, units/s."""
        o = self.options
        n = self.centreline.n
        horizon = max(st.speed, 0.0) * o.reaction_time
        steps = 1 + int(horizon / self._mean_segment)
        ahead = (st.segment + np.arange(steps + 1)) % n
        v = float(self.speed_profile[ahead].min())
        if abs(st.lateral_offset) > ROAD_HALF_WIDTH or abs(st.heading_error) > o.recovery_heading:
            v = min(v, o.recovery_speed)
        return v

    def label(self, st: TrueState) -> int:
        """The expert's action in `st`, in [0, 5) (server numbering)."""
        o = self.options
        target = self.target_speed(st)
        v = st.vx
        if v > target + o.hard_brake_margin:
            return BRAKE
        # Steer when letting the wheels return would leave them more than a
        # quantum off delta*: holding a bend then alternates steering with
        # the longitudinal actions instead of steering every step and never
        # accelerating.
        desired = self.desired_steer(st)
        e_free = abs(desired - _next_steer(st.steer, NOOP))
        e_left = abs(desired - _next_steer(st.steer, LEFT))
        e_right = abs(desired - _next_steer(st.steer, RIGHT))
        if e_free > STEER_QUANTUM + o.steer_deadband and min(e_left, e_right) + o.steer_deadband < e_free:
            return LEFT if e_left < e_right else RIGHT
        # Sliding: power would break the rear wheels loose; roll until the
        # tyres grip again.
        sideslip = math.atan2(st.vy, max(abs(st.vx), 1e-6))
        sliding = st.speed > 5.0 and abs(sideslip) > o.slide_sideslip
        if v < target and not sliding:
            return GAS
        if v > target + o.brake_margin:
            return BRAKE
        return NOOP
