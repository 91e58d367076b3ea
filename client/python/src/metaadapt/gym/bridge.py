"""metaadapt-gym serve: CarRacing behind the experiment runner's Simulator
interface (client/sim/gym_simulator.h runs this as its child process).

One JSON object per line: a hello with the tasks on stdout first; then per
"run" request on stdin, a "log" line per episode and the "outcomes" (the
fields of client/sim/simulator.h's EpisodeOutcome) or an "error" with its
status code. EOF on stdin ends it. Everything else the process prints
(pygame's banner, warnings) goes to stderr, so stdout carries only the
protocol.

A plan runs as simulator.cc's CarRacingSimulator runs it: recorded to the
server (the task created with the plan's split) through the Recorder, or
locally; driven by the expert (SOURCE_EXPERT) or by a policy fetched from
the server through the Agent (SOURCE_AGENT), under the override supervisor
while a policy drives. The expert itself drives without the supervisor
(record.py: it would take over from itself on the tightest bends).
"""

from __future__ import annotations

import json
import os
import sys
from typing import IO, Any

import numpy as np

from metaadapt.gym.env import NUM_ACTIONS, GymTaskEnv
from metaadapt.gym.record import SIMULATOR_LABEL, PolicyDriver, RecordOptions, record_episode
from metaadapt.gym.rollout import Driver, ExpertDriver, StepRecord, run_episode
from metaadapt.gym.supervisor import OverrideEvent, Supervisor
from metaadapt.gym.tasks import GymTask, find_task

SIMULATOR_NAME = "gymnasium-car-racing"


def _protocol_stdout() -> IO[str]:
    """The real stdout for the protocol; fd 1 (and sys.stdout) become stderr."""
    protocol = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    return protocol


