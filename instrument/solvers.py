"""Three small numerical solvers of the measurement's path: a bracketed root, a bounded scalar
minimum, non-negative least squares.

They are what the analysis used from ``scipy.optimize`` (``brentq``, ``minimize_scalar``'s
bounded method, ``nnls``), which costs a fresh command about 0.1 s to import for these three
alone. :func:`brent_root` and :func:`bounded_minimum` are ports of scipy's (Brent 1973,
chapters 4 and 5): the same iterations, the same floating-point operations in the same
order, hence the same results (``tests/test_solvers.py`` checks them against scipy).
:func:`nonnegative_least_squares` is Lawson and Hanson's active-set method (1974, chapter 23),
compiled; its solution agrees with scipy's to round-off wherever it is unique.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numba
import numpy as np

__all__ = ["brent_root", "bounded_minimum", "nonnegative_least_squares",
           "nonnegative_least_squares_on_columns"]

EPS = float(np.finfo(float).eps)
_RTOL_MIN = 4 * EPS  # scipy's brentq refuses a smaller rtol


def brent_root(f: Callable[[float], float], a: float, b: float, *, xtol: float = 2e-12,
               rtol: float = 4 * EPS, maxiter: int = 100) -> float:
    """The root of ``f`` in [a, b] by Brent's method (``scipy.optimize.brentq``, ported).

    ``f(a)`` and ``f(b)`` must differ in sign (ValueError otherwise, or if ``f`` returns nan);
    the root is found to ``xtol + rtol |x|``. RuntimeError if ``maxiter`` iterations do not
    converge.
    """
    if xtol <= 0:
        raise ValueError(f"xtol too small ({xtol:g} <= 0)")
    if rtol < _RTOL_MIN:
        raise ValueError(f"rtol too small ({rtol:g} < {_RTOL_MIN:g})")

    def value(x: float) -> float:
        fx = float(f(x))
        if math.isnan(fx):
            raise ValueError(f"the function value at x={x:f} is nan; the solver cannot continue")
        return fx

    xtol, rtol = float(xtol), float(rtol)
    xpre, xcur = float(a), float(b)
    xblk = fblk = spre = scur = 0.0
    fpre, fcur = value(xpre), value(xcur)
    if fpre == 0:
        return float(xpre)
    if fcur == 0:
        return float(xcur)
    if math.copysign(1.0, fpre) == math.copysign(1.0, fcur):
        raise ValueError("f(a) and f(b) must have different signs")
    for _ in range(maxiter):
        if fpre != 0 and fcur != 0 and math.copysign(1.0, fpre) != math.copysign(1.0, fcur):
            xblk, fblk = xpre, fpre
            spre = scur = xcur - xpre
        if abs(fblk) < abs(fcur):
            xpre, xcur, xblk = xcur, xblk, xcur
            fpre, fcur, fblk = fcur, fblk, fcur
        delta = (xtol + rtol * abs(xcur)) / 2
        sbis = (xblk - xcur) / 2
        if fcur == 0 or abs(sbis) < delta:
            return float(xcur)
        if abs(spre) > delta and abs(fcur) < abs(fpre):
            if xpre == xblk:  # interpolate
                stry = -fcur * (xcur - xpre) / (fcur - fpre)
            else:  # extrapolate (inverse quadratic)
                dpre = (fpre - fcur) / (xpre - xcur)
                dblk = (fblk - fcur) / (xblk - xcur)
                stry = -fcur * (fblk * dblk - fpre * dpre) / (dblk * dpre * (fblk - fpre))
            if 2 * abs(stry) < min(abs(spre), 3 * abs(sbis) - delta):  # a good short step
                spre, scur = scur, stry
            else:  # bisect
                spre = scur = sbis
        else:  # bisect
            spre = scur = sbis
        xpre, fpre = xcur, fcur
        if abs(scur) > delta:
            xcur += scur
        else:
            xcur += delta if sbis > 0 else -delta
        fcur = value(xcur)
    raise RuntimeError(f"brent_root did not converge in {maxiter} iterations")


def bounded_minimum(f: Callable[[float], float], a: float, b: float, *, xatol: float = 1e-5,
                    maxiter: int = 500) -> float:
    """A local minimum of ``f`` on [a, b] by Brent's golden-section and parabolic search
    (``scipy.optimize.minimize_scalar(method="bounded")``, ported); its x, to ``xatol``."""
    a, b = float(a), float(b)
    if not (math.isfinite(a) and math.isfinite(b)) or a > b:
        raise ValueError("the bounds must be finite with a <= b")
    sqrt_eps = math.sqrt(2.2e-16)
    golden_mean = 0.5 * (3.0 - math.sqrt(5.0))
    fulc = a + golden_mean * (b - a)
    nfc, xf = fulc, fulc
    rat = e = 0.0
    fx = float(f(xf))
    num = 1
    ffulc = fnfc = fx
    xm = 0.5 * (a + b)
    tol1 = sqrt_eps * abs(xf) + xatol / 3.0
    tol2 = 2.0 * tol1
    while abs(xf - xm) > (tol2 - 0.5 * (b - a)):
        golden = True
        if abs(e) > tol1:  # try a parabola through the three best points
            golden = False
            r = (xf - nfc) * (fx - ffulc)
            q = (xf - fulc) * (fx - fnfc)
            p = (xf - fulc) * q - (xf - nfc) * r
            q = 2.0 * (q - r)
            if q > 0.0:
                p = -p
            q = abs(q)
            r = e
            e = rat
            if abs(p) < abs(0.5 * q * r) and p > q * (a - xf) and p < q * (b - xf):
                rat = (p + 0.0) / q
                x = xf + rat
                if (x - a) < tol2 or (b - x) < tol2:
                    rat = tol1 * (_sign(xm - xf) + ((xm - xf) == 0))
            else:
                golden = True
        if golden:  # a golden-section step
            e = (a - xf) if xf >= xm else (b - xf)
            rat = golden_mean * e
        x = xf + (_sign(rat) + (rat == 0)) * max(abs(rat), tol1)
        fu = float(f(x))
        num += 1
        if fu <= fx:
            if x >= xf:
                a = xf
            else:
                b = xf
            fulc, ffulc = nfc, fnfc
            nfc, fnfc = xf, fx
            xf, fx = x, fu
        else:
            if x < xf:
                a = x
            else:
                b = x
            if fu <= fnfc or nfc == xf:
                fulc, ffulc = nfc, fnfc
                nfc, fnfc = x, fu
            elif fu <= ffulc or fulc == xf or fulc == nfc:
                fulc, ffulc = x, fu
        xm = 0.5 * (a + b)
        tol1 = sqrt_eps * abs(xf) + xatol / 3.0
        tol2 = 2.0 * tol1
        if num >= maxiter:
            break
    return float(xf)


def _sign(x: float) -> float:
    """numpy's sign of a float: -1, 0 or 1 (nan for nan)."""
    return x if math.isnan(x) else float((x > 0) - (x < 0))


