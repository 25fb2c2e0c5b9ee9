"""Block B of the paper: k from the static grip (Eq. 18), and a creeping grip corrected.

- :func:`static_stiffness`: k from the mean grip angles by Eq. 18, its std propagated from the
  angles' covariance through a numerical gradient.
- :func:`creep_corrected_stiffness`: the same balance for a grip that still creeps (a slow
  sample: c / k of tens of seconds), with the measured angular rates and a known c.

Pure functions; k in N/m, c in N s/m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..equilibrium import stiffness_from_angles
from ..linearization import geometry_terms
from ..params import GripperParams

__all__ = [
    "StaticStiffness",
    "static_stiffness",
    "creep_corrected_stiffness",
]


@dataclass(frozen=True)
class StaticStiffness:
    """k from the grip angles (Eq. 18) with its propagated std."""

    k: float  # [N/m]
    std: float  # [N/m], one sigma
    gradient: tuple[float, float]  # dk/dtheta2, dk/dtheta4 [N/m/rad]


def static_stiffness(params: GripperParams, theta2: float, theta4: float,
                     cov: np.ndarray | None = None) -> StaticStiffness:
    """Block B: k = k4 theta4 / (l sin(theta4~ - theta3) u) (Eq. 18), std by linear propagation.

    Parameters
    ----------
    params : GripperParams
    theta2, theta4 : float
        Mean jaw rotations at the grip [rad].
    cov : array_like, shape (2, 2), optional
        Covariance of (theta2, theta4) means [rad^2]; None means exact angles (std 0).

    Notes
    -----
    When k is far above the jaw's tip stiffness k4/l^2 (0.134 N/m here), both jaws move
    almost rigidly, u is the small difference of two close rotations and the gradient is
    large: the std grows accordingly (it is not clipped).
    """
    for name, v in (("theta2", theta2), ("theta4", theta4)):
        if not isinstance(v, int | float | np.floating) or not math.isfinite(v):
            raise ValueError(f"{name} must be a finite number, got {v!r}")
    k = float(stiffness_from_angles(params, theta2, theta4))  # Eq. 18
    if not math.isfinite(k):
        raise ValueError("k is undefined at these angles: the sample is not deformed")
    grad = []
    for i in range(2):
        x = [float(theta2), float(theta4)]
        h = 1e-5 * abs(x[i]) + 1e-12
        xp, xm = list(x), list(x)
        xp[i] += h
        xm[i] -= h
        grad.append(
            (float(stiffness_from_angles(params, *xp)) - float(stiffness_from_angles(params, *xm)))
            / (2 * h)
        )
    g = np.array(grad)
    if cov is None:
        std = 0.0
    else:
        cov = np.asarray(cov, dtype=float)
        if cov.shape != (2, 2):
            raise ValueError("cov must be the 2x2 covariance of (theta2, theta4)")
        std = math.sqrt(max(float(g @ cov @ g), 0.0))
    return StaticStiffness(k, std, (grad[0], grad[1]))


def creep_corrected_stiffness(params: GripperParams, theta2: float, theta4: float, rate2: float,
                              rate4: float, c: float, cov: np.ndarray | None = None
                              ) -> StaticStiffness:
    r"""k from the jaw-4 balance of a grip that is still creeping (Eqs. 13, 15, quasi-static).

    With tau4 = 0 and the jaw's inertia negligible at the creep's time scale, Eq. 15 gives
    F l sin(theta4~ - theta3) = c4 dtheta4/dt + k4 theta4 with F = k u + c du/dt, so

    .. math::  k = \frac{(c_4 \dot\theta_4 + k_4 \theta_4) / (l \sin(\tilde\theta_4 -
               \theta_3)) - c\,\dot u}{u}, \qquad
               \dot u = \frac{\partial u}{\partial\theta_2}\dot\theta_2
               + \frac{\partial u}{\partial\theta_4}\dot\theta_4

    which is Eq. 18 when the rates vanish. ``cov`` is the 5x5 covariance of
    (theta2, theta4, rate2, rate4, c); the std follows from a numerical gradient.
    """
    x0 = np.array([theta2, theta4, rate2, rate4, c], dtype=float)
    if not np.all(np.isfinite(x0)):
        raise ValueError("angles, rates and c must be finite")

    def k_of(x: np.ndarray) -> float:
        gt = geometry_terms(params, x[0], x[1])
        udot = gt.U2 * x[2] + gt.U4 * x[3]  # Eqs. 13, 33-34
        force = (params.hinge_damping * x[3] + params.hinge_stiffness * x[1]) / (
            gt.l * gt.s4)  # Eq. 15 with tau4 = 0 and I4 theta4'' neglected
        return float((force - x[4] * udot) / gt.u0)

    k = k_of(x0)
    if not math.isfinite(k):
        raise ValueError("k is undefined at these angles: the sample is not deformed")
    grad = np.zeros(5)
    for i in range(5):
        h = 1e-6 * abs(x0[i]) + (1e-12 if i < 2 else 1e-15)
        xp, xm = x0.copy(), x0.copy()
        xp[i] += h
        xm[i] -= h
        grad[i] = (k_of(xp) - k_of(xm)) / (2 * h)
    std = 0.0
    if cov is not None:
        cov = np.asarray(cov, dtype=float)
        if cov.shape != (5, 5):
            raise ValueError("cov must be the 5x5 covariance of (theta2, theta4, rate2, rate4, c)")
        std = math.sqrt(max(float(grad @ cov @ grad), 0.0))
    return StaticStiffness(k, std, (float(grad[0]), float(grad[1])))
