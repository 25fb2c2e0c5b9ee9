"""The grip regulator: a discrete PID on theta4 with a one-sided, saturating torque, and an
advisor that proposes its gains from the linearized model (paper, Section 5.1, Fig. 7).

The loop is positive-gain: closing jaw 2 harder (more negative tau2) pushes jaw 4 further
open (more negative theta4), so with ``e = theta4_ref - theta4`` the regulator output is
``tau2 = Ki integral(e) + Kp e - Kd dtheta4/dt``, clipped to ``[tau_min, 0]`` (a comb drive
only pulls). The integrator stops integrating while the output is saturated in the
direction the error pushes (conditional integration, anti-windup).

:func:`pid_step` is plain arithmetic that also compiles under numba: the simulated gripper's
real-time loop calls this very function.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property, lru_cache

import numpy as np
from numba.extending import register_jitable
from scipy.linalg import expm

from .device import RegulatorSettings
from .equilibrium import equilibrium_for_torque
from .linearization import coefficients, w21
from .params import DEFAULT_GRIPPER, GripperParams, KelvinVoigt

#: Largest condition number of the closed loop's eigenvectors for which the step response is
#: computed from the eigendecomposition (about 1e-9 from the matrix exponential at 3e5).
EIG_COND_MAX = 1e8

__all__ = ["pid_step", "Advice", "advise_gains", "loop_margins", "predicted_step"]


@register_jitable
def pid_step(ref, meas, integ, dfilt, prev_meas, ki, kp, kd, alpha, h, tau_min):
    """One update of the discrete PID; returns ``(tau2, integ, dfilt, saturated)``.

    Parameters are floats: ``integ`` the integrator's output [N m], ``dfilt`` the filtered
    derivative of the measurement [rad/s], ``alpha = exp(-2 pi f_c h)`` the derivative
    filter's pole, ``h`` the sample time [s], ``tau_min`` (< 0) the most negative torque.
    ``saturated`` is -1 at tau_min, +1 at 0, 0 in between.
    """
    e = ref - meas
    dfilt = alpha * dfilt + (1.0 - alpha) * (meas - prev_meas) / h  # derivative on measurement
    unsat = integ + kp * e - kd * dfilt
    sat = 0
    tau = unsat
    if unsat <= tau_min:
        tau = tau_min
        sat = -1
    elif unsat >= 0.0:
        tau = 0.0
        sat = 1
    # Conditional integration: no integration further into saturation (anti-windup).
    if not ((sat == -1 and e < 0.0) or (sat == 1 and e > 0.0)):
        integ = integ + ki * e * h
    return tau, integ, dfilt, sat


def loop_margins(
    ki: float, kp: float, kd: float, k: float, *, params: GripperParams = DEFAULT_GRIPPER,
    grip_torque: float = -2e-9, rate_hz: float = 10_000.0, omega=None,
) -> tuple[float, float, float]:
    """Gain margin, phase margin [rad] and gain-crossover frequency [rad/s] of the grip loop.

    The loop is C(s) W21(s) e^{-s h} (one sample of computation delay plus the zero-order
    hold's half sample, approximated by e^{-1.5 s h}) at the grip point reached with
    ``grip_torque`` on a sample of stiffness ``k`` (any c: the grip loop is dominated by the
    static gain and the undamped common mode of the jaws).
    """
    return _margins(ki, kp, kd, _plant_response(k, params, grip_torque, rate_hz, omega))


def _plant_response(k: float, params: GripperParams, grip_torque: float, rate_hz: float,
                    omega=None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(omega, s = i omega, W21(s), e^{-1.5 s h}) of :func:`loop_margins`' loop."""
    omega = _default_omega(rate_hz) if omega is None else omega
    s = 1j * omega
    sample = KelvinVoigt(k, 1e-3)
    op = equilibrium_for_torque(params, sample, grip_torque)
    plant = w21(coefficients(params, sample, op), omega)
    h = 1.0 / rate_hz
    return omega, s, plant, np.exp(-1.5 * s * h)


@lru_cache(maxsize=8)
def _default_omega(rate_hz: float) -> np.ndarray:
    """The frequency grid of the margins [rad/s]: 1e-3 to the Nyquist frequency (read-only)."""
    omega = np.logspace(-3, math.log10(math.pi * rate_hz), 20000)
    omega.flags.writeable = False
    return omega


def _margins(ki: float, kp: float, kd: float, response) -> tuple[float, float, float]:
    """:func:`loop_margins` of the PID (ki, kp, kd) on a plant response of
    :func:`_plant_response` (the same plant serves every gain)."""
    omega, s, plant, delay = response
    ctrl = ki / s + kp + kd * s
    loop = ctrl * plant * delay
    mag = np.abs(loop)
    phase = np.unwrap(np.angle(loop))
    # Phase crossovers: arg L = -pi (mod 2 pi); gain margin from the largest |L| there.
    wrapped = (phase + np.pi) % (2 * np.pi) - np.pi
    idx = np.nonzero(np.diff(np.sign(np.sin(wrapped))) != 0)[0]
    idx = [i for i in idx if np.cos(wrapped[i]) < 0]
    gm = float(1.0 / np.max(mag[idx])) if idx else math.inf
    cross = np.nonzero((mag[:-1] >= 1) & (mag[1:] < 1))[0]
    if len(cross):
        i = cross[0]
        pm = float(np.pi + phase[i])
        wc = float(omega[i])
    else:
        pm, wc = math.inf, math.nan
    return gm, pm, wc


@dataclass(frozen=True)
class Advice:
    """Gains proposed by :func:`advise_gains`, with what they give over the k range.

    The predicted step response (:attr:`step_time`, :attr:`step_theta4`) is computed on first
    access only: it costs hundreds of matrix exponentials that a measurement never uses.
    """

    settings: RegulatorSettings
    gain_margin: float  # worst over the k range [-]
    phase_margin: float  # worst over the k range [rad]
    crossover: tuple[float, float]  # gain crossover [rad/s], softest and stiffest sample
    k_range: tuple[float, float]  # [N/m]
    params: GripperParams = field(default=DEFAULT_GRIPPER, repr=False)
    grip_torque: float = -2e-9  # [N m], the grip point of the predictions

    @cached_property
    def _step(self) -> tuple[np.ndarray, np.ndarray]:
        return predicted_step(self.settings.ki, self.k_range[0], params=self.params,
                              grip_torque=self.grip_torque)

    @property
    def step_time(self) -> np.ndarray:
        """Time grid of the predicted closed-loop step response at the softest k [s]."""
        return self._step[0]

    @property
    def step_theta4(self) -> np.ndarray:
        """Predicted closed-loop step response theta4 / theta4_ref at the softest k [-]."""
        return self._step[1]


def advise_gains(
    *, params: GripperParams = DEFAULT_GRIPPER, k_range=(1e-3, 1.0), target_gain_margin: float = 3.0,
    rate_hz: float = 10_000.0, grip_torque: float = -2e-9,
) -> Advice:
    """Propose an integral-only regulator with the target gain margin over ``k_range``.

    With integral action only the loop gain scales with Ki, so the largest Ki with gain margin
    ``target_gain_margin`` for every k in the range is Ki_1 * min_k GM(Ki_1, k) / target.
    A proportional term makes soft samples unstable (MODEL.md) and is not proposed.

    The advice is a pure function of its arguments and is cached per (params, k range, target,
    rate, grip torque): a second call with the same arguments costs nothing.
    """
    if target_gain_margin <= 1:
        raise ValueError("target_gain_margin must be > 1")
    lo, hi = k_range
    if not 0 < lo <= hi:
        raise ValueError("k_range must be (k_min, k_max) with 0 < k_min <= k_max")
    return _advise(params, float(lo), float(hi), float(target_gain_margin), float(rate_hz),
                   float(grip_torque))


@lru_cache(maxsize=32)
def _advise(params: GripperParams, lo: float, hi: float, target_gain_margin: float,
            rate_hz: float, grip_torque: float) -> Advice:
    ks = np.geomspace(lo, hi, 13)
    plants = [_plant_response(k, params, grip_torque, rate_hz) for k in ks]
    gms = [_margins(1.0, 0.0, 0.0, plant)[0] for plant in plants]
    ki = float(min(gms) / target_gain_margin)
    margins = [_margins(ki, 0.0, 0.0, plant) for plant in plants]
    return Advice(
        settings=RegulatorSettings(ki=ki),
        gain_margin=float(min(m[0] for m in margins)),
        phase_margin=float(min(m[1] for m in margins)),
        crossover=(margins[0][2], margins[-1][2]),
        k_range=(lo, hi),
        params=params,
        grip_torque=grip_torque,
    )


def predicted_step(ki: float, k: float, *, params: GripperParams = DEFAULT_GRIPPER,
                   grip_torque: float = -2e-9, duration: float | None = None):
    """Closed-loop step response theta4/theta4_ref of the integral regulator (python-control).

    Built in state space (the transfer function's coefficients span too many decades for a
    polynomial form to stay accurate), on a log-spaced time grid from 1e-5 s to ``duration``.
    """
    import control

    from .linearization import state_space

    sample = KelvinVoigt(k, 1e-3)
    op = equilibrium_for_torque(params, sample, grip_torque)
    plant = state_space(params, sample, op)[1, 0]  # tau2 -> theta4
    regulator = control.ss([[0.0]], [[1.0]], [[ki]], [[0.0]])  # ki / s
    closed = control.feedback(control.series(regulator, plant), 1)
    dc = float(np.real(w21(coefficients(params, sample, op), 0.0)))
    if duration is None:
        duration = 8.0 / max(ki * dc, 1e-6)  # a few time constants of the integral loop
    t = np.concatenate([[0.0], np.geomspace(1e-5, duration, 600)])
    a, b, c = (np.asarray(m) for m in (closed.A, closed.B, closed.C))
    # Step response of x' = A x + B, y = C x, exactly: y(t) = C A^-1 (e^{At} - I) B.
    ainv_b = np.linalg.solve(a, b)
    lam, vec = np.linalg.eig(a)
    if np.linalg.cond(vec) < EIG_COND_MAX:
        # Diagonalised: e^{At} = V e^{Lambda t} V^-1, one exponential per eigenvalue and time.
        weights = (c @ vec).ravel() * np.linalg.solve(vec, ainv_b).ravel()
        y = np.real((np.exp(np.outer(t, lam)) - 1.0) @ weights)
    else:  # (nearly) defective: a matrix exponential per time
        y = np.array([(c @ (expm(a * ti) @ ainv_b - ainv_b)).item() for ti in t])
    return t, y
