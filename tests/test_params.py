"""Parameters: derived values computed from Table 1 and the comb geometry, and bad input refused."""

import dataclasses
import math

import pytest

from instrument.params import (
    DEFAULT_GRIPPER,
    AirDamping,
    CombDrive,
    GripperParams,
    KelvinVoigt,
    OperatingLimits,
)


def test_rest_length_is_the_closure_at_zero_rotation():
    g = GripperParams()
    assert g.rest_length == pytest.approx(159.135e-6, abs=1e-9)
    # Not Table 1's rounded 150 um, nor the paper's d - 2 l cos(theta2_hat).
    paper = g.frame_length - 2 * g.jaw_length * math.cos(g.theta2_hat)
    assert paper == pytest.approx(156.8e-6, abs=0.1e-6)
    assert abs(g.rest_length - paper) > 1e-6


def test_rest_length_follows_the_geometry():
    # Symmetric jaws (theta2_hat = pi - theta4_hat) give u_hat = d + 2 l cos(theta4_hat).
    g = GripperParams(theta2_hat=math.pi - 1.7, theta4_hat=1.7)
    assert g.rest_length == pytest.approx(g.frame_length + 2 * g.jaw_length * math.cos(1.7), rel=1e-12)


def test_the_derived_values_kept_on_an_instance_follow_a_replaced_one():
    """rest_length and the comb's equivalent radius are computed once per instance (frozen
    fields); an instance made by dataclasses.replace computes its own, equal to a fresh one's."""
    g = GripperParams()
    assert g.rest_length == g.rest_length and g.comb.equivalent_radius > 0
    moved = dataclasses.replace(g, theta2_hat=math.pi - 1.7, theta4_hat=1.7)
    assert moved.rest_length == GripperParams(theta2_hat=math.pi - 1.7, theta4_hat=1.7).rest_length
    assert moved.rest_length != g.rest_length
    comb = dataclasses.replace(g.comb, gap=2 * g.comb.gap)
    assert comb.equivalent_radius == CombDrive(gap=2 * g.comb.gap).equivalent_radius
    assert comb.torque_constant != g.comb.torque_constant
    assert dataclasses.replace(g, comb=comb) != g and GripperParams() == g


def test_comb_equivalent_radius_and_constants():
    comb = CombDrive()
    assert comb.equivalent_radius == pytest.approx(7.095e-4, rel=1e-3)
    assert comb.outer_radius == pytest.approx(400e-6 + 2 * 40 * 8e-6)
    assert comb.equivalent_radius / comb.outer_radius == pytest.approx(0.68, abs=0.01)
    assert comb.torque_constant == pytest.approx(3.35e-12, rel=2e-3)
    assert comb.capacitance_slope == pytest.approx(6.7e-12, rel=2e-3)
    assert comb.capacitance_slope == pytest.approx(2 * comb.torque_constant, rel=1e-12)
    # About 24 V for a 2 nN m grip.
    assert math.sqrt(2e-9 / comb.torque_constant) == pytest.approx(24.4, abs=0.2)


def test_equivalent_radius_is_the_eq16_sum():
    comb = CombDrive(fingers=3, gap=2e-6, finger_width=4e-6, inner_radius=100e-6)
    r0, g, w = 100e-6, 2e-6, 4e-6
    a = [(r0 + 2 * k * (w + g)) / (r0 + 2 * k * (w + g) - g) for k in (1, 2)]
    b = [(r0 + (2 * k + 1) * (w + g)) / (r0 + 2 * k * (w + g) + w) for k in (0, 1, 2)]
    want = g / 6 * (sum(1 / math.log(x) for x in a) + sum(1 / math.log(x) for x in b))
    assert comb.equivalent_radius == pytest.approx(want, rel=1e-14)


def test_air_damping_with_and_without_knudsen():
    plain = AirDamping(knudsen_correction=False)
    assert plain.coefficient == pytest.approx(1.246e-12, rel=1e-12)
    air = AirDamping()
    assert air.knudsen_number == pytest.approx(0.035)
    assert air.coefficient == pytest.approx(1.246e-12 / 1.07, rel=1e-12)
    assert air.coefficient == pytest.approx(1.165e-12, rel=1e-3)


def test_hinge_damping_table_or_air_model():
    assert DEFAULT_GRIPPER.hinge_damping == 1.24e-12
    assert GripperParams(damping=None).hinge_damping == pytest.approx(AirDamping().coefficient)
    assert GripperParams(damping=0.0).hinge_damping == 0.0


def test_tip_stiffness():
    assert DEFAULT_GRIPPER.tip_stiffness == pytest.approx(0.134, rel=1e-3)


def test_frozen_and_plain_data():
    with pytest.raises(dataclasses.FrozenInstanceError):
        DEFAULT_GRIPPER.jaw_length = 1.0
    d = DEFAULT_GRIPPER.to_dict()
    assert d["comb"]["fingers"] == 40
    assert d["derived"]["rest_length"] == DEFAULT_GRIPPER.rest_length
    assert d["derived"]["comb_torque_constant"] == DEFAULT_GRIPPER.comb.torque_constant


@pytest.mark.parametrize(
    ("make", "name"),
    [
        (lambda: GripperParams(jaw_length=-1.496e-3), "jaw_length"),
        (lambda: GripperParams(frame_length=-5.47e-4), "frame_length"),
        (lambda: GripperParams(frame_length=math.nan), "frame_length"),
        (lambda: GripperParams(inertia=0.0), "inertia"),
        (lambda: GripperParams(hinge_stiffness=math.inf), "hinge_stiffness"),
        (lambda: GripperParams(damping=-1e-12), "damping"),
        (lambda: CombDrive(gap=-3e-6), "gap"),
        (lambda: CombDrive(inner_radius=math.nan), "inner_radius"),
        (lambda: CombDrive(fingers=0), "fingers"),
        (lambda: CombDrive(fingers=2.5), "fingers"),
        (lambda: AirDamping(gap=0.0), "gap"),
        (lambda: AirDamping(mean_free_path=-1e-9), "mean_free_path"),
        (lambda: OperatingLimits(max_voltage=-1.0), "max_voltage"),
        (lambda: KelvinVoigt(-1e-2, 1e-3), "k"),
        (lambda: KelvinVoigt(1e-2, -1e-3), "c"),
        (lambda: KelvinVoigt(math.nan, 1e-3), "k"),
        (lambda: KelvinVoigt(1e-2, math.inf), "c"),
    ],
)
def test_bad_parameters_name_the_field(make, name):
    with pytest.raises(ValueError, match=rf"\.{name} must"):
        make()


def test_a_spring_only_sample_is_allowed():
    assert KelvinVoigt(1e-2, 0.0).c == 0.0
