"""Cramér-Rao bound of k and c for a measurement protocol, from the model's Fisher information.

The data of a protocol, in steady state and to first order, are the means of theta2 and
theta4 over the held grip (``static_time``) and, per excitation frequency omega_j over N_j
samples, the means and the lock-in phasors

.. math::  \\Theta_2 = W_{11}(i\\omega_j) U_j, \\qquad \\Theta_4 = W_{21}(i\\omega_j) U_j

with W11 = (a42 s^2 + a41 s + a40) / D and W21 = -(b41 s + b40) / D (Eqs. 38-42). With white
readout noise of std sigma per sample, a mean over N samples has variance sigma^2 / N and
each real component of a phasor 2 sigma^2 / N. The parameters are (k, c), the grip torque
tau0 (a nuisance: the regulator finds it) and, unless ``torque_known``, the complex torque
amplitude U_j of every frequency (nuisances too: an estimator from theta4/theta2 alone does
not use the torque). The bound is the (k, c) block of the inverse Fisher information.

The means over a block are one pair of observations per *record*, not per line: the lines of
one multisine record are demodulated from the same samples, so its means of theta2 and theta4
enter once (``records``: one label per frequency, equal labels sharing a record; default every
frequency its own record, as in a stepped sine).
"""

from __future__ import annotations

import math

import numpy as np

from .config import ProtocolConfig
from .equilibrium import equilibrium_for_torque
from .linearization import coefficients
from .params import GripperParams, KelvinVoigt

__all__ = ["cramer_rao"]


def _responses(params: GripperParams, k: float, c: float, tau0: float, omega: np.ndarray,
               ops: dict):
    """(grip point, W11, W21) at (k, c, tau0); ``ops`` keeps the grip points by (k, tau0):
    c does not enter the statics (Eqs. 17-18), so the c-steps share the centre's."""
    sample = KelvinVoigt(k, c)
    op = ops.get((k, tau0))
    if op is None:
        op = ops[(k, tau0)] = equilibrium_for_torque(params, sample, tau0)
    co = coefficients(params, sample, op)
    s = 1j * omega
    p2 = (co.a22 * s + co.a21) * s + co.a20
    p4 = (co.a42 * s + co.a41) * s + co.a40
    q2 = co.b21 * s + co.b20
    q4 = co.b41 * s + co.b40
    den = p2 * p4 - q2 * q4
    return op, p4 / den, -q4 / den  # W11, W21 (Eqs. 41-42)


def cramer_rao(
    params: GripperParams, sample: KelvinVoigt, config: ProtocolConfig, noise_std: float, *,
    rate_hz: float = 10_000.0, grip_torque: float = -2e-9, torque_known: bool = False,
    frequencies=None, periods=None, amplitudes=None, static_samples: float | None = None,
    records=None,
) -> np.ndarray:
    """2x2 Cramér-Rao covariance bound of (k, c) for the protocol ``config``.

    ``grip_torque`` is the torque that holds the grip [N m]; the excitation's amplitude is
    ``config.excitation.amplitude`` times its magnitude (torque mode). ``frequencies`` [rad/s]
    and ``periods`` (one count per frequency) default to the configuration's; give them for
    the adaptive protocol, whose frequencies depend on the sample. ``amplitudes`` [N m] (one
    per frequency) are the torque amplitudes actually applied (e.g. the measured ones in
    reference mode; default: ``config.excitation.amplitude * |grip_torque|``);
    ``static_samples`` the number of samples of the static block (default:
    ``config.static_time * rate_hz``). ``noise_std`` [rad] is the white readout noise per
    sample on each angle. ``records`` (one label per frequency) says which lines share one
    record (a multisine): that record's means of theta2 and theta4 count once, over its
    longest line's samples; default: every frequency is a record of its own.
    """
    if noise_std <= 0:
        raise ValueError("noise_std must be > 0")
    ex = config.excitation
    if frequencies is None:
        frequencies = ex.frequencies
    if frequencies is None:
        raise ValueError("frequencies: the configuration lets the protocol choose them; "
                         "give the ones it chose")
    omega = np.asarray(frequencies, dtype=float)
    cycles = np.broadcast_to(np.asarray(ex.periods if periods is None else periods, float),
                             omega.shape)
    n_static = config.static_time * rate_hz if static_samples is None else float(static_samples)
    n_freq = cycles * 2 * math.pi / omega * rate_hz
    m = len(omega)
    eps = np.broadcast_to(np.asarray(ex.amplitude * abs(grip_torque) if amplitudes is None
                                     else amplitudes, float), omega.shape)
    labels = list(range(m)) if records is None else list(records)
    if len(labels) != m:
        raise ValueError(f"records: one label per frequency ({m}), got {len(labels)}")
    # The lines whose record's means are counted: the longest of each record.
    owner = {}
    for j, label in enumerate(labels):
        if label not in owner or n_freq[j] > n_freq[owner[label]]:
            owner[label] = j
    with_means = sorted(owner.values())

    ops: dict = {}  # the grip points of this bound's steps

    def observe(theta: np.ndarray) -> np.ndarray:
        k, c, tau0 = theta[:3]
        if torque_known:
            u = -1j * eps  # tau = eps sin(wt) = Re(-i eps e^{iwt})
        else:
            u = theta[3::2] + 1j * theta[4::2]
        op, w11, w21 = _responses(params, k, c, tau0, omega, ops)
        y = [op.theta2, op.theta4]
        for j in range(m):
            th2, th4 = w11[j] * u[j], w21[j] * u[j]
            if j in with_means:
                y += [op.theta2, op.theta4]
            y += [th2.real, th2.imag, th4.real, th4.imag]
        return np.array(y)

    var = [noise_std**2 / n_static] * 2
    for j in range(m):
        if j in with_means:
            var += [noise_std**2 / n_freq[j]] * 2
        var += [2 * noise_std**2 / n_freq[j]] * 4
    weight = 1.0 / np.array(var)

    theta = [sample.k, sample.c, grip_torque]
    if not torque_known:
        for j in range(m):
            theta += [0.0, -eps[j]]
    theta = np.array(theta)
    scale = np.abs(theta) + np.r_[0, 0, 0, np.repeat(eps, 2) if not torque_known else []]
    rows = 2 + 2 * len(with_means) + 4 * m  # the grip's angles, the records' means, the lines
    jac = np.empty((rows, len(theta)))
    for i in range(3):  # k, c, tau0: central differences (the grip point moves with them)
        d = np.zeros_like(theta)
        d[i] = 1e-6 * scale[i]
        jac[:, i] = (observe(theta + d) - observe(theta - d)) / (2 * d[i])
    if not torque_known:  # y is linear in each torque phasor u_j: its columns in closed form
        _, w11, w21 = _responses(params, *theta[:3], omega, ops)
        jac[:, 3:] = 0.0
        row = 2
        for j in range(m):
            row += 2 if j in with_means else 0
            for col, unit in ((3 + 2 * j, 1.0), (4 + 2 * j, 1j)):  # d/d Re u_j, d/d Im u_j
                th2, th4 = w11[j] * unit, w21[j] * unit
                jac[row:row + 4, col] = (th2.real, th2.imag, th4.real, th4.imag)
            row += 4
    fim = jac.T @ (weight[:, None] * jac)
    return np.linalg.inv(fim)[:2, :2]
