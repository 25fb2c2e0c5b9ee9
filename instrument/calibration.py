"""Self-calibration of the gripper without a sample: k2 = k4, c2 = c4 and the torque constant.

With the jaws empty, jaw 2 on its comb drive is a lightly damped rotor (Eq. 14 with F = 0)

.. math::  I_2 \\ddot\\theta_2 + c_2 \\dot\\theta_2 + k_2 \\theta_2 = \\tau_2 = g\\,\\tau_{rec}

where tau_rec = -K_T v^2 is the torque the device records with the K_T its firmware holds
and g = K_T,true / K_T,firmware (Eq. 16). Only ratios are observable from theta2 against
tau_rec: a = k2 / I2 (the resonance, sqrt(a) ~ 4.9e3 rad/s), b = c2 / I2 (its width; Q ~ 50)
and q = g / I2 (the gain). The absolute scale comes from the best-known quantity, the
inertia I2: a jaw of solid silicon whose outline is set by lithography (density 2329
kg/m^3; Table 1's value to its digits and the etch tolerance,
:class:`~instrument.params.Tolerances`); k2 = I2 a, c2 = I2 b, K_T = K_T,firmware I2 q.

What is measured, and why:

1. **Static deflection against the drive** (:attr:`CalibrationConfig.static_torques`, with
   zero drive first): the mean theta2 at each held torque; its slope is the DC gain q / a
   (1e-8 rad on 1e-2 rad in half a second). Jaw 4, on its own hinge with nothing between
   the jaws, must not move: if theta4 follows theta2 beyond its noise, a sample is present
   and the calibration is refused (:class:`SamplePresent`).
2. **A swept sine around the resonance** (torque mode, a small amplitude on a held offset;
   the drive's torque is one-sided): a coarse sweep over +-20 % of the nominal sqrt(k2/I2)
   (a fabricated k2 is off by several percent), then a fine sweep over +-2 half-widths of
   the peak it found. The 10 kHz loop samples 780 Hz 12.8 times a period, enough for a
   lock-in over whole periods but not for the continuous-time approximation of the
   sampled-data factor (sinc^2 ~ 0.98, a 0.5 rad lag): the fit uses the exact discrete-time
   response of the rotor under a zero-order hold with the device's readout (integrating
   or instantaneous, with its latency, :class:`~instrument.readout.ReadoutConventions`).
   A swept sine (rather than a ring-down) keeps the drive's torque known at every sample
   and reuses the lock-in's covariance.

Jaw 4 has no drive of its own in this device's loop (``v4`` is always 0), so its hinge is
taken equal to jaw 2's (k4 = k2, c4 = c2, as in Table 1: the same etch makes both).

:func:`run_calibration` runs the experiment on a :class:`~instrument.device.Gripper` and
returns a :class:`Calibration` (the estimates, their statistical stds at a fixed I2, the
inertia's u, the flag against the nominal device). SI units throughout.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm

from .batch_means import batch_trend
from .demodulation import demodulate_many
from .device import DeviceInfo, Drive, Gripper, InterlockTripped
from .estimators.direct import complex_matrix
from .params import DEFAULT_TOLERANCES, CalibrationUncertainty, GripperParams, Tolerances
from .readout import ReadoutConventions

__all__ = [
    "CalibrationConfig",
    "Calibration",
    "CalibrationPoint",
    "SamplePresent",
    "CalibrationCancelled",
    "run_calibration",
    "rotor_response",
    "FLAG_SIGMA",
]

FLAG_SIGMA = 3.0  # a calibrated parameter this many combined stds from the nominal is flagged
SAMPLE_SIGMA = 8.0  # jaw 4 following jaw 2 by this many stds means a sample is present
MAX_POINTS = 40  # frequencies of one sweep
MAX_SECONDS = 10.0  # of one settle or acquisition


class SamplePresent(ValueError):
    """The calibration found a sample between the jaws (jaw 4 follows jaw 2)."""


class CalibrationCancelled(RuntimeError):
    """The calibration was cancelled between two blocks."""


@dataclass(frozen=True)
class CalibrationConfig:
    """The calibration experiment (see the module docstring); torques in N m, times in s."""

    static_torques: tuple[float, ...] = (-1e-9, -2e-9, -3e-9, -4e-9)
    offset: float = -2e-9  # held torque of the sweep
    amplitude: float = 5e-11  # sine amplitude of the sweep (about 8e-3 rad at resonance)
    coarse_span: float = 0.2  # +- relative span of the coarse sweep around the nominal peak
    coarse_points: int = 11
    fine_points: int = 9
    fine_halfwidths: float = 2.0  # the fine sweep covers the peak +- this many half-widths
    settle_time: float = 0.3  # [s] after each change (>= 10 ring-down times 2 I2 / c2)
    acquire_time: float = 0.5  # [s] averaged or demodulated per point
    ramp_time: float = 0.1  # [s] of each static step

    def validate(self, max_torque: float = math.inf) -> None:
        """Raise ``ValueError`` naming the field that is out of bounds."""
        torques = self.static_torques
        if not (isinstance(torques, tuple | list) and 2 <= len(torques) <= MAX_POINTS):
            raise ValueError(f"static_torques: give 2 to {MAX_POINTS} torques [N m]")
        for tau in torques:
            if not (isinstance(tau, int | float) and math.isfinite(tau) and -max_torque <= tau < 0):
                raise ValueError(f"static_torques: each must be < 0 and >= -{max_torque:.3g} N m "
                                 f"(a comb drive only pulls), got {tau!r}")
        if not (math.isfinite(self.offset) and -max_torque <= self.offset < 0):
            raise ValueError(f"offset must be < 0 and >= -{max_torque:.3g} N m, got {self.offset!r}")
        if not (math.isfinite(self.amplitude) and 0 < self.amplitude < abs(self.offset)):
            raise ValueError("amplitude must be > 0 and below |offset| (the torque stays one-sided)")
        if not (math.isfinite(self.coarse_span) and 0 < self.coarse_span <= 0.5):
            raise ValueError("coarse_span must be in (0, 0.5]")
        for name in ("coarse_points", "fine_points"):
            v = getattr(self, name)
            if not (isinstance(v, int) and 3 <= v <= MAX_POINTS):
                raise ValueError(f"{name} must be an integer in [3, {MAX_POINTS}], got {v!r}")
        if not (math.isfinite(self.fine_halfwidths) and 0.5 <= self.fine_halfwidths <= 10):
            raise ValueError("fine_halfwidths must be in [0.5, 10]")
        for name in ("settle_time", "acquire_time", "ramp_time"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and 0 < v <= MAX_SECONDS):
                raise ValueError(f"{name} must be in (0, {MAX_SECONDS:g}] s, got {v!r}")

    def duration(self) -> float:
        """Planned length of the experiment [s] of device time."""
        per = self.settle_time + self.acquire_time
        return (len(self.static_torques) + 1) * (per + self.ramp_time) + \
            (self.coarse_points + self.fine_points) * per


@dataclass(frozen=True)
class CalibrationPoint:
    """One frequency of the sweep: theta2 / tau_rec with its (Re, Im) covariance [rad/(N m)]."""

    omega: float  # [rad/s]
    response: complex
    cov: np.ndarray
    theta4_ratio: float  # |theta4| / |theta2| (a sample would make it large)


@dataclass(frozen=True)
class Calibration:
    """The estimated gripper parameters, their uncertainties and the flag against nominal.

    ``hinge_stiffness`` k2 = k4 [N m/rad], ``damping`` c2 = c4 [N m s/rad],
    ``torque_constant`` K_T [N m/V^2], each with its statistical std at fixed ``inertia``
    [kg m^2], whose own u is ``inertia_std``; ``resonance`` sqrt(k2/I2) [rad/s] and
    ``quality`` Q = sqrt(k2 I2)/c2; ``z`` each parameter's distance from the nominal device in
    combined stds (calibration and tolerance); ``flagged`` when one exceeds
    :data:`FLAG_SIGMA`, ``notes`` why.
    """

    hinge_stiffness: float
    hinge_stiffness_std: float
    damping: float
    damping_std: float
    torque_constant: float
    torque_constant_std: float
    inertia: float
    inertia_std: float
    resonance: float
    quality: float
    static_gain: float  # theta2 / tau_rec at DC [rad/(N m)]
    chi2: float
    dof: int
    z: dict[str, float] = field(default_factory=dict)
    flagged: bool = False
    notes: list[str] = field(default_factory=list)
    points: list[CalibrationPoint] = field(default_factory=list)

    @property
    def uncertainty(self) -> CalibrationUncertainty:
        """What the budget of a measurement needs (:mod:`instrument.uncertainty`)."""
        return CalibrationUncertainty(self.hinge_stiffness_std, self.damping_std,
                                      self.torque_constant_std, self.inertia_std)

    def params(self, nominal: GripperParams) -> GripperParams:
        """``nominal`` with the calibrated k2 = k4, c2 = c4, K_T and I2."""
        return dataclasses.replace(
            nominal, hinge_stiffness=self.hinge_stiffness, damping=self.damping,
            inertia=self.inertia,
            comb=dataclasses.replace(nominal.comb, measured_torque_constant=self.torque_constant))

    def to_dict(self) -> dict:
        """Plain data (JSON): the estimates, their stds, the flag (no sweep points)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "points"}
        out["z"] = dict(self.z)
        out["notes"] = list(self.notes)
        out["sweep"] = [{"omega": p.omega, "re": p.response.real, "im": p.response.imag,
                         "theta4_ratio": p.theta4_ratio} for p in self.points]
        return out

    @classmethod
    def from_dict(cls, data: dict) -> Calibration:
        """The inverse of :meth:`to_dict` (without the sweep points)."""
        names = {f.name for f in dataclasses.fields(cls)} - {"points"}
        return cls(**{k: v for k, v in data.items() if k in names})


