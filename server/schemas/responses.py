"""Response models of the REST API (``...Public``): what the server returns.

The result's models are not written here: they are derived from the one definition in
:mod:`instrument.results` by :func:`server.schemas.derive.public_model`. The OpenAPI schema
built from them is enough to generate a client.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from instrument import results

from .common import Backend, PhaseName, SessionStatus
from .derive import public_model
from .requests import ControllerIn, NoiseIn, ProtocolIn, SampleIn

__all__ = [
    "EstimatePublic",
    "BudgetEntryPublic",
    "RatioPublic",
    "FrequencyPublic",
    "OperatingPointPublic",
    "SpectrumPointPublic",
    "ParameterPublic",
    "ModelFitPublic",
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


def _legacy_estimate(data: Any) -> Any:
    """Results stored before estimates carried their quantity: infer it from the unit."""
    if isinstance(data, dict) and "quantity" not in data:
        unit = str(data.get("unit", "")).replace("*", " ")
        return {**data, "quantity": "damping" if unit.startswith("N s") else "stiffness"}
    return data


BudgetEntryPublic = public_model(results.BudgetEntry, "BudgetEntryPublic")
EstimatePublic = public_model(results.Estimate, "EstimatePublic", before=_legacy_estimate)
RatioPublic = public_model(results.Ratio, "RatioPublic")
OperatingPointPublic = public_model(results.OperatingPoint, "OperatingPointPublic")
FrequencyPublic = public_model(results.FrequencyResult, "FrequencyPublic")
SpectrumPointPublic = public_model(results.SpectrumPoint, "SpectrumPointPublic")
ParameterPublic = public_model(results.Parameter, "ParameterPublic")
ModelFitPublic = public_model(results.ModelFitResult, "ModelFitPublic")
ResultPublic = public_model(results.MeasurementResult, "ResultPublic")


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
    device: dict[str, Any] | None = Field(
        None, description="The device it ran on (key) and the calibration it used (id, version, "
        "result); recorded by the server, not part of a request")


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


# The model's static grip point (paper, Eqs. 17-18) is an operating point.
SteadyStatePublic = OperatingPointPublic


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
