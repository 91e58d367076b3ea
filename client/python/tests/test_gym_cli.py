"""metaadapt-gym's server subcommands against a real server: record-expert
stores the expert's demonstrations; trial drives with the server's policy
through the Agent, the expert labelling every step."""

from __future__ import annotations

import pathlib
import subprocess
import sys

import numpy as np

from metaadapt.v1 import demonstration_pb2 as dpb

GYM = pathlib.Path(sys.executable).parent / "metaadapt-gym"
TINY = {
    "latent": 4, "encoder_channels": [4, 8, 8, 8], "decoder_dense": 8, "decoder_channels": [8, 8, 4, 3],
    "hidden": 8, "components": 2, "vae_epochs": 1, "vae_batch_size": 16, "mdn_epochs": 1,
}


def gym(*args: str) -> str:
    run = subprocess.run([str(GYM), *args], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    return run.stdout


def test_record_expert_then_trial_with_the_servers_policy(server, client):
    out = gym("record-expert", f"--server={server.target}", "--task=classic", "--episodes=2", "--max_steps=60")
    assert "committed 2 expert episodes" in out
    episodes = client.list_episodes("classic")
    assert len(episodes) == 2 and all(e.step_count == 60 for e in episodes)
    assert client.get_task("classic").split == dpb.SPLIT_TRAIN
    steps = list(client.read_steps(episodes[0].episode_id))
    assert all(s.HasField("expert_action") and not s.expert_in_control for s in steps)
    image = steps[0].observation.image
    assert (image.encoding, image.width, image.height) == (dpb.IMAGE_ENCODING_RAW_RGB8, 96, 96)
    # The track and the car are drawn: the frame is not one flat colour.
    assert len(np.unique(np.frombuffer(image.data, np.uint8).reshape(-1, 3), axis=0)) > 3

    wm = client.train_world_model(tasks=["classic"], parameters=TINY, progress=False).version
    policy = client.train_policy(train_tasks=["classic"], parameters={"steps": 50}, progress=False).version

    out = gym("trial", f"--server={server.target}", "--task=night", "--episodes=1", "--max_steps=60")
    assert f"policy (global) v{policy}, world model v{wm}" in out
    (trial,) = client.list_episodes("night")
    assert client.get_task("night").split == dpb.SPLIT_TEST
    assert trial.step_count == 60 and trial.source == dpb.SOURCE_AGENT and trial.policy_version == policy
    steps = list(client.read_steps(trial.episode_id))
    assert all(s.HasField("expert_action") and s.HasField("agent_action") for s in steps)
    night = client.get_episode(trial.episode_id, include_overrides=True)
    kinds = [o.kind for o in night.overrides]
    assert kinds == [dpb.OverrideEvent.KIND_START, dpb.OverrideEvent.KIND_END] * (len(kinds) // 2)
    in_control = [s.expert_in_control for s in steps]
    for start, end in zip(night.overrides[::2], night.overrides[1::2]):
        assert all(in_control[start.step_index:end.step_index])


def test_an_unknown_task_is_named():
    run = subprocess.run([str(GYM), "record-expert", "--server=127.0.0.1:1", "--task=no-such-task"],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 1 and "no-such-task" in run.stderr
