"""Synchronous (lock-in) demodulation and the paper's signal blocks A, C and D.

The lock-in fits, by linear least squares over the samples of a block,

.. math::

    x(t) = x_0 + a \\cos\\omega t + b \\sin\\omega t \\;[+\\, \\textstyle\\sum_k d_k P_k(\\tau)]

(the optional trend: Legendre polynomials P_k of the reduced time tau = (t - t_mid) / half_span,
which absorb a slow drift or a slow residual transient) and reports the complex phasor
:math:`X = a - i b`, so that
:math:`x(t) = x_0 + \\mathrm{Re}(X e^{i\\omega t})`: the amplitude is :math:`|X|` and the
phase :math:`\\arg X` (a sine of phase :math:`\\varphi` has :math:`X = e^{i(\\varphi - \\pi/2)}`).
The covariance of :math:`(\\mathrm{Re} X, \\mathrm{Im} X)` is estimated from the data: either
from the residual variance, assuming the noise is white in time (``noise="white"``), or from the
residual's own spectrum in a band around omega (``noise="local"``: the residual is projected on
the neighbouring DFT bins of the window, which estimates the noise spectral density at omega
even when the noise is coloured, as in closed loop; a window too short for that, about three
periods or less, falls back to the white estimate), or from the readout's own noise under a
closed loop (``noise="readout"``: the white noise per sample that the first differences of the
residual hold, :func:`~instrument.batch_means.difference_cov`; the motion the loop adds in
response to that noise obeys the plant's equations, so it cancels from the ratios of the
phasors, which the readout noise alone disturbs, see ``docs/estimation.md``). Several signals demodulated on the same
samples (theta2, theta4, tau2) get their cross-covariance from the same residuals.

The paper's blocks (Di Giamberardino et al., Micromachines 2018, Section 5.3, Fig. 11):
A, the averaging filter (mean over a whole number of periods); C, the amplitude of the
steady-state sinusoid, from the peak (max - min) or from the integral of the square
(Eqs. 47-49: amplitude = sqrt(2 (<x^2> - <x>^2))); D, M(omega) = amplitude / eps.

Frequencies ``omega`` in rad/s, times in s; time is the last axis of arrays.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numba
import numpy as np

from .angle_addition import SMALL_ROTATION, cos_sin_taylor

__all__ = [
    "Demodulated",
    "demodulate",
    "demodulate_many",
    "demodulate_lines",
    "whole_periods",
    "periods_in",
    "average",
    "peak_amplitude",
    "rms_amplitude",
    "amplitude_ratio",
    "polar_std",
    "lockin_regressors",
    "lockin_line_regressors",
    "lockin_rate_map",
]

NoiseModel = Literal["white", "local", "readout"]

LOCAL_BINS = 12  # sideband DFT bins on each side of omega used by noise="local"
PERIOD_TOLERANCE = 1e-6  # relative tolerance on "a whole number of periods"


@dataclass(frozen=True)
class Demodulated:
    """Lock-in result of one signal at one frequency.

    Attributes
    ----------
    omega : float
        Demodulation frequency [rad/s].
    offset : float
        Constant part x0: the trend's mean over the window (its value at the window's mid
        time for a linear drift; P2, P4, ... do not vanish there).
    phasor : complex
        X with x = x0 + Re(X exp(i omega t)), t the block's own time stamps.
    drift : float
        Slope of the fitted trend at the window's mid time [unit/s] (0.0 without a trend).
    noise_var : float
        Residual variance per sample (white-noise estimate), [unit^2].
    cov : numpy.ndarray
        2x2 covariance of (Re X, Im X).
    n : int
        Number of samples.
    trend : tuple of float
        Coefficients of the Legendre polynomials P1..Pd of the trend, in the window's reduced
        time tau = (t - t_mid) / half_span in [-1, 1] (empty without a trend).
    t_mid, half_span : float
        The window's mid time and half length [s].
    """

    omega: float
    offset: float
    phasor: complex
    drift: float
    noise_var: float
    cov: np.ndarray
    n: int
    trend: tuple[float, ...] = ()
    t_mid: float = 0.0
    half_span: float = 1.0

    def baseline(self, t) -> np.ndarray:
        """The fitted non-oscillating part x0 + sum_k c_k P_k(tau) at times ``t``."""
        tau = (np.asarray(t, float) - self.t_mid) / self.half_span
        return self.offset + np.polynomial.legendre.legval(tau, (0.0, *self.trend))

    def baseline_rate(self, t) -> np.ndarray:
        """Time derivative of :meth:`baseline` [unit/s]."""
        tau = (np.asarray(t, float) - self.t_mid) / self.half_span
        der = np.polynomial.legendre.legder((0.0, *self.trend)) if self.trend else (0.0,)
        return np.polynomial.legendre.legval(tau, der) / self.half_span + 0.0 * tau

    @property
    def amplitude(self) -> float:
        """|X|, the amplitude of the sinusoid."""
        return abs(self.phasor)

    @property
    def phase(self) -> float:
        """arg X [rad], the phase of the cosine component."""
        return math.atan2(self.phasor.imag, self.phasor.real)

    @property
    def amplitude_std(self) -> float:
        """One-sigma uncertainty of |X| (first order)."""
        return polar_std(self.phasor, self.cov)[0]

    @property
    def phase_std(self) -> float:
        """One-sigma uncertainty of arg X [rad] (first order)."""
        return polar_std(self.phasor, self.cov)[1]


def polar_std(z: complex, cov: np.ndarray) -> tuple[float, float]:
    """First-order std of (|z|, arg z) from the 2x2 covariance of (Re z, Im z)."""
    r = abs(z)
    if r == 0:
        s = math.sqrt(max(np.trace(cov), 0.0) / 2)
        return s, math.inf
    jac = np.array([[z.real / r, z.imag / r], [-z.imag / r**2, z.real / r**2]])
    c = jac @ np.asarray(cov, float) @ jac.T
    return math.sqrt(max(c[0, 0], 0.0)), math.sqrt(max(c[1, 1], 0.0))


def _kron(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.kron`` of two 2-D arrays (the same products), without its general machinery."""
    (m, n), (p, q) = a.shape, b.shape
    return (a[:, None, :, None] * b[None, :, None, :]).reshape(m * p, n * q)