def rotor_response(omega, a: float, b: float, q: float, dt: float,
                   readout: ReadoutConventions) -> np.ndarray:
    """Recorded theta2 / tau_rec of the empty rotor at omega, exact for the sampled loop.

    theta'' + b theta' + a theta = q tau (a = k2/I2, b = c2/I2, q = g/I2), the torque held
    over each sample interval (zero-order hold), the angle read at the sample instant or
    averaged over the interval before it, then delayed by the latency. With
    Phi = e^{A dt}, F1 = int_0^dt e^{As} ds and F2 = int_0^dt int_0^s e^{Ar} dr ds (one
    matrix exponential), a sampled sinusoid z^n = e^{i omega n dt} gives
    X = (zI - Phi)^-1 F1 B; instantaneous: theta = C X; integrating:
    theta = z^-1 C (F1 X + F2 B) / dt.
    """
    a_m = np.array([[0.0, 1.0], [-a, -b]])
    big = np.zeros((6, 6))
    big[0:2, 0:2] = a_m
    big[0:2, 2:4] = np.eye(2)
    big[2:4, 4:6] = np.eye(2)
    e = expm(big * dt)
    phi, f1, f2 = e[0:2, 0:2], e[0:2, 2:4], e[0:2, 4:6]
    bvec = np.array([0.0, q])
    out = []
    for w in np.atleast_1d(np.asarray(omega, float)):
        z = np.exp(1j * w * dt)
        x = np.linalg.solve(z * np.eye(2) - phi, f1 @ bvec)
        if readout.sampling == "integrating":
            y = (f1 @ x + f2 @ bvec)[0] / (z * dt)
        else:
            y = x[0]
        out.append(y * np.exp(-1j * w * readout.latency))
    return np.array(out)


