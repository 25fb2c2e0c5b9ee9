"""Nonlinear equations of motion of the two jaws with the sample between them (Eqs. 14-15).

.. math::

    I_2 \\ddot\\theta_2 = \\tau_2 - F l \\sin(\\tilde\\theta_2 - \\theta_3) - c_2 \\dot\\theta_2 - k_2 \\theta_2

    I_4 \\ddot\\theta_4 = \\tau_4 + F l \\sin(\\tilde\\theta_4 - \\theta_3) - c_4 \\dot\\theta_4 - k_4 \\theta_4

with the Kelvin-Voigt sample force F = k u + c du/dt (tension positive), sample inertia
neglected. The state is ``x = [theta2, dtheta2/dt, theta4, dtheta4/dt]`` (rad, rad/s), the
input ``u = [tau2, tau4]`` (N m). The parameters travel as one flat float vector (see
:func:`plant_vector`) so that the same right-hand side runs in numpy, in numba and in
python-control's ``NonlinearIOSystem``.
"""

from __future__ import annotations

import numpy as np
from numba.extending import register_jitable

from .kinematics import closure
from .params import GripperParams, KelvinVoigt

__all__ = [
    "P_TH2HAT", "P_TH4HAT", "P_D", "P_L", "P_I", "P_KH", "P_CH", "P_UHAT", "P_K", "P_C",
    "plant_vector",
    "rhs",
    "energy",
    "nonlinear_system",
]

# Layout of the flat parameter vector.
P_TH2HAT, P_TH4HAT, P_D, P_L, P_I, P_KH, P_CH, P_UHAT, P_K, P_C = range(10)


def plant_vector(gripper: GripperParams, sample: KelvinVoigt) -> np.ndarray:
    """Flat parameter vector ``p`` for :func:`rhs` (layout: the ``P_*`` constants)."""
    g = gripper
    return np.array(
        [
            g.theta2_hat, g.theta4_hat, g.frame_length, g.jaw_length, g.inertia,
            g.hinge_stiffness, g.hinge_damping, g.rest_length, sample.k, sample.c,
        ],
        dtype=float,
    )


@register_jitable
def rhs(t, x, u, p):
    """State derivative dx/dt of the nonlinear plant (Eqs. 13-15).

    Parameters
    ----------
    t : float
        Time [s] (unused: the plant is time invariant).
    x : array, shape (4,)
        ``[theta2, w2, theta4, w4]``.
    u : array, shape (2,)
        ``[tau2, tau4]`` [N m].
    p : array
        Parameter vector from :func:`plant_vector`.

    Returns
    -------
    dxdt : ndarray, shape (4,)
    """
    l = p[P_L]
    th2t = p[P_TH2HAT] + x[0]
    th4t = p[P_TH4HAT] + x[2]
    u_t, th3 = closure(th2t, th4t, p[P_D], l)  # Eqs. 9-10
    s2 = np.sin(th2t - th3)
    s4 = np.sin(th4t - th3)
    udot = x[1] * l * s2 - x[3] * l * s4  # Eq. 13
    force = p[P_K] * (u_t - p[P_UHAT]) + p[P_C] * udot  # Kelvin-Voigt, tension positive
    out = np.empty(4)
    out[0] = x[1]
    out[1] = (u[0] - force * l * s2 - p[P_CH] * x[1] - p[P_KH] * x[0]) / p[P_I]  # Eq. 14
    out[2] = x[3]
    out[3] = (u[1] + force * l * s4 - p[P_CH] * x[3] - p[P_KH] * x[2]) / p[P_I]  # Eq. 15
    return out


def energy(x, p):
    """Stored energy [J]: kinetic + hinge springs + sample spring (Lagrangian of Eqs. 14-15)."""
    th2t = p[P_TH2HAT] + x[0]
    th4t = p[P_TH4HAT] + x[2]
    u_t, _ = closure(th2t, th4t, p[P_D], p[P_L])
    du = u_t - p[P_UHAT]
    return (
        0.5 * p[P_I] * (x[1] ** 2 + x[3] ** 2)
        + 0.5 * p[P_KH] * (x[0] ** 2 + x[2] ** 2)
        + 0.5 * p[P_K] * du**2
    )


def nonlinear_system(gripper: GripperParams, sample: KelvinVoigt, name: str = "tweezers"):
    """The plant as a python-control ``NonlinearIOSystem`` (inputs tau2, tau4; outputs angles)."""
    import control

    p = plant_vector(gripper, sample)
    return control.nlsys(
        lambda t, x, u, params: rhs(t, x, u, p),
        lambda t, x, u, params: np.array([x[0], x[2]]),
        inputs=["tau2", "tau4"],
        outputs=["theta2", "theta4"],
        states=["theta2", "w2", "theta4", "w4"],
        name=name,
    )
