"""Fabricated virtual devices and the self-calibration of the empty gripper."""

import dataclasses
import math

import numpy as np
import pytest

from instrument.calibration import (
    CalibrationConfig,
    SamplePresent,
    run_calibration,
)
from instrument.config import ExcitationConfig, ProtocolConfig
from instrument.fabrication import HostView, fabricate
from instrument.inversion import response
from instrument.measurement import run_measurement
from instrument.params import DEFAULT_GRIPPER, DEFAULT_TOLERANCES, KelvinVoigt
from instrument.simulator import SimulatedGripper

DEVICE_SEED = 6  # hinge widths 2.1 % wide: k2 = k4 6.2 % stiffer than drawn


def empty_device(fab, *, readout="integrating", seed=3, known=DEFAULT_GRIPPER, sample=None):
    """The fabricated gripper, empty, as the host knows it (the drawing's parameters)."""
    sim = SimulatedGripper(sample or KelvinVoigt(0.0, 0.0), params=fab.true, readout=readout,
                           rng=np.random.default_rng(seed),
                           torque_constant=known.comb.torque_constant)
    return HostView(sim, dataclasses.replace(sim.info, params=known))


# --------------------------------------------------------------------------- fabrication


def test_a_device_seed_gives_one_device_and_the_host_does_not_see_it():
    a, b = fabricate(DEVICE_SEED), fabricate(DEVICE_SEED)
    assert a.true == b.true and a.true != fabricate(DEVICE_SEED + 1).true
    assert a.nominal == DEFAULT_GRIPPER
    width = a.deviations["hinge_width"] / DEFAULT_TOLERANCES.hinge_width_nominal
    assert 0.01 < width < 0.05  # "a few percent" wide
    assert a.relative_error("hinge_stiffness") == pytest.approx(
        (1 + width) ** 3 * 62.5e-6 / (62.5e-6 + a.deviations["hinge_radius"]) - 1, rel=1e-12)
    view = empty_device(a)
    assert view.info.params == DEFAULT_GRIPPER  # what the pipeline gets
    assert view.device.info.params == a.true


def test_fabrication_spreads_as_the_tolerances_say():
    errors = np.array([fabricate(s).relative_error("hinge_stiffness") for s in range(400)])
    assert np.std(errors) == pytest.approx(DEFAULT_TOLERANCES.hinge_stiffness_rel, rel=0.15)
    assert abs(np.mean(errors)) < 0.02


@pytest.mark.parametrize("seed", [-1, 1.5, True, "3"])
def test_a_bad_device_seed_is_refused(seed):
    with pytest.raises(ValueError, match="device seed"):
        fabricate(seed)


# --------------------------------------------------------------------------- calibration


@pytest.mark.parametrize("readout", ["integrating", "instantaneous"])
def test_self_calibration_finds_the_fabricated_hinge(readout):
    fab = fabricate(DEVICE_SEED)
    cal = run_calibration(empty_device(fab, readout=readout))
    true = fab.true
    # what is observable (ratios to the inertia) is found to its statistical std
    for value, std, truth in (
        (cal.hinge_stiffness, cal.hinge_stiffness_std, true.hinge_stiffness),
        (cal.damping, cal.damping_std, true.hinge_damping),
        (cal.torque_constant, cal.torque_constant_std, true.comb.torque_constant),
    ):
        ratio, true_ratio = value / cal.inertia, truth / true.inertia
        assert abs(ratio - true_ratio) < 5 * std / cal.inertia + 1e-9 * true_ratio
    # the absolute scale is the inertia's: within 2 of its stds, and 0.3 %
    for value, truth in ((cal.hinge_stiffness, true.hinge_stiffness),
                         (cal.damping, true.hinge_damping)):
        assert abs(value / truth - 1) < min(0.003, 2 * cal.inertia_std / cal.inertia)
    assert cal.resonance == pytest.approx(math.sqrt(true.hinge_stiffness / true.inertia),
                                          rel=1e-5)
    assert cal.chi2 / cal.dof < 2
    assert not cal.flagged and abs(cal.z["hinge_stiffness"]) < 3


def test_a_device_far_outside_its_tolerances_is_flagged():
    fab = fabricate(DEVICE_SEED)
    off = dataclasses.replace(fab, true=dataclasses.replace(
        fab.true, hinge_stiffness=1.5 * DEFAULT_GRIPPER.hinge_stiffness))
    cal = run_calibration(empty_device(off))
    assert cal.flagged
    assert "hinge_stiffness" in cal.notes[0] and "beyond the device's tolerances" in cal.notes[0]
    assert cal.z["hinge_stiffness"] > 3


@pytest.mark.parametrize("sample", [KelvinVoigt(0.01, 0.001), KelvinVoigt(1e-3, 0.0)])
def test_a_calibration_with_a_sample_between_the_jaws_is_refused(sample):
    with pytest.raises(SamplePresent, match="a sample is between the jaws"):
        run_calibration(empty_device(fabricate(DEVICE_SEED), sample=sample))