@numba.njit(cache=True, nogil=True)
def _block_defect(t, x) -> int:
    """0 if ``t`` (n,) and the signals ``x`` (a tuple of (n,) arrays) are finite and ``t``
    strictly increasing; 1 if a value is not finite, 2 if ``t`` does not increase (one
    pass, no temporaries)."""
    for i in range(t.size):
        if not math.isfinite(t[i]):
            return 1
    for j in range(len(x)):
        xj = x[j]
        for i in range(xj.size):
            if not math.isfinite(xj[i]):
                return 1
    for i in range(1, t.size):
        if not t[i] > t[i - 1]:
            return 2
    return 0


def _check_block(t, omega: float, signals: Sequence) -> tuple[np.ndarray, tuple]:
    """``t`` as a float array and the signals as a tuple of contiguous float arrays (not
    stacked: no copy of what already is one), checked."""
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size < 8:
        raise ValueError("t must be a 1-D array of at least 8 samples")
    if not (isinstance(omega, int | float | np.floating) and math.isfinite(omega) and omega > 0):
        raise ValueError(f"omega must be a finite positive number [rad/s], got {omega!r}")
    if isinstance(signals, np.ndarray) and signals.ndim != 2:
        raise ValueError(f"signals must be a sequence of arrays (m, n), got an array of shape "
                         f"{signals.shape}")
    # read-only arrays copied: the compiled passes take one tuple type for all the signals
    x = tuple(v if v.flags.writeable else v.copy()
              for v in (np.ascontiguousarray(s, dtype=float) for s in signals))
    wrong = next((v.shape for v in x if v.shape != t.shape), None)
    if not x or wrong is not None:
        raise ValueError(f"each signal must have the {t.size} samples of t, got "
                         f"{'none' if not x else f'shape {wrong}'}")
    defect = _block_defect(t, x)
    if defect == 1:
        raise ValueError("t and the signals must be finite")
    if defect == 2:
        raise ValueError("t must be strictly increasing")
    return t, x


