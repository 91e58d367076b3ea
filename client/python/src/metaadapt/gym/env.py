"""GymTaskEnv: Gymnasium's CarRacing-v3 dressed as one task of the task file.

The environment is `gymnasium.make("CarRacing-v3", continuous=False,
domain_randomize=False, render_mode="rgb_array")`: 96 x 96 RGB frames at
50 Hz, the frame the server's world-model preprocessing takes (the top 84
rows, without the indicator bar, resized to 64 x 64).

Actions. The server's and the paper's five actions (client/sim/car.h) are
0 noop, 1 left, 2 right, 3 gas, 4 brake. CarRacing-v3's discrete actions
(car_racing.py) are 0 noop, 1 steer right, 2 steer left, 3 gas, 4 brake,
so left and right swap: GYM_ACTION[a] is the Gymnasium action for server
action a. Everything in this package speaks server actions.

Seeds. Episode seed s on a task with salt k resets CarRacing with
mix_seed(k, s), the SplitMix64 mixing of client/sim/random.h, so equal
episode seeds on two tasks still draw different tracks, and the noise
stream is seeded with mix_seed(mix_seed(k, s), NOISE_SALT) as client/sim/
env.cc seeds its own. The same (task, seed) therefore reproduces an
episode's track and frames bit for bit (for a given gymnasium and Box2D
version; the sim and CarRacing draw different tracks from the same seed).

Noise. On a task with observation_noise_sigma > 0 (the test tasks), every
frame returned by reset and step carries i.i.d. Gaussian noise of standard
deviation sigma * 255 on every pixel and channel, rounded and saturated to
8 bits. The sim adds its noise to the 64 x 64 observation; here the client
only has the 96 x 96 frame, which the server then downsamples, so the noise
the policy sees is smoothed by the resize (about sigma / 1.5 per pixel).

Units. Positions and lengths are Box2D world units, velocities units per
second. The car is about 5 units long (3.24 between axles) and the road
2 * TRACK_WIDTH = 13.3 units wide, so a unit is roughly a metre.

True state. true_state() reads Box2D (the hull's pose and velocity, the
front wheels' steering joint, which wheels touch a road tile) and the
track's centreline, for the privileged expert, the override supervisor and
tests. Agents should see only frames.

Not thread-safe; one GymTaskEnv per thread. Box2D and pygame hold no state
shared between instances that matters here.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any

# pygame needs a video driver even for off-screen surfaces; a headless
# machine has none unless SDL is told to use its dummy driver.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium
import numpy as np
from gymnasium.envs.box2d import car_racing

from metaadapt.gym.tasks import GymTask

NUM_ACTIONS = 5
ACTION_NAMES = ("noop", "left", "right", "gas", "brake")
NOOP, LEFT, RIGHT, GAS, BRAKE = range(NUM_ACTIONS)
# GYM_ACTION[server action] = CarRacing-v3 discrete action.
GYM_ACTION = (0, 2, 1, 3, 4)

FRAME_SIZE = car_racing.STATE_W  # 96
STEP_SECONDS = 1.0 / car_racing.FPS
# Half the road's width, world units (car_racing.py: tiles span
# +-TRACK_WIDTH about the centreline).
ROAD_HALF_WIDTH = car_racing.TRACK_WIDTH
PLAYFIELD = car_racing.PLAYFIELD
DEFAULT_MAX_STEPS = 1000  # CarRacing-v3's own TimeLimit (20 s)

# Salt of the observation-noise stream (client/sim/env.cc kNoiseSalt).
NOISE_SALT = 0x6F62732D6E6F6973
_MASK64 = (1 << 64) - 1


def mix_seed(a: int, b: int) -> int:
    """SplitMix64 finaliser of a ^ (golden * b + c), as client/sim/random.cc.

    A well-mixed 64-bit seed from two inputs (a task's salt and an episode
    seed); equal to the C++ MixSeed bit for bit.
    """
    z = (a ^ ((b * 0x9E3779B97F4A7C15 + 0x632BE59BD9B4E019) & _MASK64)) & _MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
    return z ^ (z >> 31)


def wrap_angle(a: float) -> float:
    """a wrapped to (-pi, pi]."""
    return a - 2.0 * math.pi * math.ceil((a - math.pi) / (2.0 * math.pi))


class Centreline:
    """The track's centreline as a closed polyline, from CarRacing's `track`.

    Point i is track[i]'s (x, y); segment i runs from point i to point
    i + 1 (mod N) and is the road tile i + 1 (car_racing.py builds tile i
    between track[i - 1] and track[i]). The car starts at point 0.

    points: N x 2; heading: N, of segment i (rad, counter-clockwise from +x);
    arc_length: N, s of point i; curvature: N, at point i (1/unit, + left).
    """

    def __init__(self, track: list[tuple[float, float, float, float]]):
        self.points = np.array([(x, y) for _, _, x, y in track], dtype=np.float64)
        self.n = len(self.points)
        self._delta = np.roll(self.points, -1, axis=0) - self.points  # N x 2
        self._seg_len = np.hypot(self._delta[:, 0], self._delta[:, 1])
        self._seg_len2 = np.maximum(self._seg_len**2, 1e-12)
        self.heading = np.arctan2(self._delta[:, 1], self._delta[:, 0])
        self.arc_length = np.concatenate(([0.0], np.cumsum(self._seg_len)[:-1]))
        self.length = float(self._seg_len.sum())
        turn = np.angle(np.exp(1j * (self.heading - np.roll(self.heading, 1))))
        self.curvature = turn / np.maximum(0.5 * (self._seg_len + np.roll(self._seg_len, 1)), 1e-9)

    def project(self, x: float, y: float) -> tuple[int, float, float]:
        """Nearest point to (x, y): (segment, arc length s, signed lateral offset, + left)."""
        q = np.array((x, y))
        rel = q - self.points
        t = np.clip((rel * self._delta).sum(axis=1) / self._seg_len2, 0.0, 1.0)
        foot = self.points + t[:, None] * self._delta
        d2 = ((q - foot) ** 2).sum(axis=1)
        i = int(np.argmin(d2))
        dx, dy = self._delta[i]
        rx, ry = rel[i]
        lateral = (dx * ry - dy * rx) / max(self._seg_len[i], 1e-12)
        return i, float(self.arc_length[i] + t[i] * self._seg_len[i]), float(lateral)

    def wrap_s(self, s: float) -> float:
        return s % self.length

    def point_at(self, s: float) -> np.ndarray:
        """The centreline's point at arc length s (wrapped)."""
        s = self.wrap_s(s)
        i = int(np.searchsorted(self.arc_length, s, side="right")) - 1
        t = (s - self.arc_length[i]) / max(self._seg_len[i], 1e-12)
        return self.points[i] + t * self._delta[i]

    def segment_at(self, s: float) -> int:
        return int(np.searchsorted(self.arc_length, self.wrap_s(s), side="right")) - 1


