"""The session manager: queues, runs, aborts and follows measurement sessions.

Each session is an asyncio task on the server's event loop; the numerical work
(:func:`instrument.measurement.run_measurement`, synchronous) runs in a worker thread whose
``emit`` callback records the raw samples in the store (flushed every
``settings.flush_interval`` seconds, from the worker thread, so storage never blocks the
loop) and forwards the events to the loop thread-safely (``loop.call_soon_threadsafe``),
frames merged and decimated to ``settings.stream_rate`` samples per second and at most 25
messages per second per session (a live view: the store keeps every sample).

Scheduling: at most ``settings.max_simulated_sessions`` simulated sessions run at once and
hardware sessions strictly one at a time; the others wait in a FIFO queue per backend
(their ``queue_position`` is public), at most ``settings.max_queued`` in all (beyond,
:class:`QueueFull`). A request is validated once into a :class:`~server.spec.SessionSpec`
(bounded by ``settings.session_limits``); a running session whose device time or sample
count reaches those bounds is stopped and ends ``failed`` with its data. Abort sets the session's ``threading.Event``, which
the pipeline reads between blocks of samples; the session then ends ``aborted`` with its data
kept. An exception ends the session ``failed`` with the message; the server carries on.

Followers: :meth:`SessionManager.add_listener` registers ``callback(session_id, event)``,
called on the loop's thread with every instrument event (frames decimated) and a
:class:`SessionUpdate` on each status change; :meth:`SessionManager.subscribe` gives a
WebSocket client its own :class:`~server.stream.ClientQueue` of encoded messages.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from instrument.device import DeviceError, InterlockTripped, SampleBlock
from instrument.events import Frames, ResultReady, Status

from . import backends
from .schemas import SessionCreate, finite_or_none
from .settings import Settings
from .spec import SessionLimits, SessionSpec
from .store import FINISHED, SessionRow, Store
from .stream import (
    ClientQueue,
    Message,
    decimate,
    event_message,
    result_message,
    session_status_message,
)

__all__ = [
    "SessionManager",
    "SessionUpdate",
    "SessionNotFound",
    "SessionBusy",
    "QueueFull",
    "LimitReached",
    "Listener",
]

log = logging.getLogger(__name__)

FRAME_INTERVAL = 0.04  # [s] of wall time between two frame messages: below one 50 ms block,
# so a real-time session streams every block as it comes (at most 25 messages a second)
STATUS_INTERVAL = 0.1  # [s] of wall time between two progress messages of one phase
SHUTDOWN_GRACE = 5.0  # [s] a stopping server waits for running sessions to end
QUEUE_RETRY_AFTER = 30  # [s] a client refused by a full queue is told to wait


@dataclass(frozen=True)
class SessionUpdate:
    """A session changed status (queued, running, completed, failed, aborted, interrupted)."""

    status: str
    error: str | None = None


Listener = Callable[[str, object], None]


class SessionNotFound(LookupError):
    """No session with that id."""


class SessionBusy(RuntimeError):
    """The session is queued or running (it cannot be deleted yet)."""


class QueueFull(RuntimeError):
    """``settings.max_queued`` sessions already wait; ``retry_after`` [s] is a hint."""

    def __init__(self, message: str, retry_after: int = QUEUE_RETRY_AFTER):
        super().__init__(message)
        self.retry_after = retry_after


class LimitReached(RuntimeError):
    """A running session reached the server's device-time or sample bound."""


@dataclass(eq=False)
class _Run:
    """Live state of a queued or running session."""

    id: str
    spec: SessionSpec
    cancel: threading.Event = field(default_factory=threading.Event)
    subscribers: set[ClientQueue] = field(default_factory=set)
    status: str = "queued"
    phase: str | None = None
    progress: float = 0.0
    result: dict[str, Any] | None = None  # latest (partial) result
    final_sent: bool = False  # a final result message went out
    task: asyncio.Task | None = None
    recorder: _Recorder | None = None

    @property
    def backend(self) -> str:
        return self.spec.backend


