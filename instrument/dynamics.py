"""Nonlinear equations of motion of the two jaws with the sample between them (Eqs. 14-15).

.. math::

    I_2 \\ddot\\theta_2 = \\tau_2 - F l \\sin(\\tilde\\theta_2 - \\theta_3) - c_2 \\dot\\theta_2 - k_2 \\theta_2

    I_4 \\ddot\\theta_4 = \\tau_4 + F l \\sin(\\tilde\\theta_4 - \\theta_3) - c_4 \\dot\\theta_4 - k_4 \\theta_4

with the sample force (tension positive, sample inertia neglected)

.. math::

    F = k_\\infty u + c \\dot u + \\sum_i f_i, \\qquad
    \\dot f_i = k_i \\dot u - (k_i / c_i) f_i

where u is the change of the sample's length from the four-bar closure (Eqs. 9-13) and each
Maxwell arm (k_i in series with c_i) carries its force f_i as an internal state: the
realisation of :mod:`instrument.samples` (a Kelvin-Voigt sample has k_inf = k, c and no
arm). The state is ``x = [theta2, dtheta2/dt, theta4, dtheta4/dt, f_1, ..., f_m]`` (rad,
rad/s, N), the input ``u = [tau2, tau4]`` (N m). The parameters travel as one flat float
vector (see :func:`plant_vector`) so that the same right-hand side runs in numpy, in numba and
in python-control's ``NonlinearIOSystem``.
"""

from __future__ import annotations

import numpy as np
from numba.extending import register_jitable

from .kinematics import closure
from .params import GripperParams, KelvinVoigt
from .samples import DEFAULT_BAND, MAX_ARMS, Realisation

__all__ = [
    "P_TH2HAT", "P_TH4HAT", "P_D", "P_L", "P_I", "P_KH", "P_CH", "P_UHAT", "P_K", "P_C",
    "P_NARMS", "P_ARMS", "N_JAW_STATES",
    "realise",
    "plant_vector",
    "n_states",
    "rhs",
    "rhs_into",
    "rhs_trig_into",
    "energy",
    "sample_force",
    "nonlinear_system",
]

# Layout of the flat parameter vector: the gripper, the sample's spring k_inf [N/m] and
# parallel dashpot c [N s/m], the number of Maxwell arms m, then (k_i [N/m], k_i/c_i [1/s])
# for each arm.
P_TH2HAT, P_TH4HAT, P_D, P_L, P_I, P_KH, P_CH, P_UHAT, P_K, P_C, P_NARMS, P_ARMS = range(12)
N_JAW_STATES = 4  # theta2, w2, theta4, w4; the arms' forces follow


def realise(sample, band=DEFAULT_BAND) -> Realisation:
    """The spring, dashpot and Maxwell arms that stand for ``sample`` in the time domain.

    Parameters
    ----------
    sample : instrument.samples model, instrument.params.KelvinVoigt or Realisation
        Any sample model (its ``realisation(band)``: exact for Kelvin-Voigt, Maxwell, Zener
        and generalized Maxwell bodies, a Prony fit for the springpots), the plain
        Kelvin-Voigt of :mod:`instrument.params` (k, c, no arm) or a realisation itself.
    band : (float, float)
        Band [rad/s] of the springpots' Prony fit (default 1e-2 to 1e4 rad/s).

    Raises
    ------
    ValueError
        A realisation with more than :data:`instrument.samples.MAX_ARMS` arms.
    """
    if isinstance(sample, Realisation):
        real = sample
    elif hasattr(sample, "realisation"):
        real = sample.realisation(band)
    elif isinstance(sample, KelvinVoigt):
        real = Realisation(float(sample.k), float(sample.c), (), tuple(band), exact=True)
    else:
        raise TypeError(f"not a sample model: {sample!r}")
    if len(real.arms) > MAX_ARMS:
        raise ValueError(f"the sample's realisation has {len(real.arms)} Maxwell arms, "
                         f"more than the {MAX_ARMS} the simulator integrates")
    return real


def plant_vector(gripper: GripperParams, sample, band=DEFAULT_BAND) -> np.ndarray:
    """Flat parameter vector ``p`` for :func:`rhs` (layout: the ``P_*`` constants).

    ``sample`` is anything :func:`realise` takes; its Maxwell arms set the number of
    internal states (:func:`n_states`).
    """
    g = gripper
    real = realise(sample, band)
    arms = [v for ki, ci in real.arms for v in (ki, ki / ci)]
    return np.array(
        [
            g.theta2_hat, g.theta4_hat, g.frame_length, g.jaw_length, g.inertia,
            g.hinge_stiffness, g.hinge_damping, g.rest_length, real.k_inf, real.c,
            len(real.arms), *arms,
        ],
        dtype=float,
    )


def n_states(p) -> int:
    """Length of the state vector for the parameter vector ``p``: 4 + the number of arms."""
    return N_JAW_STATES + int(p[P_NARMS])


@register_jitable
def rhs(t, x, u, p):
    """State derivative dx/dt of the nonlinear plant (Eqs. 13-15) with the sample's arms.

    Parameters
    ----------
    t : float
        Time [s] (unused: the plant is time invariant).
    x : array, shape (4 + m,)
        ``[theta2, w2, theta4, w4, f_1, ..., f_m]`` [rad, rad/s, rad, rad/s, N].
    u : array, shape (2,)
        ``[tau2, tau4]`` [N m].
    p : array
        Parameter vector from :func:`plant_vector` (m = ``p[P_NARMS]`` arms).

    Returns
    -------
    dxdt : ndarray, shape (4 + m,)
    """
    out = np.empty(4 + int(p[P_NARMS]))
    rhs_into(x, u, p, out)
    return out


