"""Model-free complex stiffness K*(omega) of the sample from the measured theta4/theta2.

The second row of the linearized equations (Eq. 38) is jaw 4's balance,
(b41 s + b40) + (a42 s^2 + a41 s + a40) H = 0 with H = delta theta4 / delta theta2. Its
sample terms are of two kinds (Eqs. 31-37): the change of the sample's force, which for a
Kelvin-Voigt sample is (k + s c) delta u, and the turn of the static force F0 = k u0 with
the sample's inclination. For any linear viscoelastic sample the first becomes
K*(omega) delta u and the second keeps the static force F0, so that at s = i omega

.. math::

    q_4 = -K^* l s_4 U_2 + F_0 l \\cos_4 T_2, \\qquad
    p_4 = I_4 s^2 + c_4 s + k_4 - K^* l s_4 U_4 - F_0 l \\cos_4 (1 - T_4)

and q4 + p4 H = 0 is linear in K*:

.. math::

    K^*(\\omega) = \\frac{F_0 l \\cos_4 T_2 + P H}{l s_4 (U_2 + U_4 H)}, \\qquad
    P = I_4 s^2 + c_4 s + k_4 - F_0 l \\cos_4 (1 - T_4)

(s4 = sin(theta4~ - theta3), cos4 = cos(theta4~ - theta3), U = du/dtheta, T = dtheta3/dtheta,
Eqs. 33-36). With K* = k + i omega c and F0 = k u0 this is the row of
:func:`instrument.estimators.direct_terms`. F0 comes from jaw 4's static balance at the grip,
F0 l s4 = k4 theta4 (Eq. 18 with tau4 = 0), whatever the sample. K* is analytic in H, so its
2x2 covariance is M C_H M^T with M the real matrix of multiplication by dK*/dH.

omega in rad/s, K* in N/m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .equilibrium import OperatingPoint, operating_point_from_angles
from .estimators import complex_matrix
from .linearization import geometry_terms
from .params import GripperParams

__all__ = [
    "StiffnessSpectrum",
    "static_force",
    "complex_stiffness_from_ratio",
    "stiffness_spectrum",
    "theta_ratio_for_stiffness",
]


@dataclass(frozen=True, eq=False)
class ComplexSpectrum:
    """A complex quantity at n frequencies with the 2x2 covariance of its (real, imaginary) parts.

    ``storage`` and ``loss`` are the parts (K', K'' or E', E''), with their stds.
    """

    value: np.ndarray  # (n,) complex
    cov: np.ndarray  # (n, 2, 2)

    @property
    def storage(self) -> np.ndarray:
        return self.value.real

    @property
    def loss(self) -> np.ndarray:
        return self.value.imag

    @property
    def storage_std(self) -> np.ndarray:
        return np.sqrt(self.cov[:, 0, 0])

    @property
    def loss_std(self) -> np.ndarray:
        return np.sqrt(self.cov[:, 1, 1])

    @property
    def storage_loss_cov(self) -> np.ndarray:
        return self.cov[:, 0, 1]


@dataclass(frozen=True, eq=False)
class StiffnessSpectrum(ComplexSpectrum):
    """K*(omega) [N/m] at the frequencies ``omega`` [rad/s], with (K', K'') covariance and tan delta."""

    omega: np.ndarray = None  # (n,) [rad/s]
    tan_delta: np.ndarray = None  # (n,) K''/K' [-]
    tan_delta_std: np.ndarray = None  # (n,) [-]


def static_force(params: GripperParams, op: OperatingPoint) -> float:
    """F0 = k4 theta4 / (l sin(theta4~ - theta3)) [N]: jaw 4's static balance (Eq. 18, tau4 = 0).

    Tension positive; a gripped sample is compressed and F0 < 0.
    """
    gt = geometry_terms(params, op.theta2, op.theta4)
    return float(params.hinge_stiffness * op.theta4 / (gt.l * gt.s4))  # Eq. 18


def _parts(params: GripperParams, op: OperatingPoint, s: np.ndarray, f0: float):
    gt = geometry_terms(params, op.theta2, op.theta4)
    l, s4, c4 = gt.l, float(gt.s4), float(gt.cos4)
    u2, u4, t2, t4 = float(gt.U2), float(gt.U4), float(gt.T2), float(gt.T4)
    prestress2 = f0 * l * c4 * t2  # Eq. 38, b40's F0 term: k u0 l cos4 T2
    p = ((params.inertia * s + params.hinge_damping) * s + params.hinge_stiffness
         - f0 * l * c4 * (1.0 - t4))  # Eq. 38: I4 s^2 + c4 s + k4 - F0 l cos4 (1 - T4)
    return l * s4, u2, u4, prestress2, p


def theta_ratio_for_stiffness(params: GripperParams, op: OperatingPoint, omega, k_star,
                              force: float | None = None) -> np.ndarray:
    """H = delta theta4 / delta theta2 of a sample of complex stiffness ``k_star`` (Eq. 38).

    The forward form of :func:`complex_stiffness_from_ratio`: H = -q4 / p4.
    """
    s = 1j * np.asarray(omega, dtype=float)
    f0 = static_force(params, op) if force is None else float(force)
    ls4, u2, u4, pre, p = _parts(params, op, s, f0)
    k_star = np.asarray(k_star, dtype=complex)
    return -(-k_star * ls4 * u2 + pre) / (p - k_star * ls4 * u4)  # Eq. 38: H = -q4 / p4


def k_star(params: GripperParams, op: OperatingPoint, s, h, f0: float):
    """K* [N/m] and dK*/dH from H = theta4/theta2 at s = i omega (arrays), with the sample's
    static force ``f0`` [N]: q4 + p4 H = 0 solved for K* (Eq. 38)."""
    ls4, u2, u4, pre, p = _parts(params, op, s, f0)
    den = ls4 * (u2 + u4 * h)
    k = (pre + p * h) / den  # q4 + p4 H = 0 solved for K*
    dk_dh = ls4 * (p * u2 - u4 * pre) / den**2
    return k, dk_dh


def complex_stiffness_from_ratio(params: GripperParams, op: OperatingPoint, omega, h, h_cov,
                                 *, force: float | None = None,
                                 op_cov: np.ndarray | None = None) -> StiffnessSpectrum:
    """K*(omega) with its 2x2 covariance from the measured H = theta4/theta2 at each frequency.

    Parameters
    ----------
    params, op : GripperParams, OperatingPoint
        The gripper and the grip point (mean angles) about which the jaws oscillate.
    omega : array_like, shape (n,)
        Frequencies [rad/s].
    h : array_like of complex, shape (n,)
        Measured delta theta4 / delta theta2.
    h_cov : array_like, shape (n, 2, 2)
        Covariance of (Re H, Im H) at each frequency.
    force : float, optional
        The sample's static force F0 [N]; by default jaw 4's static balance at ``op``
        (:func:`static_force`).
    op_cov : array_like, shape (2, 2), optional
        Covariance of the grip angles (theta2, theta4) [rad^2], propagated through a
        numerical Jacobian (F0 follows the angles unless ``force`` is given). The
        frequencies then share this part of their covariance; it is added per frequency.

    Returns
    -------
    StiffnessSpectrum
        K* [N/m], cov [(N/m)^2], tan delta = K''/K' with its linearly propagated std.
    """
    omega = np.atleast_1d(np.asarray(omega, dtype=float))
    h = np.atleast_1d(np.asarray(h, dtype=complex))
    h_cov = np.asarray(h_cov, dtype=float).reshape(-1, 2, 2)
    if not (omega.size == h.size == h_cov.shape[0]) or omega.size == 0:
        raise ValueError("omega, h and h_cov must describe the same (non-empty) set of frequencies")
    for name, arr in (("omega", omega), ("h", h), ("h_cov", h_cov)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be finite")
    if np.any(omega <= 0):
        raise ValueError("omega must be > 0")
    if force is not None and not math.isfinite(force):
        raise ValueError("force must be finite")
    s = 1j * omega
    f0 = static_force(params, op) if force is None else float(force)
    k, dk_dh = k_star(params, op, s, h, f0)
    if not np.all(np.isfinite(k)):
        raise ValueError("K* is undefined here: U2 + U4 H = 0 (the sample's length does not change)")
    cov = np.empty((omega.size, 2, 2))
    for j in range(omega.size):
        m = complex_matrix(complex(dk_dh[j]))
        cov[j] = m @ h_cov[j] @ m.T
    if op_cov is not None:
        op_cov = np.asarray(op_cov, dtype=float)
        if op_cov.shape != (2, 2):
            raise ValueError("op_cov must be the 2x2 covariance of (theta2, theta4)")
        angles = np.array([op.theta2, op.theta4])
        jac = np.zeros((omega.size, 2, 2))
        for i in range(2):
            dx = 1e-6 * abs(angles[i]) + 1e-12
            out = []
            for sgn in (1.0, -1.0):
                x = angles.copy()
                x[i] += sgn * dx
                op_i = operating_point_from_angles(params, x[0], x[1], op.tau2)
                f_i = static_force(params, op_i) if force is None else f0
                out.append(k_star(params, op_i, s, h, f_i)[0])
            d = (out[0] - out[1]) / (2 * dx)
            jac[:, 0, i], jac[:, 1, i] = d.real, d.imag
        cov = cov + np.einsum("nij,jk,nlk->nil", jac, op_cov, jac)
    return stiffness_spectrum(omega, k, cov)


def stiffness_spectrum(omega, value, cov) -> StiffnessSpectrum:
    """K* [N/m] at ``omega`` [rad/s] with its (n, 2, 2) covariance, and tan delta = K''/K'
    with its linearly propagated std."""
    value = np.asarray(value, dtype=complex)
    storage, loss = value.real, value.imag
    with np.errstate(divide="ignore", invalid="ignore"):
        tan = loss / storage
        g = np.stack([-loss / storage**2, 1.0 / storage], axis=1)  # d tan / d(K', K'')
    tan_var = np.einsum("ni,nij,nj->n", g, cov, g)
    return StiffnessSpectrum(value=value, cov=cov, omega=np.asarray(omega, float), tan_delta=tan,
                             tan_delta_std=np.sqrt(np.maximum(tan_var, 0.0)))
