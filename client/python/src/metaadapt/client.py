"""The metaadapt client: one channel to a server, and the calls of its
services in Python terms.

    from metaadapt import Client
    client = Client("127.0.0.1:50051")
    client.create_task("classic", split="train")
    with client.recorder() as rec:                 # metaadapt.Recorder
        ...
    wm = client.train_world_model(tasks=["classic"])          # version
    theta = client.train_policy(train_tasks=["classic"])      # version
    v = client.adapt("night", method="weighted")              # version
    weights = client.importance_weights("night")              # numpy
    agent = client.agent(task="night")                        # metaadapt.Agent

Every failed call raises the metaadapt.errors exception of its status code
(InvalidArgument, NotFound, ...), whose message names the field.

Thread safety: a Client may be shared by threads (gRPC channels and stubs
are thread safe); the iterators it returns belong to one thread each.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import grpc
import numpy as np

from metaadapt import errors
from metaadapt._transport import TlsOptions, Transport
from metaadapt.recorder import Recorder
from metaadapt.v1 import demonstration_pb2 as dpb
from metaadapt.v1 import model_pb2 as mpb
from metaadapt.v1 import training_pb2 as tpb
from metaadapt.v1 import world_model_pb2 as wpb

if TYPE_CHECKING:
    from metaadapt.agent import Agent  # imported when used: it loads the native extension

__all__ = ["Client", "JobResult", "ImportanceWeights", "TlsOptions"]


@dataclasses.dataclass(frozen=True)
class JobResult:
    """How a job ended: its id, the version it published (a policy version
    for train_policy and adapt, a world-model version for
    train_world_model) and its last progress report."""

    job_id: str
    version: int
    last: tpb.JobProgress


@dataclasses.dataclass
class ImportanceWeights:
    """A test task's importance weights P over D_train (PAPER.md Eq. 4), as
    GetImportanceWeights streams them: one row per training step, in
    D_train's order, and the summary.

    Arrays have one entry per row: episode_id and task (object arrays of
    str; empty for an episode deleted since), step_index (int64), p (the
    logits, float32) and weight (P = softmax(p), float32).
    """

    episode_id: np.ndarray
    step_index: np.ndarray
    task: np.ndarray
    p: np.ndarray
    weight: np.ndarray
    samples: int
    effective_sample_size: float
    mass_per_task: dict[str, float]
    # The audit lists: the lowest- (lowest first) and highest-weighted (highest
    # first) training steps, as ImportanceWeight messages.
    lowest: list[mpb.ImportanceWeight]
    highest: list[mpb.ImportanceWeight]
    policy_version: int
    job_id: str

    def to_pandas(self) -> Any:
        """The rows as a pandas DataFrame (needs the `pandas` extra)."""
        try:
            import pandas as pd
        except ImportError as e:  # an optional dependency
            raise ImportError("importance_weights(...).to_pandas() needs pandas: "
                              "pip install 'metaadapt[pandas]'") from e
        return pd.DataFrame({"episode_id": self.episode_id, "step_index": self.step_index,
                             "task": self.task, "p": self.p, "weight": self.weight})


def _enum(enum: Any, prefix: str, value: int | str | None, name: str) -> int:
    """An enum value from its number, its full name or its short name
    ("weighted" for ADAPT_METHOD_WEIGHTED)."""
    if value is None:
        return 0
    if isinstance(value, int):
        return value
    full = value if value.upper().startswith(prefix) else prefix + value.upper().replace("-", "_")
    try:
        return enum.Value(full)
    except ValueError:
        choices = ", ".join(n[len(prefix):].lower() for n in enum.keys() if not n.endswith("UNSPECIFIED"))
        raise errors.InvalidArgument(f"{name}: unknown value {value!r} (one of {choices})") from None


def _message(cls: Any, value: Any, name: str) -> Any:
    """A message from itself, a mapping of its fields, or None (empty)."""
    if value is None:
        return cls()
    if isinstance(value, cls):
        return value
    if isinstance(value, Mapping):
        try:
            return cls(**value)
        except (ValueError, TypeError) as e:
            raise errors.InvalidArgument(f"{name}: {e}") from None
    raise errors.InvalidArgument(f"{name}: expected {cls.DESCRIPTOR.full_name} or a dict of its fields")


class Client:
    """A connection to one metaadapt server: the calls of its services over
    a metaadapt._transport.Transport, whose arguments it takes (target, tls,
    token, timeout, max_message_bytes, keepalive_seconds,
    keepalive_timeout_seconds; their meaning is documented there)."""

    def __init__(self, target: str, *, tls: TlsOptions | None = None, token: str | None = None,
                 timeout: float = 10.0, max_message_bytes: int | None = None,
                 keepalive_seconds: float = 20.0, keepalive_timeout_seconds: float = 10.0) -> None:
        self.transport = Transport(target, tls=tls, token=token, timeout=timeout,
                                   max_message_bytes=max_message_bytes, keepalive_seconds=keepalive_seconds,
                                   keepalive_timeout_seconds=keepalive_timeout_seconds)
        self.target = target
        self.tls = tls
        self.max_message_bytes = self.transport.max_message_bytes
        self.channel = self.transport.channel
        self.demonstrations = self.transport.demonstrations
        self.training = self.transport.training
        self.models = self.transport.models

    @property
    def timeout(self) -> float:
        """The default deadline of unary calls, in seconds (settable)."""
        return self.transport.timeout

    @timeout.setter
    def timeout(self, seconds: float) -> None:
        self.transport.timeout = seconds

    @property
    def metadata(self) -> tuple[tuple[str, str], ...]:
        """The metadata sent with every call (the token, if any)."""
        return self.transport.metadata

    def close(self) -> None:
        """Closes the channel; calls in flight are cancelled."""
        self.transport.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ helpers --

    def _call(self, method: Callable[..., Any], request: Any, timeout: float | None = None) -> Any:
        return self.transport.call(method, request, timeout)

    def _stream(self, method: Callable[..., Any], request: Any,
                timeout: float | None = None) -> Iterator[Any]:
        return self.transport.stream(method, request, timeout)

    # -------------------------------------------------------------- tasks --

    def server_info(self) -> dpb.ServerInfo:
        return self._call(self.demonstrations.GetServerInfo, dpb.GetServerInfoRequest())

    def create_task(self, name: str, *, split: int | str = "train", action_count: int = 5,
                    labels: Mapping[str, str] | None = None) -> dpb.Task:
        """Creates a task. ALREADY_EXISTS (AlreadyExists) if one of that name
        exists with other settings."""
        task = dpb.Task(name=name, split=_enum(dpb.Split, "SPLIT_", split, "split"),
                        action_count=action_count, labels=dict(labels or {}))
        return self._call(self.demonstrations.CreateTask, dpb.CreateTaskRequest(task=task))

    def get_task(self, name: str) -> dpb.Task:
        return self._call(self.demonstrations.GetTask, dpb.GetTaskRequest(name=name))

    def list_tasks(self) -> list[dpb.Task]:
        return list(self._call(self.demonstrations.ListTasks, dpb.ListTasksRequest()).tasks)

    # ----------------------------------------------------------- episodes --

    def recorder(self, **options: Any) -> "Recorder":
        """A Recorder on this client's channel (options: Recorder's)."""
        return Recorder(self.transport, **options)

    def list_episodes(self, task: str = "") -> list[dpb.Episode]:
        return list(self._call(self.demonstrations.ListEpisodes,
                               dpb.ListEpisodesRequest(task=task)).episodes)

    def get_episode(self, episode_id: str, *, include_overrides: bool = False) -> dpb.GetEpisodeResponse:
        return self._call(self.demonstrations.GetEpisode,
                          dpb.GetEpisodeRequest(episode_id=episode_id, include_overrides=include_overrides))

    def read_steps(self, episode_id: str, *, start_index: int = 0, limit: int = 0,
                   skip_observations: bool = False) -> Iterator[dpb.Step]:
        """An episode's steps, in order (an iterator: the stream stays open
        while it is read)."""
        return self._stream(self.demonstrations.ReadSteps,
                            dpb.ReadStepsRequest(episode_id=episode_id, start_index=start_index,
                                                 limit=limit, skip_observations=skip_observations))

    def delete_episode(self, episode_id: str) -> None:
        self._call(self.demonstrations.DeleteEpisode, dpb.DeleteEpisodeRequest(episode_id=episode_id))

    # --------------------------------------------------------------- jobs --

    def _run_job(self, method: Callable[..., Any], request: Any, progress: bool | None,
                 version_field: str, label: str,
                 on_progress: Callable[[tpb.JobProgress], None] | None) -> JobResult:
        last: tpb.JobProgress | None = None
        bar = _ProgressBar(label, progress)
        try:
            for report in self._stream(method, request):
                last = report
                bar.update(report)
                if on_progress is not None:
                    on_progress(report)
        finally:
            bar.close()
        return _job_result(last, version_field)

    def train_world_model(self, *, tasks: Sequence[str] = (), episode_ids: Sequence[str] = (),
                          sources: Sequence[int | str] = (),
                          parameters: wpb.WorldModelParameters | Mapping[str, Any] | None = None,
                          progress: bool | None = None,
                          on_progress: Callable[[tpb.JobProgress], None] | None = None) -> JobResult:
        """Trains V and M (PAPER.md section 1) on the image episodes of the
        tasks (or the episodes named) and streams its progress until it ends.
        Returns the published world-model version (JobResult.version).

        progress: a tqdm bar (None: when stderr is a terminal and tqdm is
        installed). A job that fails raises its status' exception; one that
        is cancelled raises Cancelled.
        """
        request = _world_model_request(tasks, episode_ids, sources, parameters)
        return self._run_job(self.training.TrainWorldModel, request, progress, "world_model_version",
                             "world model", on_progress)

    def train_policy(self, *, train_tasks: Sequence[str] = (),
                     parameters: tpb.TrainPolicyParameters | Mapping[str, Any] | None = None,
                     initial_version: int = 0, states: int | str = "auto",
                     world_model_version: int = 0, progress: bool | None = None,
                     on_progress: Callable[[tpb.JobProgress], None] | None = None) -> JobResult:
        """Trains the global policy theta* on D_train (the train tasks' labelled
        steps), from scratch or from initial_version (DAgger aggregation).
        Returns the published policy version."""
        request = _train_policy_request(train_tasks, parameters, initial_version, states,
                                        world_model_version)
        return self._run_job(self.training.TrainPolicy, request, progress, "policy_version",
                             "train policy", on_progress)

    def adapt(self, test_task: str, *, method: int | str = "weighted", base_version: int = 0,
              train_tasks: Sequence[str] = (),
              parameters: tpb.AdaptParameters | Mapping[str, Any] | None = None,
              progress: bool | None = None,
              on_progress: Callable[[tpb.JobProgress], None] | None = None) -> JobResult:
        """Adapts theta* to a test task (PAPER.md Algorithm 1 for "weighted";
        "dagger" and "finetune" are the baselines) and returns the policy
        version published for the task."""
        request = _adapt_request(test_task, method, base_version, train_tasks, parameters)
        return self._run_job(self.training.Adapt, request, progress, "policy_version", f"adapt {test_task}",
                             on_progress)

    def start_train_world_model(self, **arguments: Any) -> str:
        """train_world_model's job, started and left running: its id (for
        watch_job, wait_job, cancel_job). Arguments: train_world_model's."""
        request = _world_model_request(arguments.pop("tasks", ()), arguments.pop("episode_ids", ()),
                                       arguments.pop("sources", ()), arguments.pop("parameters", None))
        _no_more(arguments)
        return self._start_job(self.training.TrainWorldModel, request)

    def start_train_policy(self, **arguments: Any) -> str:
        """train_policy's job, started and left running: its id."""
        request = _train_policy_request(arguments.pop("train_tasks", ()), arguments.pop("parameters", None),
                                        arguments.pop("initial_version", 0), arguments.pop("states", "auto"),
                                        arguments.pop("world_model_version", 0))
        _no_more(arguments)
        return self._start_job(self.training.TrainPolicy, request)

    def start_adapt(self, test_task: str, **arguments: Any) -> str:
        """adapt's job, started and left running: its id."""
        request = _adapt_request(test_task, arguments.pop("method", "weighted"),
                                 arguments.pop("base_version", 0), arguments.pop("train_tasks", ()),
                                 arguments.pop("parameters", None))
        _no_more(arguments)
        return self._start_job(self.training.Adapt, request)

    def _start_job(self, method: Callable[..., Any], request: Any) -> str:
        # The first report names the job; the job outlives the stream.
        stream = self._stream(method, request)
        try:
            first = next(stream)
        except StopIteration:
            raise errors.Unknown("job: the stream ended without a progress report") from None
        finally:
            stream.close()
        return first.job_id

    def watch_job(self, job_id: str) -> Iterator[tpb.JobProgress]:
        """A job's progress reports from now until it ends."""
        return self._stream(self.training.WatchJob, tpb.WatchJobRequest(job_id=job_id))

    def wait_job(self, job_id: str, *, progress: bool | None = None) -> JobResult:
        """Watches a job to its end; returns what it published (the version
        of its kind) or raises its error."""
        job = self.get_job(job_id)
        field = "world_model_version" if job.kind == tpb.JOB_KIND_TRAIN_WORLD_MODEL else "policy_version"
        return self._run_job(self.training.WatchJob, tpb.WatchJobRequest(job_id=job_id), progress, field,
                             job_id, None)

    def get_job(self, job_id: str) -> tpb.Job:
        return self._call(self.training.GetJob, tpb.GetJobRequest(job_id=job_id))

    def list_jobs(self, task: str = "") -> list[tpb.Job]:
        return list(self._call(self.training.ListJobs, tpb.ListJobsRequest(task=task)).jobs)

    def cancel_job(self, job_id: str) -> tpb.Job:
        """Requests cancellation; the job ends CANCELLED and publishes nothing."""
        return self._call(self.training.CancelJob, tpb.CancelJobRequest(job_id=job_id))

    # ------------------------------------------------------------- models --

    def fetch_policy(self, task: str = "", version: int = 0, *,
                     metadata_only: bool = False) -> mpb.Policy:
        """A task's policy ("" for the global theta*); version 0: the latest."""
        return self._call(self.models.GetPolicy,
                          mpb.GetPolicyRequest(task=task, version=version, metadata_only=metadata_only))

    def list_policies(self, task: str = "", *, all_tasks: bool = False) -> list[mpb.Policy]:
        return list(self._call(self.models.ListPolicies,
                               mpb.ListPoliciesRequest(task=task, all_tasks=all_tasks)).policies)

    def watch_policy(self, task: str = "", *, include_current: bool = True) -> Iterator[mpb.Policy]:
        """Every new version of a task's policy as it is published (and the
        current one first, with include_current). An endless iterator: break
        out of it, or close the client, to stop."""
        return self._stream(self.models.WatchPolicy,
                            mpb.WatchPolicyRequest(task=task, include_current=include_current))

    def fetch_world_model(self, version: int = 0, *, metadata_only: bool = False,
                          timeout: float = 60.0) -> wpb.WorldModel:
        """A world model (version 0: the latest), reassembled from its chunks
        and checked against the size and XXH64 the server sent (DataLoss if
        they differ)."""
        model, _ = self._fetch_world_model(version, metadata_only, False, timeout)
        return model

    def fetch_reconstruction_sheet(self, version: int = 0, *, timeout: float = 60.0) -> bytes:
        """The PNG of a world model's reconstructions (frames and V's decodings)."""
        _, sheet = self._fetch_world_model(version, False, True, timeout)
        return sheet

    def _fetch_world_model(self, version: int, metadata_only: bool, sheet: bool,
                           timeout: float) -> tuple[wpb.WorldModel, bytes]:
        from metaadapt import _native

        header: wpb.WorldModel | None = None
        expected, expected_hash = -1, 0
        parts: list[bytes] = []
        png = b""
        request = wpb.GetWorldModelRequest(version=version, metadata_only=metadata_only,
                                           include_reconstruction_sheet=sheet)
        for chunk in self._stream(self.models.GetWorldModel, request, timeout=timeout):
            if chunk.HasField("header"):
                header = chunk.header
                expected, expected_hash = chunk.serialized_bytes, chunk.serialized_xxh64
            parts.append(chunk.data)
            if chunk.reconstruction_sheet_png:
                png = chunk.reconstruction_sheet_png
        if metadata_only:
            if header is None:
                raise errors.DataLoss("world model: no header received")
            return header, png
        data = b"".join(parts)
        if expected < 0 or len(data) != expected or _native.hash64(data) != expected_hash:
            raise errors.DataLoss(f"world model: received {len(data)} bytes, the server announced "
                                  f"{expected} (or the hash differs)")
        model = wpb.WorldModel()
        model.ParseFromString(data)
        return model, png

    def list_world_models(self) -> list[wpb.WorldModel]:
        return list(self._call(self.models.ListWorldModels, wpb.ListWorldModelsRequest()).world_models)

    def read_states(self, episode_id: str, *, world_model_version: int = 0, start_index: int = 0,
                    limit: int = 0) -> tuple[np.ndarray, np.ndarray, int]:
        """The states the server computed for an episode's steps: (step
        indices (int64, L), states (float32, L x state_dim), the world-model
        version)."""
        indices: list[int] = []
        rows: list[Sequence[float]] = []
        version = 0
        request = wpb.ReadStatesRequest(episode_id=episode_id, world_model_version=world_model_version,
                                        start_index=start_index, limit=limit)
        for chunk in self._stream(self.models.ReadStates, request):
            version = chunk.world_model_version
            for s in chunk.states:
                indices.append(s.step_index)
                rows.append(s.state)
        states = np.array(rows, dtype=np.float32) if rows else np.zeros((0, 0), np.float32)
        return np.array(indices, dtype=np.int64), states, version

    def importance_weights(self, test_task: str, *, limit: int = 0,
                           audit_size: int = 10) -> ImportanceWeights:
        """The importance weights of a test task's latest weighted adaptation,
        with the per-task mass and the audit lists."""
        episode, step, task, p, weight = [], [], [], [], []
        summary: mpb.WeightsSummary | None = None
        request = mpb.GetImportanceWeightsRequest(test_task=test_task, limit=limit, audit_size=audit_size)
        for chunk in self._stream(self.models.GetImportanceWeights, request):
            if chunk.HasField("summary"):
                summary = chunk.summary
                continue
            w = chunk.weight
            episode.append(w.episode_id)
            step.append(w.step_index)
            task.append(w.task)
            p.append(w.p)
            weight.append(w.weight)
        if summary is None:
            raise errors.DataLoss("importance weights: the stream ended without its summary")
        return ImportanceWeights(
            episode_id=np.array(episode, dtype=object), step_index=np.array(step, dtype=np.int64),
            task=np.array(task, dtype=object), p=np.array(p, dtype=np.float32),
            weight=np.array(weight, dtype=np.float32), samples=summary.samples,
            effective_sample_size=summary.effective_sample_size,
            mass_per_task=dict(summary.mass_per_task), lowest=list(summary.lowest),
            highest=list(summary.highest), policy_version=summary.policy_version, job_id=summary.job_id)

    def agent(self, task: str = "", *, policy_version: int = 0, world_model_version: int | None = None,
              threads: int = 1) -> "Agent":
        """An Agent with a task's policy ("" for theta*) and the world model
        it was trained on (or world_model_version, 0: the latest)."""
        from metaadapt.agent import Agent

        policy = self.fetch_policy(task, policy_version)
        if world_model_version is None:
            world_model_version = policy.provenance.world_model_version
        return Agent(self.fetch_world_model(world_model_version), policy, threads=threads)


