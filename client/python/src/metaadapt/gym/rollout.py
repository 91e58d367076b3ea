"""The rollout loop and the drivers: DAgger with overrides on CarRacing.

Per step k (k = 0, 1, ...), with frame o_k and true state s_k, as
client/sim/rollout.h:
  1. label_k = expert.label(s_k)            (every step, for DAgger)
  2. agent_k = driver.act(o_k, s_k)         (every step, even while the
     expert drives, so a recurrent policy sees every frame and agreement
     is measured on all states)
  3. the supervisor (if any) decides who controls step k; a change of
     hands is an OverrideEvent at k
  4. applied_k = label_k if the expert is in control else agent_k;
     driver.on_applied(applied_k); env.step(applied_k) -> reward_k
After the last step: END(n) if a takeover was still running.

run_episode returns the summary, the override events and, unless
keep_steps=False, every step's (frame, applied action, expert label, ...),
so that recording to the server is layered on top (record.py).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Protocol

import numpy as np

from metaadapt.gym.env import GAS, LEFT, NUM_ACTIONS, RIGHT, GymTaskEnv, TrueState, mix_seed
from metaadapt.gym.expert import Expert, ExpertOptions
from metaadapt.gym.supervisor import OverrideEvent, Supervisor


class Driver(Protocol):
    """Chooses actions. A learned policy uses only the frame; privileged and
    scripted drivers may read the true state."""

    def begin_episode(self, env: GymTaskEnv) -> None:
        """Called after env.reset, before the first act."""

    def act(self, frame: np.ndarray, state: TrueState) -> int:
        """The driver's action (server numbering, [0, 5)) for this frame."""

    def on_applied(self, action: int) -> None:
        """The action actually applied this step (the expert's during an override)."""


class ExpertDriver:
    """The expert as a driver (demonstrations: the supervisor never needs to act)."""

    def __init__(self, options: ExpertOptions = ExpertOptions()):
        self.options = options
        self._expert: Expert | None = None

    def begin_episode(self, env: GymTaskEnv) -> None:
        assert env.centreline is not None
        self._expert = Expert(env.centreline, self.options)

    def act(self, frame: np.ndarray, state: TrueState) -> int:
        assert self._expert is not None, "begin_episode first"
        return self._expert.label(state)

    def on_applied(self, action: int) -> None:
        pass


class ConstantDriver:
    """Always the same action (e.g. noop: the car stalls and the supervisor takes over)."""

    def __init__(self, action: int):
        self.action = action

    def begin_episode(self, env: GymTaskEnv) -> None:
        pass

    def act(self, frame: np.ndarray, state: TrueState) -> int:
        return self.action

    def on_applied(self, action: int) -> None:
        pass


class RandomDriver:
    """Uniformly random actions, each held for hold_steps steps; seeded per
    episode from `seed` and the episode's seed, so runs repeat."""

    def __init__(self, seed: int = 0, hold_steps: int = 5):
        self.seed = seed
        self.hold_steps = hold_steps
        self._rng = np.random.default_rng(0)
        self._held = 0
        self._action = 0

    def begin_episode(self, env: GymTaskEnv) -> None:
        self._rng = np.random.default_rng(mix_seed(self.seed, env.seed))
        self._held = 0

    def act(self, frame: np.ndarray, state: TrueState) -> int:
        if self._held == 0:
            self._action = int(self._rng.integers(NUM_ACTIONS))
            self._held = self.hold_steps
        self._held -= 1
        return self._action

    def on_applied(self, action: int) -> None:
        pass


class ScriptedBadDriver:
    """The expert, except that every `period` steps it swerves for `swerve`
    steps (alternating gas and a hard turn, the side alternating per
    swerve): mostly right, regularly off the road, so the supervisor takes
    over and hands back many times an episode (tests)."""

    def __init__(self, period: int = 120, swerve: int = 30):
        self.period = period
        self.swerve = swerve
        self._expert = ExpertDriver()
        self._step = 0

    def begin_episode(self, env: GymTaskEnv) -> None:
        self._expert.begin_episode(env)
        self._step = 0

    def act(self, frame: np.ndarray, state: TrueState) -> int:
        k = self._step
        self._step += 1
        cycle, phase = divmod(k, self.period)
        if k >= self.period and phase < self.swerve:
            turn = LEFT if cycle % 2 else RIGHT
            return GAS if phase % 2 else turn
        return self._expert.act(frame, state)

    def on_applied(self, action: int) -> None:
        pass


DRIVERS: dict[str, Callable[[int], Driver]] = {
    "expert": lambda seed: ExpertDriver(),
    "random": lambda seed: RandomDriver(seed),
    "scripted-bad": lambda seed: ScriptedBadDriver(),
    "noop": lambda seed: ConstantDriver(0),
}


