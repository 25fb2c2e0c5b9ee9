"""c at known k from several frequencies at once (the paper's blocks C-E, jointly).

:func:`joint_damping` fits c by least squares on the amplitudes |W21| or on the phases of
theta4/theta2, with k's uncertainty carried into the std. Pure functions; c in N s/m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from ..equilibrium import OperatingPoint
from ..inversion import C_BRACKET, Observable, Quantity, response_in_c
from ..linearization import _Store
from ..params import GripperParams
from .misfit import mismatch_scale

CONVERGED_STEP = 1e-12  # Gauss-Newton stops below this step in log10 c
QUADRATIC_STEP = 1e-6  # steps shorter than this in log10 c skip the line search

__all__ = [
    "JointFit",
    "joint_damping",
]


@dataclass(frozen=True)
class JointFit:
    """c from several frequencies at known k; ``std`` includes k's uncertainty."""

    c: float  # [N s/m]
    std: float  # [N s/m]
    chi2: float
    dof: int
    ambiguous: bool
    note: str = ""


def _affine(params, op, k, omega) -> np.ndarray:
    """Eq. 38's polynomials at ``omega`` split by c (:class:`~instrument.linearization.
    DampingAffine`), stacked (8, n): p2_0, p2_1, p4_0, p4_1, q2_0, q2_1, q4_0, q4_1.

    Kept for the last few (params, grip, k, omega): an analysis fits the amplitudes and the
    phases at the same k, each also at k +- a step. Not to be written to."""
    key = (params, op.theta2, op.theta4, k, omega.tobytes())
    kept = _AFFINE.get(key)
    if kept is not None:
        return kept
    a = response_in_c(params, op, k, omega)  # Eq. 38 is affine in c
    out = np.empty((8, omega.size), dtype=complex)
    for row, v in zip(out, (a.p2_0, a.p2_1, a.p4_0, a.p4_1, a.q2_0, a.q2_1, a.q4_0, a.q4_1),
                      strict=True):
        row[...] = v  # an array over omega, or a constant
    return _AFFINE.keep(key, out)


