"""Levenberg-Marquardt least squares in a box, for problems of a few parameters.

Minimises cost(x) = 1/2 |r(x)|^2 over lo <= x <= hi with an analytic Jacobian J = dr/dx,
the way the model fits (:mod:`instrument.fitting`) need it: 2 to 6 parameters, a few tens of
residuals, many starts, so that the solver's own work per iteration must be small next to
one evaluation of r and J (``scipy.optimize.least_squares``' trust-region reflective method
spends several times an evaluation on its bookkeeping per iteration here).

Each iteration solves the damped normal equations

.. math:: (J_F^T J_F + \\mu\\, \\mathrm{diag}(J_F^T J_F))\\, h = -J_F^T r

(Marquardt's scaling; Madsen, Nielsen and Tingleff, *Methods for non-linear least squares
problems*, 2004, Algorithm 3.16) over the free parameters F: a parameter on a bound whose
descent direction points out of the box is held there (an active set). The step is projected
onto the box; it is taken when the cost falls, and mu follows Nielsen's rule (gain ratio
rho = actual / predicted reduction: mu times max(1/3, 1 - (2 rho - 1)^3) on success, times
nu = 2, 4, 8, ... on failure).

It stops, converged, when a taken step lowers the cost by less than ``ftol`` times it, when
a step is shorter than ``xtol`` (|dx| < xtol (xtol + |x|)), when no free parameter has a
gradient, or when the damping has grown past any use (no step lowers the cost); and,
not converged, after ``max_nfev`` evaluations (of r and of J together), or, with
``stall=(chunk, rel)``, when ``chunk`` evaluations have lowered the cost by less than ``rel``
times it (a search crawling along a flat valley).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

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
    A non-finite cost (a residual of inf or nan) counts as a failed step.
    """
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    x = np.clip(np.asarray(x0, dtype=float), lo, hi)
    r = np.asarray(fun(x), dtype=float)
    cost = 0.5 * float(r @ r)
    j = np.asarray(jac(x), dtype=float)
    nfev, njev = 1, 1
    mu = 1e-3 if damping is None else float(damping)
    nu = 2.0
    reason = ""
    chunk, stall_rel = stall if stall is not None else (max_nfev, 0.0)
    mark, mark_cost = chunk, cost  # the next check of progress, and the cost at the last
    while nfev + njev < max_nfev:
        if nfev + njev >= mark:
            if mark_cost - cost <= stall_rel * cost:
                return LeastSquaresResult(x, cost, r, j, nfev, njev, False, "stalled", mu)
            mark, mark_cost = nfev + njev + chunk, cost
        g = j.T @ r
        free = ~(((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0)))  # the rest held on a bound
        jf = j[:, free]
        a = jf.T @ jf
        diag = a.diagonal().copy()
        dmax = float(diag.max()) if diag.size else 0.0
        if not dmax > 0 or not np.any(g[free]):
            reason = "gradient zero"
            break
        if mu > MU_MAX:
            reason = "no step lowers the cost"
            break
        np.maximum(diag, 1e-30 * dmax, out=diag)  # a column of zeros still gets a damping
        a[np.diag_indices_from(a)] += mu * diag
        try:
            h = np.linalg.solve(a, -g[free])
        except np.linalg.LinAlgError:
            mu *= nu
            nu *= 2.0
            continue
        step = np.zeros_like(x)
        step[free] = h
        x_new = np.clip(x + step, lo, hi)
        s = x_new - x
        if math.sqrt(float(s @ s)) < xtol * (xtol + math.sqrt(float(x @ x))):
            reason = "step below xtol"
            break
        r_new = np.asarray(fun(x_new), dtype=float)
        nfev += 1
        cost_new = 0.5 * float(r_new @ r_new)
        js = j @ s
        predicted = -float(g @ s) - 0.5 * float(js @ js)
        actual = cost - cost_new
        if math.isfinite(cost_new) and actual > 0 and predicted > 0:
            rho = actual / predicted
            x, r, cost = x_new, r_new, cost_new
            j = np.asarray(jac(x), dtype=float)
            njev += 1
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            if actual < ftol * cost:
                reason = "cost change below ftol"
                break
        else:
            mu *= nu
            nu *= 2.0
    converged = bool(reason)
    return LeastSquaresResult(x, cost, r, j, nfev, njev, converged,
                              reason or "evaluation budget spent", mu)
