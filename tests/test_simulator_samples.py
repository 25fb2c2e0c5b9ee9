"""The simulated gripper with viscoelastic samples: K*(omega) through the whole loop, creep,
the position drive, and Kelvin-Voigt unchanged."""

import math
from pathlib import Path

import numpy as np
import pytest

from instrument.demodulation import demodulate_many, whole_periods
from instrument.device import Drive, RegulatorSettings
from instrument.dynamics import n_states, plant_vector
from instrument.equilibrium import operating_point_from_angles
from instrument.params import DEFAULT_GRIPPER
from instrument.params import KelvinVoigt as PlainKelvinVoigt
from instrument.samples import (
    MAX_ARMS,
    FractionalKelvinVoigt,
    GeneralizedMaxwell,
    KelvinVoigt,
    Maxwell,
    PowerLaw,
    Realisation,
    Zener,
)
from instrument.simulator import SimulatedGripper
from instrument.spectrum import complex_stiffness_from_ratio

RATE = 10_000
GRIP = -2e-9  # [N m]
K2 = DEFAULT_GRIPPER.hinge_stiffness
REFERENCE = Path(__file__).parent / "data" / "kelvin_voigt_traces.npz"

SAMPLES = {
    "zener": Zener(k_inf=0.008, k1=0.012, c1=6e-3),
    "generalized-maxwell": GeneralizedMaxwell(k_inf=0.005, c=0.0,
                                              arms=[(0.01, 1e-3), (0.02, 2e-5)]),
    "fractional-kelvin-voigt": FractionalKelvinVoigt(k=0.01, c_alpha=2e-3, alpha=0.4),
    "power-law": PowerLaw(k0=0.01, alpha=0.2, omega0=10.0),
}
FREQUENCIES = (1.0, 10.0, 100.0, 1000.0)  # [rad/s]


def _measure_k_star(sample, omega, drive="torque", rel_amp=0.02):
    """K*(omega) from the noise-free simulated theta4/theta2 (lock-in on whole periods).

    Grip at GRIP for 3 s, then a small excitation: a torque sine of rel_amp |GRIP| on the
    grip, or (``drive="position"``) jaw 2 held at its grip angle with a reference sine of
    rel_amp |theta2|. After max(3 periods, 0.5 s) of settling, 4 whole periods are demodulated
    with a cubic trend (the sample's slow creep) and put through instrument.spectrum.
    """
    sim = SimulatedGripper(sample, noise=None)
    sim.drive(Drive("torque", offset=GRIP, ramp=0.5))
    sim.read(3 * RATE)
    if drive == "torque":
        sim.drive(Drive("torque", offset=GRIP, amplitude=rel_amp * abs(GRIP), omega=omega))
    else:
        theta2 = float(sim.state[0])
        sim.drive(Drive("position", offset=theta2))
        sim.read(RATE)
        sim.drive(Drive("position", offset=theta2, amplitude=rel_amp * abs(theta2), omega=omega))
    period = 2 * math.pi / omega
    sim.read(int(max(3 * period, 0.5) * RATE))
    block = sim.read(int(round(4 * period * RATE)) + 2)
    assert block.trip is None
    window = whole_periods(block.t, omega)
    (d2, d4), _ = demodulate_many(block.t[window], [block.theta2[window], block.theta4[window]],
                                  omega, drift=3)
    op = operating_point_from_angles(DEFAULT_GRIPPER, d2.offset, d4.offset,
                                     float(np.mean(block.tau2[window])))
    spectrum = complex_stiffness_from_ratio(DEFAULT_GRIPPER, op, [omega],
                                            [d4.phasor / d2.phasor], np.zeros((1, 2, 2)))
    return complex(spectrum.value[0]), sim


@pytest.mark.parametrize("omega", FREQUENCIES)
@pytest.mark.parametrize("name", list(SAMPLES))
def test_measured_complex_stiffness_is_the_exact_one(name, omega):
    """Through the nonlinear four-bar, the loop and the lock-in: within 0.5 % of the exact
    K* (the Prony realisation's error included) and within 0.1 % of the realisation's own."""
    sample = SAMPLES[name]
    k_star, sim = _measure_k_star(sample, omega)
    exact = complex(sample.complex_stiffness(omega))
    realised = complex(sim.realisation.complex_stiffness(omega))
    assert abs(k_star / exact - 1) < 5e-3
    assert abs(k_star / realised - 1) < 1e-3