@pytest.mark.parametrize("change, field", [
    ({"amplitude": 3e-9}, "amplitude"),
    ({"static_torques": (1e-9, -2e-9)}, "static_torques"),
    ({"coarse_points": 1000}, "coarse_points"),
    ({"acquire_time": 3600.0}, "acquire_time"),
])
def test_calibration_config_bounds_name_the_field(change, field):
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(CalibrationConfig(), **change).validate()


def test_a_calibration_round_trips_through_plain_data():
    cal = run_calibration(empty_device(fabricate(DEVICE_SEED)))
    data = cal.to_dict()
    again = type(cal).from_dict(data)
    assert again.hinge_stiffness == cal.hinge_stiffness and again.z == cal.z
    assert len(data["sweep"]) == len(cal.points)


# --------------------------------------------------------------------------- must show


def _measure(fab, sample, known, calibration=None, seed=0):
    sim = SimulatedGripper(sample, params=fab.true, rng=np.random.default_rng(seed),
                           torque_constant=known.comb.torque_constant)
    info = dataclasses.replace(sim.info, params=known, calibration=calibration)
    config = ProtocolConfig(excitation=ExcitationConfig(frequencies=(5.0, 50.0), periods=4,
                                                        settle_periods=2))
    return run_measurement(HostView(sim, info), config).stiffness


@pytest.mark.slow
def test_self_calibration_removes_the_hinge_bias_on_five_hidden_samples():
    """Before: k biased by k4's 6 % error, yet within 2 combined stds of the truth. After a
    self-calibration: within 0.3 % and 2 combined stds, on five samples the analysis never
    sees (k in 1e-3..1 N/m, c in 1e-4..0.1 N s/m, drawn log-uniformly)."""
    fab = fabricate(DEVICE_SEED)
    # k4 theta4 = F l s4 (Eq. 18): a k4 stiffer than drawn reads k low by k4_drawn / k4_true
    bias = 1 / (1 + fab.relative_error("hinge_stiffness")) - 1
    cal = run_calibration(empty_device(fab))
    calibrated = cal.params(DEFAULT_GRIPPER)
    rng = np.random.default_rng(2026)
    for i in range(5):
        sample = KelvinVoigt(float(10 ** rng.uniform(-3, 0)), float(10 ** rng.uniform(-4, -1)))
        before = _measure(fab, sample, DEFAULT_GRIPPER, seed=i)
        assert before.value / sample.k - 1 == pytest.approx(bias, abs=0.01), sample
        assert abs(before.value - sample.k) < 2 * before.combined_std, sample
        after = _measure(fab, sample, calibrated, cal.uncertainty, seed=i)
        assert abs(after.value / sample.k - 1) <= 3e-3, (sample, after)
        assert abs(after.value - sample.k) < 2 * after.combined_std, (sample, after)
        assert after.combined_std < 0.25 * before.combined_std
        assert any(e.source.startswith("inertia (scale") for e in after.budget)
        print(f"k {sample.k:.4g}: before {before.value / sample.k - 1:+.4%} +- "
              f"{before.combined_std / sample.k:.2%}, after {after.value / sample.k - 1:+.4%} +- "
              f"{after.combined_std / sample.k:.3%}")


def test_a_firmware_torque_constant_off_the_calibration_is_corrected_by_the_host_view():
    """The device records tau2 with its firmware's K_T; the host scales by K_T,cal / K_T,fw,
    so theta4/tau2 (the amplitude method's input) is the true one."""
    fab = fabricate(4)  # K_T 4.8 % above Eq. 16's
    cal = run_calibration(empty_device(fab))
    known = cal.params(DEFAULT_GRIPPER)
    sample = KelvinVoigt(0.01, 0.001)
    config = ProtocolConfig(excitation=ExcitationConfig(frequencies=(20.0,), periods=4,
                                                        settle_periods=2))

    def w21(scale):
        sim = SimulatedGripper(sample, params=fab.true, noise=None,
                               torque_constant=DEFAULT_GRIPPER.comb.torque_constant)
        view = HostView(sim, dataclasses.replace(sim.info, params=known), torque_scale=scale)
        result = run_measurement(view, config)
        model = complex(response(known, result.operating_point, 0.01, 20.0, 0.001))
        return result.per_frequency[0].theta4_over_tau2.magnitude / abs(model) - 1

    g = cal.torque_constant / DEFAULT_GRIPPER.comb.torque_constant
    assert abs(g - 1) > 0.03
    assert abs(w21(g)) < 2e-3
    assert abs(w21(1.0) - (g - 1)) < 2e-3  # uncorrected: tau2 recorded low by 1 / g
