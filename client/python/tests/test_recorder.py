"""The Python Recorder against a real server: what it acknowledges is
stored exactly once, through cut connections too; bad input ends the
recording with the server's status as the right exception."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

import metaadapt
from metaadapt import errors
from metaadapt.v1 import demonstration_pb2 as dpb


def frame(i: int, size: int = 32) -> np.ndarray:
    """A distinct frame per step, so that a step stored twice or out of order shows."""
    rng = np.random.default_rng(i)
    return rng.integers(0, 256, size=(size, size, 3), dtype=np.uint8)


def stored(client: metaadapt.Client, episode_id: str) -> list[dpb.Step]:
    return list(client.read_steps(episode_id))


def test_an_episode_of_frames_reads_back_as_recorded(client):
    client.create_task("rec-frames", split="train")
    with client.recorder() as rec:
        ep = rec.start_episode("rec-frames", source="expert", labels={"robot": "py"})
        for i in range(40):
            assert rec.add_step(ep, frame(i), expert_action=i % 5, timestamp_ns=1000 + i) == i
        rec.add_override(ep, "start", 10, "operator")
        rec.add_override(ep, "end", 20, "recovered")
        rec.end_episode(ep)
    assert rec.progress(ep) == metaadapt.EpisodeProgress(40, 2, True)
    steps = stored(client, ep)
    assert [s.index for s in steps] == list(range(40))
    for i, s in enumerate(steps):
        image = s.observation.image
        assert image.encoding == dpb.IMAGE_ENCODING_RAW_RGB8
        assert (image.width, image.height) == (32, 32)
        assert image.data == frame(i).tobytes()
        assert s.expert_action == i % 5
        assert s.timestamp_ns == 1000 + i
    episode = client.get_episode(ep, include_overrides=True)
    assert episode.episode.step_count == 40
    assert [(o.kind, o.step_index, o.reason) for o in episode.overrides] == [
        (dpb.OverrideEvent.KIND_START, 10, "operator"), (dpb.OverrideEvent.KIND_END, 20, "recovered")]


def test_feature_vectors_and_unlabelled_steps(client):
    client.create_task("rec-features", split="train")
    with client.recorder(linger=0) as rec:
        ep = rec.start_episode("rec-features")
        rec.add_step(ep, np.array([0.5, -1.0, 2.0]), expert_action=1)
        rec.add_step(ep, [0.25, 0.0, 1.0])  # unlabelled
        rec.end_episode(ep)
    steps = stored(client, ep)
    assert list(steps[0].observation.features.values) == [0.5, -1.0, 2.0]
    assert steps[0].HasField("expert_action") and not steps[1].HasField("expert_action")


def test_backpressure_holds_at_most_max_unacked(client):
    client.create_task("rec-backpressure", split="train")
    with client.recorder(max_unacked=3, max_batch_steps=2) as rec:
        ep = rec.start_episode("rec-backpressure")
        for i in range(50):
            rec.add_step(ep, frame(i, 8), expert_action=0)
            assert len(rec._outbox) <= 3
        rec.end_episode(ep)
    assert len(stored(client, ep)) == 50


def test_cut_connections_lose_nothing_and_store_nothing_twice(client, proxy):
    """Steps stream through a proxy that drops every connection a few times;
    the Recorder reconnects, learns from the acks what is committed, and
    resends the rest."""
    client.create_task("rec-cuts", split="train")
    steps = 600
    link = metaadapt.Client(proxy.target, max_message_bytes=client.max_message_bytes)
    stop = threading.Event()

    def cutter() -> None:
        # Bounded: at most 6 cuts, 150 ms apart.
        for _ in range(6):
            if stop.wait(0.15):
                return
            proxy.cut()

    episodes = []
    with link.recorder(initial_backoff=0.02, max_backoff=0.2) as rec:
        cuts = threading.Thread(target=cutter)
        cuts.start()
        for e in range(2):
            ep = rec.start_episode("rec-cuts", episode_id=f"cuts-{e}")
            episodes.append(ep)
            for i in range(steps):
                rec.add_step(ep, frame(i + e * steps, 16), expert_action=i % 5)
                if i % 150 == 0:
                    time.sleep(0.05)  # the stream is mid-episode when the cuts come
            rec.end_episode(ep)
        rec.flush(60)
        stop.set()
        cuts.join()
    link.close()
    assert proxy.cuts >= 1
    assert rec.reconnects >= 1, "no cut hit an open stream: the test did not test resuming"
    for e, ep in enumerate(episodes):
        got = stored(client, ep)
        assert [s.index for s in got] == list(range(steps))
        assert all(s.observation.image.data == frame(i + e * steps, 16).tobytes() for i, s in enumerate(got))
        assert client.get_episode(ep).episode.step_count == steps


def test_an_invalid_step_ends_the_recording_with_the_servers_status(client):
    client.create_task("rec-bad", split="train", action_count=5)
    rec = client.recorder(linger=0)
    ep = rec.start_episode("rec-bad")
    for i in range(5):
        rec.add_step(ep, frame(i, 8), expert_action=1)
    rec.flush(30)
    rec.add_step(ep, frame(5, 8), expert_action=7)  # outside [0, 5)
    with pytest.raises(errors.InvalidArgument) as caught:
        rec.flush(30)
    assert "expert_action" in caught.value.message
    assert caught.value.code.name == "INVALID_ARGUMENT"
    # Refused from now on, with the same cause.
    with pytest.raises(errors.InvalidArgument):
        rec.add_step(ep, frame(6, 8), expert_action=1)
    with pytest.raises(errors.InvalidArgument):
        rec.close(5)
    # What was committed before it is intact.
    assert [s.index for s in stored(client, ep)] == list(range(5))


def test_an_unknown_task_is_not_found(client):
    rec = client.recorder()
    rec.start_episode("no-such-task")
    with pytest.raises(errors.NotFound) as caught:
        rec.flush(30)
    assert "no-such-task" in caught.value.message
    with pytest.raises(errors.NotFound):
        rec.close(5)


def test_misuse_is_refused_on_the_client(client):
    client.create_task("rec-misuse", split="train")
    with client.recorder() as rec:
        with pytest.raises(errors.FailedPrecondition, match="not started"):
            rec.add_step("never-started", frame(0, 8))
        ep = rec.start_episode("rec-misuse")
        with pytest.raises(errors.InvalidArgument, match="observation"):
            rec.add_step(ep, np.zeros((4, 4, 4), np.uint8))
        with pytest.raises(errors.InvalidArgument, match="observation"):
            rec.add_step(ep, b"not an image")
        with pytest.raises(errors.FailedPrecondition, match="step.index"):
            rec.add_step_message(dpb.Step(episode_id=ep, index=3))
        rec.end_episode(ep)
        with pytest.raises(errors.FailedPrecondition, match="ended"):
            rec.add_step(ep, frame(0, 8))
    with pytest.raises(errors.FailedPrecondition, match="closed"):
        rec.start_episode("rec-misuse")


def test_a_server_restart_mid_episode_is_resumed(tmp_path):
    """The server process is stopped and started again on the same port and
    database while an episode streams; nothing acknowledged is lost."""
    from metaadapt.testing import ServerProcess

    server = ServerProcess(tmp_path)
    server.start()
    try:
        client = metaadapt.Client(server.target)
        client.create_task("rec-restart", split="train")
        with client.recorder(initial_backoff=0.05, max_backoff=0.5, reconnect_deadline=30) as rec:
            ep = rec.start_episode("rec-restart")
            for i in range(100):
                rec.add_step(ep, frame(i, 8), expert_action=2)
            rec.flush(30)
            server.stop()
            for i in range(100, 200):  # queued while the server is down
                rec.add_step(ep, frame(i, 8), expert_action=2)
            server.start()
            rec.end_episode(ep)
            rec.flush(60)
        assert rec.reconnects >= 1
        got = stored(client, ep)
        assert [s.index for s in got] == list(range(200))
        assert got[150].observation.image.data == frame(150, 8).tobytes()
        client.close()
    finally:
        server.stop()
