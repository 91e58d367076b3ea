"""The Agent (the C++ client/lib/agent.h through metaadapt._native)
computes, frame by frame, exactly the states the server computes for the
same episode (ReadStates), and links no gRPC."""

from __future__ import annotations

import re
import shutil
import subprocess

import numpy as np
import pytest

import metaadapt
from metaadapt import _native, errors

# integration_util.h's TinyWorldModelParameters: a world model that trains in
# about a second.
TINY = {
    "latent": 4, "encoder_channels": [4, 8, 8, 8], "decoder_dense": 8, "decoder_channels": [8, 8, 4, 3],
    "hidden": 8, "components": 2, "vae_epochs": 2, "vae_batch_size": 16, "vae_learning_rate": 1e-3,
    "mdn_epochs": 2, "mdn_batch_size": 4, "bptt_steps": 16,
}
STEPS = 30


def frames(seed: int) -> list[np.ndarray]:
    """96 x 96 frames (CarRacing's size: the preprocessing drops the bottom
    12 rows) of a pattern that moves from step to step."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, size=(96, 96, 3), dtype=np.uint8)
    return [np.roll(base, shift=3 * t, axis=1) for t in range(STEPS)]


@pytest.fixture(scope="module")
def models(client):
    client.create_task("img-a", split="train")
    client.create_task("img-b", split="train")
    client.create_task("vec", split="train")
    with client.recorder() as rec:
        for task, seed in (("img-a", 1), ("img-b", 2)):
            for e in range(2):
                ep = rec.start_episode(task, episode_id=f"{task}-{e}")
                for t, f in enumerate(frames(10 * seed + e)):
                    rec.add_step(ep, f, expert_action=(t + e) % 5)
                rec.end_episode(ep)
        # An agent-driven episode with an override: M advances with the expert's
        # action on the expert's steps, with the agent's on the others.
        ep = rec.start_episode("img-a", episode_id="img-a-agent", source="agent")
        for t, f in enumerate(frames(99)):
            overriding = 10 <= t < 20
            rec.add_step(ep, f, expert_action=t % 5, agent_action=(t * 3) % 5, expert_in_control=overriding)
        rec.end_episode(ep)
        vec = rec.start_episode("vec", episode_id="vec-0")
        for t in range(20):
            rec.add_step(vec, np.full(3, t, np.float32), expert_action=t % 5)
        rec.end_episode(vec)
    feature_policy = client.train_policy(train_tasks=["vec"], states="features", progress=False).version
    wm = client.train_world_model(tasks=["img-a", "img-b"], parameters=TINY, progress=False).version
    policy = client.train_policy(train_tasks=["img-a", "img-b"], states="world_model",
                                 parameters={"steps": 50}, progress=False).version
    return wm, policy, feature_policy


def executed(step) -> int:
    """The action that was executed at a step (the server's rule, state_cache.cc)."""
    if step.expert_in_control and step.HasField("expert_action"):
        return step.expert_action
    if step.HasField("agent_action"):
        return step.agent_action
    return step.expert_action if step.HasField("expert_action") else 0


@pytest.mark.parametrize("episode", ["img-a-0", "img-b-1", "img-a-agent"])
def test_the_agents_states_equal_the_servers(client, models, episode):
    wm, policy, _ = models
    agent = client.agent(policy_version=policy)
    assert agent.world_model_version == wm and agent.policy_version == policy
    assert agent.frame_size == (96, 96)
    indices, server_states, version = client.read_states(episode, world_model_version=wm)
    assert version == wm and list(indices) == list(range(STEPS))
    assert server_states.shape == (STEPS, agent.state_dim)
    agent.reset()
    worst = 0.0
    for step, expected in zip(client.read_steps(episode), server_states):
        frame = np.frombuffer(step.observation.image.data, np.uint8).reshape(96, 96, 3)
        action = agent.act(frame)
        assert 0 <= action < 5
        probabilities = agent.probabilities
        assert probabilities.shape == (5,) and abs(float(probabilities.sum()) - 1) < 1e-5
        assert action == int(np.argmax(probabilities))
        worst = max(worst, float(np.max(np.abs(agent.state - expected))))
        agent.observe(executed(step))
    assert worst <= 1e-5
    # The state depends on M's history: h is not all zero after the first step.
    assert np.any(server_states[1:, 4:] != 0)


def test_a_reset_starts_the_episode_over(client, models):
    wm, policy, _ = models
    agent = client.agent(policy_version=policy)
    episode = frames(5)
    first = []
    for f in episode[:5]:
        agent.act(f)
        first.append(agent.state.copy())
    agent.reset()
    for f, expected in zip(episode[:5], first):
        agent.act(f)
        np.testing.assert_array_equal(agent.state, expected)


def test_bad_input_raises_the_exception_of_its_code(client, models):
    wm, policy, feature_policy = models
    agent = client.agent(policy_version=policy)
    with pytest.raises(errors.InvalidArgument, match="frame"):
        agent.act(np.zeros((64, 64, 3), np.uint8))  # not the world model's size
    with pytest.raises(errors.InvalidArgument, match="frame"):
        agent.act(np.zeros((96, 96), np.uint8))
    with pytest.raises(errors.InvalidArgument, match="executed_action"):
        agent.observe(5)
    with pytest.raises(errors.FailedPrecondition):
        metaadapt.Agent(client.fetch_world_model(wm), client.fetch_policy("", feature_policy))
    broken = client.fetch_world_model(wm)
    del broken.parameters[0].values[:1]
    with pytest.raises(errors.InvalidArgument):
        metaadapt.Agent(broken, client.fetch_policy("", policy))


def test_the_world_model_arrives_whole(client, models):
    wm, _, _ = models
    model = client.fetch_world_model(wm)
    assert model.version == wm and model.parameters
    header = client.fetch_world_model(wm, metadata_only=True)
    assert header.version == wm and not header.parameters
    assert client.fetch_reconstruction_sheet(wm).startswith(b"\x89PNG")
    assert wm in [m.version for m in client.list_world_models()]


def test_the_extension_links_no_grpc():
    readelf = shutil.which("readelf")
    if readelf is None:
        pytest.fail("readelf (binutils) is needed to read the extension's dependencies")
    dynamic = subprocess.run([readelf, "-d", _native.__file__], check=True, capture_output=True, text=True).stdout
    needed = [line.split("[")[1].rstrip("]") for line in dynamic.splitlines() if "(NEEDED)" in line]
    assert needed, dynamic
    assert not [n for n in needed if re.match(r"lib(grpc|gpr|address_sorting)", n)], needed
    assert any(n.startswith("libopencv_core") for n in needed)
