"""The Client's calls against a real server: tasks, the job calls (train
the policy, adapt, watch, cancel), policies, importance weights, and bad
input surfacing as the exception of its status with the field named."""

from __future__ import annotations

import threading

import numpy as np
import pytest

import metaadapt
from metaadapt import errors
from metaadapt.v1 import demonstration_pb2 as dpb
from metaadapt.v1 import training_pb2 as tpb

DIM = 4


def record_features(client: metaadapt.Client, task: str, episodes: int, steps: int, seed: int,
                    shift: float = 0.0) -> list[str]:
    """Labelled feature-vector episodes: the expert's action is the argmax of
    a fixed linear map of the state (plus a task-specific shift)."""
    rng = np.random.default_rng(seed)
    w = np.arange(5 * DIM, dtype=np.float64).reshape(5, DIM) % 3 - 1
    ids = []
    with client.recorder() as rec:
        for e in range(episodes):
            ep = rec.start_episode(task, episode_id=f"{task}-{e}")
            ids.append(ep)
            for _ in range(steps):
                s = rng.normal(size=DIM) + shift
                rec.add_step(ep, s.astype(np.float32), expert_action=int(np.argmax(w @ s)))
            rec.end_episode(ep)
    return ids


@pytest.fixture(scope="module")
def trained(client):
    """Two train tasks and a test task with demonstrations, and theta*."""
    for name, split in (("feat-a", "train"), ("feat-b", "train"), ("feat-test", "test")):
        client.create_task(name, split=split)
    record_features(client, "feat-a", 3, 40, seed=1)
    record_features(client, "feat-b", 3, 40, seed=2, shift=0.5)
    record_features(client, "feat-test", 2, 20, seed=3, shift=0.25)
    reports = []
    result = client.train_policy(train_tasks=["feat-a", "feat-b"], parameters={"steps": 200, "alpha": 0.5},
                                 progress=False, on_progress=reports.append)
    return result, reports


def test_tasks(client):
    task = client.create_task("tasks-one", split="test", labels={"simulator": "none"})
    assert task.split == dpb.SPLIT_TEST and task.action_count == 5
    assert client.get_task("tasks-one").labels["simulator"] == "none"
    assert "tasks-one" in [t.name for t in client.list_tasks()]


def test_train_policy_streams_progress_and_returns_the_version(client, trained):
    result, reports = trained
    assert result.version >= 1
    assert result.job_id and reports and reports[-1].state == tpb.JOB_STATE_SUCCEEDED
    assert all(r.job_id == result.job_id for r in reports)
    policy = client.fetch_policy("", result.version)
    assert policy.version == result.version and policy.state_dim == DIM and policy.action_count == 5
    assert len(policy.parameters) == 5 * (DIM + 1)
    assert policy.provenance.job_id == result.job_id
    assert client.get_job(result.job_id).state == tpb.JOB_STATE_SUCCEEDED


def test_adapt_and_its_importance_weights(client, trained):
    theta, _ = trained
    result = client.adapt("feat-test", method="weighted", base_version=theta.version,
                          parameters={"iterations": 20}, progress=False)
    assert result.version >= 1
    policy = client.fetch_policy("feat-test")
    assert policy.version == result.version and policy.task == "feat-test"
    assert policy.provenance.method == tpb.ADAPT_METHOD_WEIGHTED

    weights = client.importance_weights("feat-test", audit_size=3)
    rows = 2 * 3 * 40  # every labelled step of the train tasks
    assert weights.samples == rows
    assert weights.weight.shape == (rows,) and weights.weight.dtype == np.float32
    assert weights.p.shape == (rows,) and weights.step_index.dtype == np.int64
    assert abs(float(weights.weight.sum()) - 1.0) < 1e-4
    assert set(weights.task) == {"feat-a", "feat-b"}
    assert set(weights.mass_per_task) == {"feat-a", "feat-b"}
    assert abs(sum(weights.mass_per_task.values()) - 1.0) < 1e-6
    for task, mass in weights.mass_per_task.items():
        assert abs(float(weights.weight[weights.task == task].sum()) - mass) < 1e-4
    assert len(weights.lowest) == 3 and len(weights.highest) == 3
    assert weights.highest[0].weight == pytest.approx(float(weights.weight.max()))
    assert weights.lowest[0].weight == pytest.approx(float(weights.weight.min()))
    assert weights.policy_version == result.version
    frame = weights.to_pandas()
    assert list(frame.columns) == ["episode_id", "step_index", "task", "p", "weight"]
    assert len(frame) == rows and frame["episode_id"].iloc[0] == "feat-a-0"


def test_watch_policy_yields_the_current_version_and_then_new_ones(client, trained):
    theta, _ = trained
    seen: list[int] = []
    watch = client.watch_policy("feat-test", include_current=True)
    first = next(watch)
    seen.append(first.version)
    result: list[metaadapt.JobResult] = []
    worker = threading.Thread(target=lambda: result.append(
        client.adapt("feat-test", method="dagger", base_version=theta.version, progress=False)))
    worker.start()
    second = next(watch)  # the stream pushes the new version
    worker.join(60)
    watch.close()
    assert result and second.version == result[0].version > first.version


def test_cancel_job(client, trained):
    theta, _ = trained
    job_id = client.start_train_policy(train_tasks=["feat-a"], initial_version=theta.version,
                                       parameters={"steps": 10_000_000})
    assert client.get_job(job_id).state in (tpb.JOB_STATE_QUEUED, tpb.JOB_STATE_RUNNING)
    assert client.cancel_job(job_id).job_id == job_id
    with pytest.raises(errors.Cancelled):
        client.wait_job(job_id, progress=False)
    assert client.get_job(job_id).state == tpb.JOB_STATE_CANCELLED


def test_bad_input_surfaces_as_the_exception_of_its_status(client, trained):
    with pytest.raises(errors.InvalidArgument) as caught:
        client.create_task("bad-actions", action_count=1)
    assert caught.value.field is not None and "action_count" in caught.value.field
    with pytest.raises(errors.InvalidArgument) as caught:
        client.create_task("bad name with spaces")
    assert "name" in caught.value.message
    with pytest.raises(errors.NotFound):
        client.get_task("no-such-task")
    with pytest.raises(errors.NotFound):
        client.fetch_policy("feat-test", 999)
    with pytest.raises(errors.InvalidArgument) as caught:
        client.train_policy(train_tasks=["feat-a"], parameters={"steps": -1}, progress=False)
    assert "parameters.steps" in caught.value.message
    with pytest.raises(errors.NotFound):
        client.adapt("no-such-task", progress=False)
    # A job on a test task without demonstrations fails before it starts.
    client.create_task("feat-empty", split="test")
    with pytest.raises(errors.FailedPrecondition):
        client.adapt("feat-empty", progress=False)
    with pytest.raises(errors.NotFound):
        client.importance_weights("feat-empty")
    with pytest.raises(errors.InvalidArgument, match="method"):
        client.adapt("feat-test", method="magic")
    with pytest.raises(errors.InvalidArgument, match="parameters"):
        client.adapt("feat-test", parameters={"no_such_field": 1})
    # The world-model calls: none trained on this server yet.
    with pytest.raises(errors.NotFound):
        client.fetch_world_model()


def test_an_unreachable_server_is_unavailable():
    import socket

    with socket.socket() as s:  # a port with nothing listening
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(errors.Unavailable):
        metaadapt.Client(f"127.0.0.1:{port}", timeout=1.0)