@dataclasses.dataclass(frozen=True)
class TrueState:
    """The simulator's ground truth at the current step (after the last step).

    World frame: x, y in world units; heading counter-clockwise from +x.
    Body frame: vx forward, vy left.
    """

    step: int
    x: float
    y: float
    heading: float
    vx: float
    vy: float
    speed: float
    yaw_rate: float  # rad/s, + left
    steer: float  # front wheels' angle to the hull, rad, + left
    segment: int  # of the nearest centreline point (Centreline)
    progress: float  # its arc length s, units
    lateral_offset: float  # signed distance to the centreline, + left
    heading_error: float  # heading - the segment's heading, (-pi, pi]
    wheels_on_grass: int  # wheels touching no road tile (0 to 4)
    tiles_visited: int
    tile_count: int

    @property
    def on_grass(self) -> bool:
        return self.wheels_on_grass > 0


class GymTaskEnv:
    """CarRacing-v3 as one task: its colours, its noise, its seed salt.

    reset(seed) -> frame, step(action) -> (frame, reward, terminated,
    truncated), frames 96 x 96 x 3 uint8 RGB, actions the server's (module
    doc). An episode ends when CarRacing terminates it (the lap is complete:
    back on tile 0 with more than 95 % of the tiles visited, or all visited;
    or the car left the playfield, reward -100) or after max_steps steps.

    render=False skips CarRacing's drawing (most of a step's cost): physics,
    rewards and true state are unchanged, the frame stays the one of reset.
    It is meant for evaluating the expert over many episodes.
    """

    def __init__(self, task: GymTask, max_steps: int = DEFAULT_MAX_STEPS, render: bool = True):
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        self.task = task
        self.max_steps = max_steps
        self.render = render
        self._env = gymnasium.make(
            "CarRacing-v3",
            render_mode="rgb_array",
            continuous=False,
            domain_randomize=False,
            max_episode_steps=max_steps,
            # The passive checker is for environment authors; it also warns
            # on every step with render=False (the frame object repeats).
            disable_env_checker=True,
        )
        self._car_racing: Any = self._env.unwrapped
        # Set before the first reset: _create_track colours the tiles from
        # road_color, and with domain_randomize=False reset keeps them.
        self._car_racing.road_color = np.array(task.road_color, dtype=np.float64)
        self._car_racing.bg_color = np.array(task.grass_color, dtype=np.float64)
        self._car_racing.grass_color = np.array(task.grass_patch_color, dtype=np.float64)
        self._drawing = True
        self._clean_frame = np.zeros((FRAME_SIZE, FRAME_SIZE, 3), np.uint8)
        if not render:
            draw = self._car_racing._render

            # An instance attribute shadows the method: CarRacing.step then
            # returns the last drawn frame instead of drawing a new one.
            def draw_if_enabled(mode: str) -> Any:
                return draw(mode) if self._drawing else self._clean_frame

            self._car_racing._render = draw_if_enabled
        self._noise_rng = np.random.Generator(np.random.PCG64(0))
        self._frame = self._clean_frame
        self.centreline: Centreline | None = None
        self.seed = 0
        self.steps = 0
        self.episode_reward = 0.0
        self.termination = ""
        self._running = False

    # ---------------------------------------------------------------- episode

    def reset(self, seed: int) -> np.ndarray:
        """Starts the episode of `seed` (mixed with the task's salt); the first frame."""
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        env_seed = mix_seed(self.task.salt, seed)
        self._drawing = True
        frame, _ = self._env.reset(seed=env_seed)
        self._drawing = self.render
        car = self._car_racing.car
        car.hull.color = tuple(c / 255.0 for c in self.task.car_color)
        if self.render:
            # The first frame was drawn before the hull got its colour.
            frame = self._car_racing._render("state_pixels")
        self._noise_rng = np.random.Generator(np.random.PCG64(mix_seed(env_seed, NOISE_SALT)))
        self.centreline = Centreline(self._car_racing.track)
        self.seed = seed
        self.steps = 0
        self.episode_reward = 0.0
        self.termination = ""
        self._running = True
        return self._observe(frame)

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool]:
        """Applies server action `action` for one 20 ms step.

        Returns (frame, reward, terminated, truncated) as Gymnasium does;
        truncated means the step limit.
        """
        if not self._running:
            raise RuntimeError("step() without a running episode: call reset() first")
        if not 0 <= action < NUM_ACTIONS:
            raise ValueError(f"action must be in [0, {NUM_ACTIONS}), got {action}")
        frame, reward, terminated, truncated, info = self._env.step(GYM_ACTION[action])
        self.steps += 1
        self.episode_reward += float(reward)
        if terminated or truncated:
            self._running = False
            if terminated:
                self.termination = "lap_complete" if info.get("lap_finished") else "off_playfield"
            else:
                self.termination = "time_limit"
        return self._observe(frame), float(reward), bool(terminated), bool(truncated)

    def _observe(self, frame: np.ndarray) -> np.ndarray:
        self._clean_frame = frame
        sigma = self.task.observation_noise_sigma
        if sigma > 0.0:
            noise = self._noise_rng.standard_normal(frame.shape, dtype=np.float32)
            noisy = frame.astype(np.float32) + np.float32(sigma * 255.0) * noise
            frame = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
        self._frame = frame
        return frame

    # ------------------------------------------------------------- accessors

    @property
    def done(self) -> bool:
        return not self._running

    @property
    def frame(self) -> np.ndarray:
        """The current frame as the agent sees it (noise included)."""
        return self._frame

    @property
    def clean_frame(self) -> np.ndarray:
        """The current frame without observation noise (what CarRacing drew)."""
        return self._clean_frame

    @property
    def car_racing(self) -> Any:
        """The unwrapped gymnasium CarRacing instance."""
        return self._car_racing

    @property
    def tile_count(self) -> int:
        return len(self._car_racing.track)

    @property
    def tiles_visited(self) -> int:
        return int(self._car_racing.tile_visited_count)

    @property
    def tile_fraction(self) -> float:
        """Tiles visited this episode over the track's tile count."""
        return self.tiles_visited / self.tile_count

    def true_state(self) -> TrueState:
        """The ground truth of the current step, from Box2D and the centreline."""
        assert self.centreline is not None, "reset() first"
        car = self._car_racing.car
        hull = car.hull
        x, y = hull.position
        # The hull's local +y axis is its forward direction.
        heading = wrap_angle(hull.angle + 0.5 * math.pi)
        c, s = math.cos(heading), math.sin(heading)
        vel_x, vel_y = hull.linearVelocity
        segment, progress, lateral = self.centreline.project(x, y)
        return TrueState(
            step=self.steps,
            x=float(x),
            y=float(y),
            heading=heading,
            vx=vel_x * c + vel_y * s,
            vy=-vel_x * s + vel_y * c,
            speed=math.hypot(vel_x, vel_y),
            yaw_rate=float(hull.angularVelocity),
            steer=float(car.wheels[0].joint.angle),
            segment=segment,
            progress=progress,
            lateral_offset=lateral,
            heading_error=wrap_angle(heading - float(self.centreline.heading[segment])),
            wheels_on_grass=sum(1 for w in car.wheels if not w.tiles),
            tiles_visited=self.tiles_visited,
            tile_count=self.tile_count,
        )

    def close(self) -> None:
        self._env.close()
