"""Request models of the REST API: everything a client sends, validated (the contract is API.md).

Request models (``...Create``, ``...In``) check the shape of what a client sends (types,
finite numbers, no unknown field, text that can be stored) and convert it to the dataclasses
of :mod:`instrument.config`. The range checks are not restated here: :mod:`server.spec`
applies ``ProtocolConfig.validate`` (so the server and the command line refuse the same
things) and the server's bounds, once, and a refusal is a 422 whose ``loc`` is the field.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from instrument.config import (
    DEFAULT_FREQUENCIES,
    ControllerConfig,
    ExcitationConfig,
    GripConfig,
    NoiseConfig,
    ProtocolConfig,
    TargetConfig,
)
from instrument.fitting import FIT_MODELS

from .common import MAX_FREQUENCIES, MAX_SEED, Backend, Text
from .samples import GeometryIn, SampleIn

__all__ = [
    "SampleIn",
    "GripIn",
    "ExcitationIn",
    "TargetIn",
    "ProtocolIn",
    "ControllerIn",
    "NoiseIn",
    "SessionCreate",
]


class _Strict(BaseModel):
    """Unknown fields and non-finite numbers are refused (422)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class GripIn(_Strict):
    """How the sample is gripped: ``theta4_ref`` [rad] or ``tau2`` [N m], at most one."""

    theta4_ref: float | None = Field(None, description="PID target of theta4 [rad], < 0")
    tau2: float | None = Field(None, description="Grip torque [N m], < 0 (default -2e-9)")
    ramp_time: float = Field(GripConfig.ramp_time, description="Torque ramp duration [s]")
    settle_tolerance: float = Field(GripConfig.settle_tolerance, description="Settled band [rad]")
    settle_window: float = Field(GripConfig.settle_window, description="Settled time [s]")
    timeout: float = Field(GripConfig.timeout, description="Longest grip time [s]; at most "
                           "the server's TWEEZERS_MAX_DEVICE_SECONDS (600 s by default)")

    def to_config(self) -> GripConfig:
        return GripConfig(**self.model_dump())


class ExcitationIn(_Strict):
    """The sinusoidal excitation (paper, Section 5.2)."""

    mode: Literal["torque", "reference"] = Field(
        "torque", description="torque: tau2 = tau2^0 + eps sin(wt); reference: theta4_ref moves"
    )
    amplitude: float = Field(
        ExcitationConfig.amplitude, description="eps/|tau2^0| or alpha/|theta4^0|, in (0, 1)"
    )
    frequencies: list[float] | None = Field(
        None,
        max_length=MAX_FREQUENCIES,
        description="Excitation frequencies [rad/s]; null (the default) lets the protocol choose "
        "them from the static k and a probe sweep at 3, 30 and 300 rad/s",
        examples=[list(DEFAULT_FREQUENCIES)],
    )
    periods: int = Field(ExcitationConfig.periods, description="Periods acquired per frequency "
                         "(the whole plan must fit TWEEZERS_MAX_DEVICE_SECONDS, 600 s by default)")
    settle_periods: int = Field(ExcitationConfig.settle_periods, description="Least periods waited")
    max_settle_periods: int = Field(
        ExcitationConfig.max_settle_periods, description="Most periods waited"
    )
    sweep: SweepIn | None = Field(
        None, description="A log-spaced sweep instead of a list of frequencies (not both)"
    )
    waveform: Literal["sine", "multisine"] = Field(
        ExcitationConfig.waveform,
        description="sine: one frequency after another; multisine: every frequency at once on "
        "their common fundamental (each an integer multiple of it, at most 200 harmonics), "
        "amplitude the peak of the sum, periods counted in periods of the fundamental",
    )

    @model_validator(mode="after")
    def _one_way(self) -> ExcitationIn:
        if self.sweep is not None and self.frequencies is not None:
            raise ValueError("give excitation.frequencies or excitation.sweep, not both")
        return self

    def to_config(self) -> ExcitationConfig:
        data = self.model_dump(exclude={"sweep"})
        if self.sweep is not None:
            data["frequencies"] = self.sweep.frequencies()
        elif data["frequencies"] is not None:
            data["frequencies"] = tuple(data["frequencies"])
        return ExcitationConfig(**data)


