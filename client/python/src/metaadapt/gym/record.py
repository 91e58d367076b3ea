"""Recording CarRacing episodes to metaadapt-server: record-expert and trial.

As metaadapt-sim's record.h: each episode becomes an episode start, its
steps (the 96 x 96 frame the agent saw, raw RGB8, with the expert's label,
the agent's action and expert_in_control), its override events and an end,
sent through metaadapt.Recorder (which resumes a dropped connection without
loss). The server's task is created with the same name and split as the
task file's, five actions, and labels naming the simulator, so CarRacing
and metaadapt-sim data of one task meet under one server task.

Episode ids: "<prefix><task>-s<seed>" for expert demonstrations and
"<prefix>trial<T>-<policy task or global>-v<version>-<task>-s<seed>" for
trials, as metaadapt-sim's, with "gym-" in front so the two simulators'
episodes of the same seed do not collide.

The recorder and client are duck-typed (metaadapt.Recorder and
metaadapt.Client's methods used here), so tests can pass fakes.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from metaadapt.gym.env import NUM_ACTIONS, GymTaskEnv, TrueState
from metaadapt.gym.rollout import Driver, Episode, ExpertDriver, StepRecord, run_episode
from metaadapt.gym.supervisor import OverrideEvent, Supervisor
from metaadapt.gym.tasks import GymTask

SIMULATOR_LABEL = "gymnasium-car-racing-v3"


class RecorderLike(Protocol):
    """The part of metaadapt.Recorder used here."""

    def start_episode(self, task: str, *, episode_id: str | None = None, trial: int = 0,
                      source: str = "expert", policy_version: int = 0,
                      labels: dict[str, str] | None = None) -> str: ...

    def add_step(self, episode_id: str, observation_value: Any, *, expert_action: int | None = None,
                 agent_action: int | None = None, expert_in_control: bool = False) -> int: ...

    def add_override(self, episode_id: str, kind: str, step_index: int, reason: str = "") -> None: ...

    def end_episode(self, episode_id: str) -> None: ...


class AgentLike(Protocol):
    """The part of metaadapt.Agent used here."""

    def reset(self) -> None: ...

    def act(self, frame: np.ndarray) -> int: ...

    def observe(self, executed_action: int) -> None: ...


def ensure_server_task(client: Any, task: GymTask) -> None:
    """Creates `task` on the server unless it exists (with the same split;
    metaadapt.errors.AlreadyExists if it exists with other settings)."""
    from metaadapt import errors

    try:
        existing = client.get_task(task.name)
    except errors.NotFound:
        client.create_task(task.name, split=task.split, action_count=NUM_ACTIONS,
                           labels={"description": task.description})
        return
    from metaadapt.v1 import demonstration_pb2 as dpb

    want = dpb.SPLIT_TRAIN if task.split == "train" else dpb.SPLIT_TEST
    if existing.split != want:
        raise errors.FailedPrecondition(
            f'task "{task.name}" exists on the server with another split than {task.split}')


class PolicyDriver:
    """A policy from the server driving through the world-model agent.

    act() hands the frame the agent sees to Agent.act; on_applied() tells
    M the action actually executed (the expert's during an override).
    """

    def __init__(self, agent: AgentLike):
        self.agent = agent

    def begin_episode(self, env: GymTaskEnv) -> None:
        self.agent.reset()

    def act(self, frame: np.ndarray, state: TrueState) -> int:
        return int(self.agent.act(frame))

    def on_applied(self, action: int) -> None:
        self.agent.observe(action)


@dataclasses.dataclass(frozen=True)
class RecordOptions:
    source: str = "expert"  # "expert" or "agent"
    trial: int = 0
    policy_version: int = 0
    episode_prefix: str = ""
    max_steps: int = 1000
    supervise: bool = True


def record_episode(recorder: RecorderLike, env: GymTaskEnv, seed: int, driver: Driver,
                   episode_id: str, options: RecordOptions, *, server_task: str | None = None,
                   record_agent_action: bool = True, relabel: Callable[[int], int] | None = None,
                   on_step: Callable[[StepRecord], None] | None = None,
                   on_override: Callable[[OverrideEvent], None] | None = None) -> Episode:
    """Runs one episode (under the supervisor with options.supervise) and
    streams it to `recorder` as server task `server_task` (default: the
    env's task). relabel maps the expert's label to the one recorded
    (corrupted demonstrations); on_step and on_override also see every
    step and event, after they are queued."""
    recorded = recorder.start_episode(
        server_task or env.task.name, episode_id=episode_id, trial=options.trial, source=options.source,
        policy_version=options.policy_version,
        labels={"simulator": SIMULATOR_LABEL, "seed": str(seed)})

    def step(s: StepRecord) -> None:
        recorder.add_step(recorded, s.frame,
                          expert_action=relabel(s.expert_action) if relabel else s.expert_action,
                          agent_action=s.agent_action if record_agent_action else None,
                          expert_in_control=s.expert_in_control)
        if on_step is not None:
            on_step(s)

    def override(e: OverrideEvent) -> None:
        recorder.add_override(recorded, e.kind.lower(), e.step_index, e.reason)
        if on_override is not None:
            on_override(e)

    episode = run_episode(env, seed, driver, Supervisor() if options.supervise else None, keep_steps=False,
                          on_step=step, on_override=override)
    recorder.end_episode(recorded)
    return episode


def seeds_for(listed: Sequence[int], count: int, base: int | None, offset: int = 0) -> list[int]:
    """The seeds of episodes offset .. offset + count - 1: base + e when base
    is given, else the task's list (the seeds the experiment protocol fixes),
    continued past its end as listed[-1] + 1, + 2, ..."""
    if base is not None:
        return [base + e for e in range(count)]
    last = listed[-1] if listed else -1
    return [listed[i] if i < len(listed) else last + 1 + i - len(listed)
            for i in range(offset, offset + count)]


def record_expert(recorder: RecorderLike, tasks: Sequence[GymTask], episodes: int,
                  options: RecordOptions, seed: int | None = None,
                  report: Callable[[str], None] = print) -> list[Episode]:
    """Expert demonstrations on each task: `episodes` episodes each, on the
    task's demonstration seeds (or seed + e), recorded as SOURCE_EXPERT.

    The expert drives, so an override could only hand it to itself; it
    runs without the supervisor (no override events): tuned for lap time
    it passes 0.9 of the half width on some bends, which would otherwise
    record takeovers of the expert by the expert.
    """
    options = dataclasses.replace(options, source="expert", supervise=False)
    out = []
    for task in tasks:
        env = GymTaskEnv(task, max_steps=options.max_steps)
        for s in seeds_for(task.demonstration_seeds, episodes, seed):
            episode_id = f"{options.episode_prefix}gym-{task.name}-s{s}"
            episode = record_episode(recorder, env, s, ExpertDriver(), episode_id, options)
            report(f"{episode_id}: {episode.summary.format()}")
            out.append(episode)
        env.close()
    return out


def trial(recorder: RecorderLike, agent: AgentLike, task: GymTask, episodes: int,
          options: RecordOptions, policy_task: str, seed: int | None = None,
          report: Callable[[str], None] = print) -> list[Episode]:
    """Trial `options.trial` on `task`: `episodes` episodes driven by the
    agent's policy, the expert labelling every step and taking over in
    vulnerable states, recorded as SOURCE_AGENT. Episode e drives the
    task's trial seed number trial * episodes + e (or seed + e)."""
    options = dataclasses.replace(options, source="agent", supervise=True)
    env = GymTaskEnv(task, max_steps=options.max_steps)
    driver = PolicyDriver(agent)
    owner = policy_task or "global"
    out = []
    for s in seeds_for(task.trial_seeds, episodes, seed, offset=options.trial * episodes):
        episode_id = (f"{options.episode_prefix}gym-trial{options.trial}-{owner}-v{options.policy_version}"
                      f"-{task.name}-s{s}")
        episode = record_episode(recorder, env, s, driver, episode_id, options)
        report(f"{episode_id}: {episode.summary.format()}")
        out.append(episode)
    env.close()
    return out
