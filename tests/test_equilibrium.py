"""Static equilibrium of the grip and the stiffness inversion (Eqs. 17-18)."""

import math

import numpy as np
import pytest

from instrument.equilibrium import (
    equilibrium_for_theta4,
    equilibrium_for_torque,
    operating_point_from_angles,
    stiffness_from_angles,
    torque_from_angles,
)
from instrument.kinematics import sample_state
from instrument.params import GripperParams, KelvinVoigt

G = GripperParams()
KS = np.geomspace(1e-3, 1.0, 13)


def _eq17_18(g, k, op):
    th2t, th4t = g.theta2_hat + op.theta2, g.theta4_hat + op.theta4
    r17 = k * g.jaw_length * math.sin(th2t - op.theta3) * op.u + g.hinge_stiffness * op.theta2
    r18 = -k * g.jaw_length * math.sin(th4t - op.theta3) * op.u + g.hinge_stiffness * op.theta4
    return r17 - op.tau2, r18


@pytest.mark.parametrize("k", KS)
def test_torque_grip_satisfies_eqs_17_18(k):
    op = equilibrium_for_torque(G, KelvinVoigt(k, 1e-3), -2e-9)
    r17, r18 = _eq17_18(G, k, op)
    assert abs(r17) < 1e-12 * 2e-9 and abs(r18) < 1e-12 * 2e-9
    u, th3 = sample_state(op.theta2, op.theta4, G)
    assert op.u == pytest.approx(float(u), rel=1e-14) and op.theta3 == pytest.approx(float(th3))
    # A grip compresses the sample, closes jaw 2 and pushes jaw 4 open.
    assert op.u < 0 and op.theta2 < 0 and op.theta4 < 0


@pytest.mark.parametrize("k", KS)
def test_stiffness_inversion_returns_the_true_k(k):
    op = equilibrium_for_torque(G, KelvinVoigt(k, 1e-2), -2e-9)
    assert stiffness_from_angles(G, op.theta2, op.theta4) == pytest.approx(k, rel=1e-9)
    assert torque_from_angles(G, k, op.theta2, op.theta4) == pytest.approx(-2e-9, rel=1e-9)


def test_stiffness_inversion_is_elementwise():
    ops = [equilibrium_for_torque(G, KelvinVoigt(k, 0.0), -2e-9) for k in KS]
    th2 = np.array([o.theta2 for o in ops])
    th4 = np.array([o.theta4 for o in ops])
    np.testing.assert_allclose(stiffness_from_angles(G, th2, th4), KS, rtol=1e-9)
    assert np.isnan(stiffness_from_angles(G, 0.0, 0.0))


@pytest.mark.parametrize("k", [1e-3, 1e-2, 0.3])
def test_theta4_grip_is_the_same_point_as_the_torque_grip(k):
    s = KelvinVoigt(k, 1e-3)
    by_torque = equilibrium_for_torque(G, s, -2e-9)
    by_angle = equilibrium_for_theta4(G, s, by_torque.theta4)
    assert by_angle.theta2 == pytest.approx(by_torque.theta2, rel=1e-9)
    assert by_angle.tau2 == pytest.approx(-2e-9, rel=1e-9)


def test_steady_state_does_not_depend_on_c():
    for k in (1e-3, 1e-1):
        ops = [equilibrium_for_torque(G, KelvinVoigt(k, c), -2e-9) for c in (0.0, 1e-4, 1e-1)]
        assert len({(o.theta2, o.theta4) for o in ops}) == 1


def test_stiffer_samples_pass_more_of_the_grip_to_jaw_4():
    th4 = [equilibrium_for_torque(G, KelvinVoigt(k, 0.0), -2e-9).theta4 for k in KS]
    assert np.all(np.diff(th4) < 0)


def test_operating_point_from_angles():
    ref = equilibrium_for_torque(G, KelvinVoigt(1e-2, 0.0), -2e-9)
    op = operating_point_from_angles(G, ref.theta2, ref.theta4, -2e-9)
    assert op == ref
    assert math.isnan(operating_point_from_angles(G, 0.0, 0.0).tau2)


def test_no_torque_no_grip():
    op = equilibrium_for_torque(G, KelvinVoigt(1e-2, 0.0), 0.0)
    assert op.theta2 == op.theta4 == op.u == 0.0


@pytest.mark.parametrize(
    ("call", "name"),
    [
        (lambda: equilibrium_for_torque(G, KelvinVoigt(1e-2, 0.0), math.nan), "tau2"),
        (lambda: equilibrium_for_torque(G, KelvinVoigt(1e-2, 0.0), 1e-9), "tau2"),
        (lambda: equilibrium_for_theta4(G, KelvinVoigt(1e-2, 0.0), math.inf), "theta4"),
        (lambda: equilibrium_for_theta4(G, KelvinVoigt(1e-2, 0.0), 1e-4), "theta4"),
        (lambda: equilibrium_for_theta4(G, KelvinVoigt(0.0, 0.0), -1e-4), "k"),
        (lambda: equilibrium_for_theta4(G, KelvinVoigt(1e-2, 0.0), -0.2), "theta4"),
    ],
)
def test_bad_grip_requests(call, name):
    with pytest.raises(ValueError, match=name):
        call()


@pytest.mark.parametrize("tau2", [-1e-7, -1e-6, -1e-5])
def test_grip_closing_the_gap_beyond_the_sample_is_refused(tau2):
    # A soft sample under a large torque: jaw 2 would swing through the sample.
    with pytest.raises(ValueError, match="tau2: the grip would close the gap beyond the sample"):
        equilibrium_for_torque(G, KelvinVoigt(1e-3, 0.0), tau2)


def test_theta4_grip_closing_the_gap_is_refused():
    with pytest.raises(ValueError, match="theta4: the grip would close the gap"):
        equilibrium_for_theta4(G, KelvinVoigt(1e-2, 0.0), -1e-2)