@register_jitable
def rhs_into(x, u, p, out):
    """:func:`rhs` written into ``out`` (shape (4 + m,)): the compiled loop allocates nothing.

    sin(theta~ - theta3) is expanded with cos theta3 = Re(BC) / u~, sin theta3 = Im(BC) / u~
    (Eqs. 7-10), so that the four sines and cosines of the jaws are the only transcendental
    functions (:func:`rhs_trig_into` takes them given).
    """
    th2t = p[P_TH2HAT] + x[0]
    th4t = p[P_TH4HAT] + x[2]
    rhs_trig_into(x, u, p, np.cos(th2t), np.sin(th2t), np.cos(th4t), np.sin(th4t), out)


@register_jitable(inline="always")  # inlined in the simulator's loop
def rhs_trig_into(x, u, p, c2, sn2, c4, sn4, out):
    """:func:`rhs_into` given the cosines and sines of the jaws' absolute angles.

    ``c2, sn2, c4, sn4`` are cos and sin of theta~2 = theta^2 + x[0] and theta~4 = theta^4 +
    x[2]: a caller that knows them (the simulator turns them by the small angle the jaws moved
    since a reference angle) saves the transcendental functions.
    """
    m = int(p[P_NARMS])
    l = p[P_L]
    re = p[P_D] - l * c2 + l * c4  # Eq. 7
    im = -l * sn2 + l * sn4  # Eq. 8
    u_t = np.sqrt(re * re + im * im)  # Eq. 9
    s2 = (sn2 * re - c2 * im) / u_t  # sin(th2t - th3), th3 by Eq. 10
    s4 = (sn4 * re - c4 * im) / u_t  # sin(th4t - th3)
    udot = x[1] * l * s2 - x[3] * l * s4  # Eq. 13
    force = p[P_K] * (u_t - p[P_UHAT]) + p[P_C] * udot  # spring and dashpot, tension positive
    for i in range(m):
        f = x[4 + i]
        force += f  # F = k_inf u + c du/dt + sum_i f_i
        out[4 + i] = p[P_ARMS + 2 * i] * udot - p[P_ARMS + 2 * i + 1] * f  # Maxwell arm
    inv_i = 1.0 / p[P_I]  # (a product by it: the division is off the loop's critical path)
    out[0] = x[1]
    out[1] = (u[0] - force * l * s2 - p[P_CH] * x[1] - p[P_KH] * x[0]) * inv_i  # Eq. 14
    out[2] = x[3]
    out[3] = (u[1] + force * l * s4 - p[P_CH] * x[3] - p[P_KH] * x[2]) * inv_i  # Eq. 15


def sample_force(x, p) -> float:
    """The sample's force F along BC [N] (tension positive) in state ``x``."""
    l = p[P_L]
    th2t = p[P_TH2HAT] + x[0]
    th4t = p[P_TH4HAT] + x[2]
    u_t, th3 = closure(th2t, th4t, p[P_D], l)  # Eqs. 9-10
    udot = x[1] * l * np.sin(th2t - th3) - x[3] * l * np.sin(th4t - th3)  # Eq. 13
    m = int(p[P_NARMS])
    return float(p[P_K] * (u_t - p[P_UHAT]) + p[P_C] * udot + np.sum(x[4:4 + m]))


def energy(x, p):
    """Stored energy [J]: kinetic + hinge springs + sample spring + the arms' springs.

    The Lagrangian of Eqs. 14-15; an arm holding force f_i stores f_i^2 / (2 k_i).
    """
    th2t = p[P_TH2HAT] + x[0]
    th4t = p[P_TH4HAT] + x[2]
    u_t, _ = closure(th2t, th4t, p[P_D], p[P_L])
    du = u_t - p[P_UHAT]
    stored = (
        0.5 * p[P_I] * (x[1] ** 2 + x[3] ** 2)
        + 0.5 * p[P_KH] * (x[0] ** 2 + x[2] ** 2)
        + 0.5 * p[P_K] * du**2
    )
    for i in range(int(p[P_NARMS])):
        stored = stored + 0.5 * x[4 + i] ** 2 / p[P_ARMS + 2 * i]
    return stored


def nonlinear_system(gripper: GripperParams, sample, name: str = "tweezers",
                     band=DEFAULT_BAND):
    """The plant as a python-control ``NonlinearIOSystem`` (inputs tau2, tau4; outputs angles).

    States theta2, w2, theta4, w4 and, for a sample with Maxwell arms, their forces f1..fm.
    """
    import control

    p = plant_vector(gripper, sample, band)
    arms = [f"f{i + 1}" for i in range(int(p[P_NARMS]))]
    return control.nlsys(
        lambda t, x, u, params: rhs(t, x, u, p),
        lambda t, x, u, params: np.array([x[0], x[2]]),
        inputs=["tau2", "tau4"],
        outputs=["theta2", "theta4"],
        states=["theta2", "w2", "theta4", "w4", *arms],
        name=name,
    )