def _world_model_request(tasks: Sequence[str], episode_ids: Sequence[str], sources: Sequence[int | str],
                         parameters: Any) -> wpb.TrainWorldModelRequest:
    return wpb.TrainWorldModelRequest(
        tasks=list(tasks), episode_ids=list(episode_ids),
        sources=[_enum(dpb.Source, "SOURCE_", s, "sources") for s in sources],
        parameters=_message(wpb.WorldModelParameters, parameters, "parameters"))


def _train_policy_request(train_tasks: Sequence[str], parameters: Any, initial_version: int,
                          states: int | str, world_model_version: int) -> tpb.TrainPolicyRequest:
    return tpb.TrainPolicyRequest(
        train_tasks=list(train_tasks), parameters=_message(tpb.TrainPolicyParameters, parameters, "parameters"),
        initial_version=initial_version, states=_enum(tpb.StateInput, "STATE_INPUT_", states, "states"),
        world_model_version=world_model_version)


def _adapt_request(test_task: str, method: int | str, base_version: int, train_tasks: Sequence[str],
                   parameters: Any) -> tpb.AdaptRequest:
    return tpb.AdaptRequest(
        test_task=test_task, method=_enum(tpb.AdaptMethod, "ADAPT_METHOD_", method, "method"),
        base_version=base_version, train_tasks=list(train_tasks),
        parameters=_message(tpb.AdaptParameters, parameters, "parameters"))


