"""Levenberg-Marquardt least squares in a box, for problems of a few parameters.

Minimises cost(x) = 1/2 |r(x)|^2 over lo <= x <= hi with an analytic Jacobian J = dr/dx,
the way the model fits (:mod:`instrument.fitting`) need it: 2 to 6 parameters, a few tens of
residuals, many starts, so that the solver's own work per iteration must be small next to
one evaluation of r and J (``scipy.optimize.least_squares``' trust-region reflective method
spends several times an evaluation on its bookkeeping per iteration here).

Each iteration solves the damped normal equations

.. math:: (J_F^T J_F + \\mu\\, \\mathrm{diag}(J_F^T J_F))\\, h = -J_F^T r

(Marquardt's scaling; Madsen, Nielsen and Tingleff, *Methods for non-linear least squares
problems*, 2004, Algorithm 3.16; the step's linear algebra is compiled, :func:`_step`) over
the free parameters F: a parameter on a bound whose
descent direction points out of the box is held there (an active set). The step is projected
onto the box; it is taken when the cost falls, and mu follows Nielsen's rule (gain ratio
rho = actual / predicted reduction: mu times max(1/3, 1 - (2 rho - 1)^3) on success, times
nu = 2, 4, 8, ... on failure).

A step that would leave the box stops where it first meets it, that parameter on its bound.

It stops, converged, when a taken step lowers the cost by less than ``ftol`` times it (and
the model predicted the step well, gain ratio above 1/4), when a step is shorter than
``xtol`` (|dx| < xtol (xtol + |x|)), when no free parameter has a gradient, or when the
damping has grown past any use (no step lowers the cost); and, not converged, after
``max_nfev`` evaluations (of r and of J together; the last step may take it one over), with
``stall=(chunk, rel)`` when ``chunk`` evaluations have lowered the cost by less than ``rel``
times it (a search crawling along a flat valley), or when the start's cost or a Jacobian is
not finite.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np

__all__ = ["LeastSquaresResult", "levenberg_marquardt"]

MU_MAX = 1e16  # damping past which no step can lower the cost: converged


@dataclass(frozen=True)
class LeastSquaresResult:
    """The solver's end point.

    ``x`` the parameters, ``cost`` 1/2 |r|^2 there, ``jac`` J there, ``fun`` r there;
    ``nfev``/``njev`` the evaluations of r and of J; ``converged`` whether a stopping
    criterion (not the evaluation budget) ended it, ``reason`` which; ``damping`` the last
    mu, to continue from.
    """

    x: np.ndarray
    cost: float
    fun: np.ndarray
    jac: np.ndarray
    nfev: int
    njev: int
    converged: bool
    reason: str
    damping: float


def levenberg_marquardt(
    fun: Callable[[np.ndarray], np.ndarray],
    jac: Callable[[np.ndarray], np.ndarray],
    x0: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    *,
    max_nfev: int,
    ftol: float = 1e-15,
    xtol: float = 1e-15,
    damping: float | None = None,
    stall: tuple[int, float] | None = None,
) -> LeastSquaresResult:
    """Minimise 1/2 |fun(x)|^2 over lo <= x <= hi from ``x0`` (clipped into the box).

    ``jac(x)`` is d fun/dx, shape (m, n). ``damping``: the starting mu (default 1e-3; it
    multiplies diag(J^T J)), e.g. a previous result's, to continue a search. ``stall``:
    (chunk, rel), the progress rule above (none by default).
    A non-finite cost after a step (a residual of inf or nan) counts as a failed step; at the
    start it ends the search, not converged.
    """
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    x = np.clip(np.asarray(x0, dtype=float), lo, hi)
    r = np.asarray(fun(x), dtype=float)
    cost = 0.5 * float(r @ r)
    j = np.asarray(jac(x), dtype=float)
    nfev, njev = 1, 1
    mu = 1e-3 if damping is None else float(damping)
    if not (math.isfinite(cost) and np.all(np.isfinite(j))):
        return LeastSquaresResult(x, cost, r, j, nfev, njev, False, "non-finite start", mu)
    nu = 2.0
    reason = ""
    chunk, stall_rel = stall if stall is not None else (max_nfev, 0.0)
    mark, mark_cost = chunk, cost  # the next check of progress, and the cost at the last
    while nfev + njev < max_nfev:
        if nfev + njev >= mark:
            if mark_cost - cost <= stall_rel * cost:
                return LeastSquaresResult(x, cost, r, j, nfev, njev, False, "stalled", mu)
            mark, mark_cost = nfev + njev + chunk, cost
        status, x_new, g_s, js2 = _step(j, r, x, lo, hi, mu, xtol, MU_MAX)
        if status == _GRADIENT_ZERO:
            reason = "gradient zero"
            break
        if status == _DAMPING_USELESS:
            reason = "no step lowers the cost"
            break
        if status == _SINGULAR:
            mu *= nu
            nu *= 2.0
            continue
        if status == _STEP_BELOW_XTOL:
            reason = "step below xtol"
            break
        r_new = np.asarray(fun(x_new), dtype=float)
        nfev += 1
        cost_new = 0.5 * float(r_new @ r_new)
        predicted = -g_s - 0.5 * js2
        actual = cost - cost_new
        if math.isfinite(cost_new) and actual > 0 and predicted > 0:
            rho = actual / predicted
            x, r, cost = x_new, r_new, cost_new
            j = np.asarray(jac(x), dtype=float)
            njev += 1
            if not np.all(np.isfinite(j)):
                return LeastSquaresResult(x, cost, r, j, nfev, njev, False,
                                          "non-finite Jacobian", mu)
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            if actual < ftol * cost and rho > 0.25:  # a small change the model predicted
                reason = "cost change below ftol"
                break
        else:
            mu *= nu
            nu *= 2.0
    converged = bool(reason)
    return LeastSquaresResult(x, cost, r, j, nfev, njev, converged,
                              reason or "evaluation budget spent", mu)


_OK, _GRADIENT_ZERO, _DAMPING_USELESS, _SINGULAR, _STEP_BELOW_XTOL = range(5)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _step(j, r, x, lo, hi, mu, xtol, mu_max):
    """One damped step (compiled: for a handful of parameters numpy's per-call overhead
    would be most of an iteration). Returns (status, x_new, g.s, |J s|^2), status one of
    _OK, _GRADIENT_ZERO (no free parameter has a gradient), _DAMPING_USELESS (mu past
    ``mu_max``), _SINGULAR (the damped normal equations), _STEP_BELOW_XTOL."""
    m, n = j.shape
    g = j.T @ r
    free = np.empty(n, dtype=np.bool_)
    nf = 0
    for i in range(n):  # held on a bound while the descent -g points out of the box
        free[i] = not ((x[i] <= lo[i] and g[i] > 0) or (x[i] >= hi[i] and g[i] < 0))
        if free[i]:
            nf += 1
    idx = np.flatnonzero(free)
    a = np.zeros((nf, nf))
    rhs = np.empty(nf)
    dmax = 0.0
    any_g = False
    for p in range(nf):
        rhs[p] = -g[idx[p]]
        any_g = any_g or g[idx[p]] != 0
        for q in range(nf):
            acc = 0.0
            for t in range(m):
                acc += j[t, idx[p]] * j[t, idx[q]]
            a[p, q] = acc
        dmax = max(dmax, a[p, p])
    x_new = x.copy()
    if not dmax > 0 or not any_g:
        return _GRADIENT_ZERO, x_new, 0.0, 0.0
    if mu > mu_max:
        return _DAMPING_USELESS, x_new, 0.0, 0.0
    for p in range(nf):  # Marquardt: mu diag(J^T J), a zero column still damped
        a[p, p] += mu * max(a[p, p], 1e-30 * dmax)
    for p in range(nf):  # Gaussian elimination, partial pivoting
        piv = p
        for q in range(p + 1, nf):
            if abs(a[q, p]) > abs(a[piv, p]):
                piv = q
        if a[piv, p] == 0 or not math.isfinite(a[piv, p]):
            return _SINGULAR, x_new, 0.0, 0.0
        if piv != p:
            for q in range(nf):
                a[p, q], a[piv, q] = a[piv, q], a[p, q]
            rhs[p], rhs[piv] = rhs[piv], rhs[p]
        for q in range(p + 1, nf):
            f = a[q, p] / a[p, p]
            for t in range(p, nf):
                a[q, t] -= f * a[p, t]
            rhs[q] -= f * rhs[p]
    h = np.empty(nf)
    for p in range(nf - 1, -1, -1):
        acc = rhs[p]
        for q in range(p + 1, nf):
            acc -= a[p, q] * h[q]
        h[p] = acc / a[p, p]
    # the step stops where it first meets the box (that parameter lands on its bound, and
    # is held from the next step on if the descent still points out)
    alpha, first, bound = 1.0, -1, 0.0
    for p in range(nf):
        i = idx[p]
        if h[p] < 0 and x[i] + h[p] < lo[i]:
            f, b = (lo[i] - x[i]) / h[p], lo[i]
        elif h[p] > 0 and x[i] + h[p] > hi[i]:
            f, b = (hi[i] - x[i]) / h[p], hi[i]
        else:
            continue
        if f < alpha:
            alpha, first, bound = f, i, b
    for p in range(nf):
        i = idx[p]
        x_new[i] = min(max(x[i] + alpha * h[p], lo[i]), hi[i])
    if first >= 0:
        x_new[first] = bound
    s = x_new - x
    if first < 0 and math.sqrt(s @ s) < xtol * (xtol + math.sqrt(x @ x)):
        return _STEP_BELOW_XTOL, x_new, 0.0, 0.0
    js = j @ s
    return _OK, x_new, g @ s, js @ js