_AFFINE = _Store(16)  # _affine's, by (params, grip angles, k, omega)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _cdiv(ar, ai, br, bi):
    """(ar + i ai) / (br + i bi) as numpy divides complex numbers (Smith's scaling)."""
    if abs(br) >= abs(bi):
        if br == 0 and bi == 0:
            return ar / abs(br), ai / abs(br)
        rat = bi / br
        scl = 1.0 / (br + bi * rat)
        return (ar + ai * rat) * scl, (ai - ar * rat) * scl
    rat = br / bi
    scl = 1.0 / (bi + br * rat)
    return (ar * rat + ai) * scl, (ai * rat - ar) * scl


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _residuals(coef, ratio, phase, values, sigma, c, out):
    """``out`` (n,): (f_j(c) - values_j) / sigma_j, f the magnitude or the phase (``phase``)
    of W21 or, with ``ratio``, of H = -q4 / p4 (Eqs. 41-42), the phase's difference wrapped
    to (-pi, pi]."""
    for j in range(values.size):
        q4r = coef[6, j].real + c * coef[7, j].real
        q4i = coef[6, j].imag + c * coef[7, j].imag
        p4r = coef[2, j].real + c * coef[3, j].real
        p4i = coef[2, j].imag + c * coef[3, j].imag
        if ratio:  # H = -q4 / p4
            zr, zi = _cdiv(-q4r, -q4i, p4r, p4i)
        else:  # W21 = -q4 / (p2 p4 - q2 q4)
            p2r = coef[0, j].real + c * coef[1, j].real
            p2i = coef[0, j].imag + c * coef[1, j].imag
            q2r = coef[4, j].real + c * coef[5, j].real
            q2i = coef[4, j].imag + c * coef[5, j].imag
            dr = (p2r * p4r - p2i * p4i) - (q2r * q4r - q2i * q4i)
            di = (p2r * p4i + p2i * p4r) - (q2r * q4i + q2i * q4r)
            zr, zi = _cdiv(-q4r, -q4i, dr, di)
        if phase:
            d = math.atan2(zi, zr) - values[j]
            d = math.atan2(math.sin(d), math.cos(d))
        else:
            d = math.hypot(zr, zi) - values[j]
        out[j] = d / sigma[j]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _chi2_on(coef, ratio, phase, values, sigma, lcs):
    """chi2 at every log10 c of ``lcs``."""
    r = np.empty(values.size)
    out = np.empty(lcs.size)
    for g in range(lcs.size):
        _residuals(coef, ratio, phase, values, sigma, 10.0 ** lcs[g], r)
        out[g] = r @ r
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _gauss_newton(coef, ratio, phase, values, sigma, lc0, lo, hi):
    """Gauss-Newton in log10 c from lc0, kept inside [lo, hi]; returns (lc, jacobian, chi2).

    A step longer than ``QUADRATIC_STEP`` is halved while it does not lower chi2; a shorter one
    (deep in the basin, where chi2 changes at round-off) is taken whole. Stops when the step
    is below ``CONVERGED_STEP`` in log10 c (then c is within about 1e-12 relative of the
    minimum), or when no fraction of a long step down to 2^-20 lowers chi2.
    """
    n = values.size
    lc = lc0
    jac = np.zeros(n)
    r0, rp, rm, rn = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    hstep = 1e-6
    for _ in range(30):
        _residuals(coef, ratio, phase, values, sigma, 10.0**lc, r0)
        _residuals(coef, ratio, phase, values, sigma, 10.0 ** (lc + hstep), rp)
        _residuals(coef, ratio, phase, values, sigma, 10.0 ** (lc - hstep), rm)
        jac = (rp - rm) / (2 * hstep)
        jj = jac @ jac
        if jj == 0:
            break
        step = -(jac @ r0) / jj
        step = max(min(step, 0.5), -0.5)
        new = min(max(lc + step, lo), hi)
        if abs(step) < CONVERGED_STEP:
            lc = new
            break
        if abs(step) > QUADRATIC_STEP:
            # halve the step while it does not reduce chi2
            f0 = r0 @ r0
            descent = False
            for _ in range(20):
                _residuals(coef, ratio, phase, values, sigma, 10.0**new, rn)
                if rn @ rn <= f0:
                    descent = True
                    break
                new = lc + 0.5 * (new - lc)
            if not descent:
                break  # no descent left
        if abs(new - lc) < 1e-14:
            lc = new
            break
        lc = new
    _residuals(coef, ratio, phase, values, sigma, 10.0**lc, r0)
    return lc, jac, r0 @ r0