def _no_more(arguments: Mapping[str, Any]) -> None:
    if arguments:
        raise TypeError(f"unexpected arguments: {', '.join(sorted(arguments))}")


def _job_result(last: tpb.JobProgress | None, version_field: str) -> JobResult:
    if last is None:
        raise errors.Unknown("job: the stream ended without a progress report")
    if last.state == tpb.JOB_STATE_SUCCEEDED:
        return JobResult(last.job_id, getattr(last, version_field), last)
    if last.state == tpb.JOB_STATE_CANCELLED:
        raise errors.Cancelled(f"job {last.job_id}: cancelled")
    if last.state == tpb.JOB_STATE_FAILED:
        raise errors.error_from_code(last.error_code or grpc.StatusCode.UNKNOWN.value[0],
                                     f"job {last.job_id}: {last.error}")
    raise errors.Unknown(f"job {last.job_id}: the stream ended in state "
                         f"{tpb.JobState.Name(last.state)}")


class _ProgressBar:
    """A tqdm bar over a job's iterations, when asked for (or, by default,
    when stderr is a terminal and tqdm is installed)."""

    def __init__(self, label: str, enabled: bool | None) -> None:
        self._bar: Any = None
        asked = enabled is not None
        if not (enabled if asked else sys.stderr.isatty()):
            return
        try:
            from tqdm import tqdm
        except ImportError as e:  # an optional dependency
            if not asked:
                return
            raise ImportError("progress=True needs tqdm: pip install 'metaadapt[progress]'") from e
        self._bar = tqdm(desc=label, unit="it", leave=True)

    def update(self, report: tpb.JobProgress) -> None:
        if self._bar is None:
            return
        if report.iterations and self._bar.total != report.iterations:
            self._bar.total = report.iterations
        self._bar.n = report.iteration
        postfix = {"state": tpb.JobState.Name(report.state).removeprefix("JOB_STATE_").lower()}
        if report.test_loss:
            postfix["test_loss"] = f"{report.test_loss:.4g}"
        if report.HasField("world_model"):
            postfix["phase"] = report.world_model.phase
        self._bar.set_postfix(postfix, refresh=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