@pytest.mark.parametrize("omega", (1.0, 1000.0))
def test_power_law_spectrum_under_the_position_drive(omega):
    sample = SAMPLES["power-law"]
    k_star, _ = _measure_k_star(sample, omega, drive="position")
    assert abs(k_star / complex(sample.complex_stiffness(omega)) - 1) < 5e-3


def test_springpots_become_arms_and_exact_models_stay_exact():
    sim = SimulatedGripper(SAMPLES["power-law"], noise=None)
    real = sim.realisation
    assert not real.exact and 8 <= len(real.arms) <= MAX_ARMS
    assert real.band == (1e-2, 1e4)
    assert real.magnitude_error < 2e-3 and real.phase_error < 2e-3
    assert sim.arm_forces.shape == (len(real.arms),)
    zener = SimulatedGripper(SAMPLES["zener"], noise=None)
    assert zener.realisation.exact and len(zener.arm_forces) == 1
    kv = SimulatedGripper(KelvinVoigt(0.01, 1e-3), noise=None)
    assert kv.arm_forces.size == 0


def test_arm_count_is_bounded():
    arms = tuple((1e-3, 1e-3 * 10.0 ** (i / 10)) for i in range(MAX_ARMS + 1))
    with pytest.raises(ValueError, match="Maxwell arms"):
        SimulatedGripper(Realisation(0.01, 0.0, arms, (1e-2, 1e4), exact=True))
    with pytest.raises(ValueError, match="Maxwell arms"):  # a springpot over 40 decades
        SimulatedGripper(PowerLaw(0.01, 0.2), band=(1e-20, 1e20))


def test_maxwell_sample_flows_under_a_constant_torque_until_the_strain_interlock_trips():
    """A solid of the same instantaneous stiffness holds the same torque; the fluid leaves
    only the hinges to hold it and is squeezed beyond the 30 % compression-strain limit."""
    torque = -1.2e-8
    solid = SimulatedGripper(KelvinVoigt(1.0, 0.05), noise=None)
    solid.drive(Drive("torque", offset=torque, ramp=0.5))
    held = solid.read(5 * RATE)
    assert held.trip is None
    fluid = SimulatedGripper(Maxwell(1.0, 0.05), noise=None)
    fluid.drive(Drive("torque", offset=torque, ramp=0.5))
    flowed = fluid.read(5 * RATE)
    assert flowed.trip is not None and "compression-strain limit" in flowed.trip
    assert len(flowed) < 5 * RATE
    assert fluid.voltages == (0.0, 0.0)
    assert abs(flowed.theta2[-1]) > 1.4 * abs(held.theta2[-1])


def test_maxwell_sample_winds_up_the_theta4_regulator_until_the_strain_interlock_trips():
    """Holding theta4 needs a standing force, which a fluid carries only while it flows:
    the regulator closes jaw 2 without end."""
    sim = SimulatedGripper(Maxwell(0.01, 1e-3), noise=None)
    sim.drive(Drive("regulate", offset=-3e-4))
    first = sim.read(RATE)
    rest = sim.read(19 * RATE)
    assert first.trip is None
    assert rest.trip is not None and "compression-strain limit" in rest.trip
    assert rest.theta2[-1] < 2 * first.theta2[-1] < 0  # jaw 2 kept closing
    solid = SimulatedGripper(KelvinVoigt(0.01, 1e-3), noise=None)
    solid.drive(Drive("regulate", offset=-3e-4))
    assert solid.read(20 * RATE).trip is None


@pytest.mark.parametrize("sample", [Maxwell(0.01, 1e-3), Maxwell(1.0, 0.05)],
                         ids=["tau=0.1s", "tau=0.05s-stiff"])
def test_position_drive_lets_a_fluid_relax(sample):
    """Jaw 2 held where the grip left it: the sample's force relaxes, theta4 returns to 0 and
    the torque to what the hinge alone needs, k2 theta2 (jaw 4's hinge in series with the
    sample sets the pace: c / (k4 / l^2) = 0.37 s for the stiff one)."""
    sim = SimulatedGripper(sample, noise=None)
    sim.drive(Drive("torque", offset=GRIP, ramp=0.1))
    grip = sim.read(1000)
    theta2 = float(grip.theta2[-1])
    sim.drive(Drive("position", offset=theta2))
    held = sim.read(3 * RATE)
    assert held.trip is None
    peak4 = np.max(np.abs(np.concatenate([grip.theta4, held.theta4])))
    assert peak4 > 1e-4
    assert abs(held.theta4[-1]) < 1e-2 * peak4
    assert held.theta2[-1] == pytest.approx(theta2, rel=1e-4)
    assert held.tau2[-1] == pytest.approx(K2 * theta2, rel=1e-3)
    assert abs(sim.sample_force) < 1e-2 * abs(held.tau2[0]) / DEFAULT_GRIPPER.jaw_length


