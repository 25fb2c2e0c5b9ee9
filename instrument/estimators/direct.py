"""The direct estimator of k and c: theta4/theta2 and jaw 4's force balance (Eq. 38).

:func:`direct_estimate`: the direct estimator. The second linearized equation (Eq. 38)

.. math:: (b_{41} s + b_{40}) + (a_{42} s^2 + a_{41} s + a_{40})\\,H(s) = 0

is affine in (k, c) (the coefficients of Eqs. 37-38 are), so with the measured
H = delta theta4 / delta theta2 at s = i omega it reads k g_k + c g_c = r, two real
equations per frequency. Several frequencies give a weighted least squares whose weights
come from the covariance of H mapped through dq/dH = p4(i omega) (errors in variables to
first order, "effective variance"), iterated because p4 depends on (k, c). The same
equation at zero frequency, jaw 4's force balance averaged over a block (:class:`Balance`,
exact for the nonlinear plant), adds one row per block and carries most of the
information on k. A misfit
larger than noise explains widens the covariance (:func:`mismatch_scale`).

Pure functions; k in N/m, c in N s/m, omega in rad/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from ..angle_addition import SMALL_ROTATION, cos_sin_taylor
from ..demodulation import RUN, SUM_FASTMATH
from ..equilibrium import OperatingPoint, operating_point_from_angles
from ..linearization import _POINTS_KEPT, _coefficients, _Store, geometry_terms
from ..params import GripperParams
from .misfit import mismatch_scale

__all__ = [
    "complex_matrix",
    "DirectTerms",
    "direct_terms",
    "DirectFit",
    "Balance",
    "static_balance",
    "block_balance",
    "balance_terms",
    "hinge_balance",
    "direct_estimate",
]


COV_POINTS = 1000  # cells of a block on whose midpoints its balance's covariance is summed


def complex_matrix(z: complex) -> np.ndarray:
    """The real 2x2 matrix of multiplication by ``z`` on (Re, Im)."""
    return np.array([[z.real, -z.imag], [z.imag, z.real]])




@dataclass(frozen=True)
class DirectTerms:
    """The second row of Eq. 38 split as k g_k + c g_c = r, and p4's parts.

    ``p4 = p0 + k pk + c pc`` is a42 s^2 + a41 s + a40 at s = i omega; every field is a
    complex array over the frequencies.
    """

    gk: np.ndarray
    gc: np.ndarray
    r: np.ndarray
    p0: np.ndarray
    pk: np.ndarray
    pc: np.ndarray

    def p4(self, k: float, c: float) -> np.ndarray:
        """d(residual)/dH = a42 s^2 + a41 s + a40 at (k, c)."""
        return self.p0 + k * self.pk + c * self.pc


def _row_parts(params: GripperParams, op: OperatingPoint, s: np.ndarray):
    """Affine parts of q4 = b41 s + b40 and p4 = a42 s^2 + a41 s + a40 in (k, c) (Eq. 38)."""
    a42, a41, a40, pk, da41, qk, db41 = _row_coefficients(params, op.theta2, op.theta4)
    p0 = (a42 * s + a41) * s + a40  # Eq. 38: I4 s^2 + c4 s + k4 at k = c = 0
    pc = da41 * s  # Eq. 38: s d a41 / dc
    qc = db41 * s  # Eq. 38: s d b41 / dc
    return p0, pk, pc, qk, qc


def _row_coefficients(params: GripperParams, theta2: float, theta4: float) -> tuple:
    """The s-free parts of :func:`_row_parts` at one grip point: a42, a41, a40 at k = c = 0,
    d a40 / dk, d a41 / dc, d b40 / dk, d b41 / dc (Eq. 38, from its coefficients at three
    (k, c)). Kept by (the gripper's numbers they depend on, the rotations): an analysis and
    its stds ask for the same few points many times (a store like geometry_terms')."""
    key = (params.theta2_hat, params.theta4_hat, params.frame_length, params.jaw_length,
           params.inertia, params.hinge_stiffness, params.hinge_damping, float(theta2),
           float(theta4))
    parts = _ROWS.get(key)
    if parts is None:
        gt = geometry_terms(params, theta2, theta4)  # one grip point, three (k, c)
        hinges = (params.inertia, params.hinge_stiffness, params.hinge_damping)
        c00 = _coefficients(gt, 0.0, 0.0, *hinges)
        c10 = _coefficients(gt, 1.0, 0.0, *hinges)
        c01 = _coefficients(gt, 0.0, 1.0, *hinges)
        parts = _ROWS.keep(key, (c00.a42, c00.a41, c00.a40, c10.a40 - c00.a40,
                                 c01.a41 - c00.a41,
                                 c10.b40 - c00.b40,  # b40 = b41 = 0 at k = c = 0
                                 c01.b41 - c00.b41))
    return parts


_ROWS = _Store(_POINTS_KEPT)  # _row_coefficients' store


def direct_terms(params: GripperParams, op: OperatingPoint, omega, h) -> DirectTerms:
    """Split (b41 s + b40) + (a42 s^2 + a41 s + a40) H = 0 into k g_k + c g_c = r (Eq. 38)."""
    s = 1j * np.asarray(omega, dtype=float)
    h = np.asarray(h, dtype=complex)
    p0, pk, pc, qk, qc = _row_parts(params, op, s)
    return DirectTerms(gk=qk + pk * h, gc=qc + pc * h, r=-p0 * h, p0=p0 + 0 * h, pk=pk + 0 * h,
                       pc=pc + 0 * h)


@dataclass(frozen=True)
class DirectFit:
    """(k, c) from the direct estimator with their covariance.

    ``cov`` includes the propagated covariance of the operating point if one was given;
    ``chi2`` is the weighted residual sum (``dof`` = 2 n_freq + n_balances - 2 degrees of
    freedom).
    """

    k: float  # [N/m]
    c: float  # [N s/m]
    cov: np.ndarray  # 2x2, [(N/m)^2, N/m N s/m; ..., (N s/m)^2]
    chi2: float
    dof: int
    iterations: int
    scale: float = 1.0  # factor applied to cov for a significant misfit (see mismatch_scale)
    model_cov: np.ndarray | None = None  # the linearization's part of cov, if one was added

    @property
    def k_std(self) -> float:
        return math.sqrt(max(self.cov[0, 0], 0.0))

    @property
    def c_std(self) -> float:
        return math.sqrt(max(self.cov[1, 1], 0.0))


@dataclass(frozen=True)
class Balance:
    """The mean force balance of jaw 4 over one block: k A + c B = R (Eq. 15, averaged).

    With tau4 = 0, Eq. 15 averaged over a block in steady state (whole periods, or a static
    grip) is exactly ``k <u l s4> + c <du/dt l s4> = <k4 theta4 + c4 dtheta4/dt + I4 theta4''>``
    (s4 = sin(theta4~ - theta3)), the nonlinear form of Eq. 18: no linearization, no torque.
    The inertia term averages to zero and is left out. ``cov`` is the 3x3 covariance of
    (A, B, R) [m^4, m^4/s, N m^3; ...], propagated from the noise of the block's samples.
    """

    A: float  # <u l s4> [m^2]
    B: float  # <du/dt l s4> [m^2/s]
    R: float  # <k4 theta4 + c4 dtheta4/dt> [N m]
    cov: np.ndarray  # 3x3 covariance of (A, B, R)

    def variance(self, params: GripperParams, k: float, c: float) -> float:
        """Variance of the residual k A + c B - R at (k, c) [N^2 m^2]."""
        v = np.array([k, c, -1.0])
        return float(v @ self.cov @ v)


def _arm(params: GripperParams, theta2, theta4):
    """u l s4 and its ingredients at rotations (floats or arrays), through geometry_terms: with
    :func:`_rate_arm` and :func:`_arm_grad`, the definition the compiled balance passes are
    tested against."""
    gt = geometry_terms(params, theta2, theta4)
    return gt.u0 * gt.l * gt.s4, gt


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _cos_sin_near(base, cos_base, sin_base, x):
    """cos and sin of ``base + x``: :func:`~instrument.angle_addition.cos_sin_taylor` for
    |x| <= SMALL_ROTATION, otherwise math's. A jaw's rotation is a few mrad: a few
    multiply-adds instead of a trigonometric call, which is most of the balance's cost on
    every sample."""
    if not abs(x) <= SMALL_ROTATION:
        t = base + x
        return math.cos(t), math.sin(t)
    return cos_sin_taylor(cos_base, sin_base, x)


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _arm_trig(c2, sn2, c4, sn4, d, l, rest):
    """(u l s4, l s4 U2, l s4 U4) from the jaws' cosines and sines (:func:`_arm_near`)."""
    re = d - l * c2 + l * c4  # Eq. 7
    im = -l * sn2 + l * sn4  # Eq. 8
    u_t = math.sqrt(re * re + im * im)  # Eq. 9
    inv = 1.0 / u_t
    s4 = (sn4 * re - c4 * im) * inv  # sin(theta~4 - theta3), theta3 by Eq. 10
    s24 = sn2 * c4 - c2 * sn4
    u2 = (d * l * sn2 + l * l * s24) * inv  # Eq. 33
    u4 = (-d * l * sn4 - l * l * s24) * inv  # Eq. 34
    return (u_t - rest) * l * s4, l * s4 * u2, l * s4 * u4


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _arm_near(x2, x4, geom):
    """(u l s4, l s4 U2, l s4 U4) at the jaw rotations ``x2``, ``x4`` [rad]: what
    :func:`_arm` and :func:`_rate_arm` give for one sample, to round-off: the jaws' cosines
    and sines by :func:`_cos_sin_near`, the length u~ by a square root and one reciprocal for its
    quotients (``kinematics.coupler_trig`` and ``closure_partials_trig`` use hypot and
    divide, which cost more than the rest on every sample).
    ``geom`` = (theta2_hat, theta4_hat, d, l, rest length, cos and sin of both hats)."""
    th2hat, th4hat, d, l, rest, cb2, sb2, cb4, sb4 = geom
    c2, sn2 = _cos_sin_near(th2hat, cb2, sb2, x2)
    c4, sn4 = _cos_sin_near(th4hat, cb4, sb4, x4)
    return _arm_trig(c2, sn2, c4, sn4, d, l, rest)


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _arm_small(x2, x4, d, l, rest, cb2, sb2, cb4, sb4):
    """:func:`_arm_near` where both |rotations| <= SMALL_ROTATION, without a branch (its
    angle addition inlined from :mod:`instrument.angle_addition`: see the note there on
    numba's cache)."""
    c2, sn2 = cos_sin_taylor(cb2, sb2, x2)
    c4, sn4 = cos_sin_taylor(cb4, sb4, x4)
    return _arm_trig(c2, sn2, c4, sn4, d, l, rest)


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath=SUM_FASTMATH)
def _balance_sums(theta2, theta4, design, c2, c4, r2, r4, geom):
    """A = <u l s4> on the samples and B = <l s4 (U2 rate2 + U4 rate4)> on the fitted orbit
    (coefficients ``c2``, ``c4`` on the regressors ``design``, rates ``r2``, ``r4``), with the
    largest |fitted angle| of each jaw (``geom`` as for :func:`_arm_near`).

    In runs of RUN samples (the error of a long running sum would grow with the block's
    length): the run's fitted angles and rates first, then, where every rotation of the run
    is within SMALL_ROTATION (a jaw turns by a few mrad), the arms by :func:`_arm_small` in
    loops without a branch (vector instructions, the additions reordered within the run:
    round-off only); otherwise by :func:`_arm_near` sample by sample."""
    th2hat, th4hat, d, l, rest, cb2, sb2, cb4, sb4 = geom
    n = theta2.size
    p = design.shape[0]
    f2, f4, q2, q4 = np.empty(RUN), np.empty(RUN), np.empty(RUN), np.empty(RUN)
    sum_a = 0.0
    sum_b = 0.0
    max2 = 0.0
    max4 = 0.0
    for s in range(0, n, RUN):
        m = min(RUN, n - s)
        for k in range(m):
            f2[k] = 0.0
            f4[k] = 0.0
            q2[k] = 0.0
            q4[k] = 0.0
        for j in range(p):
            a2, a4, b2, b4 = c2[j], c4[j], r2[j], r4[j]
            for k in range(m):
                a = design[j, s + k]
                f2[k] += a2 * a
                f4[k] += a4 * a
                q2[k] += b2 * a
                q4[k] += b4 * a
        big = 0.0  # the run's largest |rotation|, raw or fitted
        run2 = 0.0
        run4 = 0.0
        for k in range(m):
            big = max(big, abs(theta2[s + k]), abs(theta4[s + k]))
            run2 = max(run2, abs(f2[k]))
            run4 = max(run4, abs(f4[k]))
        max2 = max(max2, run2)
        max4 = max(max4, run4)
        big = max(big, run2, run4)
        run_a = 0.0
        run_b = 0.0
        if big <= SMALL_ROTATION:
            for k in range(m):
                run_a += _arm_small(theta2[s + k], theta4[s + k], d, l, rest, cb2, sb2, cb4,
                                    sb4)[0]
            for k in range(m):
                _, rate2, rate4 = _arm_small(f2[k], f4[k], d, l, rest, cb2, sb2, cb4, sb4)
                run_b += rate2 * q2[k] + rate4 * q4[k]
        else:
            for k in range(m):
                run_a += _arm_near(theta2[s + k], theta4[s + k], geom)[0]
                _, rate2, rate4 = _arm_near(f2[k], f4[k], geom)
                run_b += rate2 * q2[k] + rate4 * q4[k]
        sum_a += run_a
        sum_b += run_b
    return sum_a / n, sum_b / n, max2, max4


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _arm_either(x2, x4, small, geom):
    """:func:`_arm_small` if ``small`` (the same for a whole loop), else :func:`_arm_near`."""
    if small:
        return _arm_small(x2, x4, geom[2], geom[3], geom[4], geom[5], geom[6], geom[7], geom[8])
    return _arm_near(x2, x4, geom)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _balance_gradients(f2, f4, h2, h4, geom, ga, rarm, drarm):
    """On fitted angles ``f2``, ``f4``: ``rarm`` (2, n) l s4 U_i, and by central differences
    of steps ``h2``, ``h4`` ``ga`` (2, n) d(u l s4)/d(theta2, theta4) and ``drarm`` (2, 2, n)
    d(l s4 U_j)/d theta_i (both from the same four shifted evaluations), point by point: by
    :func:`_arm_small` where every shifted rotation is within SMALL_ROTATION, else by
    :func:`_arm_near`."""
    big2 = 0.0
    big4 = 0.0
    for i in range(f2.size):
        big2 = max(big2, abs(f2[i]))
        big4 = max(big4, abs(f4[i]))
    small = (big2 + abs(h2) <= SMALL_ROTATION and big4 + abs(h4) <= SMALL_ROTATION)
    for i in range(f2.size):
        x2 = f2[i]
        x4 = f4[i]
        _, rarm[0, i], rarm[1, i] = _arm_either(x2, x4, small, geom)
        ap, p2, p4 = _arm_either(x2 + h2, x4, small, geom)
        am, m2, m4 = _arm_either(x2 - h2, x4, small, geom)
        ga[0, i] = (ap - am) / (2 * h2)
        drarm[0, 0, i] = (p2 - m2) / (2 * h2)
        drarm[0, 1, i] = (p4 - m4) / (2 * h2)
        ap, p2, p4 = _arm_either(x2, x4 + h4, small, geom)
        am, m2, m4 = _arm_either(x2, x4 - h4, small, geom)
        ga[1, i] = (ap - am) / (2 * h4)
        drarm[1, 0, i] = (p2 - m2) / (2 * h4)
        drarm[1, 1, i] = (p4 - m4) / (2 * h4)


def _near_geometry(params: GripperParams) -> tuple:
    """``geom`` of :func:`_arm_near` for ``params``."""
    t2, t4 = params.theta2_hat, params.theta4_hat
    return (t2, t4, params.frame_length, params.jaw_length, params.rest_length, math.cos(t2),
            math.sin(t2), math.cos(t4), math.sin(t4))


def _arm_grad(params: GripperParams, theta2, theta4) -> np.ndarray:
    """d(u l s4)/d(theta2, theta4) [m^2/rad], shape (2,) + shape of the rotations."""
    x = [np.asarray(theta2, dtype=float), np.asarray(theta4, dtype=float)]

    def arm(a, b):
        return _arm(params, a, b)[0]
    grad = []
    for i in range(2):
        h = 1e-6 * np.abs(x[i]) + 1e-12
        xp, xm = list(x), list(x)
        xp[i] = x[i] + h
        xm[i] = x[i] - h
        grad.append((arm(*xp) - arm(*xm)) / (2 * h))
    return np.array(grad, dtype=float)


def _rate_arm(params: GripperParams, theta2, theta4) -> np.ndarray:
    """l s4 (U2, U4): du/dt l s4 = that . (dtheta2/dt, dtheta4/dt) (Eq. 13), shape (2, ...)."""
    gt = geometry_terms(params, theta2, theta4)
    return np.array([gt.l * gt.s4 * gt.U2, gt.l * gt.s4 * gt.U4], dtype=float)


def static_balance(params: GripperParams, theta2: float, theta4: float, rate2: float, rate4: float,
                   mean_cov: np.ndarray, rate_cov: np.ndarray) -> Balance:
    """:class:`Balance` of a held grip from its mean angles and rates (Eqs. 13, 15, 18).

    ``mean_cov`` is the 2x2 covariance of the mean angles [rad^2], ``rate_cov`` that of the
    rates [rad^2/s^2]; the two are taken as uncorrelated (true of a line's mean and slope).
    """
    arm, u2, u4, g2, g4 = _static_arms(float(theta2), float(theta4), _near_geometry(params))
    # (A, B, R) = (arm(mean), (U2, U4) . rates (Eq. 13), k4 theta4 + c4 rate4) to first order
    jm = np.array([[g2, g4], [0.0, 0.0], [0.0, params.hinge_stiffness]])
    jr = np.array([[0.0, 0.0], [u2, u4], [0.0, params.hinge_damping]])
    cov = jm @ np.asarray(mean_cov, float) @ jm.T + jr @ np.asarray(rate_cov, float) @ jr.T
    return Balance(
        A=arm, B=u2 * rate2 + u4 * rate4,
        R=params.hinge_stiffness * theta4 + params.hinge_damping * rate4, cov=cov,
    )


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _static_arms(x2, x4, geom):
    """At one grip point: u l s4, l s4 (U2, U4) and d(u l s4)/d(theta2, theta4) by
    :func:`_arm_grad`'s central differences (step 1e-6 |theta| + 1e-12), all by
    :func:`_arm_near`."""
    arm, u2, u4 = _arm_near(x2, x4, geom)
    h = 1e-6 * abs(x2) + 1e-12
    g2 = (_arm_near(x2 + h, x4, geom)[0] - _arm_near(x2 - h, x4, geom)[0]) / (2 * h)
    h = 1e-6 * abs(x4) + 1e-12
    g4 = (_arm_near(x2, x4 + h, geom)[0] - _arm_near(x2, x4 - h, geom)[0]) / (2 * h)
    return arm, u2, u4, g2, g4


def balance_terms(params: GripperParams, theta2, theta4, rate2, rate4) -> tuple[float, float, float]:
    """(A, B, R) of :class:`Balance` on a trajectory of jaw rotations and their rates (Eq. 15).

    A = <u l s4>, B = <du/dt l s4>, R = <k4 theta4 + c4 dtheta4/dt>, the means over the
    samples given (whole periods of a steady orbit; arrays of any shapes that broadcast
    together, nan for none).
    """
    th2, th4, rt2, rt4 = (np.ascontiguousarray(v, dtype=float).ravel()
                          for v in np.broadcast_arrays(theta2, theta4, rate2, rate4))
    if th2.size == 0:
        return math.nan, math.nan, math.nan
    big_a, big_b = _orbit_sums(th2, th4, rt2, rt4, _near_geometry(params))
    return big_a, big_b, hinge_balance(params, theta4, rate4)


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath=SUM_FASTMATH)
def _orbit_sums(theta2, theta4, rate2, rate4, geom):
    """(<u l s4>, <l s4 (U2 rate2 + U4 rate4)>) on a trajectory: :func:`_arm_small` in runs of
    RUN points (vector instructions) where the run's rotations are within SMALL_ROTATION,
    :func:`_arm_near` otherwise."""
    th2hat, th4hat, d, l, rest, cb2, sb2, cb4, sb4 = geom
    n = theta2.size
    sum_a = 0.0
    sum_b = 0.0
    for s in range(0, n, RUN):
        m = min(RUN, n - s)
        big = 0.0
        for k in range(m):
            big = max(big, abs(theta2[s + k]), abs(theta4[s + k]))
        run_a = 0.0
        run_b = 0.0
        if big <= SMALL_ROTATION:
            for k in range(m):
                arm, q2, q4 = _arm_small(theta2[s + k], theta4[s + k], d, l, rest, cb2, sb2,
                                         cb4, sb4)
                run_a += arm
                run_b += q2 * rate2[s + k] + q4 * rate4[s + k]
        else:
            for k in range(m):
                arm, q2, q4 = _arm_near(theta2[s + k], theta4[s + k], geom)
                run_a += arm
                run_b += q2 * rate2[s + k] + q4 * rate4[s + k]
        sum_a += run_a
        sum_b += run_b
    return sum_a / n, sum_b / n


