"""Block E: the inverse maps from a measured frequency response to the damping c.

At a known grip point, stiffness k and frequency omega, the linearized model (Eqs. 41-42)
gives W21(i omega) = delta theta4 / tau2 and H(i omega) = delta theta4 / delta theta2 as
functions of c alone. Block E of the paper (Section 5.3, Fig. 11) inverts the amplitude
M(omega) = |W21(i omega)| for c; the same works with |H| (Figs. 15-16, no torque needed) and
with the phase (Figs. 17-18).

The inversion is a 1-D root find in log c over a bracket (default c in [1e-6, 10] N s/m):
the curve is sampled on a log grid, split into monotone pieces at its extrema (refined), and
every piece that brackets the measured value gives a root. The magnitudes are monotone in c
for this gripper (checked, not assumed); the phase is not: it rises with c, peaks at an
intermediate c and falls again, so one phase has two candidates, one on each side of the
peak ("low-c" and "high-c" branches). Both are returned; a branch is picked only with side
information (e.g. the amplitude-based or the direct estimate) that tells them apart, and the
result says which ("ambiguous" when it cannot).

Frequencies in rad/s, c in N s/m, k in N/m, phases in rad, |W21| in rad/(N m).
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np

from .equilibrium import OperatingPoint
from .linearization import DampingAffine, damping_affine, frequency_response_map
from .params import GripperParams
from .solvers import bounded_minimum, brent_root

__all__ = [
    "DampingInversion",
    "C_BRACKET",
    "response",
    "response_in_c",
    "invert_damping",
    "damping_from_magnitude",
    "damping_from_phase",
]

C_BRACKET = (1e-6, 10.0)  # [N s/m], range of c searched by the inversions
GRID_PER_DECADE = 60  # log-grid density used to locate extrema and bracket the roots
FLAT = 1e-9  # relative change below which a grid step counts as flat (round-off level)

Quantity = Literal["w21", "h"]
Observable = Literal["magnitude", "phase"]


@dataclass(frozen=True)
class DampingInversion:
    """Result of an inverse map to c.

    Attributes
    ----------
    value : float or None
        The selected c [N s/m]; None if no root, or if the root is ambiguous.
    candidates : tuple of float
        Every c in the bracket that reproduces the measured value, ascending.
    branches : tuple of str
        The branch of each candidate: "unique" on a monotone curve, else "low-c" /
        "high-c" (below / above the extremum; "branch-i" if the curve has several).
    branch : str
        Branch of ``value``: one of ``branches``, or "ambiguous" (several candidates, none
        picked), or "none" (the measured value is outside the curve's range).
    monotone : bool
        Whether the curve is monotone in c over the bracket.
    extrema : tuple of float
        c at the curve's interior extrema (the phase peak).
    note : str
        Why the branch was picked, or why nothing was.
    """

    value: float | None
    candidates: tuple[float, ...]
    branches: tuple[str, ...]
    branch: str
    monotone: bool
    extrema: tuple[float, ...]
    note: str = ""


def response(params: GripperParams, op: OperatingPoint, k: float, omega: float, c,
             quantity: Quantity = "w21"):
    """W21(i omega) or H(i omega) at grip ``op`` for stiffness k and damping(s) ``c``."""
    w, h = frequency_response_map(params, k, c, omega, op.theta2, op.theta4)  # Eqs. 41-42
    return w if quantity == "w21" else h


def response_in_c(params: GripperParams, op: OperatingPoint, k: float, omega) -> DampingAffine:
    """W21 and H at grip ``op``, stiffness k and frequencies ``omega`` as functions of c.

    The same model as :func:`response` with the c-free terms evaluated once: its ``w21(c)``
    and ``theta_ratio(c)`` agree with it to round-off.
    """
    return damping_affine(params, k, omega, op.theta2, op.theta4)  # Eqs. 37-42


def _check(k: float, omega: float, value: float, bracket: tuple[float, float], quantity: str,
           observable: str) -> None:
    for name, v in (("k", k), ("omega", omega), ("measured value", value)):
        if not isinstance(v, int | float | np.floating) or not math.isfinite(v):
            raise ValueError(f"{name} must be a finite number, got {v!r}")
    if k <= 0 or omega <= 0:
        raise ValueError("k and omega must be > 0")
    lo, hi = bracket
    if not 0 < lo < hi:
        raise ValueError(f"bracket must satisfy 0 < lo < hi, got {bracket!r}")
    if quantity not in ("w21", "h"):
        raise ValueError(f"quantity must be 'w21' or 'h', got {quantity!r}")
    if observable not in ("magnitude", "phase"):
        raise ValueError(f"observable must be 'magnitude' or 'phase', got {observable!r}")


def _observable_at(z: complex, observable: Observable, target: float) -> float:
    """The curve's value at ``z``: |z| less the target, or the phase relative to the target,
    wrapped to (-pi, pi]."""
    if observable == "magnitude":
        return abs(z) - target
    return cmath.phase(z * cmath.exp(-1j * target))


@lru_cache(maxsize=64)
def _pieces(params: GripperParams, op: OperatingPoint, k: float, omega: float,
            quantity: Quantity, observable: Observable, bracket: tuple[float, float]):
    """The curve of :func:`invert_damping` split into monotone pieces in log c.

    Returns ``(of_c, edges, extrema)``: the response as a function of a scalar c (the
    c-free terms of :func:`response_in_c` at this frequency, ``DampingAffine.at``), the
    piece edges in log10 c
    (the bracket's ends and the refined extrema) and the extrema alone. They do not depend
    on the measured value: a frequency's repeated inversions (the settling test's one-period
    estimates, the final one) share them.
    """
    lo, hi = bracket
    ngrid = max(int(GRID_PER_DECADE * math.log10(hi / lo)), 16) + 1
    logc = np.linspace(math.log10(lo), math.log10(hi), ngrid)
    affine = response_in_c(params, op, k, omega)  # the c-free terms once
    z = (affine.w21 if quantity == "w21" else affine.theta_ratio)(10.0**logc)
    curve = np.abs(z) if observable == "magnitude" else np.unwrap(np.angle(z))
    one = affine.at(0)  # Python's complex arithmetic for the scalar c of the root finders
    of_c = one.w21 if quantity == "w21" else one.theta_ratio

    def y(lc: float) -> float:
        zc = of_c(10.0**lc)
        return abs(zc) if observable == "magnitude" else cmath.phase(zc)

    # Monotone pieces: sign changes of the grid slope, ignoring round-off-flat steps.
    dy = np.diff(curve)
    scale = max(float(np.max(np.abs(curve))), 1e-300)
    sig = np.where(np.abs(dy) > FLAT * scale, np.sign(dy), 0.0)
    steps = np.flatnonzero(sig)  # grid point i is (near) an extremum where the slope's sign
    extrema_idx = steps[1:][sig[steps[1:]] != sig[steps[:-1]]]  # differs from the last one
    extrema = []
    for i in extrema_idx:
        peak = sig[i - 1] > 0 if sig[i - 1] != 0 else sig[i] < 0
        x = bounded_minimum((lambda lc: -y(lc)) if peak else y, float(logc[i - 1]),
                            float(logc[i + 1]), xatol=1e-12)
        extrema.append(float(x))
    return of_c, (float(logc[0]), *extrema, float(logc[-1])), tuple(extrema)


def invert_damping(
    params: GripperParams,
    op: OperatingPoint,
    k: float,
    omega: float,
    value: float,
    *,
    observable: Observable = "magnitude",
    quantity: Quantity = "w21",
    bracket: tuple[float, float] = C_BRACKET,
    hint: float | None = None,
    hint_std: float | None = None,
) -> DampingInversion:
    """Every c in ``bracket`` whose model response matches the measured ``value``.

    Parameters
    ----------
    params, op : GripperParams, OperatingPoint
        The gripper and the grip point (only its angles are used).
    k : float
        Sample stiffness [N/m], known (e.g. from block B).
    omega : float
        Excitation frequency [rad/s].
    value : float
        Measured |W21| [rad/(N m)] or |H| [-] (``observable="magnitude"``), or their
        phase [rad] (``observable="phase"``).
    observable, quantity : str
        Which curve: magnitude or phase of W21 (``"w21"``) or of H (``"h"``).
    bracket : (float, float)
        Search range of c [N s/m].
    hint, hint_std : float, optional
        Side information on c (another estimate and its std) used to pick among several
        candidates; without it, several candidates are reported as "ambiguous".

    Returns
    -------
    DampingInversion
    """
    _check(k, omega, value, bracket, quantity, observable)
    of_c, edges, extrema = _pieces(params, op, float(k), float(omega), quantity, observable,
                                   (float(bracket[0]), float(bracket[1])))

    def g(lc: float) -> float:
        return _observable_at(of_c(10.0**lc), observable, value)

    candidates, branches = [], []
    nseg = len(edges) - 1
    for j in range(nseg):
        a, b = edges[j], edges[j + 1]
        ga, gb = g(a), g(b)
        if observable == "phase" and (abs(ga) > math.pi / 2 or abs(gb) > math.pi / 2):
            if ga * gb < 0:
                continue  # a wrap at +-pi, not a crossing
        if ga == 0 or gb == 0 or ga * gb < 0:
            if ga == 0:
                root = a
            elif gb == 0:
                root = b
            else:
                root = brent_root(g, a, b, xtol=1e-15, rtol=4 * np.finfo(float).eps, maxiter=200)
            c = 10.0**root
            if candidates and abs(c / candidates[-1] - 1) < 1e-9:
                continue  # the same root found at a shared edge
            candidates.append(c)
            if nseg == 1:
                branches.append("unique")
            elif nseg == 2:
                branches.append("low-c" if j == 0 else "high-c")
            else:
                branches.append(f"branch-{j}")
    monotone = not extrema
    ext = tuple(10.0**e for e in extrema)
    return _select(tuple(candidates), tuple(branches), monotone, ext, hint, hint_std, bracket)


def _select(candidates, branches, monotone, extrema, hint, hint_std, bracket) -> DampingInversion:
    if not candidates:
        return DampingInversion(
            None, (), (), "none", monotone, extrema,
            f"the measured value is outside the model's range for c in [{bracket[0]:g}, "
            f"{bracket[1]:g}] N s/m",
        )
    if len(candidates) == 1:
        return DampingInversion(candidates[0], candidates, branches, branches[0], monotone,
                                extrema, "one candidate")
    if hint is None or not math.isfinite(hint) or hint <= 0:
        return DampingInversion(None, candidates, branches, "ambiguous", monotone, extrema,
                                "several candidates and no side information to pick one")
    dist = np.abs(np.log(np.asarray(candidates) / hint))
    order = np.argsort(dist)
    best, second = int(order[0]), int(order[1])
    if hint_std is not None and math.isfinite(hint_std) and hint_std > 0:
        decisive = abs(candidates[second] - hint) > 3 * hint_std and (
            abs(candidates[best] - hint) < abs(candidates[second] - hint)
        )
        why = f"the side information {hint:.3g} ± {hint_std:.2g} N s/m"
    else:
        decisive = dist[best] < 0.5 * dist[second]
        why = f"the side information {hint:.3g} N s/m (nearest in log c)"
    if not decisive:
        return DampingInversion(None, candidates, branches, "ambiguous", monotone, extrema,
                                f"{why} does not tell the candidates apart")
    return DampingInversion(candidates[best], candidates, branches, branches[best], monotone,
                            extrema, f"picked by {why}")


def damping_from_magnitude(params: GripperParams, op: OperatingPoint, k: float, omega: float,
                           magnitude: float, *, quantity: Quantity = "w21",
                           bracket: tuple[float, float] = C_BRACKET, hint: float | None = None,
                           hint_std: float | None = None) -> DampingInversion:
    """Block E: c from M(omega) = |W21(i omega)| (or |H| with ``quantity="h"``)."""
    return invert_damping(params, op, k, omega, magnitude, observable="magnitude",
                          quantity=quantity, bracket=bracket, hint=hint, hint_std=hint_std)


def damping_from_phase(params: GripperParams, op: OperatingPoint, k: float, omega: float,
                       phase: float, *, quantity: Quantity = "h",
                       bracket: tuple[float, float] = C_BRACKET, hint: float | None = None,
                       hint_std: float | None = None) -> DampingInversion:
    """c from the phase of H (default: Delta phi of theta4 against theta2) or of W21."""
    return invert_damping(params, op, k, omega, phase, observable="phase", quantity=quantity,
                          bracket=bracket, hint=hint, hint_std=hint_std)