class _Runner:
    """Drives the gripper block by block, with progress and cancellation."""

    def __init__(self, gripper: Gripper, rate: float, total: float,
                 progress: Callable[[float, str], None], cancelled: Callable[[], bool]):
        self.gripper, self.rate, self.total = gripper, rate, total
        self.progress, self.cancelled = progress, cancelled
        self.elapsed = 0.0

    def read(self, seconds: float, message: str):
        n = max(1, int(round(seconds * self.rate)))
        blocks, left = [], n
        chunk = max(1, int(round(0.05 * self.rate)))
        while left > 0:
            if self.cancelled():
                raise CalibrationCancelled("the calibration was cancelled")
            block = self.gripper.read(min(chunk, left))
            if block.trip:
                raise InterlockTripped(block.trip)
            blocks.append(block)
            left -= len(block)
            self.elapsed += len(block) / self.rate
            self.progress(min(self.elapsed / self.total, 0.99), message)
        from .device import SampleBlock
        return SampleBlock.concatenate(blocks)


def _static(run: _Runner, config: CalibrationConfig):
    """Mean theta2, theta4 and tau_rec at zero drive and at each static torque."""
    rows = []
    levels = (0.0,) + tuple(config.static_torques)
    for tau in levels:
        if tau == 0.0:
            run.gripper.drive(Drive("off"))
        else:
            run.gripper.drive(Drive("torque", offset=tau, ramp=config.ramp_time))
            run.read(config.ramp_time, f"static deflection at {tau:.3g} N m")
        run.read(config.settle_time, f"static deflection at {tau:.3g} N m")
        block = run.read(config.acquire_time, f"static deflection at {tau:.3g} N m")
        data = np.vstack([block.theta2, block.theta4, block.tau2])
        mean, _, cov, _ = batch_trend(block.t, data, 16)
        rows.append((mean, cov))
    return rows


