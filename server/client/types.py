"""What the server's JSON becomes on the client side: frozen dataclasses.

The result of a session is not restated here: it is :class:`instrument.results.MeasurementResult`
itself, parsed with :func:`instrument.results.from_dict` (a ``null`` number reads back as
``nan``, a ``null`` std as ``inf``). The other records keep only the fields they know, so a
newer server's extra fields do not break an older client (``raw`` holds the whole object).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

from instrument.results import (
    TERMINAL_STATUSES,
    Estimate,
    FrequencyResult,
    MeasurementResult,
    OperatingPoint,
    Ratio,
    from_dict,
)

__all__ = [
    "Estimate",
    "Ratio",
    "FrequencyPoint",
    "Result",
    "Session",
    "SteadyState",
    "Health",
    "Device",
    "TERMINAL_STATUSES",
]

# The result types, under the names this client has always used.
Result = MeasurementResult
FrequencyPoint = FrequencyResult
SteadyState = OperatingPoint


def _build(cls, data: Mapping[str, Any] | None, **nested):
    """An instance of the dataclass ``cls`` from the known keys of ``data``."""
    if data is None:
        return None
    names = {f.name for f in fields(cls)}
    kwargs = {k: v for k, v in data.items() if k in names}
    for key, conv in nested.items():
        if key in kwargs:
            kwargs[key] = conv(kwargs[key])
    if "raw" in names:
        kwargs["raw"] = dict(data)
    return cls(**kwargs)


@dataclass(frozen=True)
class Session:
    """One measurement session as the server shows it (``GET /api/sessions/{id}``).

    ``status``: queued, running, completed, failed, aborted or interrupted; ``phase``: grip,
    stiffness, excitation, analysis or done; ``progress`` in [0, 1]; timestamps as the
    server's ISO 8601 strings; ``config`` the normalised request (with the seed and the
    software version); ``raw`` the whole JSON object.
    """

    id: str
    status: str
    name: str = ""
    backend: str = ""
    phase: str | None = None
    progress: float = 0.0
    created_at: str | None = None
    started_at: str | None = None
    finished_at: str | None = None
    config: dict[str, Any] = field(default_factory=dict)
    error: str | None = None
    result: MeasurementResult | None = None
    queue_position: int | None = None
    samples: int = 0
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Session:
        return _build(cls, data, result=lambda r: from_dict(MeasurementResult, r))

    @property
    def done(self) -> bool:
        """True once the session will not change any more."""
        return self.status in TERMINAL_STATUSES


@dataclass(frozen=True)
class Health:
    """``GET /api/health``: ``ok`` is True when the server, its store and backend are ready."""

    status: str
    ok: bool
    backend: str = ""
    version: str = ""
    running: int = 0
    queued: int = 0
    detail: str = ""
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)


@dataclass(frozen=True)
class Device:
    """``GET /api/device``: the backend in use and the gripper's parameters."""

    backend: str
    model: str = ""
    version: str = ""
    hardware_address: str | None = None
    max_simulated_sessions: int | None = None
    params: dict[str, Any] = field(default_factory=dict)
    detail: str | None = None  # why ``params`` is empty (a hardware device that cannot tell)
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)