def test_position_drive_transfer_is_bumpless_and_tracks_a_slow_reference():
    sim = SimulatedGripper(KelvinVoigt(0.01, 1e-3), noise=None)
    sim.drive(Drive("torque", offset=GRIP, ramp=0.5))
    grip = sim.read(3 * RATE)
    sim.drive(Drive("position", offset=float(grip.theta2[-1])))
    first = sim.read(10)
    assert np.max(np.abs(first.tau2 - grip.tau2[-1])) < 1e-4 * abs(GRIP)
    target = 1.2 * float(grip.theta2[-1])
    sim.drive(Drive("position", offset=target, amplitude=1e-4, omega=2.0, ramp=0.5))
    sim.read(3 * RATE)
    block = sim.read(int(round(math.pi * RATE)))  # one period of the 2 rad/s reference
    ref = target + 1e-4 * np.sin(2.0 * (block.t - (block.t[0] - 3.0)))
    assert np.max(np.abs(block.theta2 - ref)) < 0.05 * 1e-4  # within 5 % of the amplitude


def test_position_drive_saturation_trips_the_timeout_interlock():
    """A theta2 the voltage limit cannot reach: the integrator stops (anti-windup) and the
    saturation interlock trips."""
    import dataclasses

    from instrument.params import OperatingLimits

    params = dataclasses.replace(DEFAULT_GRIPPER, limits=OperatingLimits(max_voltage=10.0,
                                                                         saturation_timeout=0.2))
    sim = SimulatedGripper(KelvinVoigt(0.01, 1e-3), params=params, noise=None)
    sim.drive(Drive("position", offset=-0.01))
    block = sim.read(5 * RATE)
    assert block.trip is not None and "saturation" in block.trip
    assert block.tau2.min() >= -params.comb.torque_constant * 10.0**2 * (1 + 1e-9)


