"""The typed specification of one session, validated once; what the manager and backends take.

:meth:`SessionSpec.from_request` turns a :class:`~server.schemas.SessionCreate` (the shape of
the body, already checked by pydantic) into a :class:`SessionSpec`: the backend resolved,
the rules of :mod:`instrument.config` applied, the server's bounds (:class:`SessionLimits`,
from the settings) checked, the seed drawn. Every refusal is a
:class:`~instrument.config.ConfigError` whose ``loc`` is the field's path in the request body
(``("protocol", "excitation", "periods")``): the route turns it into a 422 without reading
the message.

:meth:`SessionSpec.to_config` is the JSON stored with the session (the request as normalised:
post it back, without ``software_version``, to replay the session);
:meth:`SessionSpec.from_config` reads a stored one back, rows of older versions included
(missing fields take their defaults).
"""

from __future__ import annotations

import math
import secrets
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any, Literal

from instrument import __version__, moduli, samples
from instrument.config import (
    ConfigError,
    ControllerConfig,
    ExcitationConfig,
    GripConfig,
    NoiseConfig,
    ProtocolConfig,
    TargetConfig,
)
from instrument.params import DEFAULT_GRIPPER, KelvinVoigt

__all__ = ["SessionSpec", "SessionLimits", "body_location", "MAX_PERIODS", "SERVER_SEED_BITS"]

SERVER_SEED_BITS = 32  # seeds the server draws when the request gives none
MAX_PERIODS = 100_000  # periods, settle_periods, max_settle_periods: more is never useful

Pace = Literal["fast", "realtime"]

# Where a field of instrument.config's ProtocolConfig sits in the request body.
_BODY_PATHS: dict[str, tuple[str, ...]] = {
    "grip": ("protocol", "grip"),
    "excitation": ("protocol", "excitation"),
    "block_seconds": ("protocol", "block_seconds"),
    "static_time": ("protocol", "static_time"),
    "target": ("protocol", "target"),
    "controller": ("controller",),
    "noise": ("noise",),
    "sample": ("sample",),
}


def body_location(error: ConfigError) -> ConfigError:
    """``error`` located in the request body (its ``loc`` was relative to ProtocolConfig)."""
    head = error.loc[0] if error.loc else None
    prefix = _BODY_PATHS.get(head) if isinstance(head, str) else None
    if prefix is None:
        return error
    return ConfigError((*prefix, *error.loc[1:]), error.msg)


@dataclass(frozen=True)
class SessionLimits:
    """What one session may ask of the server (from the settings).

    Parameters
    ----------
    max_device_seconds : float
        Longest planned device time [s], and the device time at which a running session is
        stopped (settling may extend a plan).
    max_rate_hz : float
        Highest loop rate [Hz] (each sample is stored: about 2 kB/s per kHz).
    max_samples : int
        Most raw samples one session may store.
    """

    max_device_seconds: float = 600.0
    max_rate_hz: float = 20_000.0
    max_samples: int = 12_000_000