class Bridge:
    def __init__(self, tasks: list[GymTask], server: str, max_steps: int, out: IO[str]) -> None:
        self.tasks = tasks
        self.server = server
        self.max_steps = max_steps
        self.out = out
        self._client: Any = None
        # The last plan's Agent: consecutive plans (a policy's evaluation
        # episodes, then its trial) mostly share one; each Agent holds its
        # own world model, so only one is kept.
        self._agent_key: tuple[str, int, int] | None = None
        self._agent: Any = None

    def send(self, message: dict[str, Any]) -> None:
        self.out.write(json.dumps(message) + "\n")
        self.out.flush()

    def client(self) -> Any:
        if self._client is None:
            from metaadapt import Client

            self._client = Client(self.server, token=os.environ.get("METAADAPT_TOKEN") or None)
        return self._client

    def hello(self) -> None:
        self.send({"type": "hello", "simulator": SIMULATOR_NAME,
                   "tasks": [{"name": t.name, "split": t.split, "description": t.description} for t in self.tasks]})

    def serve(self, requests: IO[str]) -> None:
        from metaadapt.errors import MetaadaptError

        for line in requests:
            if not line.strip():
                continue
            try:
                request = json.loads(line)
                if request.get("type") != "run":
                    raise ValueError(f"unknown request type {request.get('type')!r}")
                self.send({"type": "outcomes", "outcomes": self.run(request["plan"])})
            except MetaadaptError as e:
                self.send({"type": "error", "code": e.code.value[0], "message": e.message})
            except LookupError as e:  # an unknown task
                self.send({"type": "error", "code": 5, "message": str(e)})
            except (ValueError, KeyError, TypeError) as e:
                self.send({"type": "error", "code": 3, "message": f"plan: {e}"})

    def _driver(self, plan: dict[str, Any]) -> tuple[Driver, str, int]:
        policy = plan.get("policy")
        if policy is None:
            return ExpertDriver(), "expert", 0
        key = (policy["task"], int(policy["version"]), int(plan.get("world_model_version", 0)))
        if key != self._agent_key:
            from metaadapt import Agent

            client = self.client()
            self._agent = None  # free the last one's world model first
            self._agent = Agent(client.fetch_world_model(key[2]), client.fetch_policy(key[0], key[1]))
            self._agent_key = key
        return PolicyDriver(self._agent), "agent", key[1]

    def run(self, plan: dict[str, Any]) -> list[dict[str, Any]]:
        from metaadapt import errors

        task = find_task(self.tasks, plan["task"])
        seeds = [int(s) for s in plan["seeds"]]
        driver, source, policy_version = self._driver(plan)
        supervisor = Supervisor() if source == "agent" else None
        server_task = plan.get("server_task") or ""
        recorder = None
        if server_task:
            split = plan.get("server_split") or task.split
            client = self.client()
            try:
                client.create_task(server_task, split=split, action_count=NUM_ACTIONS,
                                   labels={"simulator": SIMULATOR_LABEL, "task": task.name})
            except errors.AlreadyExists:
                pass  # created by an earlier plan (the same settings) or resumed
            recorder = client.recorder()
        env = GymTaskEnv(task, max_steps=self.max_steps)
        outcomes = []
        try:
            for e, seed in enumerate(seeds):
                outcomes.append(self._episode(env, plan, e, seed, driver, supervisor, recorder, server_task,
                                              source, policy_version))
            if recorder is not None:
                recorder.close(120)
                recorder = None
        finally:
            env.close()
            if recorder is not None:
                try:
                    recorder.close(5)
                except errors.MetaadaptError:
                    pass
        return outcomes

    def _episode(self, env: GymTaskEnv, plan: dict[str, Any], e: int, seed: int, driver: Driver,
                 supervisor: Supervisor | None, recorder: Any, server_task: str, source: str,
                 policy_version: int) -> dict[str, Any]:
        corrupt = bool(plan.get("corrupt_labels"))
        counts = [0] * NUM_ACTIONS
        agent_steps = agent_agreements = 0
        override_steps: list[int] = []
        xy: list[float] = []
        keep_positions = bool(plan.get("keep_positions"))

        def on_step(s: StepRecord) -> None:
            nonlocal agent_steps, agent_agreements
            counts[s.agent_action] += 1
            if not s.expert_in_control:
                agent_steps += 1
                agent_agreements += s.agent_action == s.expert_action
            if keep_positions:
                state = env.true_state()
                xy.extend((state.x, state.y))

        def on_override(event: OverrideEvent) -> None:
            if event.kind == "START":
                override_steps.append(event.step_index)

        episode_id = ""
        if recorder is None:
            episode = run_episode(env, seed, driver, supervisor, keep_steps=False, on_step=on_step,
                                  on_override=on_override)
        else:
            # Corrupted labels: another action than the expert's, uniform over
            # the other four, from the plan's seed reseeded per episode.
            noise = np.random.default_rng(int(plan.get("corruption_seed", 0)) + e)

            def relabel(label: int) -> int:
                other = int(noise.integers(NUM_ACTIONS - 1))
                return other + 1 if other >= label else other

            episode_id = f"{plan.get('episode_prefix', '')}{server_task}-s{seed}"
            options = RecordOptions(source=source, trial=int(plan.get("trial", 0)), policy_version=policy_version,
                                    supervise=supervisor is not None)
            episode = record_episode(recorder, env, seed, driver, episode_id, options, server_task=server_task,
                                     record_agent_action=source == "agent", relabel=relabel if corrupt else None,
                                     on_step=on_step, on_override=on_override)
        s = episode.summary
        self.send({"type": "log", "line": f"{plan['task']} {episode_id or '(not recorded)'}: {s.format()}"})
        return {"episode_id": episode_id, "seed": seed, "steps": s.steps, "agreements": s.agreements,
                "agent_steps": agent_steps, "agent_step_agreements": agent_agreements,
                "overrides": s.overrides, "override_steps": override_steps, "action_counts": counts,
                "corrupted": corrupt, "progress": s.tile_fraction, "reward": s.reward, "xy": xy}


def serve(tasks: list[GymTask], server: str, max_steps: int) -> int:
    """Runs the bridge on stdin/stdout until stdin ends."""
    out = _protocol_stdout()
    bridge = Bridge(tasks, server, max_steps, out)
    bridge.hello()
    bridge.serve(sys.stdin)
    if bridge._client is not None:
        bridge._client.close()
    return 0
