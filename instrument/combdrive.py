"""Rotary comb drives: the actuators and the capacitive angle sensors (paper, Eq. 16).

A comb drive only pulls: drive 2 can only close jaw 2 (tau2 = -T2 <= 0), drive 4 can only
close jaw 4 (tau4 = +T4 >= 0), with T = K_T v^2 and K_T = R_hat n eps0 h / g. To apply a
wanted torque the driver outputs the pre-distorted voltage v = sqrt(|tau| / K_T).
The capacitances C2 = 2 eps0 h R_hat n (chi - theta2) / g and C4 = ... (chi + theta4) / g
are linear in the rotations, which is what the capacitive readout inverts.
"""

from __future__ import annotations

import numpy as np

from .params import CombDrive

__all__ = [
    "torque_magnitude",
    "jaw_torques",
    "voltage_for_torque",
    "capacitances",
    "angles_from_capacitances",
]


def torque_magnitude(voltage, comb: CombDrive):
    """Comb-drive torque magnitude T = R_hat n eps0 h v^2 / g [N m] (Eq. 16)."""
    v = np.asarray(voltage, dtype=float)
    return comb.torque_constant * v * v  # Eq. 16


def jaw_torques(v2, v4, comb: CombDrive):
    """Signed torques (tau2, tau4) [N m] on jaws 2 and 4 for drive voltages v2, v4 [V].

    Drive 2 closes jaw 2 (negative rotation), drive 4 closes jaw 4 (positive rotation).
    """
    return -torque_magnitude(v2, comb), torque_magnitude(v4, comb)


def voltage_for_torque(tau, comb: CombDrive, jaw: int = 2):
    """Pre-distorted drive voltage v = sqrt(|tau| / K_T) [V] for a wanted jaw torque [N m].

    Raises ``ValueError`` for a torque the drive cannot produce (tau > 0 on jaw 2, tau < 0 on
    jaw 4): a comb drive only pulls.
    """
    t = np.asarray(tau, dtype=float)
    if jaw not in (2, 4):
        raise ValueError(f"jaw must be 2 or 4, got {jaw!r}")
    wrong = t > 0 if jaw == 2 else t < 0
    if np.any(wrong) or np.any(~np.isfinite(t)):
        side = "<= 0" if jaw == 2 else ">= 0"
        raise ValueError(f"tau{jaw} must be finite and {side}: comb drive {jaw} only pulls")
    return np.sqrt(np.abs(t) / comb.torque_constant)


def capacitances(theta2, theta4, comb: CombDrive):
    """Sensing capacitances (C2, C4) [F] for the jaw rotations [rad] (Eq. 16)."""
    s = comb.capacitance_slope
    return s * (comb.overlap - np.asarray(theta2)), s * (comb.overlap + np.asarray(theta4))


def angles_from_capacitances(c2, c4, comb: CombDrive):
    """Invert :func:`capacitances`: jaw rotations (theta2, theta4) [rad] from C2, C4 [F]."""
    s = comb.capacitance_slope
    return comb.overlap - np.asarray(c2) / s, np.asarray(c4) / s - comb.overlap