def joint_damping(
    params: GripperParams,
    op: OperatingPoint,
    k: float,
    omega,
    values,
    stds,
    *,
    observable: Observable = "magnitude",
    quantity: Quantity = "w21",
    k_std: float = 0.0,
    hint: float | None = None,
    bracket: tuple[float, float] = C_BRACKET,
    start: float | None = None,
) -> JointFit:
    """c minimising sum_j ((f_j(c) - values_j) / stds_j)^2 at known k (Eqs. 41-42).

    ``f_j`` is |W21| (default), |H|, or their phase, at ``omega[j]``. The minimum is located on
    a log grid over ``bracket`` and refined by Gauss-Newton in log c; its std comes from the
    Gauss-Newton curvature, plus ``(dc/dk) k_std`` from re-fitting at k +- a step. If another
    local minimum is within one unit of chi2 of the best, the fit is ``ambiguous``; ``hint``
    (another estimate of c) then picks the basin nearest to it in log c. With ``start`` (a
    c > 0 [N s/m], taken into ``bracket``) the grid is not searched: the Gauss-Newton starts
    there and the minimum of that basin is the fit (never ``ambiguous``): for re-fits of
    nearly the same data, such as the uncertainty budget's, whose c must stay in the
    measured basin.
    """
    omega = np.atleast_1d(np.asarray(omega, dtype=float))
    values = np.atleast_1d(np.asarray(values, dtype=float))
    stds = np.atleast_1d(np.asarray(stds, dtype=float))
    if not (omega.size == values.size == stds.size) or omega.size == 0:
        raise ValueError("omega, values and stds must have the same non-zero length")
    if not (np.all(np.isfinite(values)) and np.all(np.isfinite(omega)) and k > 0):
        raise ValueError("omega and values must be finite and k > 0")
    floor = 1e-12 * np.maximum(np.abs(values), 1e-300) if observable == "magnitude" else 1e-12
    sigma = np.maximum(np.nan_to_num(stds, nan=np.inf), floor)
    lo, hi = math.log10(bracket[0]), math.log10(bracket[1])
    ratio, phase = quantity != "w21", observable != "magnitude"
    coef = _affine(params, op, k, omega)
    if start is not None:
        if not (math.isfinite(start) and start > 0):
            raise ValueError(f"start must be a finite c > 0 [N s/m], got {start!r}")
        starts = [min(max(math.log10(start), lo), hi)]
    else:
        grid = np.linspace(lo, hi, int(40 * (hi - lo)) + 1)
        chi = _chi2_on(coef, ratio, phase, values, sigma, grid)
        # local minima of the grid (ends included): no lower neighbour
        below_left = np.concatenate([[True], chi[1:] <= chi[:-1]])
        below_right = np.concatenate([chi[:-1] <= chi[1:], [True]])
        starts = grid[np.flatnonzero(below_left & below_right)].tolist()
    fits = []
    for lc0 in starts:
        lc, jac, chi2 = _gauss_newton(coef, ratio, phase, values, sigma, lc0, lo, hi)
        fits.append((float(chi2), float(lc), jac))
    fits.sort(key=lambda f: f[0])
    # merge minima that converged to the same point
    distinct = [fits[0]]
    for f in fits[1:]:
        if all(abs(f[1] - d[1]) > 1e-6 for d in distinct):
            distinct.append(f)
    near = [f for f in distinct if f[0] <= distinct[0][0] + 1.0]
    ambiguous = len(near) > 1
    best = near[0]
    note = ""
    if ambiguous:
        if hint is not None and hint > 0:
            best = min(near, key=lambda f: abs(f[1] - math.log10(hint)))
            note = f"{len(near)} minima of chi2 within 1; the one nearest {hint:.3g} N s/m taken"
        else:
            note = f"{len(near)} minima of chi2 within 1: c is ambiguous"
    chi2, lc, jac = best
    c = 10.0**lc
    jj = float(jac @ jac)
    var_lc = 1.0 / jj if jj > 0 else math.inf
    scale = mismatch_scale(chi2, omega.size - 1)
    var = (c * math.log(10)) ** 2 * var_lc * scale
    if scale > 1:
        note = (note + "; " if note else "") + (
            f"misfit chi2/dof = {chi2 / (omega.size - 1):.3g}: std widened accordingly")
    if k_std > 0:
        dk = 1e-4 * k
        shifted = []
        for kk in (k + dk, k - dk):
            lck, _, _ = _gauss_newton(_affine(params, op, kk, omega), ratio, phase, values,
                                      sigma, lc, lo, hi)
            shifted.append(10.0**lck)
        dcdk = (shifted[0] - shifted[1]) / (2 * dk)
        var += (dcdk * k_std) ** 2
    if lc <= lo + 1e-9 or lc >= hi - 1e-9:
        note = (note + "; " if note else "") + "the best c is at the edge of the searched range"
        var = math.inf
    return JointFit(c, math.sqrt(var), chi2, omega.size - 1, ambiguous, note)
