"""Live stream messages of a session and the per-client queue with backpressure.

A session's events become JSON messages (``type`` = ``status``, ``frame``, ``estimate``,
``result``), encoded once and fanned out to every subscriber. Each subscriber (a WebSocket
client) has a :class:`ClientQueue`: control messages (status, estimate, result) are never
dropped; frames are bounded, and when a slow client's queue is full the oldest frames are
dropped (the next frame says how many), so a slow client sees decimated frames and never
stalls the session, the other clients or the server.

Message shapes (every one has ``type`` and ``session``): ``status`` (``status``, ``phase``,
``progress``, ``message``, ``error``, ``queue_position``), ``frame`` (``phase``, the arrays
``t, theta2, theta4, tau2, v2, v4``, ``decimation``: every n-th sample kept, ``dropped``:
frames this client missed just before this one), ``estimate`` (``kind`` = ``stiffness`` with
``stiffness`` and ``operating_point``, or ``frequency`` with ``index``, ``converged`` and
``result``), ``result`` (``final``, ``result`` as in the REST session).
"""

from __future__ import annotations

import asyncio
import json
from collections import deque
from collections.abc import Mapping
from dataclasses import asdict
from typing import Any

import numpy as np

from instrument.device import TRACE_FIELDS, SampleBlock
from instrument.events import (
    Frames,
    FrequencyEstimate,
    ResultReady,
    Status,
    StiffnessEstimate,
)

from .schemas import finite_or_none

__all__ = [
    "ClientQueue",
    "Message",
    "MAX_FRAME_POINTS",
    "decimate",
    "event_message",
    "session_status_message",
    "result_message",
]

MAX_FRAME_POINTS = 1000  # samples per trace in one frame message: two 50 ms blocks at 10 kHz
FRAME_QUEUE = 32  # frame messages a client may have pending before frames drop


class Message:
    """One stream message, encoded once: ``kind`` is ``frame`` or ``control``."""

    __slots__ = ("kind", "text", "final")

    def __init__(self, payload: Mapping[str, Any] | None = None, *, final: bool = False,
                 kind: str = "", text: str = ""):
        if payload is not None:
            kind = "frame" if payload.get("type") == "frame" else "control"
            text = json.dumps(payload, allow_nan=False, separators=(",", ":"))
        self.kind, self.text = kind, text
        self.final = final  # the stream ends after this message

    def with_dropped(self, n: int) -> Message:
        """This frame with ``"dropped": n`` (frames left out before it) added."""
        assert self.kind == "frame" and self.text.startswith("{")
        return Message(kind="frame", text=f'{{"dropped":{int(n)},{self.text[1:]}',
                       final=self.final)


def decimate(block: SampleBlock, max_points: int = MAX_FRAME_POINTS,
             min_step: int = 1) -> tuple[SampleBlock, int]:
    """Keep every ``step``-th sample, ``step >= min_step``, so that at most ``max_points``
    remain; return ``(block, step)``."""
    n = len(block)
    step = max(1, int(min_step), -(-n // max_points))
    if step == 1:
        return block, 1
    return SampleBlock(*(getattr(block, f)[::step] for f in TRACE_FIELDS), trip=block.trip), step


def _floats(a: np.ndarray) -> list:
    values = np.asarray(a, dtype=float)
    if np.isfinite(values).all():
        return values.tolist()
    return [v if np.isfinite(v) else None for v in values.tolist()]


def frame_payload(session_id: str, event: Frames, step: int = 1) -> dict[str, Any]:
    """The ``frame`` message of a (possibly decimated) block of samples."""
    payload: dict[str, Any] = {"type": "frame", "session": session_id, "phase": event.phase,
                               "decimation": step}
    for name in TRACE_FIELDS:
        payload[name] = _floats(getattr(event.block, name))
    if event.block.trip:
        payload["trip"] = event.block.trip
    return payload


def event_message(session_id: str, event: object, step: int = 1) -> Message | None:
    """The stream message of an instrument event (None for an event the stream ignores)."""
    if isinstance(event, Frames):
        return Message(frame_payload(session_id, event, step))
    if isinstance(event, Status):
        return Message({"type": "status", "session": session_id, "status": "running",
                        "phase": event.phase, "progress": finite_or_none(float(event.progress)),
                        "message": event.message})
    if isinstance(event, StiffnessEstimate):
        return Message(finite_or_none({
            "type": "estimate", "session": session_id, "kind": "stiffness",
            "stiffness": asdict(event.stiffness), "operating_point": asdict(event.operating_point),
        }))
    if isinstance(event, FrequencyEstimate):
        return Message(finite_or_none({
            "type": "estimate", "session": session_id, "kind": "frequency",
            "index": event.index, "converged": event.converged, "result": asdict(event.result),
        }))
    if isinstance(event, ResultReady):
        return result_message(session_id, event.result.to_dict(), final=event.final)
    return None


def result_message(session_id: str, result: Mapping[str, Any], *, final: bool) -> Message:
    """The ``result`` message (``final`` false for a partial result)."""
    return Message(finite_or_none({"type": "result", "session": session_id, "final": final,
                                   "result": dict(result)}))


def session_status_message(session: Mapping[str, Any], *, final: bool = False) -> Message:
    """A ``status`` message from a session's public dict (sent on connect and on changes)."""
    return Message(finite_or_none({
        "type": "status", "session": session["id"], "status": session["status"],
        "phase": session.get("phase"), "progress": session.get("progress", 0.0),
        "error": session.get("error"), "queue_position": session.get("queue_position"),
        "message": "",
    }), final=final)


class ClientQueue:
    """Pending messages of one subscriber; frames bounded, control messages kept.

    Parameters
    ----------
    max_frames : int
        Frame messages kept; a new frame beyond it drops the oldest pending frame.
    """

    def __init__(self, max_frames: int = FRAME_QUEUE):
        if max_frames < 1:
            raise ValueError("max_frames must be >= 1")
        self.max_frames = max_frames
        self._items: deque[Message] = deque()
        self._frames = 0
        self._ready = asyncio.Event()
        self.dropped = 0  # frames dropped so far
        self._reported = 0  # drops already announced to the client
        self.closed = False

    def __len__(self) -> int:
        return len(self._items)

    @property
    def pending_frames(self) -> int:
        return self._frames

    def put(self, message: Message) -> None:
        """Enqueue (never blocks; call on the event loop's thread)."""
        if self.closed:
            return
        if message.kind == "frame":
            if self._frames >= self.max_frames:
                self._drop_oldest_frame()
            self._frames += 1
        self._items.append(message)
        self._ready.set()

    def _drop_oldest_frame(self) -> None:
        for i, item in enumerate(self._items):
            if item.kind == "frame":
                del self._items[i]
                self._frames -= 1
                self.dropped += 1
                return

    async def get(self) -> Message | None:
        """The next message, waiting for one; None once closed and drained."""
        while not self._items:
            if self.closed:
                return None
            self._ready.clear()
            await self._ready.wait()
        message = self._items.popleft()
        if message.kind == "frame":
            self._frames -= 1
            if self.dropped > self._reported:  # tell the client how many it missed
                message = message.with_dropped(self.dropped - self._reported)
                self._reported = self.dropped
        return message

    def close(self) -> None:
        self.closed = True
        self._ready.set()