def periods_in(t, omega: float) -> float:
    """Number of periods 2 pi / omega spanned by uniformly sampled ``t`` (n samples * dt)."""
    t = np.asarray(t, dtype=float)
    dt = (t[-1] - t[0]) / (t.size - 1)
    return t.size * dt * omega / (2 * math.pi)


def whole_periods(t, omega: float) -> slice:
    """Slice of the last samples of ``t`` that span the largest whole number of periods.

    Raises ``ValueError`` if ``t`` spans less than one period.
    """
    t = np.asarray(t, dtype=float)
    dt = (t[-1] - t[0]) / (t.size - 1)
    periods = math.floor(periods_in(t, omega) + PERIOD_TOLERANCE)
    if periods < 1:
        raise ValueError(f"the block spans less than one period of omega = {omega} rad/s")
    n = int(round(periods * 2 * math.pi / omega / dt))
    return slice(t.size - min(n, t.size), t.size)


def demodulate_many(
    t,
    signals: Sequence,
    omega: float,
    *,
    drift: bool | int = True,
    noise: NoiseModel = "white",
    regressors: np.ndarray | None = None,
    residuals: np.ndarray | None = None,
    gram: np.ndarray | None = None,
) -> tuple[list[Demodulated], np.ndarray]:
    """Lock-in demodulation of several signals sampled at the same times.

    Parameters
    ----------
    t : array_like, shape (n,)
        Sample times [s], strictly increasing (uniform for ``noise="local"``).
    signals : sequence of array_like, each shape (n,)
        The signals (m of them).
    omega : float
        Frequency [rad/s].
    drift : bool or int
        Degree of a polynomial trend fitted as well (Legendre polynomials of the reduced time):
        True is 1, a linear drift; 3 also absorbs a slow, curved residual transient (the
        sample's creep); False or 0, none.
    noise : {"white", "local", "readout"}
        How the phasors' covariance is estimated (see the module docstring).
    regressors : numpy.ndarray, optional
        ``lockin_regressors(t, omega, int(drift))`` of these very ``t`` and ``omega``, if the
        caller has them already (a block's balance uses them too; only their shape is
        checked); computed here otherwise.
    residuals : numpy.ndarray, optional
        A C-contiguous float array of shape (m, n) that receives the fit's residuals (the
        signals less their fitted trajectories), for a caller that uses them too.
    gram : numpy.ndarray, optional
        A writeable float array of shape (p, p) that receives the regressors' Gram matrix
        A A^T (p = 3 + degree), for a caller that uses it too.

    Returns
    -------
    results : list of Demodulated
        One per signal.
    cov : numpy.ndarray, shape (2m, 2m)
        Joint covariance of (Re X_1, Im X_1, ..., Re X_m, Im X_m).
    """
    t, x = _check_block(t, omega, signals)
    if noise not in ("white", "local", "readout"):
        raise ValueError(f"noise must be 'white', 'local' or 'readout', got {noise!r}")
    n, m = t.size, len(x)
    tm = 0.5 * (t[0] + t[-1])
    half = 0.5 * (t[-1] - t[0])
    degree = int(drift)
    if degree < 0 or degree > 8:
        raise ValueError(f"drift must be a polynomial degree from 0 to 8, got {drift!r}")
    p = 3 + degree
    if n <= p:
        raise ValueError("too few samples for the fit")
    a = _regressors(regressors, t, [omega], degree)
    coef, resid, s, noise_s, inv = _least_squares(a, x, noise, residuals, gram)
    unscaled = inv[1:3, 1:3]  # (A^T A)^-1 for (a, b)
    flip = np.diag([1.0, -1.0])  # (a, b) -> (Re X, Im X) = (a, -b)
    base = flip @ unscaled @ flip
    cov = _kron(noise_s, base)  # block (i, j) = s_ij (A^T A)^-1 on (Re X, Im X)
    if noise == "local":
        local = _local_cov(t, resid, omega)
        if local is not None:
            cov = local
    out = []
    for i in range(m):
        x0, ca, sb = coef[0, i], coef[1, i], coef[2, i]
        trend = tuple(float(v) for v in coef[3:, i])
        d = _slope_at_middle(coef[3:, i], half)
        out.append(
            Demodulated(
                omega=float(omega), offset=float(x0), phasor=complex(ca, -sb), drift=float(d),
                noise_var=float(s[i, i]), cov=cov[2 * i:2 * i + 2, 2 * i:2 * i + 2].copy(), n=n,
                trend=trend, t_mid=float(tm), half_span=float(half),
            )
        )
    return out, cov