def make_driver(name: str, seed: int = 0) -> Driver:
    """A driver by name (DRIVERS' keys)."""
    if name not in DRIVERS:
        raise ValueError(f'unknown driver "{name}"; drivers are: ' + ", ".join(DRIVERS))
    return DRIVERS[name](seed)


@dataclasses.dataclass(frozen=True)
class StepRecord:
    """One step: o_k as the agent saw it (96 x 96 x 3 uint8, noise included)
    and what happened in it."""

    index: int
    frame: np.ndarray
    expert_action: int
    agent_action: int
    applied_action: int
    expert_in_control: bool
    reward: float


@dataclasses.dataclass(frozen=True)
class EpisodeSummary:
    task: str
    seed: int
    steps: int
    tiles_visited: int
    tile_count: int
    reward: float
    # "lap_complete", "off_playfield" or "time_limit".
    termination: str
    # Takeovers (START events) and the steps the expert drove.
    overrides: int
    expert_steps: int
    # Steps where the agent's action equals the expert's label.
    agreements: int

    @property
    def tile_fraction(self) -> float:
        return self.tiles_visited / self.tile_count if self.tile_count else 0.0

    @property
    def agreement(self) -> float:
        return self.agreements / self.steps if self.steps else 0.0

    def format(self) -> str:
        """One line, as metaadapt-sim's per-episode summary."""
        return (
            f"seed {self.seed}: steps {self.steps:4d}  tiles {100 * self.tile_fraction:5.1f} % "
            f"({self.tiles_visited}/{self.tile_count})  reward {self.reward:7.1f}  "
            f"overrides {self.overrides:2d} (expert drove {self.expert_steps} steps)  "
            f"agreement {100 * self.agreement:5.1f} %  {self.termination}"
        )


@dataclasses.dataclass(frozen=True)
class Episode:
    summary: EpisodeSummary
    overrides: list[OverrideEvent]
    # Empty with keep_steps=False.
    steps: list[StepRecord]


# Called as soon as a step or an override event is produced (recording).
StepCallback = Callable[[StepRecord], None]
OverrideCallback = Callable[[OverrideEvent], None]


def run_episode(
    env: GymTaskEnv,
    seed: int,
    driver: Driver,
    supervisor: Supervisor | None,
    *,
    expert_options: ExpertOptions = ExpertOptions(),
    keep_steps: bool = True,
    on_step: StepCallback | None = None,
    on_override: OverrideCallback | None = None,
) -> Episode:
    """Runs one episode of `env` from reset(seed) to its end (module doc).

    supervisor None: the driver drives throughout and the expert only
    labels (no override events). on_override is called before the step it
    concerns, on_step after it. Raises ValueError for a driver action
    outside [0, 5).
    """
    frame = env.reset(seed)
    assert env.centreline is not None
    expert = Expert(env.centreline, expert_options)
    driver.begin_episode(env)
    if supervisor is not None:
        supervisor.reset()
    events: list[OverrideEvent] = []
    steps: list[StepRecord] = []
    expert_steps = agreements = 0

    def emit(event: OverrideEvent) -> None:
        events.append(event)
        if on_override is not None:
            on_override(event)

    k = 0
    while not env.done:
        state = env.true_state()
        label = expert.label(state)
        agent_action = driver.act(frame, state)
        if not 0 <= agent_action < NUM_ACTIONS:
            raise ValueError(f"step {k}: driver action {agent_action} is not in [0, {NUM_ACTIONS})")
        in_control = False
        if supervisor is not None:
            decision = supervisor.update(k, state)
            in_control = decision.expert_in_control
            if decision.event is not None:
                emit(decision.event)
        applied = label if in_control else agent_action
        driver.on_applied(applied)
        observed = frame
        frame, reward, _, _ = env.step(applied)
        expert_steps += in_control
        agreements += agent_action == label
        record = StepRecord(k, observed, label, agent_action, applied, in_control, reward)
        if keep_steps:
            steps.append(record)
        if on_step is not None:
            on_step(record)
        k += 1
    if supervisor is not None:
        final = supervisor.finish(k)
        if final is not None:
            emit(final)
    summary = EpisodeSummary(
        task=env.task.name,
        seed=seed,
        steps=k,
        tiles_visited=env.tiles_visited,
        tile_count=env.tile_count,
        reward=env.episode_reward,
        termination=env.termination,
        overrides=sum(e.kind == "START" for e in events),
        expert_steps=expert_steps,
        agreements=agreements,
    )
    return Episode(summary, events, steps)