def test_position_gains_are_configurable_and_checked():
    sim = SimulatedGripper(KelvinVoigt(0.01, 1e-3), noise=None)
    with pytest.raises(ValueError, match="position_ki"):
        sim.configure(RegulatorSettings(position_ki=-1.0))
    slow = SimulatedGripper(KelvinVoigt(0.01, 1e-3), noise=None)
    slow.configure(RegulatorSettings(position_ki=2e-6))
    for s in (sim, slow):
        s.drive(Drive("position", offset=-3e-3, ramp=0.0))
    fast_block, slow_block = sim.read(RATE // 50), slow.read(RATE // 50)
    # Ten times less integral gain: the step is followed about ten times more slowly.
    assert abs(fast_block.theta2[-1]) > 3 * abs(slow_block.theta2[-1])


def test_set_sample_changes_the_state_size_and_keeps_the_jaws():
    sim = SimulatedGripper(KelvinVoigt(0.01, 1e-3), noise=None)
    sim.drive(Drive("torque", offset=GRIP, ramp=0.2))
    sim.read(5000)
    jaws = sim.state
    sim.set_sample(SAMPLES["generalized-maxwell"])
    np.testing.assert_array_equal(sim.state, jaws)
    np.testing.assert_array_equal(sim.arm_forces, [0.0, 0.0])  # arms relaxed when put in
    block = sim.read(5000)
    assert block.trip is None and np.any(sim.arm_forces != 0.0)
    sim.set_sample(PlainKelvinVoigt(0.01, 1e-3))
    assert sim.arm_forces.size == 0
    assert sim.read(100).trip is None


def _run_traces(sample, seed):
    sim = SimulatedGripper(sample, rng=np.random.default_rng(seed))
    sim.configure(RegulatorSettings(ki=2e-5))
    sim.drive(Drive("torque", offset=GRIP, ramp=0.5))
    a = sim.read(10_000)
    sim.drive(Drive("regulate", offset=float(a.theta4[-1]), amplitude=2e-5, omega=30.0))
    b = sim.read(5000)
    sim.drive(Drive("torque", offset=GRIP, amplitude=4e-10, omega=300.0))
    c = sim.read(5000)
    return {f: np.concatenate([getattr(x, f) for x in (a, b, c)]) for f in ("theta2", "theta4",
                                                                         "tau2")}


def test_kelvin_voigt_traces_are_those_of_the_four_state_simulator():
    """Recorded before the sample's states existed (every 50th sample of a grip, a regulated
    sine and a torque sine, with readout noise, seeds 0 and 1): the same to 1e-12 rad."""
    reference = np.load(REFERENCE)
    for i, (k, c) in enumerate([(0.01, 0.001), (1.0, 0.01)]):
        for sample in (PlainKelvinVoigt(k, c), KelvinVoigt(k, c)):
            traces = _run_traces(sample, i)
            for name in ("theta2", "theta4"):
                np.testing.assert_allclose(traces[name][::50], reference[f"s{i}_{name}"],
                                           rtol=0, atol=1e-12)
            np.testing.assert_allclose(traces["tau2"][::50], reference[f"s{i}_tau2"],
                                       rtol=0, atol=1e-21)


def test_kelvin_voigt_through_the_arm_path_equals_the_plain_path():
    """The same Kelvin-Voigt sample with a vanishing Maxwell arm beside it runs the
    five-state code (Jacobian, step matrices, products of any size) and lands on the same
    traces."""
    plain = KelvinVoigt(0.01, 1e-3)
    armed = Realisation(0.01, 1e-3, ((1e-30, 1e-30),), (1e-2, 1e4), exact=True)
    assert n_states(plant_vector(DEFAULT_GRIPPER, armed)) == 5
    a, b = _run_traces(plain, 3), _run_traces(armed, 3)
    for name in ("theta2", "theta4"):
        np.testing.assert_allclose(b[name], a[name], rtol=0, atol=1e-12)
    np.testing.assert_allclose(b["tau2"], a["tau2"], rtol=0, atol=1e-20)


def _position_loop_gain_margin(ki, k, c):
    """Gain margin of ki/s G22(s) e^{-1.5 s h}, G22 = theta2/tau2 linearized at the grip."""
    from instrument.equilibrium import equilibrium_for_torque
    from instrument.linearization import state_space

    sample = PlainKelvinVoigt(k, c)
    ss = state_space(DEFAULT_GRIPPER, sample, equilibrium_for_torque(DEFAULT_GRIPPER, sample,
                                                                     GRIP))
    a, b, cm = (np.asarray(m) for m in (ss.A, ss.B, ss.C))
    omega = np.logspace(0, math.log10(math.pi * RATE), 20_000)
    g22 = np.array([(cm[0] @ np.linalg.solve(1j * w * np.eye(4) - a, b[:, 0])) for w in omega])
    loop = ki / (1j * omega) * g22 * np.exp(-1.5j * omega / RATE)
    phase = np.unwrap(np.angle(loop))
    crossings = np.nonzero(np.diff(np.floor((phase + np.pi) / (2 * np.pi))))[0]
    return float(1.0 / np.max(np.abs(loop[crossings])))


@pytest.mark.parametrize("k, c", [(1e-6, 1e-6), (1e-2, 1e-3), (1.0, 1e-2), (1.0, 1e-4)])
def test_default_position_gain_has_the_documented_margin(k, c):
    """RegulatorSettings: gain margin >= 3.5 for samples of 0 to 1 N/m (the docstring)."""
    assert _position_loop_gain_margin(RegulatorSettings().position_ki, k, c) >= 3.5


@pytest.mark.parametrize("sample", [KelvinVoigt(1e-3, 1e-4), KelvinVoigt(1.0, 1e-2),
                                    Maxwell(1.0, 1e-3), SAMPLES["power-law"]],
                         ids=["soft", "stiff", "stiff-fluid", "power-law"])
def test_position_step_settles_without_ringing_on_soft_and_stiff_samples(sample):
    sim = SimulatedGripper(sample, noise=None)
    sim.drive(Drive("position", offset=-3e-3))
    block = sim.read(2 * RATE)
    assert block.trip is None
    error = np.abs(block.theta2 + 3e-3)
    assert np.min(block.theta2) > -3e-3 * 1.5  # overshoot below 50 %
    assert np.max(error[-RATE // 2:]) < 1e-3 * 3e-3  # settled to 0.1 % in the last 0.5 s