def demodulate_lines(
    t,
    signals: Sequence,
    omegas: Sequence[float],
    *,
    drift: bool | int = True,
    noise: NoiseModel = "white",
    regressors: np.ndarray | None = None,
    residuals: np.ndarray | None = None,
    gram: np.ndarray | None = None,
) -> tuple[list[list[Demodulated]], list[np.ndarray]]:
    """Simultaneous lock-in of several lines (a multisine) in several signals.

    One linear least-squares fit of

    .. math::

        x(t) = x_0 + \\sum_l (a_l \\cos\\omega_l t + b_l \\sin\\omega_l t)
               \\;[+\\, \\textstyle\\sum_k d_k P_k(\\tau)]

    to every signal: over whole periods of the lines' common fundamental the regressors are
    orthogonal, so each line's phasor is what :func:`demodulate_many` would give for a
    single sine, free of the other lines (no leakage). Parameters as for
    :func:`demodulate_many`, with ``omegas`` the lines [rad/s] (and ``regressors``
    :func:`lockin_line_regressors` of them, ``residuals`` an (m, n) array for the residuals,
    ``gram`` a (p, p) one for A A^T, p = 1 + 2 L + degree).

    Returns
    -------
    results : list of list of Demodulated
        ``results[l][i]``: line l of signal i; each with its own 2x2 covariance and the trend
        and offset shared by the lines.
    covs : list of numpy.ndarray, each shape (2m, 2m)
        Per line, the joint covariance of (Re X_1, Im X_1, ..., Re X_m, Im X_m) over the
        signals (the covariance between lines vanishes over whole fundamental periods and is
        not returned). ``noise="local"`` estimates each line's from the residual's sideband
        bins around it (which may include bins of the other lines, already fitted out: an
        underestimate by the fraction of such bins at most).
    """
    omegas = [float(w) for w in omegas]
    if not omegas:
        raise ValueError("omegas must hold at least one line")
    t, x = _check_block(t, omegas[0], signals)
    for w in omegas:
        if not (math.isfinite(w) and w > 0):
            raise ValueError(f"omega must be a finite positive number [rad/s], got {w!r}")
    if noise not in ("white", "local", "readout"):
        raise ValueError(f"noise must be 'white', 'local' or 'readout', got {noise!r}")
    n, m, nl = t.size, len(x), len(omegas)
    tm = 0.5 * (t[0] + t[-1])
    half = 0.5 * (t[-1] - t[0])
    degree = int(drift)
    if degree < 0 or degree > 8:
        raise ValueError(f"drift must be a polynomial degree from 0 to 8, got {drift!r}")
    p = 1 + 2 * nl + degree
    if n <= p:
        raise ValueError("too few samples for the fit")
    a = _regressors(regressors, t, omegas, degree)  # 1, (cos, sin) per line, P1..Pd
    coef, resid, s, noise_s, inv = _least_squares(a, x, noise, residuals, gram)
    flip = np.diag([1.0, -1.0])  # (a, b) -> (Re X, Im X) = (a, -b)
    trend_rows = slice(1 + 2 * nl, p)
    results, covs = [], []
    for j, w in enumerate(omegas):
        rows = slice(1 + 2 * j, 3 + 2 * j)
        cov = _kron(noise_s, flip @ inv[rows, rows] @ flip)
        if noise == "local":
            local = _local_cov(t, resid, w)
            if local is not None:
                cov = local
        line = []
        for i in range(m):
            trend = tuple(float(v) for v in coef[trend_rows, i])
            d = _slope_at_middle(coef[trend_rows, i], half)
            line.append(Demodulated(
                omega=w, offset=float(coef[0, i]),
                phasor=complex(coef[rows.start, i], -coef[rows.start + 1, i]), drift=d,
                noise_var=float(s[i, i]), cov=cov[2 * i:2 * i + 2, 2 * i:2 * i + 2].copy(), n=n,
                trend=trend, t_mid=float(tm), half_span=float(half),
            ))
        results.append(line)
        covs.append(cov)
    return results, covs