class _Recorder:
    """The worker thread's ``emit``: stores samples in chunks and forwards events to the loop."""

    def __init__(self, store: Store, run: _Run, flush_interval: float,
                 forward: Callable[[object, Message | None], None], stream_step: int = 1,
                 clock: Callable[[], float] = time.monotonic,
                 limits: SessionLimits | None = None):
        self.store, self.run, self.flush_interval = store, run, flush_interval
        self.forward, self.stream_step, self.clock = forward, stream_step, clock
        limits = limits or SessionLimits()
        self.max_samples = min(limits.max_samples,
                               math.ceil(limits.max_device_seconds * run.spec.rate_hz))
        self.limits = limits
        self.samples = 0
        self.phase: str | None = None
        self.progress = 0.0
        self.partial: dict[str, Any] | None = None
        self._dirty_result = False
        self._to_store: list[tuple[str, SampleBlock]] = []
        self._to_stream: list[Frames] = []
        self._last_flush = self._last_frame = self._last_status = clock()

    def emit(self, event: object) -> None:
        now = self.clock()
        if isinstance(event, Frames):
            self.samples += len(event.block)
            if self.samples > self.max_samples:
                # Raised in the pipeline's read: the gripper is stopped, the data kept.
                raise LimitReached(
                    f"stopped at {self.samples / self.run.spec.rate_hz:.4g} s of device time "
                    f"({self.samples} samples): this server's limit is "
                    f"{self.limits.max_device_seconds:g} s (TWEEZERS_MAX_DEVICE_SECONDS) and "
                    f"{self.limits.max_samples} samples (TWEEZERS_MAX_SAMPLES)"
                )
            if self._to_stream and self._to_stream[-1].phase != event.phase:
                self._forward_frames()
            self._to_store.append((event.phase, event.block))
            self._to_stream.append(event)
            if now - self._last_frame >= FRAME_INTERVAL:
                self._forward_frames()
        elif isinstance(event, Status):
            changed = event.phase != self.phase
            self.phase, self.progress = event.phase, float(event.progress)
            if changed:
                self._forward_frames()
                self.flush(phase_changed=True, message=event.message)
            if changed or now - self._last_status >= STATUS_INTERVAL:
                self._last_status = now
                self.forward(event, event_message(self.run.id, event))
            return
        else:
            if isinstance(event, ResultReady):
                self.partial = finite_or_none(event.result.to_dict())
                self._dirty_result = True
            self._forward_frames()
            self.forward(event, event_message(self.run.id, event))
        if now - self._last_flush >= self.flush_interval:
            self.flush()

    def _forward_frames(self) -> None:
        if not self._to_stream:
            return
        phase = self._to_stream[0].phase
        block = SampleBlock.concatenate([f.block for f in self._to_stream])
        self._to_stream.clear()
        self._last_frame = self.clock()
        small, step = decimate(block, min_step=self.stream_step)
        event = Frames(phase, small)  # type: ignore[arg-type]
        self.forward(event, event_message(self.run.id, event, step))

    def flush(self, *, phase_changed: bool = False, message: str = "") -> None:
        """Write the pending samples, phase, progress and partial result (one transaction each)."""
        self._last_flush = self.clock()
        if self._to_store:
            chunks: list[tuple[str, dict]] = []
            start = 0
            items = self._to_store
            for i in range(1, len(items) + 1):
                if i == len(items) or items[i][0] != items[start][0]:
                    merged = SampleBlock.concatenate([b for _, b in items[start:i]])
                    chunks.append((items[start][0], merged.as_dict()))
                    start = i
            self._to_store = []
            self.store.append_traces(self.run.id, chunks)
        result = self.partial if self._dirty_result else None
        self._dirty_result = False
        self.store.update_progress(self.run.id, phase=self.phase, progress=self.progress,
                                   result=result, phase_changed=phase_changed, message=message)

    def close(self) -> None:
        """Forward the last frames and write everything still pending."""
        self._forward_frames()
        self.flush()