@dataclass(frozen=True)
class SessionSpec:
    """One measurement session, as the server runs and stores it.

    Parameters
    ----------
    backend : {"simulated", "hardware"}
        Where it runs.
    protocol : instrument.config.ProtocolConfig
        Grip, excitation, regulator and loop rate (``protocol.controller.rate_hz`` [Hz]).
    sample : instrument.params.KelvinVoigt or None
        The virtual sample (simulated backend only; the device holds the real one).
    noise : instrument.config.NoiseConfig or None
        The simulated readout noise; None: noise-free.
    seed : int
        Seed of the simulation's noise.
    pace : {"fast", "realtime"}
        Simulated time as fast as possible, or with the clock.
    name : str
        Free label.
    software_version : str
        Version of the software that ran (or runs) the session.
    device : dict or None
        The device the session runs on and the calibration it uses (set by the session
        manager: ``{"key", "calibration_id", "calibration_version"}``), stored with it.
    """

    backend: Literal["simulated", "hardware"]
    protocol: ProtocolConfig
    sample: samples.SampleModel | KelvinVoigt | None
    noise: NoiseConfig | None
    seed: int
    pace: Pace = "fast"
    name: str = ""
    software_version: str = __version__
    device: dict | None = None

    def __post_init__(self) -> None:
        if self.backend not in ("simulated", "hardware"):
            raise ConfigError(("backend",), f"backend must be 'simulated' or 'hardware', "
                                            f"got {self.backend!r}")
        # The one place of the sample/backend rule.
        if self.backend == "hardware" and self.sample is not None:
            raise ConfigError(("sample",), "sample: must be absent with backend 'hardware' "
                                           "(the device holds it)")
        if self.backend == "simulated" and self.sample is None:
            raise ConfigError(("sample",), "sample: required with backend 'simulated' (k and c "
                                           "of the virtual sample)")

    @property
    def rate_hz(self) -> float:
        """The device loop's rate [Hz]."""
        return self.protocol.controller.rate_hz

    # -- from a request ------------------------------------------------------------------
    @classmethod
    def from_request(
        cls,
        request: Any,
        *,
        default_backend: str,
        hardware_configured: bool,
        limits: SessionLimits,
        draw_seed: Callable[[], int] = lambda: secrets.randbits(SERVER_SEED_BITS),
    ) -> SessionSpec:
        """Validate a :class:`~server.schemas.SessionCreate` into a spec.

        Raises
        ------
        instrument.config.ConfigError
            Located in the request body, for the first field that is wrong.
        """
        backend = request.backend or default_backend
        sample = request.sample.to_sample() if request.sample is not None else None
        protocol = ProtocolConfig(
            grip=request.protocol.grip.to_config(),
            excitation=request.protocol.excitation.to_config(),
            controller=request.controller.to_config(),
            block_seconds=request.protocol.block_seconds,
            geometry=None if request.geometry is None else request.geometry.to_geometry(),
            fit_models=None if request.models is None else tuple(request.models),
            target=None if request.protocol.target is None else request.protocol.target.to_config(),
        )
        noise = request.noise.to_config() if request.noise is not None else None
        spec = cls(backend=backend, protocol=protocol, sample=sample, noise=noise,
                   seed=draw_seed() if request.seed is None else int(request.seed),
                   pace=request.pace, name=request.name)
        if backend == "hardware" and not hardware_configured:
            raise ConfigError(("backend",), "backend: this server has no hardware gripper "
                              "configured (start it with --backend hardware --hardware-address "
                              "HOST:PORT)")
        try:
            spec.validate(limits)
        except ConfigError as exc:
            sweep = request.protocol.excitation.sweep
            if sweep is not None and exc.loc[:3] == ("protocol", "excitation", "frequencies"):
                # the frequencies came from the sweep: its end is what to change
                raise ConfigError(("protocol", "excitation", "sweep", "stop"),
                                  f"excitation.sweep: {exc.msg}") from None
            raise
        return spec

    def validate(self, limits: SessionLimits) -> None:
        """Apply the instrument's rules and the server's bounds; ``ConfigError`` in body terms."""
        try:
            self.protocol.validate(DEFAULT_GRIPPER)
            if self.noise is not None:
                self.noise.validate()
        except ConfigError as exc:
            raise body_location(exc) from None
        check_limits(self.protocol, limits)
        if (self.protocol.target is not None and self.backend == "simulated"
                and self.noise is not None):
            check_target(self.protocol, self.noise.angle_std)

    # -- stored form ---------------------------------------------------------------------
    def to_config(self) -> dict[str, Any]:
        """The JSON-ready configuration stored with the session (the request, normalised)."""
        p = self.protocol
        ex = p.excitation
        return {
            "name": self.name,
            "backend": self.backend,
            "sample": None if self.sample is None else samples.sample_from_dict(
                _sample_dict(self.sample)).to_dict(),
            "geometry": _geometry_dict(p.geometry),
            "models": None if p.fit_models is None else list(p.fit_models),
            "protocol": {
                "grip": {
                    "theta4_ref": p.grip.theta4_ref, "tau2": p.grip.tau2,
                    "ramp_time": p.grip.ramp_time, "settle_tolerance": p.grip.settle_tolerance,
                    "settle_window": p.grip.settle_window, "timeout": p.grip.timeout,
                },
                "excitation": {
                    "mode": ex.mode, "amplitude": ex.amplitude,
                    "frequencies": None if ex.frequencies is None else list(ex.frequencies),
                    "periods": ex.periods, "settle_periods": ex.settle_periods,
                    "max_settle_periods": ex.max_settle_periods,
                    "sweep": None,  # a sweep is stored as the frequencies it gave
                    "waveform": ex.waveform,
                },
                "block_seconds": p.block_seconds,
                "target": None if p.target is None else {
                    "quantity": p.target.quantity, "relative_std": p.target.relative_std,
                    "time_limit": p.target.time_limit},
            },
            "controller": {"ki": p.controller.ki, "kp": p.controller.kp,
                           "kd": p.controller.kd, "rate_hz": p.controller.rate_hz},
            "noise": None if self.noise is None else {
                "angle_std": self.noise.angle_std, "resolution": self.noise.resolution},
            "seed": self.seed,
            "pace": self.pace,
            "software_version": self.software_version,
            "device": self.device,
        }

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> SessionSpec:
        """Read a stored configuration back (missing fields take their defaults).

        No bound is applied: a row stored under other limits still loads.
        """
        protocol_in = config.get("protocol") or {}
        grip = _fields(GripConfig, protocol_in.get("grip"))
        excitation = _fields(ExcitationConfig, protocol_in.get("excitation"))
        if excitation.get("frequencies") is not None:
            excitation["frequencies"] = tuple(float(w) for w in excitation["frequencies"])
        protocol = ProtocolConfig(
            grip=GripConfig(**grip), excitation=ExcitationConfig(**excitation),
            controller=ControllerConfig(**_fields(ControllerConfig, config.get("controller"))),
            **({"block_seconds": float(protocol_in["block_seconds"])}
               if "block_seconds" in protocol_in else {}),
            geometry=_geometry_from(config.get("geometry")),
            fit_models=None if not config.get("models") else tuple(config["models"]),
            target=(None if not protocol_in.get("target")
                    else TargetConfig(**_fields(TargetConfig, protocol_in["target"]))),
        )
        sample = config.get("sample")
        noise = config.get("noise", {})
        return cls(
            backend=config.get("backend", "simulated"),
            protocol=protocol,
            sample=None if not sample else samples.sample_from_dict(sample),
            noise=None if noise is None else NoiseConfig(**_fields(NoiseConfig, noise)),
            seed=int(config.get("seed") or 0),
            pace=config.get("pace", "fast"),
            name=str(config.get("name", "")),
            software_version=str(config.get("software_version", "")),
            device=config.get("device"),
        )