def _least_squares(a: np.ndarray, x: np.ndarray, noise: str, out: np.ndarray | None,
                   gram_out: np.ndarray | None = None):
    """The lock-in's fit of the signals ``x`` (a tuple of m contiguous (n,) float arrays,
    as :func:`_check_block` gives them) on the regressors ``a`` (p, n).

    Returns the coefficients (p, m), the residuals (m, n; into ``out`` if given), their
    (cross-)covariance per sample ``resid resid^T / (n - p)``, the noise covariance the
    phasors' covariance scales (that one, or under ``noise="readout"`` the first differences'
    :func:`~instrument.batch_means.difference_cov`) and (A^T A)^-1; A A^T into ``gram_out``
    if given. The signals are fitted centred (a smaller dynamic range) by the normal
    equations: over whole periods the regressors are nearly orthogonal (cond ~ 3). Both
    passes over the samples are compiled
    (:func:`_normal_sums`, :func:`_residual_sums`); ``tests/test_demodulation.py`` checks them
    against the same algebra in numpy.
    """
    (p, n), m = a.shape, len(x)
    a = np.ascontiguousarray(a)
    if out is None:
        resid = np.empty((m, n))
    elif (out.shape != (m, n) or out.dtype != np.float64 or not out.flags.c_contiguous
          or not out.flags.writeable):
        raise ValueError(f"residuals must be a writeable C-contiguous float array of shape "
                         f"{(m, n)}")
    else:
        resid = out
    if gram_out is not None and (gram_out.shape != (p, p) or gram_out.dtype != np.float64
                                 or not gram_out.flags.writeable):
        raise ValueError(f"gram must be a writeable float array of shape {(p, p)}")
    centre, gram, rhs = _normal_sums(a, x)
    if gram_out is not None:
        gram_out[...] = gram
    inv = np.linalg.inv(gram)  # well conditioned (cond ~ 3): the inverse serves both
    coef = inv @ rhs  # shape (p, m)
    rr, dd = _residual_sums(a, x, centre, coef, resid, noise == "readout")
    coef[0] += centre
    s = rr / (n - p)  # residual (cross-)covariance per sample
    noise_s = dd / (2.0 * (n - 1)) if noise == "readout" else s  # difference_cov's
    return coef, resid, s, noise_s, inv


# The sums below are dot products over runs of RUN samples (the error of a long running sum
# would grow with the block's length); within a run the compiler may reorder the additions
# (fastmath "reassoc", which lets it use vector registers): round-off only. The balance's
# kernels (estimators/direct.py) take both too; numba's cache of a kernel is keyed on its own
# file, so after changing them here alone in a source tree, clear that file's __pycache__.
RUN = 256
SUM_FASTMATH = {"reassoc", "contract"}


@numba.njit(cache=True, nogil=True, fastmath=SUM_FASTMATH)
def _normal_sums(a, x):
    """The signals' means, A A^T and A (x - mean)^T (p, p and p, m); ``x`` a tuple of the m
    signals, each (n,)."""
    (p, n), m = a.shape, len(x)
    centre = np.zeros(m)
    for j in range(m):
        xj = x[j]
        total = 0.0
        for k0 in range(0, n, RUN):
            run = 0.0
            for k in range(k0, min(k0 + RUN, n)):
                run += xj[k]
            total += run
        centre[j] = total / n
    gram = np.zeros((p, p))
    rhs = np.zeros((p, m))
    for k0 in range(0, n, RUN):
        k1 = min(k0 + RUN, n)
        for i in range(p):
            for q in range(i + 1):
                run = 0.0
                for k in range(k0, k1):
                    run += a[i, k] * a[q, k]
                gram[i, q] += run
            for j in range(m):
                xj = x[j]
                c = centre[j]
                run = 0.0
                for k in range(k0, k1):
                    run += a[i, k] * (xj[k] - c)
                rhs[i, j] += run
    for i in range(p):
        for q in range(i):
            gram[q, i] = gram[i, q]
    return centre, gram, rhs