class SweepIn(_Strict):
    """Log-spaced frequencies from ``start`` to ``stop`` [rad/s], ``points_per_decade`` of them."""

    start: float = Field(ge=1e-3, le=1e5, description="First frequency [rad/s]")
    stop: float = Field(ge=1e-3, le=1e5, description="Last frequency [rad/s]")
    points_per_decade: float = Field(5.0, gt=0, le=50, description="Frequencies per decade")

    @model_validator(mode="after")
    def _ordered(self) -> SweepIn:
        if self.start >= self.stop:
            raise ValueError("sweep.start must be below sweep.stop")
        decades = math.log10(self.stop / self.start)
        if decades * self.points_per_decade + 1 > MAX_FREQUENCIES:
            raise ValueError(f"sweep: at most {MAX_FREQUENCIES} frequencies (fewer points_per_decade)")
        return self

    def frequencies(self) -> tuple[float, ...]:
        """The sweep's frequencies [rad/s], both ends included, 4 significant digits."""
        decades = math.log10(self.stop / self.start)
        n = max(2, int(round(decades * self.points_per_decade)) + 1)
        return tuple(float(f"{w:.4g}") for w in np.geomspace(self.start, self.stop, n))


class TargetIn(_Strict):
    """Stop at the precision asked for: acquire until std/|value| of one quantity reaches
    ``relative_std``, or ``time_limit`` seconds of device time."""

    quantity: Literal["stiffness", "damping"] = Field(
        TargetConfig.quantity, description="stiffness (k) or damping (c)")
    relative_std: float = Field(TargetConfig.relative_std, gt=0, lt=1,
                                description="std / |value| to reach, in (0, 1)")
    time_limit: float = Field(TargetConfig.time_limit, gt=0, description="Longest device time of the "
                              "measurement [s], grip to last sample; at most the server's "
                              "TWEEZERS_MAX_DEVICE_SECONDS (600 s by default)")

    def to_config(self) -> TargetConfig:
        return TargetConfig(**self.model_dump())


class ProtocolIn(_Strict):
    """Grip, then excitation."""

    grip: GripIn = Field(default_factory=GripIn)
    excitation: ExcitationIn = Field(default_factory=ExcitationIn)
    target: TargetIn | None = Field(
        None, description="Stop at this precision (needs excitation.waveform 'multisine': an "
        "information-weighted multisine is acquired until the target or its time limit); "
        "null: the fixed plan")
    block_seconds: float = Field(
        ProtocolConfig.block_seconds, description="Samples per read [s]: frame and abort granularity"
    )


class ControllerIn(_Strict):
    """The device's PID on theta4 and its loop rate."""

    ki: float | None = Field(
        ControllerConfig.ki, description="Integral gain [N m/(rad s)]; null asks the PID advisor"
    )
    kp: float = Field(ControllerConfig.kp, description="Proportional gain [N m/rad]")
    kd: float = Field(ControllerConfig.kd, description="Derivative gain [N m s/rad]")
    rate_hz: float = Field(ControllerConfig.rate_hz, description="Loop rate [Hz], 100 to the "
                           "server's TWEEZERS_MAX_RATE_HZ (20 kHz by default)")

    def to_config(self) -> ControllerConfig:
        return ControllerConfig(**self.model_dump())


class NoiseIn(_Strict):
    """The simulated angle readout's noise."""

    angle_std: float = Field(NoiseConfig.angle_std, description="White noise per sample [rad]")
    resolution: float = Field(NoiseConfig.resolution, description="Quantisation step [rad]")

    def to_config(self) -> NoiseConfig:
        return NoiseConfig(**self.model_dump())


class SessionCreate(_Strict):
    """Body of ``POST /api/sessions``: one measurement."""

    name: Text = Field("", max_length=200, description="Free label")
    backend: Backend | None = Field(
        None, description="simulated or hardware; null: the server's configured backend"
    )
    sample: SampleIn | None = Field(
        None, description="The virtual sample (simulated backend only): a sample model, "
        "Kelvin-Voigt {k, c} when 'model' is absent"
    )
    protocol: ProtocolIn = Field(default_factory=ProtocolIn)
    controller: ControllerIn = Field(default_factory=ControllerIn)
    noise: NoiseIn | None = Field(
        default_factory=NoiseIn, description="Simulated readout noise; null: noise-free"
    )
    seed: int | None = Field(
        None, ge=0, le=MAX_SEED, description="Seed of the simulation's noise; null: random (stored)"
    )
    pace: Literal["fast", "realtime"] = Field(
        "fast", description="fast: as fast as possible; realtime: simulated time runs with the clock"
    )
    geometry: GeometryIn | None = Field(
        None, description="The sample's geometry (either backend): the spectrum's moduli E', E'' "
        "in Pa; null: stiffness only"
    )
    models: list[Literal[FIT_MODELS]] | None = Field(  # type: ignore[valid-type]
        None, min_length=1, max_length=len(FIT_MODELS),
        description="The sample models fitted to the spectrum; null: every one"
    )