def _line(x: np.ndarray, y: np.ndarray, var: np.ndarray) -> tuple[float, float]:
    """Weighted slope of y on x and its std."""
    w = 1.0 / np.maximum(var, 1e-300)
    design = np.stack([np.ones_like(x), x], axis=1)
    cov = np.linalg.inv(design.T @ (design * w[:, None]))
    sol = cov @ design.T @ (w * y)
    resid = y - design @ sol
    dof = max(len(x) - 2, 1)
    scale = max(1.0, float(np.sum(w * resid**2)) / dof) if len(x) > 2 else 1.0
    return float(sol[1]), float(math.sqrt(cov[1, 1] * scale))


def _sweep_point(run: _Runner, config: CalibrationConfig, omega: float) -> CalibrationPoint:
    run.gripper.drive(Drive("torque", offset=config.offset, amplitude=config.amplitude,
                            omega=omega))
    periods = max(1, int(round(config.settle_time * omega / (2 * math.pi))))
    run.read(periods * 2 * math.pi / omega, f"sweep at {omega:.0f} rad/s")
    periods = max(4, int(round(config.acquire_time * omega / (2 * math.pi))))
    block = run.read(periods * 2 * math.pi / omega, f"sweep at {omega:.0f} rad/s")
    phasors, cov = demodulate_many(block.t, [block.theta2, block.theta4, block.tau2], omega,
                                   drift=1, noise="white")
    x2, x4, xt = phasors
    g = x2.phasor / xt.phasor
    jac = np.hstack([complex_matrix(1.0 / xt.phasor), complex_matrix(-x2.phasor / xt.phasor**2)])
    idx = [0, 1, 4, 5]
    gcov = jac @ cov[np.ix_(idx, idx)] @ jac.T
    return CalibrationPoint(float(omega), complex(g), gcov, float(abs(x4.phasor) / abs(x2.phasor)))