@numba.njit(cache=True, nogil=True, fastmath=SUM_FASTMATH)
def _residual_sums(a, x, centre, coef, resid, differences):
    """The residuals x - mean - coef^T A into ``resid`` (m, n), their sum of products
    resid resid^T and, if ``differences``, that of their first differences (else zeros)."""
    (p, n), m = a.shape, len(x)
    for j in range(m):
        xj = x[j]
        c = centre[j]
        for k in range(n):
            resid[j, k] = xj[k] - c
        for i in range(p):
            w = coef[i, j]
            for k in range(n):
                resid[j, k] -= w * a[i, k]
    rr = np.zeros((m, m))
    dd = np.zeros((m, m))
    for k0 in range(0, n, RUN):
        k1 = min(k0 + RUN, n)
        for j in range(m):
            for q in range(j + 1):
                run = 0.0
                for k in range(k0, k1):
                    run += resid[j, k] * resid[q, k]
                rr[j, q] += run
                if differences:
                    run = 0.0
                    for k in range(max(k0, 1), k1):  # the first is of samples 1 and 0
                        run += (resid[j, k] - resid[j, k - 1]) * (resid[q, k] - resid[q, k - 1])
                    dd[j, q] += run
    for j in range(m):
        for q in range(j):
            rr[q, j] = rr[j, q]
            dd[q, j] = dd[j, q]
    return rr, dd


def lockin_regressors(t, omega: float, degree: int, *, derivative: bool = False) -> np.ndarray:
    """The lock-in's regressors as rows: 1, cos wt, sin wt, P1..Pd of the reduced time.

    The reduced time is tau = (t - t_mid) / half_span over the window of ``t``, as in
    :func:`demodulate_many`. With ``derivative`` the rows are the regressors' time
    derivatives [1/s] instead (what a fitted trajectory's rate is made of): the rows times
    :func:`lockin_rate_map`.

    Returns
    -------
    numpy.ndarray, shape (3 + degree, n)
    """
    return lockin_line_regressors(t, [omega], degree, derivative=derivative)


def lockin_line_regressors(t, omegas: Sequence[float], degree: int, *,
                           derivative: bool = False) -> np.ndarray:
    """:func:`lockin_regressors` of a multisine: 1, (cos, sin) of every line, P1..Pd.

    The rows are in the order of :func:`demodulate_lines`' fit.

    Returns
    -------
    numpy.ndarray, shape (1 + 2 L + degree, n)
    """
    t = np.ascontiguousarray(t, dtype=float)
    half = 0.5 * (t[-1] - t[0])
    w = np.array([float(v) for v in omegas])
    a = np.empty((1 + 2 * w.size + int(degree), t.size))
    _fill_regressors(t, w, a)
    if derivative:
        return lockin_rate_map(omegas, degree, half) @ a
    return a


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _fill_regressors(t, omegas, a):
    """The rows of :func:`lockin_line_regressors` into ``a`` (1 + 2 L + degree, n).

    cos and sin of omega t: in runs over which omega t advances by at most SMALL_ROTATION,
    the C library's at the run's first sample and the others by angle addition from it
    (:func:`~instrument.angle_addition.cos_sin_taylor`, in loops that compile to vector
    instructions): within 3.4e-16 of the C library's on every sample (numpy's too on CPUs
    without AVX-512, where numpy may use its own within an ulp), the C library's on a run
    where the samples' times advance further (an irregular clock). P1..Pd of the reduced time
    by numpy's ``legvander`` recursion, row by row, the same operations in the same order
    (``tests/test_demodulation.py`` checks every value against numpy's)."""
    n_lines, n = omegas.size, t.size
    degree = a.shape[0] - 1 - 2 * n_lines
    tm = 0.5 * (t[0] + t[-1])
    half = 0.5 * (t[-1] - t[0])
    base = 1 + 2 * n_lines
    for k in range(n):
        a[0, k] = 1.0
    step_t = (t[-1] - t[0]) / max(n - 1, 1)  # the mean sampling step
    dx = np.empty(RUN)
    cs = np.empty(RUN)
    sn = np.empty(RUN)
    for i in range(n_lines):
        w = omegas[i]
        rc, rs = 1 + 2 * i, 2 + 2 * i
        fits = 0.9 * SMALL_ROTATION / (abs(w) * step_t)  # samples a run can span (inf, nan)
        run = max(1, int(fits)) if fits < RUN else RUN
        for s in range(0, n, run):
            m = min(run, n - s)
            x0 = w * t[s]
            c0, s0 = math.cos(x0), math.sin(x0)
            big = 0.0
            for k in range(m):
                dx[k] = w * t[s + k] - x0
                big = max(big, abs(dx[k]))
            if big <= SMALL_ROTATION:
                for k in range(m):
                    cs[k], sn[k] = cos_sin_taylor(c0, s0, dx[k])
                for k in range(m):  # the run's first: the C library's (a zero step)
                    a[rc, s + k] = cs[k]
                    a[rs, s + k] = sn[k]
            else:
                for k in range(m):
                    x = w * t[s + k]
                    a[rc, s + k] = math.cos(x)
                    a[rs, s + k] = math.sin(x)
    if degree:
        for k in range(n):
            a[base, k] = (t[k] - tm) / half  # P1 = tau
        for i in range(2, degree + 1):  # P_i from P_(i-1) and P_(i-2), row by row
            for k in range(n):
                tau = a[base, k]
                before = a[base + i - 3, k] if i > 2 else 1.0
                a[base + i - 1, k] = ((a[base + i - 2, k] * tau) * (2 * i - 1)
                                      - before * (i - 1)) / i


