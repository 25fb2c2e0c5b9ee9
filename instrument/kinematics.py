"""Kinematics of the four-bar linkage whose coupler BC is the sample (paper, Eqs. 5-13).

A = 0 and D = d are the jaw pivots; jaw 2 is AB, jaw 4 is DC, both of length l. With the
absolute jaw angles ``th2t`` (theta~2) and ``th4t`` (theta~4), the loop closure (Eq. 5)

.. math::  l e^{i\\tilde\\theta_2} + \\tilde u e^{i\\theta_3} - l e^{i\\tilde\\theta_4} - d = 0

gives the sample length ``u_tilde`` and its inclination ``theta3``.

Every function works on floats and on numpy arrays alike, and compiles under numba (the
simulator uses the same code), so it takes plain numbers rather than parameter objects.
"""

from __future__ import annotations

import numpy as np
from numba.extending import register_jitable

__all__ = ["closure", "closure_partials", "closure_partials_trig", "deformation_rate", "sample_state"]


@register_jitable
def closure(th2t, th4t, d, l):
    """Sample length and inclination from the absolute jaw angles (Eqs. 6-10).

    Parameters
    ----------
    th2t, th4t : float or array
        Absolute angles of jaws 2 and 4 [rad].
    d, l : float
        Frame link AD and jaw length [m].

    Returns
    -------
    u_tilde, theta3 : float or array
        Length of BC [m] and its inclination [rad].
    """
    re = d - l * np.cos(th2t) + l * np.cos(th4t)  # Eq. 7: Re(BC)
    im = -l * np.sin(th2t) + l * np.sin(th4t)  # Eq. 8: Im(BC)
    return np.sqrt(re * re + im * im), np.arctan2(im, re)  # Eqs. 9-10


@register_jitable
def coupler_trig(c2, s2, c4, s4, d, l):
    """Length u_tilde of BC and cos, sin of its inclination theta3, from the jaws' cosines
    and sines (Eqs. 7-10); floats or arrays."""
    re = d - l * c2 + l * c4  # Eq. 7
    im = -l * s2 + l * s4  # Eq. 8
    u_t = np.hypot(re, im)  # Eq. 9
    return u_t, re / u_t, im / u_t  # Eq. 10


@register_jitable
def closure_partials(th2t, th4t, d, l):
    """First derivatives of u_tilde and theta3 with respect to the absolute jaw angles.

    Returns
    -------
    du_d2, du_d4, dth3_d2, dth3_d4 : float or array
        Eqs. 33-36; [m/rad] for u, [-] for theta3.
    """
    c2, s2, c4, s4 = np.cos(th2t), np.sin(th2t), np.cos(th4t), np.sin(th4t)
    re = d - l * c2 + l * c4  # Eq. 7
    im = -l * s2 + l * s4  # Eq. 8
    return closure_partials_trig(c2, s2, c4, s4, np.sqrt(re * re + im * im), d, l)


@register_jitable
def closure_partials_trig(c2, s2, c4, s4, u_t, d, l):
    """:func:`closure_partials` from the jaws' cosines and sines and the length u_tilde.

    ``c2, s2, c4, s4`` are cos and sin of the absolute angles of jaws 2 and 4; the differences
    sin(th2 - th4), cos(th2 - th4) are expanded from them.
    """
    s24 = s2 * c4 - c2 * s4
    c24 = c2 * c4 + s2 * s4
    du_d2 = (d * l * s2 + l * l * s24) / u_t  # Eq. 33
    du_d4 = (-d * l * s4 - l * l * s24) / u_t  # Eq. 34
    dth3_d2 = (-d * l * c2 + l * l - l * l * c24) / (u_t * u_t)  # Eq. 35
    dth3_d4 = (d * l * c4 + l * l - l * l * c24) / (u_t * u_t)  # Eq. 36
    return du_d2, du_d4, dth3_d2, dth3_d4


@register_jitable
def deformation_rate(th2t, th4t, theta3, w2, w4, l):
    """Sample deformation rate du/dt from the jaw angular rates (Eq. 13) [m/s]."""
    return w2 * l * np.sin(th2t - theta3) - w4 * l * np.sin(th4t - theta3)  # Eq. 13


def sample_state(theta2, theta4, gripper):
    """Deformation u [m] (compression < 0) and inclination theta3 [rad] for jaw rotations.

    Convenience wrapper over :func:`closure` taking a :class:`~instrument.params.Gripper`.
    """
    g = gripper
    u_t, th3 = closure(
        g.theta2_hat + np.asarray(theta2, dtype=float),
        g.theta4_hat + np.asarray(theta4, dtype=float),
        g.frame_length,
        g.jaw_length,
    )
    return u_t - g.rest_length, th3
