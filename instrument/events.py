"""Typed events that a measurement emits while it runs.

Subscribers (the server's store and WebSocket, the terminal progress bar, live plots)
receive them through one callback ``emit(event)``; they never touch the device. The result
types they carry are defined once, in :mod:`instrument.results`.
"""

from __future__ import annotations

from dataclasses import dataclass

from .device import SampleBlock
from .results import Estimate, FrequencyResult, MeasurementResult, OperatingPoint, Phase

__all__ = [
    "Status",
    "Frames",
    "StiffnessEstimate",
    "FrequencyEstimate",
    "ResultReady",
    "Event",
]


@dataclass(frozen=True)
class Status:
    """The session entered a phase or advanced; ``progress`` in [0, 1] over the whole run."""

    phase: Phase
    progress: float
    message: str = ""


@dataclass(frozen=True)
class Frames:
    """A block of raw samples, tagged with the phase it belongs to."""

    phase: Phase
    block: SampleBlock


@dataclass(frozen=True)
class StiffnessEstimate:
    """k from the static equilibrium, as soon as the grip has settled."""

    stiffness: Estimate
    operating_point: OperatingPoint


@dataclass(frozen=True)
class FrequencyEstimate:
    """The running estimate at one frequency; ``converged`` once it is acquired."""

    index: int
    result: FrequencyResult
    converged: bool


@dataclass(frozen=True)
class ResultReady:
    """The final result (also emitted as a partial result after each frequency)."""

    result: MeasurementResult
    final: bool = True


Event = Status | Frames | StiffnessEstimate | FrequencyEstimate | ResultReady