def _slope_at_middle(trend: np.ndarray, half_span: float) -> float:
    """d/dt of the trend sum_k trend[k] P_(k+1)(tau) at the window's middle (tau = 0) [1/s]."""
    if not trend.size:
        return 0.0
    return float(trend @ _legendre_slopes_at_zero(trend.size)) / half_span


@functools.cache
def _legendre_slopes_at_zero(degree: int) -> np.ndarray:
    """P_k'(0) for k = 1..degree (1, 0, -3/2, 0, 15/8, ...), read-only."""
    out = np.array([np.polynomial.legendre.legval(0.0, np.polynomial.legendre.legder(
        np.eye(degree + 1)[k])) for k in range(1, degree + 1)])
    out.flags.writeable = False
    return out


def _regressors(given, t: np.ndarray, omegas, degree: int) -> np.ndarray:
    """``given`` (checked against the block's shape), or the block's regressors."""
    if given is None:
        return lockin_line_regressors(t, omegas, degree)
    a = np.asarray(given, dtype=float)
    if a.shape != (1 + 2 * len(omegas) + degree, t.size):
        raise ValueError(f"regressors must have shape {(1 + 2 * len(omegas) + degree, t.size)}"
                         f" (lockin_line_regressors of the block), got {a.shape}")
    return a


def lockin_rate_map(omegas: Sequence[float], degree: int, half_span: float) -> np.ndarray:
    """The square matrix D that maps :func:`lockin_line_regressors` to their time derivatives.

    d/dt cos wt = -w sin wt, d/dt sin wt = w cos wt, and the Legendre polynomials' derivative
    is a sum of lower ones, P_j' = sum (2k + 1) P_k over k = j - 1, j - 3, ... >= 0 (P_0 the
    constant row), divided by ``half_span`` [s] (d tau/dt). A fitted trajectory coef @ A has
    the rate (coef @ D) @ A.

    Returns
    -------
    numpy.ndarray, shape (1 + 2 L + degree, 1 + 2 L + degree) [1/s]
    """
    n_lines = len(omegas)
    p = 1 + 2 * n_lines + degree
    d = np.zeros((p, p))
    for i, w in enumerate(omegas):
        d[1 + 2 * i, 2 + 2 * i] = -w
        d[2 + 2 * i, 1 + 2 * i] = w
    row = [0] + list(range(1 + 2 * n_lines, p))  # the rows of P_0, P_1, ..., P_degree
    for j in range(1, degree + 1):
        for k in range(j - 1, -1, -2):
            d[row[j], row[k]] = (2 * k + 1) / half_span
    return d


