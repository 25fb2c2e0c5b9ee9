"""The linearization's own error: an O(eps^2) bound on the bias of theta4/theta2.

The direct estimator reads k and c off the linearized jaw-4 equation (Eq. 38) at the grip
point, but the measured H = theta4/theta2 is the ratio of the fundamentals of a finite
excitation (amplitude eps): the describing function of the nonlinear plant, which differs
from the linear H by O(eps^2). :func:`linearisation_error` estimates that difference from
the model itself, as the quasi-static describing function over the measured orbit: with
theta2 = theta2^0 + |X2| cos(phi + alpha2) along the orbit (X the measured phasors),

.. math::  \\Delta H \\approx \\frac{1}{2\\pi}\\int_0^{2\\pi} 2 \\sin^2(\\phi + \\alpha_2)\\,
           H(\\theta(\\phi))\\, d\\phi - H(\\theta^0)

(the describing function of a static nonlinearity y = f(x) is the mean of its local gain
f'(x) weighted by 2 sin^2 phi: N = f' + f''' A^2 / 8 + ...), H evaluated by Eqs. 41-42 at
each point of the orbit. It captures the geometric nonlinearity of the linkage; the dynamic
part it leaves out is of the same order (the analysis takes twice the resulting change of
(k, c) as the model-error std, see docs/estimation.md).
"""

from __future__ import annotations

import numpy as np

from ..equilibrium import OperatingPoint
from ..linearization import frequency_response_map
from ..params import GripperParams

__all__ = ["ORBIT_POINTS", "MODEL_ERROR_FACTOR", "linearisation_error"]

ORBIT_POINTS = 16  # points of the orbit at which H is evaluated
# The model-error std over the change this estimate makes (of (k, c), or of K* at each
# frequency): the dynamic part the quasi-static describing function leaves out is of the same
# order (docs/estimation.md).
MODEL_ERROR_FACTOR = 2.0


def linearisation_error(params: GripperParams, op: OperatingPoint, k: float, c: float, omega,
                        x2, x4) -> np.ndarray:
    """Estimated H(finite amplitude) - H(linear) at each frequency (complex, shape (n,)).

    Parameters
    ----------
    params, op : GripperParams, OperatingPoint
        The gripper and the grip point.
    k, c : float or array_like, shape (n,)
        The sample's estimate [N/m, N s/m]; per frequency, any linear sample's K*(omega) as
        k = K', c = K''/omega (at one frequency only K* enters H).
    omega : array_like, shape (n,)
        Frequencies [rad/s].
    x2, x4 : array_like of complex, shape (n,)
        The measured phasors of theta2 and theta4 [rad] (the orbit's size and shape).
    """
    omega = np.atleast_1d(np.asarray(omega, dtype=float))
    x2 = np.atleast_1d(np.asarray(x2, dtype=complex))
    x4 = np.atleast_1d(np.asarray(x4, dtype=complex))
    k, c = np.asarray(k, dtype=float), np.asarray(c, dtype=float)
    k_orbit = k[:, None] if k.ndim else k  # per frequency, broadcast over the orbit
    c_orbit = c[:, None] if c.ndim else c
    phi = 2 * np.pi * np.arange(ORBIT_POINTS) / ORBIT_POINTS
    rot = np.exp(1j * phi)[None, :]
    th2 = op.theta2 + np.real(x2[:, None] * rot)  # theta2 = |X2| cos(phi + alpha2)
    th4 = op.theta4 + np.real(x4[:, None] * rot)
    weight = 2 * np.sin(phi[None, :] + np.angle(x2)[:, None]) ** 2  # describing function
    _, h_orbit = frequency_response_map(params, k_orbit, c_orbit, omega[:, None], th2,
                                        th4)  # Eqs. 41-42
    _, h0 = frequency_response_map(params, k, c, omega, op.theta2, op.theta4)
    return np.mean(weight * h_orbit, axis=1) - h0
