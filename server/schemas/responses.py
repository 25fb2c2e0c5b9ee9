"""Response models of the REST API (``...Public``): what the server returns.

The OpenAPI schema built from them is enough to generate a client.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from .common import Backend, PhaseName, SessionStatus
from .requests import ControllerIn, NoiseIn, ProtocolIn, SampleIn

__all__ = [
    "EstimatePublic",
    "RatioPublic",
    "FrequencyPublic",
    "ResultPublic",
    "SessionConfigPublic",
    "StatusChangePublic",
    "SessionPublic",
    "SessionList",
    "SteadyStatePublic",
    "FrequencyResponsePublic",
    "DevicePublic",
    "HealthPublic",
]


class EstimatePublic(BaseModel):
    """An estimated quantity with its one-sigma uncertainty (null: not resolvable)."""

    value: float | None
    std: float | None
    unit: str
    method: str
    note: str = ""


class RatioPublic(BaseModel):
    """A complex ratio: magnitude and phase [rad] with one-sigma uncertainties."""

    magnitude: float | None
    phase: float | None
    magnitude_std: float | None = None
    phase_std: float | None = None


class FrequencyPublic(BaseModel):
    """What one excitation frequency gave."""

    omega: float
    theta4_over_tau2: RatioPublic
    theta4_over_theta2: RatioPublic
    damping_from_amplitude: float | None = None
    damping_from_phase: float | None = None
    phase_branch: str = ""
    amplitude_theta4: float | None = None
    settle_periods: int = 0


class ResultPublic(BaseModel):
    """Best estimates of k and c, the grip point, per-frequency data, every estimate."""

    stiffness: EstimatePublic
    damping: EstimatePublic | None = None
    operating_point: dict[str, float | None] = Field(
        default_factory=dict, description="theta2, theta4, theta3 [rad], u [m], tau2 [N m]"
    )
    per_frequency: list[FrequencyPublic] = Field(default_factory=list)
    estimates: list[EstimatePublic] = Field(default_factory=list)


class SessionConfigPublic(BaseModel):
    """The stored configuration: the request as normalised by the server (enough to replay)."""

    model_config = ConfigDict(extra="allow")

    name: str = ""
    backend: Backend
    sample: SampleIn | None = None
    protocol: ProtocolIn
    controller: ControllerIn
    noise: NoiseIn | None = None
    seed: int = Field(description="Seed of the simulation's noise (drawn by the server if absent)")
    pace: Literal["fast", "realtime"] = "fast"
    software_version: str = Field(description="Version of the software that ran the session")


class StatusChangePublic(BaseModel):
    """One entry of a session's history."""

    at: datetime
    status: SessionStatus
    phase: PhaseName | None = None
    progress: float | None = None
    message: str | None = None


class SessionPublic(BaseModel):
    """A session as the API shows it."""

    id: str
    name: str
    backend: Backend
    status: SessionStatus
    phase: PhaseName | None = None
    progress: float = 0.0
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    config: SessionConfigPublic
    error: str | None = None
    result: ResultPublic | None = None
    queue_position: int | None = Field(
        None, description="0-based place in the backend's queue while queued"
    )
    samples: int = Field(0, description="Raw samples stored so far")


class SessionList(BaseModel):
    """A page of sessions, newest first."""

    items: list[SessionPublic]
    total: int
    limit: int
    offset: int


class SteadyStatePublic(BaseModel):
    """Static grip point (paper, Eqs. 17-18)."""

    theta2: float = Field(description="[rad]")
    theta4: float = Field(description="[rad]")
    theta3: float = Field(description="Absolute inclination of the sample [rad]")
    u: float = Field(description="Sample deformation [m], compression < 0")
    tau2: float = Field(description="Grip torque [N m]")


class FrequencyResponsePublic(BaseModel):
    """The linearized model at one frequency (paper, Eqs. 41-42)."""

    omega: float
    theta4_over_tau2: RatioPublic
    theta4_over_theta2: RatioPublic


class DevicePublic(BaseModel):
    """The gripper and the backend in use."""

    backend: Backend
    model: str
    hardware_address: str | None = None
    max_simulated_sessions: int
    params: dict[str, Any] = Field(description="Gripper parameters (Table 1 and derived values, "
                                   "or those the hardware device reports; empty if unknown)")
    detail: str | None = Field(None, description="Why the parameters are unknown (device down)")
    version: str


class HealthPublic(BaseModel):
    """Readiness of the server, its store and its backend."""

    status: Literal["ok", "unavailable"]
    store: bool
    backend: Backend
    backend_ready: bool
    detail: str = ""
    version: str
    running: int
    queued: int