def _local_cov(t: np.ndarray, resid: np.ndarray, omega: float) -> np.ndarray | None:
    """Phasor covariance from the residual's projections on the sideband DFT bins.

    None when the window has fewer than 4 usable bins (about 3 periods or less).
    """
    n = t.size
    dt = (t[-1] - t[0]) / (n - 1)
    if np.max(np.abs(np.diff(t) - dt)) > 1e-6 * dt:
        raise ValueError("noise='local' needs uniformly sampled t")
    window = n * dt
    periods = omega * window / (2 * math.pi)
    spacing = 2 * math.pi / window
    bins = []  # offsets j of the bins omega + j * 2 pi / window
    for j in range(1, 4 * LOCAL_BINS + 1):
        for sign in (-1, 1):
            w = omega + sign * j * spacing
            k_harm = w / omega
            if w < 0.5 * omega or abs(k_harm - round(k_harm)) * periods < 0.5:
                continue  # skip DC side and the harmonics of omega
            bins.append(sign * j)
        if len(bins) >= 2 * LOCAL_BINS:
            break
    if len(bins) < 4 or 2 * max(abs(j) for j in bins) >= n:
        return None  # too short a window: the caller keeps the white-noise estimate
    # Shift omega to 0, then the sideband bins are plain DFT bins (common phases cancel below).
    spectrum = np.fft.fft(resid * np.exp(-1j * omega * t)[None, :], axis=1)
    z = (2.0 / n) * spectrum[:, np.array(bins) % n].T  # (bins, m)
    c = (z[:, :, None] * np.conj(z[:, None, :])).mean(axis=0)  # cross-spectrum at omega
    rot = np.array([[0.0, -1.0], [1.0, 0.0]])
    # block (i, j) = 0.5 [[Re c_ij, -Im c_ij], [Im c_ij, Re c_ij]] (circular complex noise)
    return 0.5 * (_kron(c.real, np.eye(2)) + _kron(c.imag, rot))


def demodulate(t, x, omega: float, *, drift: bool | int = True,
               noise: NoiseModel = "white") -> Demodulated:
    """Lock-in demodulation of one signal; see :func:`demodulate_many`.

    Examples
    --------
    >>> t = np.arange(2000) / 1000.0
    >>> d = demodulate(t, 1.0 + 0.5 * np.sin(2 * np.pi * 5 * t), 2 * np.pi * 5)
    >>> round(d.amplitude, 12), round(d.phase, 12), round(d.offset, 12)
    (0.5, -1.570796326795, 1.0)
    """
    return demodulate_many(t, [x], omega, drift=drift, noise=noise)[0][0]


def average(t, x, omega: float) -> float:
    """Block A: mean of ``x`` over the last whole number of periods (the averaging filter)."""
    sl = whole_periods(t, omega)
    return float(np.mean(np.asarray(x, float)[sl]))


def peak_amplitude(x) -> float:
    """Block C, peak detector: (max - min) / 2 of the steady-state sinusoid."""
    x = np.asarray(x, float)
    return 0.5 * float(np.max(x) - np.min(x))


def rms_amplitude(t, x, omega: float) -> float:
    """Block C, integral of the square over whole periods (Eqs. 47-49).

    ``sqrt(2 (<x^2> - <x>^2))``: the paper's ``sqrt(2 (u/T - (theta4^0)^2))`` with the mean
    from block A over the same periods.
    """
    sl = whole_periods(t, omega)
    xs = np.asarray(x, float)[sl]
    mean = np.mean(xs)
    return math.sqrt(max(2.0 * (np.mean((xs - mean) ** 2)), 0.0))  # Eqs. 47-49, centred


def amplitude_ratio(amplitude: float, eps: float) -> float:
    """Block D: M(omega) = amplitude of theta4 / eps, eps the torque amplitude (Eq. 49)."""
    if not (math.isfinite(eps) and eps != 0):
        raise ValueError(f"eps must be a finite non-zero torque amplitude, got {eps!r}")
    return amplitude / abs(eps)  # Eq. 49
