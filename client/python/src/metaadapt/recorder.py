"""Recorder: the client side of DemonstrationService.Record, with the C++
Recorder's promise (client/lib/recorder.h). It streams an episode's start,
steps, override events and end; keeps every message until the server
acknowledges it as committed; and when the connection drops (UNAVAILABLE),
reconnects with exponential backoff, re-opens its episodes, learns from the
acks of those starts what is already stored, and resends exactly the rest.
The server recognises a resent message it already committed, so nothing is
lost and nothing is stored twice.

    with client.recorder() as rec:
        ep = rec.start_episode("classic", source="expert")
        for frame, action in demo:                 # frame: H x W x 3 uint8
            rec.add_step(ep, frame, expert_action=action)
        rec.end_episode(ep)
    # leaving the block flushes: everything is committed, or it raised

Memory: at most max_unacked messages are held; add_step blocks beyond that
until acks arrive (backpressure instead of unbounded buffering).

Thread safety: every public method may be called from any thread. One
background thread runs the stream and reads its acks; gRPC's own thread
writes the requests.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import random
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import grpc
import numpy as np

from metaadapt import errors
from metaadapt._transport import Transport
from metaadapt.v1 import demonstration_pb2 as dpb

__all__ = ["Recorder", "EpisodeProgress"]


@dataclasses.dataclass(frozen=True)
class EpisodeProgress:
    """Committed progress of one episode, as the server last acknowledged it."""

    committed_steps: int = 0
    committed_overrides: int = 0
    ended: bool = False


class _Kind(enum.Enum):
    START = 0
    STEP = 1
    OVERRIDE = 2
    END = 3


@dataclasses.dataclass
class _Episode:
    start: dpb.EpisodeStart
    steps_added: int = 0
    overrides_added: int = 0
    end_added: bool = False
    progress: EpisodeProgress = EpisodeProgress()
    start_acked: bool = False  # on the current stream


@dataclasses.dataclass
class _Item:
    kind: _Kind
    episode: _Episode
    ordinal: int  # the step's index, or the override's position in its episode
    request: dpb.RecordRequest
    nbytes: int


_SOURCES = {"expert": dpb.SOURCE_EXPERT, "agent": dpb.SOURCE_AGENT, "human": dpb.SOURCE_HUMAN}
_OVERRIDE_KINDS = {"start": dpb.OverrideEvent.KIND_START, "end": dpb.OverrideEvent.KIND_END}
# Retried: the connection dropped or the server is shutting down
# (UNAVAILABLE), or the transport cut the call (CANCELLED, not by us).
_RETRYABLE = (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.CANCELLED)


def observation(value: Any) -> dpb.Observation:
    """An Observation from a frame (an H x W x 3 uint8 array: raw RGB8), a
    feature vector (a 1-D float array or sequence), encoded PNG or JPEG
    bytes, an EncodedImage or an Observation."""
    if isinstance(value, dpb.Observation):
        return value
    if isinstance(value, dpb.EncodedImage):
        return dpb.Observation(image=value)
    if isinstance(value, (bytes, bytearray, memoryview)):
        data = bytes(value)
        if data.startswith(b"\x89PNG\r\n\x1a\n"):
            encoding = dpb.IMAGE_ENCODING_PNG
        elif data.startswith(b"\xff\xd8"):
            encoding = dpb.IMAGE_ENCODING_JPEG
        else:
            raise errors.InvalidArgument("observation: bytes that are neither PNG nor JPEG "
                                         "(pass raw frames as an H x W x 3 uint8 array)")
        return dpb.Observation(image=dpb.EncodedImage(encoding=encoding, data=data))
    array = np.asarray(value)
    if array.ndim == 3 and array.dtype == np.uint8:
        if array.shape[2] != 3:
            raise errors.InvalidArgument(f"observation: a frame must have 3 channels (RGB), not {array.shape[2]}")
        return dpb.Observation(image=dpb.EncodedImage(
            encoding=dpb.IMAGE_ENCODING_RAW_RGB8, data=np.ascontiguousarray(array).tobytes(),
            width=array.shape[1], height=array.shape[0]))
    if array.ndim == 1 and np.issubdtype(array.dtype, np.number):
        return dpb.Observation(features=dpb.FeatureVector(values=array.astype(np.float32).tolist()))
    raise errors.InvalidArgument(f"observation: expected an H x W x 3 uint8 frame, a 1-D feature vector, "
                                 f"or PNG/JPEG bytes; got an array of shape {array.shape} and dtype {array.dtype}")


class Recorder:
    """Streams episodes to a server and keeps them until they are committed.

    Args:
        client: a metaadapt.Client or its Transport (their channel and token
            are used), or a "host:port" target, for which the Recorder makes
            its own connection (client_options: Transport's: tls, token,
            timeout, ...).
        max_unacked: messages held until acked; add_step blocks beyond this.
        max_batch_steps, max_batch_bytes: consecutive queued steps go out as
            one StepBatch of at most this many steps or (about) bytes.
        linger: seconds the sender waits for a fuller batch while fewer than
            max_batch_steps / 2 steps wait (starts, overrides, ends and flush
            send at once); 0 sends each step as soon as it is queued.
        initial_backoff, max_backoff: reconnect backoff in seconds, doubling
            from initial to max, with jitter.
        reconnect_deadline: seconds without a working stream after which the
            recording fails with Unavailable.
        on_ack: called with (episode_id, EpisodeProgress) for every ack, on
            the thread that reads acks: keep it short, and call nothing that
            waits for acks (flush, close, a blocking add_step).
    """

    def __init__(self, client: Any, *, max_unacked: int = 4096, max_batch_steps: int = 64,
                 max_batch_bytes: int = 1 << 20, linger: float = 0.002, initial_backoff: float = 0.05,
                 max_backoff: float = 2.0, reconnect_deadline: float = 60.0,
                 on_ack: Callable[[str, EpisodeProgress], None] | None = None,
                 **client_options: Any) -> None:
        if max_unacked < 1:
            raise errors.InvalidArgument("max_unacked: must be positive")
        if max_batch_steps < 1:
            raise errors.InvalidArgument("max_batch_steps: must be positive")
        # A target makes a connection of its own; a Client (or anything with
        # a transport) lends its own.
        self._owns_client = isinstance(client, str)
        self._client: Transport = (Transport(client, **client_options) if self._owns_client
                                   else getattr(client, "transport", client))
        self._stub = self._client.demonstrations
        self._max_unacked = max_unacked
        self._max_batch_steps = max_batch_steps
        self._max_batch_bytes = max_batch_bytes
        self._linger = linger
        self._initial_backoff = initial_backoff
        self._max_backoff = max_backoff
        self._reconnect_deadline = reconnect_deadline
        self._on_ack = on_ack

        # Producers are serialised by _add_lock, so that an episode's
        # messages reach the outbox in the order of their ordinals; _cv's
        # lock guards everything below it.
        self._add_lock = threading.Lock()
        self._cv = threading.Condition()
        self._episodes: dict[str, _Episode] = {}
        # Unacked messages in the order they were queued; _next_send is the
        # first not yet written on the current stream.
        self._outbox: collections.deque[_Item] = collections.deque()
        self._next_send = 0
        self._stream_broken = False
        # Counts streams: a generator of an earlier stream that gRPC has not
        # yet let go of sees it changed and stops, so it cannot take items of
        # the current stream's outbox cursor.
        self._stream_id = 0
        self._closing = False
        self._urgent = False
        self._stopped = False
        self._worker_done = False
        self._active_call: Any = None
        self._error: errors.MetaadaptError | None = None
        self._reconnects = 0
        self._acks_with_progress = 0
        self._closed = False
        self._worker = threading.Thread(target=self._run, name="metaadapt-recorder", daemon=True)
        self._worker.start()

    # ------------------------------------------------------------ public --

    def start_episode(self, task: str, *, episode_id: str | None = None, trial: int = 0,
                      source: int | str = "expert", policy_version: int = 0,
                      labels: Mapping[str, str] | None = None) -> str:
        """Opens an episode and returns its id (a new UUID unless given).
        Starting an id again with the same settings is a no-op."""
        if isinstance(source, str):
            if source not in _SOURCES:
                raise errors.InvalidArgument(f"source: unknown value {source!r} (one of {', '.join(_SOURCES)})")
            source = _SOURCES[source]
        start = dpb.EpisodeStart(episode_id=episode_id or str(uuid.uuid4()), task=task, trial=trial,
                                 source=source, policy_version=policy_version, labels=dict(labels or {}))
        self.start_episode_message(start)
        return start.episode_id

    def start_episode_message(self, start: dpb.EpisodeStart) -> None:
        """start_episode with the message itself."""
        with self._add_lock:
            with self._cv:
                self._check_usable()
                held = self._episodes.get(start.episode_id)
                if held is not None:
                    if held.start != start:
                        raise errors.FailedPrecondition(
                            f"episode {start.episode_id}: started already with other settings")
                    return
                episode = _Episode(start=dpb.EpisodeStart())
                episode.start.CopyFrom(start)
                self._episodes[start.episode_id] = episode
            request = dpb.RecordRequest(start=start)
            self._enqueue(_Item(_Kind.START, episode, 0, request, request.ByteSize()))

    def add_step(self, episode_id: str, observation_value: Any, *, expert_action: int | None = None,
                 agent_action: int | None = None, expert_in_control: bool = False,
                 timestamp_ns: int | None = None) -> int:
        """Queues the episode's next step and returns its index. The
        observation is a frame (H x W x 3 uint8, sent as raw RGB8), a feature
        vector, PNG/JPEG bytes, or an Observation; timestamp_ns defaults to
        now."""
        step = dpb.Step(episode_id=episode_id, observation=observation(observation_value),
                        expert_in_control=expert_in_control,
                        timestamp_ns=time.time_ns() if timestamp_ns is None else timestamp_ns)
        if expert_action is not None:
            step.expert_action = int(expert_action)
        if agent_action is not None:
            step.agent_action = int(agent_action)
        return self.add_step_message(step, assign_index=True)

    def add_step_message(self, step: dpb.Step, *, assign_index: bool = False) -> int:
        """Queues a Step message. Its index must be the episode's next (or
        is set to it with assign_index). Returns the index."""
        return self._add(_Kind.STEP, step.episode_id, step, assign_index)

    def add_override(self, episode_id: str, kind: int | str, step_index: int, reason: str = "") -> None:
        """An override event: the expert took control at step_index
        ("start") or handed it back ("end"); step_index is a step already
        added or the next."""
        if isinstance(kind, str):
            if kind not in _OVERRIDE_KINDS:
                raise errors.InvalidArgument(f"kind: unknown value {kind!r} (start or end)")
            kind = _OVERRIDE_KINDS[kind]
        event = dpb.OverrideEvent(episode_id=episode_id, kind=kind, step_index=step_index, reason=reason)
        self._add(_Kind.OVERRIDE, episode_id, event, False)

    def end_episode(self, episode_id: str) -> None:
        """Ends the episode with the number of steps added."""
        self._add(_Kind.END, episode_id, dpb.EpisodeEnd(episode_id=episode_id), False)

    def flush(self, timeout: float = 30.0) -> None:
        """Waits until everything queued is committed. DeadlineExceeded on
        timeout; the recording's error if it failed."""
        with self._cv:
            self._urgent = True
            self._cv.notify_all()
            done = self._cv.wait_for(lambda: not self._outbox or self._error is not None or self._stopped,
                                     timeout)
            if self._error is not None:
                raise self._error
            if not done:
                raise errors.DeadlineExceeded(
                    f"flush: {len(self._outbox)} messages not acknowledged after {timeout:g} s")
            if self._outbox:
                raise errors.FailedPrecondition("recorder stopped with messages unsent")

    def close(self, timeout: float = 30.0) -> None:
        """Flushes, then closes the stream; returns within about `timeout`
        whatever the server or the link does (a stream whose end has not
        come by then is cancelled). Raises what flush raised. Further calls
        fail."""
        if self._closed:
            return
        self._closed = True
        deadline = time.monotonic() + timeout
        flush_error: errors.MetaadaptError | None = None
        try:
            self.flush(timeout)
        except errors.MetaadaptError as e:
            flush_error = e
        with self._cv:
            self._closing = True
            if flush_error is not None:
                self._stopped = True  # give up on what is left
                self._stream_broken = True
                if self._active_call is not None:
                    self._active_call.cancel()
            self._cv.notify_all()
            # Everything is acked: the stream ends when the server sends its
            # status. One that does not is cancelled at the deadline; nothing
            # acked is lost by it.
            finished = self._cv.wait_for(lambda: self._worker_done,
                                         max(deadline - time.monotonic(), 1.0))
            if not finished:
                self._stopped = True
                self._stream_broken = True
                if self._active_call is not None:
                    self._active_call.cancel()
                self._cv.notify_all()
        self._worker.join(timeout=5.0)
        if self._owns_client:
            self._client.close()
        if flush_error is not None:
            raise flush_error

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
            return
        # Leaving on an exception: still try to commit what was added, but let
        # the original exception propagate.
        try:
            self.close()
        except errors.MetaadaptError:
            pass

    def progress(self, episode_id: str) -> EpisodeProgress:
        """The episode's committed progress (all zero if unknown)."""
        with self._cv:
            episode = self._episodes.get(episode_id)
            return episode.progress if episode is not None else EpisodeProgress()

    def added(self, episode_id: str) -> tuple[int, int, bool] | None:
        """(steps, overrides, ended) added to an episode, or None if this
        Recorder does not hold it."""
        with self._cv:
            e = self._episodes.get(episode_id)
            return None if e is None else (e.steps_added, e.overrides_added, e.end_added)

    @property
    def reconnects(self) -> int:
        """Times the stream was re-established after a failure."""
        with self._cv:
            return self._reconnects

    @property
    def error(self) -> errors.MetaadaptError | None:
        """The error that ended the recording, or None."""
        with self._cv:
            return self._error

    # ----------------------------------------------------------- producer --

    def _check_usable(self) -> None:
        if self._error is not None:
            raise self._error
        if self._closing or self._stopped:
            raise errors.FailedPrecondition("recorder: closed")

    def _add(self, kind: _Kind, episode_id: str, message: Any, assign_index: bool) -> int:
        with self._add_lock:
            with self._cv:
                self._check_usable()
                episode = self._episodes.get(episode_id)
                if episode is None:
                    raise errors.FailedPrecondition(f"episode {episode_id}: not started on this recorder")
                if episode.end_added:
                    raise errors.FailedPrecondition(f"episode {episode_id}: ended already")
                if kind is _Kind.STEP:
                    if assign_index:
                        message.index = episode.steps_added
                    elif message.index != episode.steps_added:
                        raise errors.FailedPrecondition(
                            f"step.index: {message.index}, but the episode's next step is {episode.steps_added}")
                    ordinal = episode.steps_added
                    episode.steps_added += 1
                    request = dpb.RecordRequest(step=message)
                elif kind is _Kind.OVERRIDE:
                    ordinal = episode.overrides_added
                    episode.overrides_added += 1
                    request = dpb.RecordRequest(override_event=message)
                else:
                    message.step_count = episode.steps_added
                    ordinal = 0
                    episode.end_added = True
                    request = dpb.RecordRequest(end=message)
            self._enqueue(_Item(kind, episode, ordinal, request, request.ByteSize()))
            return ordinal

    def _enqueue(self, item: _Item) -> None:
        with self._cv:
            self._cv.wait_for(lambda: len(self._outbox) < self._max_unacked or self._error is not None
                              or self._stopped)
            self._check_usable()
            self._outbox.append(item)
            if item.kind is not _Kind.STEP:
                self._urgent = True
            self._cv.notify_all()

    # --------------------------------------------------------------- acks --

    @staticmethod
    def _acked(item: _Item) -> bool:
        p = item.episode.progress
        if item.kind is _Kind.START:
            return item.episode.start_acked
        if item.kind is _Kind.STEP:
            return p.committed_steps > item.ordinal
        if item.kind is _Kind.OVERRIDE:
            return p.committed_overrides > item.ordinal
        return p.ended

    def _prune_locked(self) -> None:
        # Acks are per episode, so acked messages can sit behind unacked ones
        # of another episode: drop every acked one, keeping the order.
        kept: collections.deque[_Item] = collections.deque()
        kept_before_cursor = 0
        for i, item in enumerate(self._outbox):
            if self._acked(item):
                continue
            if i < self._next_send:
                kept_before_cursor += 1
            kept.append(item)
        self._outbox = kept
        self._next_send = kept_before_cursor

    def _handle_ack(self, ack: dpb.RecordAck) -> None:
        with self._cv:
            episode = self._episodes.get(ack.episode_id)
            if episode is None:
                return
            episode.start_acked = True
            old = episode.progress
            new = EpisodeProgress(max(old.committed_steps, ack.committed_steps),
                                  max(old.committed_overrides, ack.committed_overrides),
                                  old.ended or ack.ended)
            if new != old:
                self._acks_with_progress += 1
            episode.progress = new
            # Drop acked messages from the front (the common case: one episode
            # at a time); walk the whole outbox only when it is full.
            while self._outbox and self._acked(self._outbox[0]):
                self._outbox.popleft()
                if self._next_send > 0:
                    self._next_send -= 1
            if len(self._outbox) >= self._max_unacked:
                self._prune_locked()
            self._cv.notify_all()
        if self._on_ack is not None:
            self._on_ack(ack.episode_id, new)

    # ------------------------------------------------------------- stream --

    def _requests(self, stream_id: int, starts: list[dpb.RecordRequest]) -> Iterator[dpb.RecordRequest]:
        """Stream `stream_id`'s requests (gRPC's thread iterates it): the
        starts of the open episodes, then, once their acks said what is
        committed, the outbox in order, coalescing consecutive steps into
        StepBatches. Returning half-closes the stream."""
        yield from starts
        cv = self._cv

        def gone() -> bool:
            return self._stream_broken or self._stream_id != stream_id

        if starts:
            with cv:
                cv.wait_for(lambda: gone() or all(
                    self._episodes[r.start.episode_id].start_acked for r in starts), 10.0)
                if gone():
                    return
                self._prune_locked()
        while True:
            with cv:
                cv.wait_for(lambda: gone() or self._next_send < len(self._outbox)
                            or (self._closing and not self._outbox))
                if gone() or self._next_send >= len(self._outbox):
                    return  # broken, or closing with everything acked
                # Linger briefly for a fuller batch when only a few steps wait
                # and nothing asks for them to go now: each write wakes
                # threads on both sides, which costs more than the step.
                def full() -> bool:
                    return (gone() or self._urgent or self._closing
                            or len(self._outbox) - self._next_send >= self._max_batch_steps // 2)
                if not full() and self._linger > 0:
                    cv.wait_for(full, self._linger)
                    if gone():
                        return
                self._urgent = False
                item = self._outbox[self._next_send]
                self._next_send += 1
                # A start already re-sent at the top of this stream is skipped.
                if item.kind is _Kind.START and item.episode.start_acked:
                    continue
                picked = [item]
                if item.kind is _Kind.STEP:
                    nbytes = item.nbytes
                    while (self._next_send < len(self._outbox)
                           and self._outbox[self._next_send].kind is _Kind.STEP
                           and len(picked) < self._max_batch_steps and nbytes < self._max_batch_bytes):
                        following = self._outbox[self._next_send]
                        self._next_send += 1
                        picked.append(following)
                        nbytes += following.nbytes
            if item.kind is _Kind.STEP:
                batch = dpb.RecordRequest()
                batch.steps.steps.extend(p.request.step for p in picked)
                yield batch
            else:
                yield item.request

    def _run_stream(self) -> tuple[grpc.StatusCode, str]:
        """One stream's life: its final status."""
        with self._cv:
            self._stream_broken = False
            self._stream_id += 1
            starts = []
            for episode in self._episodes.values():
                episode.start_acked = False
                if not episode.progress.ended:
                    starts.append(dpb.RecordRequest(start=episode.start))
            self._next_send = 0
            if self._stopped:
                return grpc.StatusCode.CANCELLED, "recorder stopped"
            call = self._stub.Record(self._requests(self._stream_id, starts), metadata=self._client.metadata)
            self._active_call = call
        code, details = grpc.StatusCode.OK, ""
        try:
            for ack in call:
                self._handle_ack(ack)
        except grpc.RpcError as e:
            code, details = e.code(), e.details() or ""
        finally:
            with self._cv:
                self._stream_broken = True
                self._active_call = None
                clean_close = self._closing and not self._outbox
                self._cv.notify_all()
        if clean_close:
            return code, details
        if code == grpc.StatusCode.OK:
            return grpc.StatusCode.UNAVAILABLE, "stream ended early"
        return code, details

    def _run(self) -> None:
        rng = random.Random()
        backoff = self._initial_backoff
        failing_since: float | None = None
        first = True
        try:
            while True:
                with self._cv:
                    if not first:
                        self._reconnects += 1
                    acks_before = self._acks_with_progress
                first = False
                started = time.monotonic()
                code, details = self._run_stream()
                with self._cv:
                    if self._stopped:
                        break
                    if code == grpc.StatusCode.OK or (self._closing and not self._outbox):
                        break
                    if code not in _RETRYABLE:
                        self._error = errors.error_from_code(code, f"recording failed: {details}")
                        break
                    # A stream that made progress resets the backoff and the
                    # deadline: one that lasted, or one whose acks moved an
                    # episode on.
                    if time.monotonic() - started > 1.0 or self._acks_with_progress > acks_before:
                        backoff = self._initial_backoff
                        failing_since = None
                    if failing_since is None:
                        failing_since = time.monotonic()
                    if time.monotonic() - failing_since > self._reconnect_deadline:
                        self._error = errors.Unavailable(
                            f"recording failed: no working stream for {self._reconnect_deadline:g} s; "
                            f"last error: {details}")
                        break
                    wait = backoff * rng.uniform(0.5, 1.0)
                    backoff = min(backoff * 2, self._max_backoff)
                    self._cv.wait_for(lambda: self._stopped, wait)
                    if self._stopped:
                        break
        finally:
            with self._cv:
                self._stopped = True
                self._worker_done = True
                self._cv.notify_all()
