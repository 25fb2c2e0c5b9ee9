"""What the 3D view draws: the magnified mechanism, the strain colours, the comb-drive fingers.

The mechanism is the four-bar linkage of the paper (Di Giamberardino et al., Micromachines
2018, Section 3, Fig. 4): pivots A = 0 and D = d, jaws AB and DC of length l, and the sample
BC between the tips. Its real rotations are around 1e-3 rad, invisible at any zoom, so the
view draws a *magnified* configuration: with the magnification m, the drawn absolute jaw
angles are

.. math::  \\theta_2^{draw} = \\hat\\theta_2 + m\\,\\theta_2, \\qquad
           \\theta_4^{draw} = \\hat\\theta_4 + m\\,\\theta_4,

and everything else follows from the loop closure (Eqs. 5-10) at those angles: the tips B and
C, and the drawn sample length |BC|, which is û + m u to first order. The colour of the sample
shows its *true* strain u/û (compression red, tension blue), never the magnified one.

Scene units are millimetres (``SCENE_SCALE`` scene units per metre); the mechanism lies in the
x-y plane with +y up. The comb-drive layout is schematic: the paper gives the finger formulas
(Eq. 16) but no placement, so each drive is drawn as its n concentric finger arcs (radius r0 to
r_max) on the side of its pivot away from the sample, the rotor turning with its jaw and
overlapping the fixed stator by chi at rest (by chi - theta2 and chi + theta4 when turned).

Pure functions of the geometry (no viser): :mod:`server.viewer` draws what they return.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from instrument.kinematics import closure
from instrument.params import DEFAULT_GRIPPER, GripperParams

__all__ = [
    "SCENE_SCALE",
    "DEFAULT_STRAIN_SCALE",
    "JAW_WIDTH",
    "SAMPLE_WIDTH",
    "Pose",
    "pose",
    "strain_color",
    "auto_magnification",
    "MAX_MAGNIFICATION",
    "AUTO_STRAIN",
    "comb_arcs",
    "quat_z",
    "lift",
]

SCENE_SCALE = 1e3  # scene units per metre: the scene is drawn in millimetres
DEFAULT_STRAIN_SCALE = 0.10  # |u/u_hat| drawn at full colour: 10 % strain
JAW_WIDTH = 60e-6  # [m], drawn in-plane width of a jaw (not given in the paper; schematic)
SAMPLE_WIDTH = 50e-6  # [m], the paper's sample is about 50 um x 200 um in plane (Section 3)
AUTO_STRAIN = 0.35  # auto magnification draws the sample at this compression
MAX_MAGNIFICATION = 200.0

# Colour map end points (RGB) for the strain: a diverging map, neutral grey at zero.
_COMPRESSION = np.array([200.0, 40.0, 40.0])
_NEUTRAL = np.array([225.0, 225.0, 220.0])
_TENSION = np.array([40.0, 90.0, 200.0])

# Schematic placement of the comb drives: the direction of the middle of each rotor,
# relative to its jaw [rad] (drive 2 down-left of A, drive 4 down-right of D).
_COMB_DIRECTION = {2: 2.43, 4: 3.83}


@dataclass(frozen=True)
class Pose:
    """The drawn configuration of the mechanism, in metres and radians.

    ``a``, ``b``, ``c``, ``d`` are the points A, B, C, D as (x, y); ``th2t``, ``th4t`` the
    drawn absolute jaw angles; ``theta3`` the drawn inclination of BC; ``length`` the drawn
    sample length |BC|; ``strain`` the true strain u/û and ``u`` the true deformation [m]
    (compression < 0), both unmagnified.
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    th2t: float
    th4t: float
    theta3: float
    length: float
    u: float
    strain: float
    magnification: float


