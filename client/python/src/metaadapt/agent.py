"""The world-model agent (PAPER.md section 1) on the client: frame in,
action out. V encodes the frame to mu_t, the state is s_t = [mu_t, h_{t-1}]
(or mu_t for a model-free world model), the controller C picks
argmax_a softmax(W s_t + b), and once the action actually executed is known
(the agent's own, or the expert's during an override) M advances h with
[mu_t, onehot(a_t)].

It runs the C++ code the server and the C++ clients run (the extension
metaadapt._native over client/lib/agent.h), so Python computes exactly the
states the server trains on (ReadStates).

    agent = client.agent(task="night")          # or Agent(world_model, policy)
    agent.reset()
    for frame in frames:                        # H x W x 3 uint8, RGB
        a = agent.act(frame)
        executed = expert_action if overriding else a
        agent.observe(executed)                 # optional when a was executed

Not thread safe: one Agent per control loop.
"""

from __future__ import annotations

import numpy as np

from metaadapt import _native
from metaadapt.v1 import model_pb2 as mpb
from metaadapt.v1 import world_model_pb2 as wpb

__all__ = ["Agent"]


class Agent:
    """V, one M step and C over a world model and a policy.

    Args:
        world_model: a full WorldModel message (Client.fetch_world_model).
        policy: a Policy message with its parameters (Client.fetch_policy),
            trained on that world model's states.
        threads: threads V's layers run on (1: the calling thread only).

    Raises:
        FailedPrecondition: the policy was trained on other states (its
            state_dim differs, or its provenance names another world model).
        InvalidArgument: a message whose parameters do not fit its
            architecture (the field is named).
    """

    def __init__(self, world_model: wpb.WorldModel, policy: mpb.Policy, *, threads: int = 1) -> None:
        self._native = _native.Agent(world_model.SerializeToString(), policy.SerializeToString(), threads)
        self.action_count = policy.action_count

    def reset(self) -> None:
        """A new episode: M's state h = c = 0."""
        self._native.reset()

    def act(self, frame: np.ndarray) -> int:
        """The policy's action for s_t of this frame (frame_height x
        frame_width x 3, uint8, RGB). InvalidArgument if its size is not the
        world model's."""
        return self._native.act(np.ascontiguousarray(frame, dtype=np.uint8))

    def observe(self, executed_action: int) -> None:
        """The action executed after the last act() (in [0, action_count));
        without it the next act() advances M with the agent's own action."""
        self._native.observe(int(executed_action))

    @property
    def state(self) -> np.ndarray:
        """s_t of the last act() (float32, state_dim), before any
        standardisation the policy applies: the server's state for the step."""
        return self._native.state

    @property
    def probabilities(self) -> np.ndarray:
        """The policy's action probabilities at the last act() (float32)."""
        return self._native.probabilities

    @property
    def state_dim(self) -> int:
        return self._native.state_dim

    @property
    def frame_size(self) -> tuple[int, int]:
        """(width, height) of the frames the world model takes."""
        return self._native.frame_width, self._native.frame_height

    @property
    def world_model_version(self) -> int:
        return self._native.world_model_version

    @property
    def policy_version(self) -> int:
        return self._native.policy_version