class SessionManager:
    """Runs measurement sessions against the store, the backends and the followers.

    Parameters
    ----------
    store : Store
        Where sessions, history and traces are kept.
    settings : Settings
        Limits, backend, flush interval.
    open_gripper : callable
        ``open_gripper(settings, spec) -> Gripper``; :func:`server.backends.open_gripper`.
    runner : callable, optional
        ``runner(gripper, protocol, emit, cancelled) -> MeasurementResult``;
        :func:`instrument.measurement.run_measurement` by default.
    """

    def __init__(self, store: Store, settings: Settings, *,
                 open_gripper: Callable[[Settings, SessionSpec], Any] = backends.open_gripper,
                 runner: Callable[..., Any] | None = None):
        self.store = store
        self.settings = settings
        self._open_gripper = open_gripper
        self._runner = runner
        self.limits = {"simulated": settings.max_simulated_sessions, "hardware": 1}
        self._queues: dict[str, deque[_Run]] = {b: deque() for b in self.limits}
        self._running: dict[str, set[_Run]] = {b: set() for b in self.limits}
        self._runs: dict[str, _Run] = {}
        self._listeners: list[Listener] = []
        self._executor = ThreadPoolExecutor(
            max_workers=settings.max_simulated_sessions + 2, thread_name_prefix="measurement"
        )
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closing = False

    # -- start-up ------------------------------------------------------------------------
    def warm_up(self, warm: Callable[[Settings], None] = backends.warm_up) -> None:
        """Load the pipeline and compile the simulator in a worker thread (non-blocking)."""
        self._warm = asyncio.get_running_loop().run_in_executor(
            self._executor, warm, self.settings
        )

    def warm_status(self) -> str | None:
        """None once warmed up (or if never asked to), else what is still going on or failed."""
        warm = getattr(self, "_warm", None)
        if warm is None:
            return None
        if not warm.done():
            return "warming up: loading the pipeline and the simulator (compiled on first start)"
        exc = warm.exception()
        return None if exc is None else f"the simulator could not start: {exc}"

    # -- followers -----------------------------------------------------------------------
    def add_listener(self, callback: Listener) -> None:
        """Call ``callback(session_id, event)`` on the loop's thread for every event."""
        self._listeners.append(callback)

    def remove_listener(self, callback: Listener) -> None:
        if callback in self._listeners:
            self._listeners.remove(callback)

    def subscribe(self, session_id: str) -> ClientQueue | None:
        """A new queue of the session's messages, or None if it is not queued or running."""
        run = self._runs.get(session_id)
        if run is None:
            return None
        queue = ClientQueue()
        run.subscribers.add(queue)
        return queue

    def unsubscribe(self, session_id: str, queue: ClientQueue) -> None:
        run = self._runs.get(session_id)
        if run is not None:
            run.subscribers.discard(queue)
        queue.close()

    def _notify(self, run: _Run, event: object, message: Message | None) -> None:
        if isinstance(event, Status):
            run.phase, run.progress = event.phase, float(event.progress)
        elif isinstance(event, ResultReady):
            run.result = finite_or_none(event.result.to_dict())
            run.final_sent = run.final_sent or event.final
        if message is not None:
            for queue in list(run.subscribers):
                queue.put(message)
        for callback in list(self._listeners):
            try:
                callback(run.id, event)
            except Exception:  # a follower's bug must not stop a measurement: log it
                log.exception("session listener %r failed on %s", callback, type(event).__name__)

    def _status_changed(self, run: _Run, *, final: bool = False) -> None:
        row = self.store.get_session(run.id)
        if row is None:
            return
        public = self.public(row)
        self._notify(run, SessionUpdate(public["status"], public["error"]),
                     session_status_message(public, final=final))

    # -- queries -------------------------------------------------------------------------
    def counts(self) -> tuple[int, int]:
        """(running, queued) sessions."""
        return (sum(len(s) for s in self._running.values()),
                sum(len(q) for q in self._queues.values()))

    def busy(self, backend: str) -> bool:
        """Whether a session of ``backend`` runs or waits."""
        return bool(self._running[backend]) or bool(self._queues[backend])

    @property
    def hardware_busy(self) -> bool:
        return bool(self._running["hardware"])

    def public(self, row: SessionRow) -> dict[str, Any]:
        """A stored row with the live phase, progress, partial result and queue position."""
        out = dict(row)
        out["queue_position"] = None
        run = self._runs.get(row["id"])
        if run is not None and row["status"] in ("queued", "running"):
            if run.status == "running":
                out["phase"], out["progress"] = run.phase, run.progress
                if run.result is not None:
                    out["result"] = run.result
            else:
                queue = self._queues[run.backend]
                out["queue_position"] = next(
                    (i for i, r in enumerate(queue) if r is run), None
                )
        return out

    def get(self, session_id: str) -> dict[str, Any]:
        row = self.store.get_session(session_id)
        if row is None:
            raise SessionNotFound(session_id)
        return self.public(row)

    # -- commands ------------------------------------------------------------------------
    def create(self, request: SessionCreate) -> dict[str, Any]:
        """Store a new session (committed before this returns) and queue it; its public dict.

        Raises
        ------
        instrument.config.ConfigError
            The request does not fit the instrument or the server's bounds (``loc`` is the
            field's path in the request body).
        QueueFull
            ``settings.max_queued`` sessions already wait for a backend.
        RuntimeError
            The server is shutting down.
        """
        spec = SessionSpec.from_request(
            request, default_backend=self.settings.backend,
            hardware_configured=self.settings.hardware_configured,
            limits=self.settings.session_limits,
        )
        return self.submit(spec)

    def submit(self, spec: SessionSpec) -> dict[str, Any]:
        """Store and queue a validated spec; its public dict (see :meth:`create`)."""
        if self._closing:
            raise RuntimeError("the server is shutting down")
        backend = spec.backend
        spec = dataclasses.replace(spec, device=backends.device_record(self.store, self.settings,
                                                                       backend))
        if len(self._running[backend]) >= self.limits[backend]:
            queued = self.counts()[1]
            if queued >= self.settings.max_queued:
                raise QueueFull(
                    f"the queue is full: {queued} sessions wait for a backend (at most "
                    f"{self.settings.max_queued}, TWEEZERS_MAX_QUEUED); retry later"
                )
        session_id = secrets.token_hex(8)
        row = self.store.create_session(session_id, spec.name, backend, spec.to_config())
        run = _Run(session_id, spec)
        self._runs[session_id] = run
        self._queues[backend].append(run)
        self._schedule()
        return self.public(self.store.get_session(session_id) or row)

    def abort(self, session_id: str) -> dict[str, Any]:
        """Ask a session to stop; a queued one ends at once, a running one within a block."""
        row = self.store.get_session(session_id)
        if row is None:
            raise SessionNotFound(session_id)
        run = self._runs.get(session_id)
        if run is not None:
            run.cancel.set()
            if run.status == "queued":
                self._queues[run.backend].remove(run)
                self._finish(run, "aborted", error=None, result=None)
        return self.get(session_id)

    def delete(self, session_id: str) -> None:
        row = self.store.get_session(session_id)
        if row is None:
            raise SessionNotFound(session_id)
        if row["status"] not in FINISHED or session_id in self._runs:
            raise SessionBusy(f"session {session_id} is {row['status']}: abort it first")
        self.store.delete_session(session_id)

    # -- running -------------------------------------------------------------------------
    def _schedule(self) -> None:
        for backend, queue in self._queues.items():
            while queue and len(self._running[backend]) < self.limits[backend]:
                run = queue.popleft()
                self._running[backend].add(run)
                run.status = "running"
                self.store.set_status(run.id, "running")
                run.task = asyncio.get_running_loop().create_task(
                    self._execute(run), name=f"session-{run.id}"
                )
        for queue in self._queues.values():  # the others moved up in their queue
            for run in queue:
                if run.subscribers:
                    self._status_changed(run)

    async def _execute(self, run: _Run) -> None:
        loop = asyncio.get_running_loop()
        status, error, result = "completed", None, None
        gripper = None
        aborted: type[BaseException] | None = None

        def forward(event: object, message: Message | None) -> None:
            loop.call_soon_threadsafe(self._notify, run, event, message)

        def work(gripper, runner):
            recorder = _Recorder(
                self.store, run, self.settings.flush_interval, forward,
                stream_step=math.ceil(run.spec.rate_hz / self.settings.stream_rate),
                limits=self.settings.session_limits,
            )
            run.recorder = recorder
            try:
                return runner(gripper, run.spec.protocol, recorder.emit, run.cancel.is_set)
            finally:
                recorder.close()

        try:
            self._status_changed(run)
            from instrument.measurement import MeasurementAborted, run_measurement

            aborted = MeasurementAborted
            runner = self._runner or run_measurement
            gripper = await loop.run_in_executor(self._executor, self._open_gripper,
                                                 self.settings, run.spec)
            if run.cancel.is_set():
                raise MeasurementAborted("aborted before the measurement started")
            measured = await loop.run_in_executor(self._executor, work, gripper, runner)
            result = finite_or_none(measured.to_dict())
        except InterlockTripped as exc:
            status, error = "failed", f"interlock tripped: {exc.reason}"
        except DeviceError as exc:
            status, error = "failed", f"device error: {exc}"
        except LimitReached as exc:
            status, error = "failed", str(exc)
        except Exception as exc:  # any failure ends this session only; the server carries on
            if (aborted is not None and isinstance(exc, aborted)) or run.cancel.is_set():
                # aborted, or failed while stopping on the user's request: the user's word counts
                if not (aborted is not None and isinstance(exc, aborted)):
                    log.info("session %s: %s while aborting", run.id, exc)
                if self._closing:
                    status, error = "interrupted", "the server stopped during the session"
                else:
                    status = "aborted"
            else:
                log.exception("session %s failed", run.id)
                status, error = "failed", f"{type(exc).__name__}: {exc}"
        finally:
            if gripper is not None:
                try:
                    await loop.run_in_executor(self._executor, gripper.close)
                except Exception:  # closing a broken device: the session is over anyway
                    log.exception("session %s: closing the gripper failed", run.id)
        if result is None and run.recorder is not None:
            result = run.recorder.partial
        self._running[run.backend].discard(run)
        try:
            self._finish(run, status, error=error, result=result)
        except Exception:  # the store failed: the row stays "running", marked interrupted later
            log.exception("session %s: recording its end (%s) failed", run.id, status)
            self._runs.pop(run.id, None)
            for queue in list(run.subscribers):
                queue.close()
        finally:
            self._schedule()  # the next session in the queue starts whatever happened here

    def _finish(self, run: _Run, status: str, *, error: str | None,
                result: dict[str, Any] | None) -> None:
        done = status == "completed"
        self.store.set_status(
            run.id, status, error=error, result=result,
            phase="done" if done else None, progress=1.0 if done else None,
        )
        run.status = status
        if result is not None and not run.final_sent:
            message = result_message(run.id, result, final=True)
            for queue in list(run.subscribers):
                queue.put(message)
        self._status_changed(run, final=True)
        self._runs.pop(run.id, None)
        for queue in list(run.subscribers):
            queue.close()
        run.subscribers.clear()

    async def shutdown(self) -> None:
        """Stop: queued sessions end ``interrupted``, running ones are asked to stop."""
        self._closing = True
        for queue in self._queues.values():
            while queue:
                self._finish(queue.popleft(), "interrupted",
                             error="the server stopped before the session started", result=None)
        tasks = [run.task for run in self._runs.values() if run.task is not None]
        for run in self._runs.values():
            run.cancel.set()
        if tasks:
            await asyncio.wait(tasks, timeout=SHUTDOWN_GRACE)
        self._executor.shutdown(wait=False, cancel_futures=True)