def pose(theta2: float, theta4: float, gripper: GripperParams = DEFAULT_GRIPPER,
         magnification: float = 1.0) -> Pose:
    """Drawn configuration for the jaw rotations ``theta2``, ``theta4`` [rad].

    Parameters
    ----------
    theta2, theta4 : float
        True jaw rotations from the initial configuration [rad].
    gripper : GripperParams
        Geometry (Table 1).
    magnification : float
        Factor m > 0 on the rotations (see the module docstring).

    Returns
    -------
    Pose
    """
    if not math.isfinite(magnification) or magnification <= 0:
        raise ValueError(f"magnification must be a finite number > 0, got {magnification!r}")
    g = gripper
    d, l = g.frame_length, g.jaw_length
    u_true, _ = closure(g.theta2_hat + theta2, g.theta4_hat + theta4, d, l)  # Eqs. 6-10
    th2t = g.theta2_hat + magnification * theta2
    th4t = g.theta4_hat + magnification * theta4
    length, theta3 = closure(th2t, th4t, d, l)  # Eqs. 6-10 at the drawn angles
    a = np.zeros(2)
    dd = np.array([d, 0.0])
    b = a + l * np.array([math.cos(th2t), math.sin(th2t)])  # B = A + l e^{i th2}
    c = dd + l * np.array([math.cos(th4t), math.sin(th4t)])  # C = D + l e^{i th4}
    u = float(u_true) - g.rest_length
    return Pose(a, b, c, dd, float(th2t), float(th4t), float(theta3), float(length), u,
                u / g.rest_length, float(magnification))


def strain_color(strain: float, scale: float = DEFAULT_STRAIN_SCALE) -> tuple[int, int, int]:
    """RGB colour of a strain: grey at zero, red in compression, blue in tension.

    Linear in ``strain / scale``, saturating at ``|strain| >= scale``.
    """
    if scale <= 0:
        raise ValueError(f"scale must be > 0, got {scale!r}")
    s = float(np.clip(strain / scale, -1.0, 1.0)) if math.isfinite(strain) else 0.0
    end = _COMPRESSION if s < 0 else _TENSION
    rgb = _NEUTRAL + abs(s) * (end - _NEUTRAL)
    return (int(round(rgb[0])), int(round(rgb[1])), int(round(rgb[2])))


def auto_magnification(strain: float, target: float = AUTO_STRAIN) -> float:
    """The magnification that draws a sample at ``strain`` with the drawn strain ``target``.

    The drawn deformation is about m u, so m = target / |strain|, kept within
    [1, ``MAX_MAGNIFICATION``].
    """
    if not math.isfinite(strain) or strain == 0:
        return 1.0
    return float(np.clip(target / abs(strain), 1.0, MAX_MAGNIFICATION))


def comb_arcs(gripper: GripperParams, drive: int, segments: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Finger arcs of comb drive ``drive`` (2 or 4), in its pivot's frame, in metres.

    Returns ``(rotor, stator)`` as arrays of line segments, shape (N, 2, 2), at the rest
    configuration (absolute angles from the frame link AD). Turning the rotor by the jaw
    rotation theta
    changes the overlap from chi to chi - theta2 (drive 2) or chi + theta4 (drive 4), as the
    capacitances of Eq. 16 say.
    """
    if drive not in (2, 4):
        raise ValueError(f"drive must be 2 or 4, got {drive!r}")
    comb = gripper.comb
    chi, n, pitch = comb.overlap, comb.fingers, comb.gap + comb.finger_width
    span = 2.0 * chi  # angular length of a finger (schematic)
    rest = gripper.theta2_hat if drive == 2 else gripper.theta4_hat
    mid = rest + _COMB_DIRECTION[drive]
    rotor_lo = mid - span / 2
    # Drive 2 pulls clockwise (theta2 < 0): its stator lies at lower angles; drive 4 at higher.
    stator_lo = rotor_lo - span + chi if drive == 2 else rotor_lo + span - chi
    r0 = comb.inner_radius

    def arcs(radii: np.ndarray, lo: float) -> np.ndarray:
        phi = np.linspace(lo, lo + span, segments + 1)
        pts = radii[:, None, None] * np.stack([np.cos(phi), np.sin(phi)], axis=-1)[None]
        return np.stack([pts[:, :-1], pts[:, 1:]], axis=2).reshape(-1, 2, 2)

    rotor = arcs(r0 + 2 * pitch * np.arange(n), rotor_lo)  # rotor fingers at r0 + 2k(w+g)
    stator = arcs(r0 + pitch * (2 * np.arange(n) + 1), stator_lo)  # interleaved, Eq. 16
    return rotor, stator


def quat_z(angle: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation by ``angle`` about +z."""
    return np.array([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])


def lift(points: np.ndarray, z: float = 0.0) -> np.ndarray:
    """(…, 2) points in metres to (…, 3) scene units at height ``z`` [m]."""
    pts = np.asarray(points, dtype=float) * SCENE_SCALE
    zcol = np.full(pts.shape[:-1] + (1,), z * SCENE_SCALE)
    return np.concatenate([pts, zcol], axis=-1)