def _check_empty(static_rows, points, omega_r: float | None = None) -> None:
    """Refuse when jaw 4 follows jaw 2: a sample couples them."""
    th2 = np.array([m[0] for m, _ in static_rows])
    th4 = np.array([m[1] for m, _ in static_rows])
    var4 = np.array([c[1, 1] for _, c in static_rows])
    slope4, std4 = _line(th2, th4, var4)
    if abs(slope4) > SAMPLE_SIGMA * std4 and abs(slope4) > 1e-4:
        raise SamplePresent(
            f"a sample is between the jaws: jaw 4 follows jaw 2 (d theta4 / d theta2 = "
            f"{slope4:.3g}, {abs(slope4) / std4:.0f} std from zero); calibrate the empty gripper")
    for p in points:
        if p.theta4_ratio > 1e-2:
            raise SamplePresent(
                f"a sample is between the jaws: at {p.omega:.0f} rad/s jaw 4 moves "
                f"{p.theta4_ratio:.2g} times as much as jaw 2; calibrate the empty gripper")


def _fit(points: list[CalibrationPoint], static_gain: float, static_std: float, dt: float,
         readout: ReadoutConventions, x0: np.ndarray):
    """Weighted least squares of (a, b, q) to the sweep and the static gain (log parameters)."""
    whit = []
    for p in points:
        c = p.cov + 1e-12 * np.trace(p.cov) * np.eye(2)
        whit.append(np.linalg.cholesky(np.linalg.inv(c)).T)
    omega = np.array([p.omega for p in points])
    meas = np.array([p.response for p in points])

    def resid(lx):
        a, b, q = np.exp(lx)
        model = rotor_response(omega, a, b, q, dt, readout)
        d = model - meas
        r = [w @ np.array([e.real, e.imag]) for w, e in zip(whit, d, strict=True)]
        r.append(np.array([(q / a - static_gain) / static_std]))
        return np.concatenate(r)

    from scipy.optimize import least_squares  # here: a measurement does not calibrate

    sol = least_squares(resid, np.log(x0), method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14)
    x = np.exp(sol.x)
    jac = sol.jac / x[None, :]  # d r / d(a, b, q) from d r / d(log a, log b, log q)
    cov = np.linalg.inv(jac.T @ jac)
    chi2 = float(sol.fun @ sol.fun)
    dof = sol.fun.size - 3
    if dof > 2 and chi2 / dof > 1:  # a misfit beyond the noise widens the covariance
        cov = cov * chi2 / dof
    return x, cov, chi2, dof


