"""Static equilibrium of the grip and the stiffness inversion (paper, Section 5.1, Eqs. 17-18).

At steady state with tau4 = 0 (Eqs. 17-18):

.. math::

    \\tau_2^0 = k l \\sin(\\tilde\\theta_2^0 - \\theta_3^0) u^0 + k_2 \\theta_2^0, \\qquad
    0 = -k l \\sin(\\tilde\\theta_4^0 - \\theta_3^0) u^0 + k_4 \\theta_4^0

so ``k = k4 theta4 / (l sin(theta4~ - theta3) u)`` needs the two angles only.
"""

from __future__ import annotations

import math

import numpy as np

from .kinematics import closure
from .params import GripperParams, KelvinVoigt
from .results import OperatingPoint
from .solvers import brent_root

__all__ = [
    "OperatingPoint",
    "operating_point_from_angles",
    "equilibrium_for_torque",
    "equilibrium_for_theta4",
    "stiffness_from_angles",
    "torque_from_angles",
]


def _geometry(gripper: GripperParams, theta2, theta4):
    g = gripper
    th2t = g.theta2_hat + theta2
    th4t = g.theta4_hat + theta4
    u_t, th3 = closure(th2t, th4t, g.frame_length, g.jaw_length)  # Eqs. 9-10
    return th2t, th4t, u_t - g.rest_length, th3


def _check_finite(**values: float) -> None:
    for name, v in values.items():
        if not isinstance(v, int | float | np.floating) or not math.isfinite(v):
            raise ValueError(f"{name} must be a finite number, got {v!r}")


def _check_grip(gripper: GripperParams, u: float, th3: float, name: str) -> None:
    # A closing grip compresses the sample (u <= 0); the tips have crossed when BC has turned by
    # more than 90 degrees from its rest direction or the "compression" became a tension.
    crossed = u > 0 or math.cos(th3 - _geometry(gripper, 0.0, 0.0)[3]) <= 0.0
    if -u >= gripper.rest_length or crossed:
        raise ValueError(
            f"{name}: the grip would close the gap beyond the sample "
            f"(compression {-u:.3e} m, rest length {gripper.rest_length:.3e} m, "
            f"jaw tips crossed: {crossed})"
        )


def _newton(residual, z0: np.ndarray, tol: float = 1e-13, max_iter: int = 50):
    """Newton's method with a central-difference Jacobian; None if it does not converge."""
    z = z0.astype(float).copy()
    for _ in range(max_iter):
        r = residual(z)
        if np.max(np.abs(r)) < tol:
            return z
        h = 1e-7 * max(np.max(np.abs(z)), 1e-6)
        jac = np.empty((len(r), len(z)))
        for j in range(len(z)):
            dz = np.zeros_like(z)
            dz[j] = h
            jac[:, j] = (residual(z + dz) - residual(z - dz)) / (2 * h)
        z = z - np.linalg.solve(jac, r)
    return z if np.max(np.abs(residual(z))) < 1e3 * tol else None


def stiffness_from_angles(gripper: GripperParams, theta2, theta4):
    """Sample stiffness k [N/m] from the steady-state jaw rotations (Eq. 18).

    Works elementwise on arrays. Undefined (nan) where the sample is not deformed.
    """
    g = gripper
    _, th4t, u, th3 = _geometry(g, np.asarray(theta2, float), np.asarray(theta4, float))
    with np.errstate(divide="ignore", invalid="ignore"):
        return g.hinge_stiffness * theta4 / (g.jaw_length * np.sin(th4t - th3) * u)  # Eq. 18


def torque_from_angles(gripper: GripperParams, k: float, theta2, theta4):
    """Grip torque tau2 [N m] that holds the given rotations with stiffness k (Eq. 17)."""
    g = gripper
    th2t, _, u, th3 = _geometry(g, np.asarray(theta2, float), np.asarray(theta4, float))
    return k * g.jaw_length * np.sin(th2t - th3) * u + g.hinge_stiffness * theta2  # Eq. 17


