"""Linearization of Eqs. 14-15 about a grip point and the transfer functions (Eqs. 22-42).

With delta u and delta theta3 expanded to first order in delta theta2, delta theta4
(Eqs. 31-37), the two equations of motion become (Eq. 38)

.. math::

    (a_{22} s^2 + a_{21} s + a_{20})\\,\\delta\\theta_2 + (b_{21} s + b_{20})\\,\\delta\\theta_4 = \\tau_2

    (b_{41} s + b_{40})\\,\\delta\\theta_2 + (a_{42} s^2 + a_{41} s + a_{40})\\,\\delta\\theta_4 = 0

so that W21(s) = delta theta4 / tau2 = -(b41 s + b40) / D(s) with
D = (a22 s^2 + a21 s + a20)(a42 s^2 + a41 s + a40) - (b21 s + b20)(b41 s + b40) (Eqs. 41-42),
and the angle-only ratio H(s) = delta theta4 / delta theta2 = -(b41 s + b40) / (a42 s^2 + a41 s + a40).
The paper writes N(s) = b41 s + b40 and leaves the sign to its convention; here the sign is
the one that makes W21 the true response of theta4 to tau2 (positive DC gain).

Frequencies ``omega`` in rad/s; magnitudes of W21 in rad/(N m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numba
import numpy as np

from .equilibrium import OperatingPoint
from .kinematics import closure_partials_trig, coupler_trig
from .params import GripperParams, KelvinVoigt

__all__ = [
    "Coefficients",
    "GeometryTerms",
    "geometry_terms",
    "coefficients",
    "w21",
    "theta_ratio",
    "transfer_functions",
    "state_space",
    "state_matrices",
    "frequency_response_map",
    "DampingAffine",
    "damping_affine",
]


@dataclass(frozen=True)
class GeometryTerms:
    """Grip-point geometry that multiplies k and c in the linearized equations.

    ``s2 = sin(theta2~0 - theta3^0)``, ``s4 = sin(theta4~0 - theta3^0)``, ``cos2``, ``cos4``
    likewise; ``U2, U4`` = d u~/d theta~ (Eqs. 33-34); ``T2, T4`` = d theta3/d theta~
    (Eqs. 35-36); ``u0`` the deformation at the grip [m]. Fields are floats or arrays.
    """

    l: object
    u0: object
    s2: object
    s4: object
    cos2: object
    cos4: object
    U2: object
    U4: object
    T2: object
    T4: object


def geometry_terms(gripper: GripperParams, theta2, theta4) -> GeometryTerms:
    """Evaluate :class:`GeometryTerms` at the grip rotations (floats or arrays).

    The cosines and sines of the two jaws are the only transcendental functions: theta3's
    enter through cos theta3 = Re(BC) / u~ and sin theta3 = Im(BC) / u~ (Eqs. 7-10).
    """
    g = gripper
    d, l = g.frame_length, g.jaw_length
    if isinstance(theta2, _SCALARS) and isinstance(theta4, _SCALARS):
        # one grip point (most calls): the same arithmetic, compiled, as numpy scalars; an
        # analysis asks for the same few points many times, so they are kept
        key = (g.theta2_hat, g.theta4_hat, d, l, float(theta2), float(theta4))
        terms = _POINTS.get(key)
        if terms is None:
            u_t, *rest = _geometry_kernel(g.theta2_hat + key[4], g.theta4_hat + key[5], d, l)
            s2, s4, cos2, cos4, U2, U4, T2, T4 = (np.float64(v) for v in rest)
            terms = _POINTS.keep(key, GeometryTerms(
                l=l, u0=np.float64(u_t) - g.rest_length, s2=s2, s4=s4, cos2=cos2, cos4=cos4,
                U2=U2, U4=U4, T2=T2, T4=T4))
        return terms
    # arrays (broadcast together): the same compiled arithmetic, point by point
    th2t, th4t = np.broadcast_arrays(g.theta2_hat + _float(theta2),
                                     g.theta4_hat + _float(theta4))
    out = np.empty((9,) + th2t.shape)
    _geometry_points(np.ascontiguousarray(th2t).reshape(-1),
                     np.ascontiguousarray(th4t).reshape(-1), d, l, out.reshape(9, -1))
    u_t, s2, s4, cos2, cos4, U2, U4, T2, T4 = out
    return GeometryTerms(l=l, u0=u_t - g.rest_length, s2=s2, s4=s4, cos2=cos2, cos4=cos4,
                         U2=U2, U4=U4, T2=T2, T4=T4)


_SCALARS = (float, int, np.floating, np.integer)


class _Store(dict):
    """Immutable values kept by key (one object serves every caller; races between threads
    cost a duplicate computation at most), bounded: cleared when ``size`` are held."""

    def __init__(self, size: int) -> None:
        super().__init__()
        self.size = size

    def keep(self, key, value):
        """``value``, kept under ``key``."""
        if len(self) >= self.size:
            self.clear()
        self[key] = value
        return value


_POINTS_KEPT = 4096  # grip points a store keeps
# geometry_terms of the grip points asked for lately, by (the four-bar's parameters, which
# are all the terms depend on, and the rotations)
_POINTS = _Store(_POINTS_KEPT)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _geometry_kernel(th2t, th4t, d, l):
    """:func:`geometry_terms` at one grip point, from the absolute jaw angles: (u~, s2, s4,
    cos2, cos4, U2, U4, T2, T4); the arrays' path applies it point by point
    (:func:`_geometry_points`), so the two agree to the last bit. Numba's cache
    of this function is keyed on this file: after editing only ``kinematics.coupler_trig``
    or ``closure_partials_trig`` in a source tree, clear ``__pycache__``."""
    c2, sn2, c4, sn4 = math.cos(th2t), math.sin(th2t), math.cos(th4t), math.sin(th4t)
    u_t, c3, s3 = coupler_trig(c2, sn2, c4, sn4, d, l)  # Eqs. 7-10
    U2, U4, T2, T4 = closure_partials_trig(c2, sn2, c4, sn4, u_t, d, l)  # Eqs. 33-36
    return (u_t, sn2 * c3 - c2 * s3, sn4 * c3 - c4 * s3, c2 * c3 + sn2 * s3, c4 * c3 + sn4 * s3,
            U2, U4, T2, T4)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _geometry_points(th2t, th4t, d, l, out):
    """:func:`_geometry_kernel` at every point of ``th2t``, ``th4t`` (1-D) into the rows of
    ``out`` (9, n)."""
    for i in range(th2t.size):
        (out[0, i], out[1, i], out[2, i], out[3, i], out[4, i], out[5, i], out[6, i],
         out[7, i], out[8, i]) = _geometry_kernel(th2t[i], th4t[i], d, l)


def _float(x):
    """A float as a numpy scalar (cheaper arithmetic than a 0-d array), else a float array."""
    if isinstance(x, _SCALARS):
        return np.float64(x)
    return np.asarray(x, dtype=float)


@dataclass(frozen=True)
class Coefficients:
    """a_ij, b_ij of Eq. 38 (floats or arrays broadcast over k, c and the grip point)."""

    a22: object
    a21: object
    a20: object
    b21: object
    b20: object
    a42: object
    a41: object
    a40: object
    b41: object
    b40: object


def _coefficients(gt: GeometryTerms, k, c, inertia, k_h, c_h) -> Coefficients:
    l = gt.l
    return Coefficients(
        a22=inertia + 0.0 * k,  # Eq. 37, I2
        a21=c * l * gt.s2 * gt.U2 + c_h,  # Eq. 37: c l sin(.) du/dth2 + c2
        a20=k * l * gt.s2 * gt.U2 + k * l * gt.u0 * gt.cos2 * (1.0 - gt.T2) + k_h,  # Eq. 37
        b21=c * l * gt.s2 * gt.U4,  # Eq. 37
        b20=k * l * gt.s2 * gt.U4 - k * l * gt.u0 * gt.cos2 * gt.T4,  # Eq. 37
        a42=inertia + 0.0 * k,  # Eq. 38, I4
        a41=-c * l * gt.s4 * gt.U4 + c_h,  # Eq. 38: -c l sin(.) du/dth4 + c4
        a40=-k * l * gt.s4 * gt.U4 - k * l * gt.u0 * gt.cos4 * (1.0 - gt.T4) + k_h,  # Eq. 38
        b41=-c * l * gt.s4 * gt.U2,  # Eq. 38
        b40=-k * l * gt.s4 * gt.U2 + k * l * gt.u0 * gt.cos4 * gt.T2,  # Eq. 38
    )


def coefficients(gripper: GripperParams, sample: KelvinVoigt, op: OperatingPoint) -> Coefficients:
    """Closed-form a_ij, b_ij (Eqs. 37-40) at the grip point ``op``."""
    gt = geometry_terms(gripper, op.theta2, op.theta4)
    return _coefficients(
        gt, sample.k, sample.c, gripper.inertia, gripper.hinge_stiffness, gripper.hinge_damping
    )


def _polys(co: Coefficients, s):
    p2 = (co.a22 * s + co.a21) * s + co.a20
    p4 = (co.a42 * s + co.a41) * s + co.a40
    q2 = co.b21 * s + co.b20
    q4 = co.b41 * s + co.b40
    return p2, p4, q2, q4


def w21(co: Coefficients, omega):
    """W21(i omega) = delta theta4 / tau2 [rad/(N m)] (Eqs. 41-42), complex."""
    s = 1j * np.asarray(omega, dtype=float)
    p2, p4, q2, q4 = _polys(co, s)
    return -q4 / (p2 * p4 - q2 * q4)  # Eqs. 41-42


def theta_ratio(co: Coefficients, omega):
    """H(i omega) = delta theta4 / delta theta2 [-], from the second row of Eq. 38, complex."""
    s = 1j * np.asarray(omega, dtype=float)
    _, p4, _, q4 = _polys(co, s)
    return -q4 / p4


def transfer_functions(gripper: GripperParams, sample: KelvinVoigt, op: OperatingPoint):
    """python-control ``TransferFunction`` objects ``(W21, H)`` at the grip point."""
    import control

    co = coefficients(gripper, sample, op)
    p2 = [co.a22, co.a21, co.a20]
    p4 = [co.a42, co.a41, co.a40]
    q2 = [co.b21, co.b20]
    q4 = [co.b41, co.b40]
    den = np.polysub(np.polymul(p2, p4), np.polymul(q2, q4))  # Eq. 42
    return control.tf(np.negative(q4), den), control.tf(np.negative(q4), p4)  # Eq. 41


def state_space(gripper: GripperParams, sample: KelvinVoigt, op: OperatingPoint):
    """Linearized plant as a python-control ``StateSpace``.

    States ``[dtheta2, dw2, dtheta4, dw4]``, input ``tau2``, outputs ``[dtheta2, dtheta4]``.
    Built from the same coefficients: M xdd + C xd + K x = [tau2, 0]
    (the matrices of :func:`state_matrices`).
    """
    import control

    return control.ss(*state_matrices(gripper, sample, op))


def state_matrices(gripper: GripperParams, sample: KelvinVoigt, op: OperatingPoint):
    """``(A, B, C, D)`` of :func:`state_space` as numpy arrays (python-control not needed)."""
    co = coefficients(gripper, sample, op)
    mass = np.diag([co.a22, co.a42])
    damp = np.array([[co.a21, co.b21], [co.b41, co.a41]])
    stiff = np.array([[co.a20, co.b20], [co.b40, co.a40]])
    minv = np.linalg.inv(mass)
    a = np.zeros((4, 4))
    a[0, 1] = a[2, 3] = 1.0
    a[np.ix_([1, 3], [0, 2])] = -minv @ stiff
    a[np.ix_([1, 3], [1, 3])] = -minv @ damp
    b = np.zeros((4, 1))
    b[[1, 3], 0] = minv @ np.array([1.0, 0.0])
    cmat = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    return a, b, cmat, np.zeros((2, 1))


def frequency_response_map(gripper: GripperParams, k, c, omega, theta2, theta4):
    """Vectorised W21 and H over broadcast arrays of k, c, omega and grip rotations.

    Returns ``(w21, h)`` as complex arrays of the broadcast shape; no Python loop, so a grid
    of millions of (k, c, omega) points evaluates in well under a second.
    """
    gt = geometry_terms(gripper, theta2, theta4)
    co = _coefficients(
        gt, np.asarray(k, float), np.asarray(c, float), gripper.inertia,
        gripper.hinge_stiffness, gripper.hinge_damping,
    )
    s = 1j * np.asarray(omega, dtype=float)
    p2, p4, q2, q4 = _polys(co, s)
    return -q4 / (p2 * p4 - q2 * q4), -q4 / p4


@dataclass(frozen=True)
class DampingAffine:
    """Eq. 38's polynomials at s = i omega split by their dependence on c (they are affine in it).

    ``p2 = p2_0 + c p2_1`` and likewise ``p4``, ``q2``, ``q4`` (complex arrays over omega, or
    complex numbers at one frequency: :meth:`at`) at a fixed gripper, grip point and
    stiffness k: the geometry, k and omega are evaluated once, and W21 or H at any c costs a
    few complex operations (:meth:`w21`, :meth:`theta_ratio`; on complex numbers and a float
    c, Python's arithmetic, without numpy's cost per operation).
    """

    p2_0: np.ndarray
    p2_1: np.ndarray
    p4_0: np.ndarray
    p4_1: np.ndarray
    q2_0: np.ndarray
    q2_1: np.ndarray
    q4_0: np.ndarray
    q4_1: np.ndarray

    def at(self, j: int = 0) -> DampingAffine:
        """The terms of the ``j``-th frequency, as complex numbers."""
        return DampingAffine(*(complex(np.ravel(getattr(self, f.name))[j]) for f in fields(self)))

    def w21(self, c):
        """W21(i omega) [rad/(N m)] at damping(s) ``c`` broadcast against omega (Eqs. 41-42)."""
        c = c if isinstance(c, float) else np.asarray(c, dtype=float)
        q4 = self.q4_0 + c * self.q4_1
        p2 = self.p2_0 + c * self.p2_1
        p4 = self.p4_0 + c * self.p4_1
        q2 = self.q2_0 + c * self.q2_1
        return -q4 / (p2 * p4 - q2 * q4)

    def theta_ratio(self, c):
        """H(i omega) [-] at damping(s) ``c`` broadcast against omega."""
        c = c if isinstance(c, float) else np.asarray(c, dtype=float)
        return -(self.q4_0 + c * self.q4_1) / (self.p4_0 + c * self.p4_1)


def damping_affine(gripper: GripperParams, k: float, omega, theta2: float, theta4: float
                   ) -> DampingAffine:
    """:class:`DampingAffine` at stiffness ``k`` [N/m], frequencies ``omega`` [rad/s] and the grip
    rotations: the same Eq. 37-38 coefficients as :func:`frequency_response_map`, with c
    factored out (a21, b21, a41, b41 are c times a geometry term, plus the hinges' c_h)."""
    gt = geometry_terms(gripper, theta2, theta4)
    co = _coefficients(gt, float(k), 0.0, gripper.inertia, gripper.hinge_stiffness,
                       gripper.hinge_damping)  # the c-free parts
    l = gt.l
    s = 1j * np.asarray(omega, dtype=float)
    p2_0, p4_0, q2_0, q4_0 = _polys(co, s)
    return DampingAffine(
        p2_0=p2_0, p2_1=s * (l * gt.s2 * gt.U2),  # Eq. 37: c l sin(.) du/dth2
        p4_0=p4_0, p4_1=s * (-l * gt.s4 * gt.U4),  # Eq. 38: -c l sin(.) du/dth4
        q2_0=q2_0, q2_1=s * (l * gt.s2 * gt.U4),  # Eq. 37
        q4_0=q4_0, q4_1=s * (-l * gt.s4 * gt.U2),  # Eq. 38
    )
