"""Comb drives (Eq. 16): one-sided torque, voltage pre-distortion, capacitive angle readout."""

import math

import numpy as np
import pytest

from instrument.combdrive import (
    angles_from_capacitances,
    capacitances,
    jaw_torques,
    torque_magnitude,
    voltage_for_torque,
)
from instrument.params import CombDrive

COMB = CombDrive()


def test_zero_voltage_gives_zero_torque():
    assert torque_magnitude(0.0, COMB) == 0.0
    t2, t4 = jaw_torques(0.0, 0.0, COMB)
    assert t2 == 0.0 and t4 == 0.0


def test_torque_scales_with_the_square_of_the_voltage():
    v = np.array([1.0, 2.0, 10.0, 24.0, -24.0, 120.0])
    t = torque_magnitude(v, COMB)
    np.testing.assert_allclose(t / v**2, COMB.torque_constant, rtol=1e-15)
    assert torque_magnitude(2.0, COMB) == pytest.approx(4 * torque_magnitude(1.0, COMB), rel=1e-15)
    want = COMB.equivalent_radius * COMB.fingers * COMB.permittivity * COMB.thickness / COMB.gap
    assert torque_magnitude(1.0, COMB) == pytest.approx(want, rel=1e-15)  # Eq. 16


def test_drives_only_close_their_jaw():
    t2, t4 = jaw_torques(np.array([5.0, -5.0]), np.array([7.0, -7.0]), COMB)
    assert np.all(t2 < 0) and np.all(t4 > 0)


@pytest.mark.parametrize("jaw", [2, 4])
def test_voltage_for_torque_inverts_the_torque(jaw):
    sign = -1.0 if jaw == 2 else 1.0
    tau = sign * np.geomspace(1e-12, 4e-8, 9)
    v = voltage_for_torque(tau, COMB, jaw=jaw)
    assert np.all(v >= 0)
    t2, t4 = jaw_torques(v, v, COMB)
    np.testing.assert_allclose(t2 if jaw == 2 else t4, tau, rtol=1e-14)
    assert voltage_for_torque(-2e-9, COMB) == pytest.approx(math.sqrt(2e-9 / COMB.torque_constant))


def test_voltage_for_an_impossible_torque_is_refused():
    with pytest.raises(ValueError, match="tau2"):
        voltage_for_torque(1e-9, COMB, jaw=2)
    with pytest.raises(ValueError, match="tau4"):
        voltage_for_torque(-1e-9, COMB, jaw=4)
    with pytest.raises(ValueError, match="tau2"):
        voltage_for_torque(math.nan, COMB)
    with pytest.raises(ValueError, match="jaw"):
        voltage_for_torque(-1e-9, COMB, jaw=3)


def test_capacitance_is_linear_in_the_rotation():
    c2, c4 = capacitances(0.0, 0.0, COMB)
    assert c2 == pytest.approx(COMB.rest_capacitance) and c4 == pytest.approx(COMB.rest_capacitance)
    # Closing jaw 2 (theta2 < 0) or jaw 4 (theta4 > 0) increases the overlap.
    c2b, c4b = capacitances(-1e-3, 1e-3, COMB)
    assert c2b - c2 == pytest.approx(1e-3 * COMB.capacitance_slope, rel=1e-9)
    assert c4b - c4 == pytest.approx(1e-3 * COMB.capacitance_slope, rel=1e-9)


def test_angles_from_capacitances_round_trip():
    rng = np.random.default_rng(7)
    th2 = rng.uniform(-0.02, 0.02, 50)
    th4 = rng.uniform(-0.02, 0.02, 50)
    b2, b4 = angles_from_capacitances(*capacitances(th2, th4, COMB), COMB)
    np.testing.assert_allclose(b2, th2, rtol=0, atol=1e-15)
    np.testing.assert_allclose(b4, th4, rtol=0, atol=1e-15)
    # One attofarad resolves about 1.5e-7 rad.
    assert 1e-18 / COMB.capacitance_slope == pytest.approx(1.49e-7, rel=1e-2)