def operating_point_from_angles(gripper: GripperParams, theta2: float, theta4: float, tau2=math.nan):
    """The :class:`OperatingPoint` at measured rotations (u, theta3 from the closure)."""
    _, _, u, th3 = _geometry(gripper, float(theta2), float(theta4))
    return OperatingPoint(float(theta2), float(theta4), float(th3), float(u), float(tau2))


def equilibrium_for_theta4(gripper: GripperParams, sample: KelvinVoigt, theta4: float) -> OperatingPoint:
    """Grip point where the regulator holds jaw 4 at ``theta4`` (tau4 = 0), Eqs. 17-18.

    Solves Eq. 18 for theta2, then Eq. 17 gives the torque that holds it.
    """
    _check_finite(theta4=theta4)
    g = gripper
    if sample.k <= 0:
        raise ValueError("sample.k must be > 0 to hold a grip")
    if theta4 > 0:
        raise ValueError(
            "theta4 must be <= 0: a grip pushes jaw 4 open, and holding it closed would need "
            "tau2 > 0, which comb drive 2 cannot produce"
        )
    if theta4 == 0:
        return OperatingPoint(0.0, 0.0, float(_geometry(g, 0.0, 0.0)[3]), 0.0, 0.0)

    def eq18(theta2: float) -> float:
        _, th4t, u, th3 = _geometry(g, theta2, theta4)
        return -sample.k * g.jaw_length * math.sin(th4t - th3) * u + g.hinge_stiffness * theta4

    # theta4 < 0 (jaw 4 pushed open) needs compression, i.e. jaw 2 closed: theta2 < 0.
    lim = 0.5
    lo, hi = (-lim, 0.0) if theta4 < 0 else (0.0, lim)
    try:
        theta2 = brent_root(eq18, lo, hi, xtol=1e-16, rtol=4 * np.finfo(float).eps, maxiter=200)
    except ValueError as exc:
        raise ValueError(f"theta4 = {theta4!r} rad cannot be reached by any grip") from exc
    _, _, u, th3 = _geometry(g, theta2, theta4)
    _check_grip(g, u, th3, "theta4")
    tau2 = float(torque_from_angles(g, sample.k, theta2, theta4))
    return OperatingPoint(float(theta2), float(theta4), float(th3), float(u), tau2)


def equilibrium_for_torque(gripper: GripperParams, sample: KelvinVoigt, tau2: float) -> OperatingPoint:
    """Grip point reached with a constant torque ``tau2`` on jaw 2 and tau4 = 0 (Eqs. 17-18)."""
    _check_finite(tau2=tau2)
    g = gripper
    if tau2 > 0:
        raise ValueError("tau2 must be <= 0: comb drive 2 only closes jaw 2")
    if tau2 == 0:
        return OperatingPoint(0.0, 0.0, float(_geometry(g, 0.0, 0.0)[3]), 0.0, 0.0)

    def residual(z: np.ndarray) -> np.ndarray:
        theta2, theta4 = z
        th2t, th4t, u, th3 = _geometry(g, theta2, theta4)
        return np.array(
            [
                (sample.k * g.jaw_length * math.sin(th2t - th3) * u + g.hinge_stiffness * theta2
                 - tau2) / abs(tau2),  # Eq. 17
                (-sample.k * g.jaw_length * math.sin(th4t - th3) * u
                 + g.hinge_stiffness * theta4) / abs(tau2),  # Eq. 18
            ]
        )

    # Linear first guess: jaw 2 against its hinge and the sample in series with jaw 4.
    kt = sample.k * g.jaw_length**2
    k_series = kt * g.hinge_stiffness / (kt + g.hinge_stiffness) if kt > 0 else 0.0
    theta2_0 = tau2 / (g.hinge_stiffness + k_series)
    theta4_0 = theta2_0 * k_series / g.hinge_stiffness
    z = _newton(residual, np.array([theta2_0, theta4_0]))
    if z is None:
        raise ValueError(f"no grip equilibrium found for tau2 = {tau2!r} N m")
    theta2, theta4 = (float(v) for v in z)
    _, _, u, th3 = _geometry(g, theta2, theta4)
    _check_grip(g, u, th3, "tau2")
    return OperatingPoint(theta2, theta4, float(th3), float(u), float(tau2))
