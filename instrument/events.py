"""Typed events that a measurement emits while it runs, and its result.

Subscribers (the server's store and WebSocket, the terminal progress bar, live plots)
receive them through one callback ``emit(event)``; they never touch the device. The
result mirrors the REST contract (``result`` of a session in API.md).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Literal

from .device import SampleBlock

__all__ = [
    "Phase",
    "Estimate",
    "Ratio",
    "FrequencyResult",
    "MeasurementResult",
    "Status",
    "Frames",
    "FrequencyEstimate",
    "StiffnessEstimate",
    "ResultReady",
    "Event",
]

Phase = Literal["grip", "stiffness", "excitation", "analysis", "done"]


@dataclass(frozen=True)
class Estimate:
    """One estimated quantity with its one-sigma uncertainty."""

    value: float
    std: float
    unit: str
    method: str  # "static", "direct", "amplitude", "phase", ...
    note: str = ""  # e.g. why the uncertainty is large


@dataclass(frozen=True)
class Ratio:
    """A complex ratio as magnitude and phase [rad], with their one-sigma uncertainties."""

    magnitude: float
    phase: float
    magnitude_std: float = 0.0
    phase_std: float = 0.0


@dataclass(frozen=True)
class FrequencyResult:
    """What one excitation frequency gave."""

    omega: float  # [rad/s]
    theta4_over_tau2: Ratio  # [rad/(N m)]
    theta4_over_theta2: Ratio  # [-]
    damping_from_amplitude: float | None = None  # [N s/m], paper's blocks C-E
    damping_from_phase: float | None = None  # [N s/m], phase inversion (branch resolved)
    phase_branch: str = ""  # "low-c", "high-c", or "ambiguous"
    amplitude_theta4: float = 0.0  # [rad], steady-state amplitude of theta4
    settle_periods: int = 0  # periods waited before acquiring


@dataclass(frozen=True)
class MeasurementResult:
    """Best estimates of k and c, the operating point, per-frequency data, other estimates."""

    stiffness: Estimate
    damping: Estimate | None
    operating_point: dict
    per_frequency: list[FrequencyResult] = field(default_factory=list)
    estimates: list[Estimate] = field(default_factory=list)  # every estimate, paper's too

    def to_dict(self) -> dict:
        return asdict(self)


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
    operating_point: dict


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