def _sample_dict(sample) -> dict[str, Any]:
    """A sample model's dict (the instrument's own ``to_dict``; a bare KelvinVoigt too)."""
    if hasattr(sample, "to_dict"):
        return sample.to_dict()
    return {"model": samples.KelvinVoigt.name, "k": sample.k, "c": sample.c}


def _geometry_dict(geometry) -> dict[str, Any] | None:
    if geometry is None:
        return None
    if isinstance(geometry, moduli.Prism):
        return {"kind": "prism", "length": geometry.length, "area": geometry.area}
    return {"kind": "sphere", "radius": geometry.radius, "poisson": geometry.poisson}


def _geometry_from(data: Mapping[str, Any] | None):
    if not data:
        return None
    if data.get("kind") == "prism":
        return moduli.Prism(float(data["length"]), float(data["area"]))
    return moduli.Sphere(float(data["radius"]), float(data.get("poisson", 0.5)))


def _fields(kind: type, data: Mapping[str, Any] | None) -> dict[str, Any]:
    """The entries of ``data`` that are fields of the dataclass ``kind``."""
    names = kind.__dataclass_fields__
    return {k: v for k, v in (data or {}).items() if k in names}


# -- the server's bounds -------------------------------------------------------------------
_LIMIT_HINTS = {
    ("excitation", "periods"): "fewer periods",
    ("excitation", "settle_periods"): "fewer settle_periods",
    ("excitation", "frequencies"): "higher frequencies (each takes settle_periods + periods "
                                   "of its periods)",
    ("grip", "ramp_time"): "a shorter ramp_time",
    ("grip", "settle_window"): "a shorter settle_window",
}


def _planned(protocol: ProtocolConfig) -> float:
    from instrument.measurement.planning import plan_duration

    return plan_duration(protocol, protocol.excitation.frequencies)


def _culprit(protocol: ProtocolConfig, fits: Callable[[ProtocolConfig], bool]) -> tuple[str, str]:
    """The field whose default alone would make ``protocol`` fit, else the excitation."""
    defaults = {"excitation": ExcitationConfig(), "grip": GripConfig()}
    for part, name in _LIMIT_HINTS:
        current = getattr(protocol, part)
        default = getattr(defaults[part], name)
        if getattr(current, name) == default:
            continue
        trial = replace(protocol, **{part: replace(current, **{name: default})})
        if fits(trial):
            return part, name
    return "excitation", "frequencies" if protocol.excitation.frequencies else "periods"