def nonnegative_least_squares(a, b, *, maxiter: int | None = None) -> tuple[np.ndarray, float]:
    """x >= 0 minimising ||a x - b||, and that norm (``scipy.optimize.nnls``'s contract).

    Lawson and Hanson's active-set method: a variable enters the passive set where the
    gradient points into the feasible side the most, the passive set's unconstrained least
    squares is solved, and a step back to the boundary drops the variables it would make
    negative. ``maxiter`` (default 10 n) bounds the least-squares solves; RuntimeError past
    it.
    """
    a = np.ascontiguousarray(a, dtype=float)
    b = np.ascontiguousarray(b, dtype=float).reshape(-1)
    if a.ndim != 2 or a.shape[0] != b.size:
        raise ValueError(f"a must be (m, n) and b (m,), got {a.shape} and {b.shape}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("a and b must be finite")
    x, status = _lawson_hanson(a, b, int(maxiter or 10 * a.shape[1]))
    if status:
        raise RuntimeError("nonnegative_least_squares: the maximum number of iterations was reached")
    return x, float(np.linalg.norm(a @ x - b))


def nonnegative_least_squares_on_columns(a, b, columns, *, maxiter: int | None = None
                                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`nonnegative_least_squares` of ``b`` on each set of ``a``'s columns.

    ``columns`` (k, q) holds one set of q column indices per row. Returns x (k, q), the
    residual norms (k,) and whether each solve finished within ``maxiter`` (default 10 q)
    least-squares solves (k,; where not, x is the solve's last and the norm inf): what k
    calls of :func:`nonnegative_least_squares` on ``a[:, row]`` give, with the input
    checked once.
    """
    a = np.ascontiguousarray(a, dtype=float)
    b = np.ascontiguousarray(b, dtype=float).reshape(-1)
    cols = np.ascontiguousarray(columns, dtype=np.int64)
    if a.ndim != 2 or a.shape[0] != b.size:
        raise ValueError(f"a must be (m, n) and b (m,), got {a.shape} and {b.shape}")
    if cols.ndim != 2 or (cols.size and (cols.min() < 0 or cols.max() >= a.shape[1])):
        raise ValueError(f"columns must be (k, q) indices of a's {a.shape[1]} columns")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("a and b must be finite")
    limit = int(maxiter or 10 * cols.shape[1])
    k = cols.shape[0]
    xs = np.zeros((k, cols.shape[1]))
    norms = np.full(k, np.inf)
    done = np.zeros(k, dtype=bool)
    for r in range(k):  # the compiled method itself, without the checks of each call
        sub = np.ascontiguousarray(a[:, cols[r]])
        xs[r], status = _lawson_hanson(sub, b, limit)
        if status == 0:
            done[r] = True
            norms[r] = float(np.linalg.norm(sub @ xs[r] - b))
    return xs, norms, done


@numba.njit(cache=True, nogil=True)
def _lawson_hanson(a, b, maxiter):
    """(x, 0) or (x so far, 1) when ``maxiter`` least-squares solves did not finish."""
    m, n = a.shape
    x = np.zeros(n)
    passive = np.zeros(n, dtype=np.bool_)
    # a variable whose own coefficient comes out <= 0 as it enters (round-off, on an
    # ill-conditioned or underdetermined passive set) waits until x moves: without this the
    # method can cycle
    blocked = np.zeros(n, dtype=np.bool_)
    # w_i counts as positive above its round-off: eps sqrt(m) |a_i| |b|, ten times over
    tol = np.empty(n)
    bnorm = math.sqrt(b @ b)
    for i in range(n):
        tol[i] = 10.0 * 2.220446049250313e-16 * math.sqrt(m * np.sum(a[:, i] ** 2)) * bnorm
    solves = 0
    while True:
        w = a.T @ (b - a @ x)  # minus the gradient of ||a x - b||^2 / 2
        j = -1
        best = 0.0
        for i in range(n):
            if not passive[i] and not blocked[i] and w[i] > tol[i] and w[i] > best:
                best = w[i]
                j = i
        if j < 0:
            return x, 0
        passive[j] = True
        entering = True
        while True:
            solves += 1
            if solves > maxiter:
                return x, 1
            idx = np.flatnonzero(passive)
            z = np.linalg.lstsq(a[:, idx], b)[0]
            if entering:
                entering = False
                if z[np.searchsorted(idx, j)] <= 0:
                    passive[j] = False
                    blocked[j] = True
                    break
            blocked[:] = False
            if np.all(z > 0):
                x[:] = 0.0
                x[idx] = z
                break
            alpha = np.inf  # the longest step from x towards z that stays feasible
            limit = -1  # the variable that step takes to zero
            for q in range(idx.size):
                if z[q] <= 0:
                    step = x[idx[q]] / (x[idx[q]] - z[q])
                    if step < alpha:
                        alpha = step
                        limit = idx[q]
            for q in range(idx.size):
                i = idx[q]
                x[i] += alpha * (z[q] - x[i])
                if i == limit or x[i] <= 0.0:
                    x[i] = 0.0
                    passive[i] = False
            if not np.any(passive):
                break