def run_calibration(
    gripper: Gripper,
    config: CalibrationConfig | None = None,
    *,
    tolerances: Tolerances = DEFAULT_TOLERANCES,
    nominal: GripperParams | None = None,
    progress: Callable[[float, str], None] = lambda fraction, message: None,
    cancelled: Callable[[], bool] = lambda: False,
) -> Calibration:
    """Calibrate the empty gripper: static deflection, swept resonance, fit (module docstring).

    Parameters
    ----------
    gripper : Gripper
        The device; its ``info.params`` are what the host knows (their K_T is the firmware's,
        their inertia the absolute scale).
    config : CalibrationConfig
        The experiment (defaults: about 17 s of device time).
    tolerances : Tolerances
        The nominal device's tolerances, for the inertia's u and the flag.
    nominal : GripperParams
        The drawing the calibration is compared with (default: ``gripper.info.params``).
    progress, cancelled : callables
        ``progress(fraction, message)`` after each block; ``cancelled()`` checked before each.

    Raises
    ------
    SamplePresent
        Jaw 4 follows jaw 2: the gripper is not empty (nothing is estimated).
    CalibrationCancelled, InterlockTripped, DeviceError
        As their names say; the gripper is stopped in every case.
    """
    config = config or CalibrationConfig()
    info: DeviceInfo = gripper.info
    known = info.params
    nominal = nominal or known
    config.validate(known.comb.torque_constant * known.limits.max_voltage**2)
    rate = float(info.rate_hz)
    dt = 1.0 / rate
    run = _Runner(gripper, rate, config.duration(), progress, cancelled)
    try:
        rows = _static(run, config)
        taus = np.array([m[2] for m, _ in rows])
        th2 = np.array([m[0] for m, _ in rows])
        var2 = np.array([c[0, 0] for _, c in rows])
        _check_empty(rows, [])
        gain, gain_std = _line(taus, th2, var2)  # q / a [rad/(N m)]
        # Coarse sweep around the peak the known parameters predict, then a fine one.
        a_known = known.hinge_stiffness / known.inertia
        w0 = math.sqrt(a_known)
        coarse = [_sweep_point(run, config, w) for w in
                  w0 * np.linspace(1 - config.coarse_span, 1 + config.coarse_span,
                                   config.coarse_points)]
        _check_empty(rows, coarse)
        peak = max(coarse, key=lambda p: abs(p.response))
        half = max(0.5 * known.hinge_damping / known.inertia, 1e-3 * peak.omega)
        lo_w = peak.omega - config.fine_halfwidths * half * 4
        hi_w = peak.omega + config.fine_halfwidths * half * 4
        fine = [_sweep_point(run, config, w) for w in np.linspace(lo_w, hi_w, config.fine_points)]
        points = coarse + fine
        _check_empty(rows, points)
    finally:
        gripper.stop()
    peak = max(points, key=lambda p: abs(p.response))
    a0 = peak.omega**2
    b0 = known.hinge_damping / known.inertia
    x, cov, chi2, dof = _fit(points, gain, gain_std, dt, info.readout,
                             np.array([a0, b0, gain * a0]))
    a, b, q = x
    j = known.inertia
    u_j = math.hypot(tolerances.inertia_digits, tolerances.inertia_fabrication * j)
    kt_fw = known.comb.torque_constant
    std = np.sqrt(np.diag(cov))
    cal = Calibration(
        hinge_stiffness=float(j * a), hinge_stiffness_std=float(j * std[0]),  # k2 = I2 a
        damping=float(j * b), damping_std=float(j * std[1]),  # c2 = I2 b
        torque_constant=float(kt_fw * j * q), torque_constant_std=float(kt_fw * j * std[2]),
        inertia=float(j), inertia_std=float(u_j),
        resonance=float(math.sqrt(a)), quality=float(math.sqrt(a) / b),
        static_gain=float(gain), chi2=chi2, dof=int(dof), points=points,
    )
    progress(1.0, "calibration complete")
    return _flagged(cal, nominal, tolerances)


def _flagged(cal: Calibration, nominal: GripperParams, tol: Tolerances) -> Calibration:
    """``cal`` with each parameter's distance from ``nominal`` in combined stds, and the flag."""
    comb = dataclasses.replace(nominal.comb, measured_torque_constant=None)
    gap_rel = abs(dataclasses.replace(comb, gap=comb.gap + tol.comb_gap).torque_constant
                  / comb.torque_constant - 1)
    expected = {  # (calibrated, its std, nominal, the nominal's tolerance)
        "hinge_stiffness": (cal.hinge_stiffness, cal.hinge_stiffness_std, nominal.hinge_stiffness,
                            math.hypot(tol.hinge_stiffness_digits,
                                       tol.hinge_stiffness_rel * nominal.hinge_stiffness)),
        "damping": (cal.damping, cal.damping_std, nominal.hinge_damping,
                    math.hypot(tol.damping_digits, tol.damping_rel * nominal.hinge_damping)),
        "torque_constant": (cal.torque_constant, cal.torque_constant_std,
                            nominal.comb.torque_constant,
                            math.hypot(tol.torque_constant_model, gap_rel)
                            * nominal.comb.torque_constant),
    }
    z, notes = {}, []
    for name, (value, std, nom, tol_u) in expected.items():
        z[name] = float((value - nom) / math.hypot(std, tol_u))
        if abs(z[name]) > FLAG_SIGMA:
            notes.append(f"{name} = {value:.4g} is {z[name]:+.1f} combined std from the nominal "
                         f"{nom:.4g}: beyond the device's tolerances")
    return dataclasses.replace(cal, z=z, flagged=bool(notes), notes=notes)