def check_limits(protocol: ProtocolConfig, limits: SessionLimits) -> None:
    """Refuse what would drive the device or fill the store beyond ``limits``.

    Raises
    ------
    instrument.config.ConfigError
        Located in the request body: ``controller.rate_hz`` above ``max_rate_hz``, a
        ``grip.timeout`` longer than ``max_device_seconds``, more than :data:`MAX_PERIODS`
        periods, a planned device time (:func:`instrument.measurement.planning.plan_duration`) above
        ``max_device_seconds`` or planned samples above ``max_samples`` (located at the field
        whose default alone would fit; with a target, at its ``time_limit``, the plan).
    """
    rate = protocol.controller.rate_hz
    target = protocol.target
    if target is not None and target.time_limit > limits.max_device_seconds:
        raise ConfigError(("protocol", "target", "time_limit"),
                          f"target.time_limit must be <= {limits.max_device_seconds:g} s on this "
                          "server (TWEEZERS_MAX_DEVICE_SECONDS)")
    if rate > limits.max_rate_hz:
        raise ConfigError(("controller", "rate_hz"),
                          f"controller.rate_hz must be <= {limits.max_rate_hz:g} Hz on this "
                          "server (TWEEZERS_MAX_RATE_HZ)")
    for name in ("periods", "settle_periods", "max_settle_periods"):
        if getattr(protocol.excitation, name) > MAX_PERIODS:
            raise ConfigError(("protocol", "excitation", name),
                              f"excitation.{name} must be <= {MAX_PERIODS}")
    if protocol.grip.timeout > limits.max_device_seconds:
        raise ConfigError(("protocol", "grip", "timeout"),
                          f"grip.timeout must be <= {limits.max_device_seconds:g} s on this "
                          "server (TWEEZERS_MAX_DEVICE_SECONDS)")
    planned = _planned(protocol)
    if not math.isfinite(planned) or planned > limits.max_device_seconds:
        part, name = _culprit(protocol, lambda p: _planned(p) <= limits.max_device_seconds)
        raise ConfigError(
            ("protocol", part, name),
            f"{part}.{name}: the planned device time is {planned:.4g} s, above this server's "
            f"limit of {limits.max_device_seconds:g} s (TWEEZERS_MAX_DEVICE_SECONDS); ask "
            f"for {_LIMIT_HINTS[(part, name)]}",
        )
    samples = planned * rate
    if samples > limits.max_samples:
        if rate > ControllerConfig.rate_hz and planned * ControllerConfig.rate_hz <= limits.max_samples:
            where, what = ("controller", "rate_hz"), "controller.rate_hz"
        elif protocol.target is not None:  # the plan is the target's time limit
            where, what = ("protocol", "target", "time_limit"), "target.time_limit"
        else:
            part, name = _culprit(protocol, lambda p: _planned(p) * rate <= limits.max_samples)
            where, what = ("protocol", part, name), f"{part}.{name}"
        raise ConfigError(
            where,
            f"{what}: the plan stores {samples:.3g} samples, above this server's limit of "
            f"{limits.max_samples:.3g} (TWEEZERS_MAX_SAMPLES)",
        )


def check_target(protocol: ProtocolConfig, noise_std: float) -> None:
    """Refuse a target below what its time limit allows at the readout noise ``noise_std``.

    The bound (:func:`instrument.measurement.target.floor_relative_std`) is optimistic, the
    most favourable sample of the instrument's range: a target it refuses no sample reaches.

    Raises
    ------
    instrument.config.ConfigError
        At ``protocol.target.relative_std``.
    """
    from instrument.measurement.target import floor_relative_std

    floor = floor_relative_std(DEFAULT_GRIPPER, protocol, noise_std)
    target = protocol.target
    if target.relative_std < floor:
        raise ConfigError(
            ("protocol", "target", "relative_std"),
            f"target.relative_std: {target.relative_std:g} is below {floor:.3g}, the best "
            f"std/{target.quantity} any sample of the range could reach in the time limit of "
            f"{target.time_limit:g} s at {noise_std:g} rad of readout noise; ask for a larger "
            "relative_std or a longer time_limit",
        )
