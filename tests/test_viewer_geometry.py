"""What the 3D view draws: magnified pose, strain colours, comb-drive fingers (no viser)."""

import math

import numpy as np
import pytest

from instrument.kinematics import closure, sample_state
from instrument.params import DEFAULT_GRIPPER, CombDrive, GripperParams
from server.viewer_geometry import (
    AUTO_STRAIN,
    DEFAULT_STRAIN_SCALE,
    MAX_MAGNIFICATION,
    SCENE_SCALE,
    auto_magnification,
    comb_arcs,
    lift,
    pose,
    quat_z,
    strain_color,
)

G = DEFAULT_GRIPPER
GRIP = (-6.241863e-03, -4.265119e-04)  # MODEL.md reference grip, k = 0.01


def test_rest_pose_is_the_initial_configuration():
    p = pose(0.0, 0.0, G, 7.0)
    l, d = G.jaw_length, G.frame_length
    assert np.allclose(p.a, [0, 0]) and np.allclose(p.d, [d, 0])
    assert np.allclose(p.b, [l * math.cos(G.theta2_hat), l * math.sin(G.theta2_hat)])
    assert np.allclose(p.c, [d + l * math.cos(G.theta4_hat), l * math.sin(G.theta4_hat)])
    assert p.length == pytest.approx(G.rest_length, rel=1e-12)
    assert p.u == pytest.approx(0.0, abs=1e-15) and p.strain == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("m", [1.0, 3.0, 12.5])
def test_tips_are_the_kinematics_points_at_the_magnified_angles(m):
    th2, th4 = GRIP
    p = pose(th2, th4, G, m)
    th2t, th4t = G.theta2_hat + m * th2, G.theta4_hat + m * th4
    assert p.th2t == pytest.approx(th2t) and p.th4t == pytest.approx(th4t)
    length, theta3 = closure(th2t, th4t, G.frame_length, G.jaw_length)  # Eqs. 6-10
    bc = p.c - p.b
    assert np.hypot(*bc) == pytest.approx(length, rel=1e-12)  # the sample spans the tips
    assert math.atan2(bc[1], bc[0]) == pytest.approx(theta3, abs=1e-12)
    assert p.length == pytest.approx(length, rel=1e-12) and p.theta3 == pytest.approx(theta3)
    assert np.hypot(*(p.b - p.a)) == pytest.approx(G.jaw_length)
    assert np.hypot(*(p.c - p.d)) == pytest.approx(G.jaw_length)


def test_drawn_length_is_rest_length_plus_magnified_u_and_strain_is_true():
    th2, th4 = 1e-4, -3e-5  # small: first order holds to ~1e-9 m
    u_true = float(sample_state(th2, th4, G)[0])
    for m in (1.0, 4.0, 10.0):
        p = pose(th2, th4, G, m)
        assert p.u == pytest.approx(u_true, rel=1e-9)  # never magnified
        assert p.strain == pytest.approx(u_true / G.rest_length, rel=1e-9)
        assert p.length == pytest.approx(G.rest_length + m * u_true, abs=(m * 1e-4) ** 2 * 1e-3)
    # at the reference grip the compression is 5.4 % (MODEL.md: u0 = -8.612835e-06 m)
    assert pose(*GRIP, G, 5.0).u == pytest.approx(-8.612835e-06, rel=1e-5)


@pytest.mark.parametrize("m", [0.0, -1.0, math.nan, math.inf])
def test_bad_magnification_is_refused(m):
    with pytest.raises(ValueError, match="magnification"):
        pose(0.0, 0.0, G, m)


def test_strain_colour_map():
    neutral = strain_color(0.0)
    assert max(neutral) - min(neutral) < 10  # grey
    reds = [strain_color(-s) for s in (0.01, 0.03, 0.06, DEFAULT_STRAIN_SCALE)]
    blues = [strain_color(s) for s in (0.01, 0.03, 0.06, DEFAULT_STRAIN_SCALE)]
    for r in reds:
        assert r[0] > r[2]  # compression is red
    for b in blues:
        assert b[2] > b[0]  # tension is blue
    greens = [r[1] for r in reds]
    assert greens == sorted(greens, reverse=True) and len(set(greens)) == len(greens)
    assert strain_color(-5 * DEFAULT_STRAIN_SCALE) == strain_color(-DEFAULT_STRAIN_SCALE)  # saturates
    assert strain_color(-0.02, scale=0.02) == strain_color(-DEFAULT_STRAIN_SCALE)
    assert all(0 <= c <= 255 for c in strain_color(-0.05) + strain_color(0.05))
    with pytest.raises(ValueError):
        strain_color(0.01, scale=0.0)


def test_auto_magnification_draws_the_target_strain():
    strain = pose(*GRIP, G).strain
    m = auto_magnification(strain)
    assert m == pytest.approx(AUTO_STRAIN / abs(strain))
    drawn = pose(*GRIP, G, m)
    assert (drawn.length - G.rest_length) / G.rest_length == pytest.approx(-AUTO_STRAIN, rel=0.1)
    assert auto_magnification(1e-9) == MAX_MAGNIFICATION
    assert auto_magnification(0.9) == 1.0
    assert auto_magnification(0.0) == 1.0


def _span(segments):
    phi = np.unwrap(np.arctan2(segments[..., 1], segments[..., 0]).ravel())
    return phi.min(), phi.max()


@pytest.mark.parametrize("drive", [2, 4])
def test_comb_fingers_interleave_and_overlap_by_chi(drive):
    comb = CombDrive()
    rotor, stator = comb_arcs(GripperParams(comb=comb), drive, segments=8)
    assert rotor.shape == (comb.fingers * 8, 2, 2) and stator.shape == rotor.shape
    pitch = comb.gap + comb.finger_width
    r_rotor = np.unique(np.round(np.hypot(*rotor.reshape(-1, 2).T), 12))
    r_stator = np.unique(np.round(np.hypot(*stator.reshape(-1, 2).T), 12))
    assert np.allclose(r_rotor, comb.inner_radius + 2 * pitch * np.arange(comb.fingers))
    assert np.allclose(r_stator, comb.inner_radius + pitch * (2 * np.arange(comb.fingers) + 1))
    assert r_stator.max() < comb.outer_radius
    (r_lo, r_hi), (s_lo, s_hi) = _span(rotor), _span(stator)
    for theta in (0.0, -0.02, 0.03):  # rotor turned by the jaw rotation
        overlap = min(r_hi + theta, s_hi) - max(r_lo + theta, s_lo)
        expected = comb.overlap - theta if drive == 2 else comb.overlap + theta  # Eq. 16: C2, C4
        assert overlap == pytest.approx(expected, abs=1e-12)


def test_comb_arcs_refuses_an_unknown_drive():
    with pytest.raises(ValueError, match="drive"):
        comb_arcs(G, 3)


def test_scene_helpers():
    assert np.allclose(lift([1e-3, 2e-3], z=-1e-3), [1.0, 2.0, -1.0])
    assert SCENE_SCALE == 1e3
    q = quat_z(math.pi / 2)
    assert np.allclose(q, [math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])
    assert np.linalg.norm(q) == pytest.approx(1.0)