def hinge_balance(params: GripperParams, theta4, rate4) -> float:
    """R = <k4 theta4 + c4 dtheta4/dt> of :func:`balance_terms` [N m]: the hinge's part of
    Eq. 15, the only one that does not depend on the four-bar's geometry."""
    return params.hinge_stiffness * float(np.mean(theta4)) + params.hinge_damping * float(
        np.mean(rate4))


def block_balance(params: GripperParams, theta2, theta4, coef2, coef4, design, rate_map,
                  noise_cov: np.ndarray, *, gram: np.ndarray | None = None) -> Balance:
    """:class:`Balance` of a block of samples in periodic steady state, with its covariance.

    ``theta2``, ``theta4``: the measured samples (A and R are their exact means);
    ``coef2``, ``coef4``: the lock-in coefficients of each angle on the regressors
    ``design`` (p, n) whose time derivatives are ``rate_map @ design``, ``rate_map`` (p, p)
    (:func:`~instrument.demodulation.lockin_regressors`,
    :func:`~instrument.demodulation.lockin_rate_map`): the fitted (noise-free) trajectories
    and their rates, used for B = <du/dt l s4> (a derivative of the raw samples would be all
    noise). ``noise_cov`` is the 2x2 (long-run) covariance per sample of the angles' noise.
    ``gram``: ``design @ design.T`` if the caller has it (the lock-in's normal equations,
    :func:`~instrument.demodulation.demodulate_many`'s ``gram``), whose first row, that of
    the constant regressor, also gives the regressors' means.

    The covariance of (A, B, R) is propagated to first order from the samples' noise: each of
    A, B, R is a linear functional sum_t w(t) e(t) of the noise e of each angle (B through the
    least-squares coefficients, (A^T A)^-1 A e), so cov = sum_ij S_ij <w_i, w_j>: the rate's
    variance is that of the regression actually fitted (cubic trend and sinusoid), and the
    rate-dependent part of the orbit's mean (the area its loop encloses) is included.
    """
    th = [np.ascontiguousarray(theta2, float), np.ascontiguousarray(theta4, float)]
    a = np.ascontiguousarray(design, float)
    dmap = np.asarray(rate_map, float)
    if dmap.shape != (a.shape[0], a.shape[0]):
        raise ValueError(f"rate_map must be ({a.shape[0]}, {a.shape[0]}), got {dmap.shape}")
    if not (th[0].ndim == 1 and th[0].shape == th[1].shape == (a.shape[1],)):
        raise ValueError(f"theta2 and theta4 must be 1-D with the design's {a.shape[1]} samples, "
                         f"got {th[0].shape} and {th[1].shape}")
    coefs = [np.asarray(coef2, float), np.asarray(coef4, float)]
    if not coefs[0].shape == coefs[1].shape == (a.shape[0],):
        raise ValueError(f"coef2 and coef4 must have the design's {a.shape[0]} rows")
    rate_coefs = [cf @ dmap for cf in coefs]  # the rate's coefficients on the regressors
    n = th[0].size
    geom = _near_geometry(params)
    # A on the samples, B on the fitted orbit (l s4 U_i there, Eq. 13), in one pass
    big_a, big_b, max2, max4 = _balance_sums(th[0], th[1], a, coefs[0], coefs[1],
                                             rate_coefs[0], rate_coefs[1], geom)
    if gram is None:
        gram = a @ a.T
        mean_a = a.mean(axis=1)
    else:
        gram = np.asarray(gram, float)
        if gram.shape != (a.shape[0], a.shape[0]):
            raise ValueError(f"gram must be ({a.shape[0]}, {a.shape[0]}), got {gram.shape}")
        mean_a = gram[0] / n  # the constant row's products: the rows' sums
    g_rate = dmap @ mean_a  # d mean(rate)/d coef
    big_r = params.hinge_stiffness * float(np.mean(th[1])) + params.hinge_damping * float(
        rate_coefs[1] @ mean_a)
    # Linear functionals: A = mean(arm(theta)), R = k4 mean(theta4) + c4 mean(rate4) on raw
    # samples / coefficients; B on the coefficients (dB/dcoef), mapped to the samples by
    # the least-squares solution coef = G^-1 a e.
    # The weights are smooth along the orbit: their sums are taken by the midpoint rule on
    # cells of ``stride`` samples (at least ~ COV_POINTS of them; the last cell holds the rest),
    # which keeps long blocks cheap and changes the covariance by far less than its precision.
    stride = max(1, n // COV_POINTS)
    cells = n // stride
    pick = np.arange(cells) * stride + stride // 2  # each cell's middle sample
    width = np.full(cells, float(stride))  # samples a cell stands for
    if n > cells * stride:
        pick = np.append(pick, (cells * stride + n) // 2)
        width = np.append(width, float(n - cells * stride))
    a_s = np.ascontiguousarray(a[:, pick])
    fs = [cf @ a_s for cf in coefs]
    rs = [rc @ a_s for rc in rate_coefs]
    da_s = dmap @ a_s
    ns = a_s.shape[1]
    root = np.sqrt(width)
    ga, rarm_s, drarm = np.empty((2, ns)), np.empty((2, ns)), np.empty((2, 2, ns))
    h = 1e-6 * np.array([max2, max4]) + 1e-12
    _balance_gradients(fs[0], fs[1], h[0], h[1], geom, ga, rarm_s, drarm)
    w_coef = []  # per angle i: (3, p) weights on the coefficients, plus the direct sample part
    w_samp = []
    for i in range(2):
        # dB/dcoef_i = mean(d(l s4 U)/dtheta_i . rate * a + l s4 U_i * da)
        db = (a_s @ (width * (drarm[i, 0] * rs[0] + drarm[i, 1] * rs[1]))
              + da_s @ (width * rarm_s[i])) / n
        dr = params.hinge_damping * g_rate if i == 1 else np.zeros_like(g_rate)
        w_coef.append(np.vstack([np.zeros_like(db), db, dr]))
        samp = np.zeros((3, ns))  # the sample weights * sqrt(width): sums scale right
        samp[0] = ga[i] / n
        if i == 1:
            samp[2] = params.hinge_stiffness / n
        w_samp.append(samp * root)
    a = a_s * root  # so that samp @ a.T is the full sum
    cov = np.zeros((3, 3))
    ginv = np.linalg.inv(gram)
    s = np.asarray(noise_cov, float)
    for i in range(2):
        for j in range(2):
            if s[i, j] == 0:
                continue
            # <w_i, w_j> with w = samp + a^T G^-1 wc^T: samp.samp + samp a^T G^-1 wc + ... + wc G^-1 wc
            sa_i = w_samp[i] @ a.T  # (3, p)
            sa_j = w_samp[j] @ a.T
            inner = (w_samp[i] @ w_samp[j].T + sa_i @ ginv @ w_coef[j].T
                     + w_coef[i] @ ginv @ sa_j.T + w_coef[i] @ ginv @ w_coef[j].T)
            cov += s[i, j] * inner
    return Balance(A=float(big_a), B=float(big_b), R=big_r, cov=0.5 * (cov + cov.T))


def _balance_arrays(balances: tuple) -> tuple[np.ndarray, np.ndarray]:
    """The balances' (A, B, R), shape (m, 3), and covariances, shape (m, 3, 3), for
    :func:`_solve` (stacked once per estimate)."""
    if not balances:
        return np.empty((0, 3)), np.empty((0, 3, 3))
    return (np.array([[bal.A, bal.B, bal.R] for bal in balances], dtype=float),
            np.array([bal.cov for bal in balances], dtype=float))


def _solve(terms: DirectTerms, h_cov: np.ndarray, theta: np.ndarray | None,
           balances: tuple[np.ndarray, np.ndarray] = (np.empty((0, 3)), np.empty((0, 3, 3)))):
    """One weighted least-squares solve; weights from p4 at ``theta`` (None: unweighted).

    ``balances`` are :func:`_balance_arrays` of the balances, one row each, weighted by the
    variance of its residual k A + c B - R (:meth:`Balance.variance`). The frequencies' rows
    are whitened together (closed-form 2x2 algebra), each by the covariance of its residual,
    errors in variables: de = p4 dH. Returns (k, c), the whitened design (rows: balances,
    then Re and Im of each frequency) and the weighted residual sum. Compiled
    (:func:`_solve_kernel`): a measurement makes a few hundred of these small solves.
    """
    abr, bcov = balances
    weighted = theta is not None
    k, c = (float(theta[0]), float(theta[1])) if weighted else (0.0, 0.0)
    a_w, b_w, sol, full_rank = _solve_kernel(
        terms.gk, terms.gc, terms.r, terms.p0, terms.pk, terms.pc,
        np.ascontiguousarray(h_cov, dtype=float), k, c, weighted,
        np.ascontiguousarray(abr, dtype=float), np.ascontiguousarray(bcov, dtype=float))
    if not full_rank:  # dependent columns: the minimum-norm solution
        colscale = np.maximum(np.sqrt(np.einsum("ij,ij->j", a_w, a_w)), 1e-300)
        sol = np.linalg.lstsq(a_w / colscale, b_w, rcond=None)[0] / colscale
    resid = b_w - a_w @ sol
    return sol, a_w, float(resid @ resid)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _solve_kernel(gk, gc, r, p0, pk, pc, h_cov, k, c, weighted, abr, bcov):
    """:func:`_solve`'s arithmetic: the whitened rows, and the least-squares (k, c) of the
    columns scaled to unit norm by Gram-Schmidt QR (``full_rank`` False when the columns
    are dependent to round-off: eps max(m, 2) of the largest singular value, numpy.lstsq's
    own cut, and the caller solves it by SVD)."""
    nb, n = abr.shape[0], gk.size
    a_w = np.empty((nb + 2 * n, 2))
    b_w = np.empty(nb + 2 * n)
    v = (k, c, -1.0)
    for i in range(nb):
        var = 0.0
        if weighted:  # Balance.variance: v . cov v
            for p in range(3):
                row = 0.0
                for q in range(3):
                    row += bcov[i, p, q] * v[q]
                var += row * v[p]
        if var > 0 and math.isfinite(var):
            wb = 1.0 / math.sqrt(var)
        else:
            wb = 1.0 / max(abs(abr[i, 2]), 1e-300)
        a_w[i, 0] = wb * abr[i, 0]
        a_w[i, 1] = wb * abr[i, 1]
        b_w[i] = wb * abr[i, 2]
    for j in range(n):
        p4 = p0[j] + k * pk[j] + c * pc[j] if weighted else p0[j]
        inv = 1.0 / max(abs(p4), 1e-300)
        w00, w01, w10, w11 = inv, 0.0, 0.0, inv
        if weighted:  # cov_e = M H M^T, M the 2x2 of multiplication by p4
            pr, pi = p4.real, p4.imag
            h00, h01, h10, h11 = h_cov[j, 0, 0], h_cov[j, 0, 1], h_cov[j, 1, 0], h_cov[j, 1, 1]
            m00, m01 = pr * h00 - pi * h10, pr * h01 - pi * h11
            m10, m11 = pi * h00 + pr * h10, pi * h01 + pr * h11
            e00, e01 = m00 * pr - m01 * pi, m00 * pi + m01 * pr
            e10, e11 = m10 * pr - m11 * pi, m10 * pi + m11 * pr
            scale = e00 + e11
            if scale > 0 and math.isfinite(scale):
                w00, w01, w11 = _whiten2(e00 + 1e-12 * scale, e01, e10, e11 + 1e-12 * scale)
                w10 = 0.0
        gr, gi, hr, hi = gk[j].real, gk[j].imag, gc[j].real, gc[j].imag
        a_w[nb + 2 * j, 0] = w00 * gr + w01 * gi
        a_w[nb + 2 * j, 1] = w00 * hr + w01 * hi
        a_w[nb + 2 * j + 1, 0] = w10 * gr + w11 * gi
        a_w[nb + 2 * j + 1, 1] = w10 * hr + w11 * hi
        b_w[nb + 2 * j] = w00 * r[j].real + w01 * r[j].imag
        b_w[nb + 2 * j + 1] = w10 * r[j].real + w11 * r[j].imag
    m = nb + 2 * n
    s0 = max(math.sqrt(np.sum(a_w[:, 0] * a_w[:, 0])), 1e-300)
    s1 = max(math.sqrt(np.sum(a_w[:, 1] * a_w[:, 1])), 1e-300)
    x0 = a_w[:, 0] / s0
    x1 = a_w[:, 1] / s1
    r00 = math.sqrt(np.sum(x0 * x0))
    sol = np.zeros(2)
    if r00 > 0:
        q0 = x0 / r00
        r01 = np.sum(q0 * x1)
        rest = x1 - r01 * q0
        r11 = math.sqrt(np.sum(rest * rest))
        if r11 > 2.220446049250313e-16 * max(m, 2) * math.hypot(r00, r01):
            t1 = np.sum(rest * b_w) / (r11 * r11)
            sol[0] = (np.sum(q0 * b_w) - r01 * t1) / r00 / s0
            sol[1] = t1 / s1
            return a_w, b_w, sol, True
    return a_w, b_w, sol, False


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _whiten2(s00, s01, s10, s11):
    """(w00, w01, w11) of the upper-triangular W with W^T W = S^-1 for one 2x2 covariance S:
    the transposed Cholesky factor of the inverse, in closed form."""
    det = s00 * s11 - s01 * s10
    i00, i10, i11 = s11 / det, -s10 / det, s00 / det  # the inverse's lower triangle
    l00 = math.sqrt(i00)
    l10 = i10 / l00
    return l00, l10, math.sqrt(i11 - l10 * l10)


def _pinv_2x2(m: np.ndarray) -> np.ndarray:
    """The pseudo-inverse of a symmetric positive semi-definite 2x2 ``m`` (a Gram matrix): the
    closed-form inverse where ``m`` is well conditioned (its eigenvalues' ratio below 1e12,
    and the columns' correlation short of 1 - 1e-10), numpy's SVD-based pinv otherwise
    (which costs ten times more on so small a matrix, and cuts off a singular value below
    1e-15 of the largest)."""
    a, b, d = float(m[0, 0]), 0.5 * float(m[0, 1] + m[1, 0]), float(m[1, 1])
    det = a * d - b * b
    big = 0.5 * (a + d) + math.hypot(0.5 * (a - d), b)  # the larger eigenvalue
    if (a > 0 and d > 0 and math.isfinite(det) and det > 1e-10 * a * d
            and det > 1e-12 * big * big):  # det / big is the smaller eigenvalue
        return np.array([[d, -b], [-b, a]]) / det
    return np.linalg.pinv(m)


def direct_estimate(
    params: GripperParams,
    op: OperatingPoint,
    omega,
    h,
    h_cov,
    *,
    op_cov: np.ndarray | None = None,
    balances: tuple[Balance, ...] = (),
    iterations: int = 3,
    noise_dof: float = math.inf,
) -> DirectFit:
    """k and c jointly from H = delta theta4 / delta theta2 at one or several frequencies.

    Parameters
    ----------
    params, op : GripperParams, OperatingPoint
        The gripper and the grip point (its angles set the geometry of Eq. 38).
    omega : array_like, shape (n,)
        Frequencies [rad/s].
    h : array_like of complex, shape (n,)
        Measured H(i omega).
    h_cov : array_like, shape (n, 2, 2)
        Covariance of (Re H, Im H) at each frequency (zeros for exact data).
    op_cov : array_like, shape (2, 2), optional
        Covariance of the grip angles (theta2, theta4); propagated through a numerical
        Jacobian of the estimate (the H are independent of it).
    balances : sequence of Balance
        Mean force balances of jaw 4 (:func:`static_balance`, :func:`block_balance`): the
        same equation at zero frequency, one more row each, weighted by its own variance.
        They carry most of the information on k; the H rows most of it on c.
    iterations : int
        Reweighting passes after the first unweighted solve.
    noise_dof : float
        Degrees of freedom of the variances behind the weights (inf: known), for the misfit
        test (:func:`mismatch_scale`).

    Returns
    -------
    DirectFit
    """
    omega = np.atleast_1d(np.asarray(omega, dtype=float))
    h = np.atleast_1d(np.asarray(h, dtype=complex))
    h_cov = np.asarray(h_cov, dtype=float).reshape(-1, 2, 2)
    if not (omega.size == h.size == h_cov.shape[0]) or omega.size == 0:
        raise ValueError("omega, h and h_cov must describe the same (non-empty) set of frequencies")
    if not (np.all(np.isfinite(omega)) and np.all(np.isfinite(h)) and np.all(np.isfinite(h_cov))):
        raise ValueError("omega, h and h_cov must be finite")
    if np.any(omega <= 0):
        raise ValueError("omega must be > 0")
    balances = tuple(balances)
    dof = 2 * omega.size + len(balances) - 2
    terms = direct_terms(params, op, omega, h)
    stacked = _balance_arrays(balances)
    theta, a_w, chi2 = _solve(terms, h_cov, None, stacked)
    done = 0
    for _ in range(iterations):
        theta, a_w, chi2 = _solve(terms, h_cov, theta, stacked)
        done += 1
    weighted = bool(np.any(h_cov != 0))
    if weighted:
        cov = _pinv_2x2(a_w.T @ a_w)
    else:
        cov = np.zeros((2, 2))
        chi2 = 0.0
    scale = mismatch_scale(chi2, dof, noise_dof)
    cov = cov * scale
    if op_cov is not None:
        op_cov = np.asarray(op_cov, dtype=float)
        jac = np.zeros((2, 2))
        angles = np.array([op.theta2, op.theta4])
        for i in range(2):
            dh = 1e-6 * abs(angles[i]) + 1e-12
            est = []
            for sgn in (1, -1):
                x = angles.copy()
                x[i] += sgn * dh
                op_i = operating_point_from_angles(params, x[0], x[1], op.tau2)
                t_i = direct_terms(params, op_i, omega, h)
                est.append(_solve(t_i, h_cov, theta if weighted else None, stacked)[0])
            jac[:, i] = (est[0] - est[1]) / (2 * dh)
        cov = cov + jac @ op_cov @ jac.T
    return DirectFit(float(theta[0]), float(theta[1]), cov, chi2, dof, done, scale)
