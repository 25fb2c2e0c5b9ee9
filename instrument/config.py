"""Configuration of one measurement: grip, excitation, regulator, sensing, pacing.

Plain frozen dataclasses with units and documented defaults; the server's request schema
maps onto them one to one (``server/schemas/requests.py``). ``validate()`` raises
:class:`ConfigError` (a ``ValueError``) for anything out of range: its ``loc`` is the field's
path as data (``("excitation", "amplitude")``), its message names the field in words too.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Literal

from .params import DEFAULT_GRIPPER, GripperParams

__all__ = [
    "ConfigError",
    "GripConfig",
    "ExcitationConfig",
    "ControllerConfig",
    "NoiseConfig",
    "TargetConfig",
    "ProtocolConfig",
    "DEFAULT_FREQUENCIES",
    "DEFAULT_GRIP_TORQUE",
]

DEFAULT_GRIP_TORQUE = -2e-9  # [N m], the paper's grip torque (reference values of MODEL.md)
DEFAULT_FREQUENCIES = (2.0, 5.0, 10.0, 20.0)  # [rad/s]


class ConfigError(ValueError):
    """A configuration value out of range, with the field's location as data.

    Parameters
    ----------
    loc : tuple of str or int
        Path of the field within the configuration, e.g. ``("grip", "tau2")``; ``()`` for
        the configuration as a whole.
    msg : str
        What is wrong, in words that name the field (``str(error)`` is this message).
    """

    def __init__(self, loc: tuple[str | int, ...], msg: str):
        super().__init__(msg)
        self.loc = tuple(loc)
        self.msg = msg


def _path(name: str) -> tuple[str, ...]:
    return tuple(name.split("."))


def _finite(name: str, value: float) -> None:
    if not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(_path(name), f"{name} must be a finite number, got {value!r}")


@dataclass(frozen=True)
class GripConfig:
    """How the sample is gripped before the measurement.

    Give at most one target:
    - ``theta4_ref`` [rad]: the paper's PID on theta4 goes straight to this angle;
    - ``tau2`` [N m]: a torque ramp to this grip torque, then the PID holds the theta4 it
      reached (the paper's quasi-static manual grip, made automatic);
    - neither: ``tau2`` = -2e-9 N m (the default, good for k from 1e-3 to 1 N/m: compression
      strain from 0.4 % to 6 %).
    ``ramp_time`` [s] is the duration of the torque ramp; ``settle_tolerance`` [rad] the
    theta4 band the grip must stay in, over ``settle_window`` [s], to count as settled;
    ``timeout`` [s] the longest the grip may take (it also caps the wait for the held grip
    to relax before the stiffness is averaged).
    """

    theta4_ref: float | None = None
    tau2: float | None = None
    ramp_time: float = 1.0
    settle_tolerance: float = 2e-6
    settle_window: float = 0.5
    timeout: float = 60.0

    def validate(self, max_torque: float = math.inf) -> None:
        """Raise :class:`ConfigError` at the field; ``max_torque`` [N m] is the drive's limit."""
        if self.theta4_ref is not None and self.tau2 is not None:
            raise ConfigError(("grip",), "grip: give theta4_ref or tau2, not both")
        if self.theta4_ref is not None:
            _finite("grip.theta4_ref", self.theta4_ref)
            if self.theta4_ref >= 0:
                raise ConfigError(("grip", "theta4_ref"),
                                  "grip.theta4_ref must be < 0: compression pushes jaw 4 open")
        if self.tau2 is not None:
            _finite("grip.tau2", self.tau2)
            if self.tau2 >= 0:
                raise ConfigError(("grip", "tau2"), "grip.tau2 must be < 0: comb drive 2 only closes jaw 2")
            if -self.tau2 > max_torque:
                raise ConfigError(
                    ("grip", "tau2"),
                    f"grip.tau2 must be >= {-max_torque:.3g} N m: comb drive 2 reaches at most "
                    f"{max_torque:.3g} N m at its voltage limit"
                )
        for name in ("ramp_time", "settle_tolerance", "settle_window", "timeout"):
            v = getattr(self, name)
            _finite(f"grip.{name}", v)
            if v <= 0:
                raise ConfigError(("grip", name), f"grip.{name} must be > 0")

    @property
    def grip_torque(self) -> float:
        """Torque target of the ramp when no theta4_ref is given [N m]."""
        return DEFAULT_GRIP_TORQUE if self.tau2 is None else self.tau2


@dataclass(frozen=True)
class ExcitationConfig:
    """The sinusoidal excitation (paper, Section 5.2, Eq. 43-46).

    mode ``"torque"``: tau2 = tau2^0 + eps sin(omega t), eps = ``amplitude`` * |tau2^0|;
    mode ``"reference"``: theta4_ref = theta4^0 + alpha sin(omega t), alpha = ``amplitude`` *
    |theta4^0|, in closed loop. ``frequencies`` [rad/s]; None (the default) lets the protocol
    choose them from the measured stiffness and a coarse probe sweep (see
    :mod:`instrument.measurement`); ``DEFAULT_FREQUENCIES`` are the API example's. ``periods``: whole periods
    acquired per frequency; ``settle_periods``: the least number of periods waited before
    acquiring (more if the response has not yet converged); ``max_settle_periods`` the most.

    ``waveform`` ``"sine"`` (the paper's stepped sine: one frequency after another) or
    ``"multisine"``: every frequency at once, on their common fundamental omega_0 (each must
    be an integer multiple of it, at most 200 harmonics: :mod:`instrument.excitation`), with
    Schroeder phases; ``amplitude`` is then the peak of the sum relative to the offset, which
    keeps tau2 one-sided; ``periods`` and ``max_settle_periods`` count periods of the
    fundamental, and the transient wait is ten of the sample's slowest time constants
    (``settle_periods`` is not used). With ``frequencies`` None the protocol probes, then
    chooses the lines (:func:`instrument.excitation.spread_lines`).
    """

    mode: Literal["torque", "reference"] = "torque"
    amplitude: float = 0.2
    frequencies: tuple[float, ...] | None = None
    periods: int = 20
    settle_periods: int = 5
    max_settle_periods: int = 60
    waveform: Literal["sine", "multisine"] = "sine"

    def validate(self, rate_hz: float = 10_000.0) -> None:
        if self.mode not in ("torque", "reference"):
            raise ConfigError(("excitation", "mode"),
                              f"excitation.mode must be 'torque' or 'reference', got {self.mode!r}")
        if self.waveform not in ("sine", "multisine"):
            raise ConfigError(("excitation", "waveform"), "excitation.waveform must be 'sine' or "
                              f"'multisine', got {self.waveform!r}")
        _finite("excitation.amplitude", self.amplitude)
        if not 0 < self.amplitude < 1:
            raise ConfigError(
                ("excitation", "amplitude"),
                "excitation.amplitude must be in (0, 1): a larger one would reverse the "
                "one-sided comb-drive torque"
            )
        if self.frequencies is not None:
            if len(self.frequencies) == 0:
                raise ConfigError(("excitation", "frequencies"), "excitation.frequencies must not be empty")
            nyquist_safe = 2 * math.pi * rate_hz / 20  # at least 20 samples per period
            for i, w in enumerate(self.frequencies):
                where = ("excitation", "frequencies", i)
                if not isinstance(w, int | float) or not math.isfinite(w):
                    raise ConfigError(where, f"excitation.frequencies must be finite, got {w!r}")
                if w <= 0:
                    raise ConfigError(where, "excitation.frequencies must be > 0 rad/s")
                if w > nyquist_safe:
                    raise ConfigError(
                        where,
                        f"excitation.frequencies: {w} rad/s is above {nyquist_safe:.0f} rad/s, "
                        f"the highest the {rate_hz:.0f} Hz controller samples 20 times a period"
                    )
        if self.waveform == "multisine" and self.frequencies is not None:
            from .excitation import MAX_LINES, common_fundamental

            if len(self.frequencies) > MAX_LINES:
                raise ConfigError(("excitation", "frequencies"),
                                  f"excitation.frequencies: a multisine has at most {MAX_LINES} lines")
            try:
                common_fundamental(self.frequencies)
            except ValueError as exc:
                raise ConfigError(("excitation", "frequencies"),
                                  f"excitation.frequencies: {exc}") from None
        for name in ("periods", "settle_periods", "max_settle_periods"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ConfigError(("excitation", name), f"excitation.{name} must be a positive integer")
        if self.max_settle_periods < self.settle_periods:
            raise ConfigError(("excitation", "max_settle_periods"),
                              "excitation.max_settle_periods must be >= settle_periods")


@dataclass(frozen=True)
class ControllerConfig:
    """The device's regulator and loop rate. ``ki=None`` asks the PID advisor for gains."""

    ki: float | None = None  # [N m/(rad s)]
    kp: float = 0.0  # [N m/rad]
    kd: float = 0.0  # [N m s/rad]
    rate_hz: float = 10_000.0  # [Hz]

    def validate(self) -> None:
        """Raise :class:`ConfigError` located at the field."""
        for name in ("kp", "kd", "rate_hz"):
            _finite(f"controller.{name}", getattr(self, name))
        if self.ki is not None:
            _finite("controller.ki", self.ki)
            if self.ki <= 0:
                raise ConfigError(("controller", "ki"),
                                  "controller.ki must be > 0 (integral action holds the grip)")
        for name in ("kp", "kd"):
            if getattr(self, name) < 0:
                raise ConfigError(("controller", name), f"controller.{name} must be >= 0")
        if not 100 <= self.rate_hz <= 1e6:
            raise ConfigError(("controller", "rate_hz"),
                              "controller.rate_hz must be between 100 and 1e6 Hz")


@dataclass(frozen=True)
class NoiseConfig:
    """Capacitive angle readout: white noise per sample and resolution, in angle units.

    ``angle_std`` [rad] per sample (1e-6 rad at 10 kHz is about 7 aF rms with the default comb
    geometry); ``resolution`` [rad], the readout's quantisation step (0: none).
    """

    angle_std: float = 1e-6
    resolution: float = 0.0

    def validate(self) -> None:
        for name in ("angle_std", "resolution"):
            v = getattr(self, name)
            _finite(f"noise.{name}", v)
            if v < 0:
                raise ConfigError(("noise", name), f"noise.{name} must be >= 0")


@dataclass(frozen=True)
class TargetConfig:
    """Stop at the precision asked for (the target-driven multisine, ``measurement.target``).

    ``quantity`` ``"stiffness"`` (k) or ``"damping"`` (c), the names of
    :data:`instrument.results.Quantity`; ``relative_std`` [-] the std over |value| to reach,
    in (0, 1); ``time_limit`` [s] the longest device time of the whole measurement (grip to
    last sample, as ``MeasurementResult.device_seconds``; the grip, the probe and the static
    block are not cut: a limit they reach ends it before the excitation). The session
    acquires until the Fisher-predicted std meets the target or the limit is reached, and
    says which.
    """

    quantity: Literal["stiffness", "damping"] = "damping"
    relative_std: float = 1e-3
    time_limit: float = 60.0

    def validate(self) -> None:
        """Raise :class:`ConfigError` located at the field."""
        if self.quantity not in ("stiffness", "damping"):
            raise ConfigError(("target", "quantity"), "target.quantity must be 'stiffness' or "
                              f"'damping', got {self.quantity!r}")
        _finite("target.relative_std", self.relative_std)
        if not 0 < self.relative_std < 1:
            raise ConfigError(("target", "relative_std"),
                              "target.relative_std must be in (0, 1): a relative standard "
                              f"deviation, got {self.relative_std!r}")
        _finite("target.time_limit", self.time_limit)
        if self.time_limit <= 0:
            raise ConfigError(("target", "time_limit"), "target.time_limit must be > 0 s")


@dataclass(frozen=True)
class ProtocolConfig:
    """Everything the measurement sequence needs besides the gripper itself."""

    grip: GripConfig = field(default_factory=GripConfig)
    excitation: ExcitationConfig = field(default_factory=ExcitationConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    static_time: float = 2.0  # [s] of the held grip averaged for the stiffness (block A)
    block_seconds: float = 0.05  # [s] of samples per read (frames and abort granularity)
    # The sample's geometry (instrument.moduli.Prism or Sphere): the spectrum's moduli in Pa.
    geometry: object | None = None
    # The sample models fitted to the spectrum (names of instrument.fitting.FIT_MODELS); None: all.
    fit_models: tuple[str, ...] | None = None
    # Stop at this precision (the target-driven multisine); None: the fixed plan.
    target: TargetConfig | None = None

    def validate(self, params: GripperParams = DEFAULT_GRIPPER) -> None:
        """Raise :class:`ConfigError` at the field; ``params`` gives the drive's torque limit."""
        self.grip.validate(params.comb.torque_constant * params.limits.max_voltage**2)
        self.controller.validate()
        self.excitation.validate(self.controller.rate_hz)
        ex, max_torque = self.excitation, params.comb.torque_constant * params.limits.max_voltage**2
        if (ex.waveform == "multisine" and ex.mode == "torque" and self.grip.theta4_ref is None
                and -self.grip.grip_torque * (1 + ex.amplitude) > max_torque):
            raise ConfigError(
                ("excitation", "amplitude"),
                f"excitation.amplitude: the multisine's peak |tau2| = "
                f"{-self.grip.grip_torque * (1 + ex.amplitude):.3g} N m exceeds the "
                f"{max_torque:.3g} N m comb drive 2 reaches at its voltage limit"
            )
        if self.target is not None:
            self.target.validate()
            if ex.waveform != "multisine":
                raise ConfigError(("excitation", "waveform"),
                                  "excitation.waveform must be 'multisine' with a target (the "
                                  "target-driven protocol plays an information-weighted multisine)")
            if ex.mode != "torque":
                raise ConfigError(("excitation", "mode"),
                                  "excitation.mode must be 'torque' with a target (the design "
                                  "weights the torque amplitudes)")
            least = (self.grip.ramp_time if self.grip.theta4_ref is None else 0.0) \
                + 2 * self.grip.settle_window + self.static_time
            if self.target.time_limit <= least:
                raise ConfigError(("target", "time_limit"),
                                  f"target.time_limit must be above {least:.3g} s: the grip and "
                                  "the static block alone take that long")
        _finite("static_time", self.static_time)
        if not 0.01 <= self.static_time <= 600:
            raise ConfigError(("static_time",), "static_time must be between 0.01 and 600 s")
        _finite("block_seconds", self.block_seconds)
        if not 0 < self.block_seconds <= 1:
            raise ConfigError(("block_seconds",), "block_seconds must be in (0, 1]")

    def to_dict(self) -> dict:
        return asdict(self)
