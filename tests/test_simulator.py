"""The simulated gripper: protocol, fidelity to the plant, replay, pacing and interlocks."""

import dataclasses

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from instrument.config import NoiseConfig
from instrument.device import Drive, Gripper, InterlockTripped, RegulatorSettings
from instrument.dynamics import plant_vector, rhs
from instrument.equilibrium import equilibrium_for_torque
from instrument.params import DEFAULT_GRIPPER, KelvinVoigt, OperatingLimits
from instrument.simulator import SimulatedGripper

SAMPLE = KelvinVoigt(0.01, 0.001)


def _grip(sim, tau=-2e-9, seconds=3.0):
    sim.drive(Drive("torque", offset=tau, ramp=0.5))
    return sim.read(int(seconds * 10_000))


def test_implements_the_gripper_protocol():
    sim = SimulatedGripper(SAMPLE)
    assert isinstance(sim, Gripper)
    assert sim.info.backend == "simulated"
    assert sim.info.rate_hz == 10_000.0


def test_zero_drive_keeps_the_jaws_at_rest():
    sim = SimulatedGripper(SAMPLE, noise=None)
    block = sim.read(5000)
    assert np.all(block.theta2 == 0) and np.all(block.theta4 == 0)
    assert np.all(block.v2 == 0) and np.all(block.tau2 == 0)


@pytest.mark.parametrize("k", [1e-3, 1e-2, 1e-1, 1.0])
def test_constant_torque_reaches_the_static_equilibrium(k):
    sample = KelvinVoigt(k, 1e-3)
    sim = SimulatedGripper(sample, noise=None)
    block = _grip(sim, seconds=4.0)
    op = equilibrium_for_torque(DEFAULT_GRIPPER, sample, -2e-9)
    assert block.tau2[-1] == pytest.approx(-2e-9, rel=1e-12)
    assert block.theta2[-1] == pytest.approx(op.theta2, rel=1e-7)
    assert block.theta4[-1] == pytest.approx(op.theta4, rel=1e-7)


def test_sample_block_times_are_the_sample_clock():
    sim = SimulatedGripper(SAMPLE, noise=None, rate_hz=5000.0)
    a, b = sim.read(100), sim.read(50)
    t = np.concatenate([a.t, b.t])
    assert np.allclose(np.diff(t), 1 / 5000.0)
    assert t[0] == 0.0 and len(b) == 50


def test_matches_a_tight_solve_ivp_integration_under_a_torque_sine():
    """The exponential-Euler step against LSODA on the same zero-order-held input."""
    sim = SimulatedGripper(SAMPLE, noise=None, readout="instantaneous")
    _grip(sim, seconds=1.0)
    x0 = sim.state
    sim.drive(Drive("torque", offset=-2e-9, amplitude=4e-10, omega=300.0))
    block = sim.read(300)
    p = plant_vector(DEFAULT_GRIPPER, SAMPLE)
    x = x0
    worst = 0.0
    for i in range(300):
        worst = max(worst, abs(x[0] - block.theta2[i]), abs(x[2] - block.theta4[i]))
        u = np.array([block.tau2[i], 0.0])
        x = solve_ivp(rhs, (0, 1e-4), x, method="LSODA", args=(u, p), rtol=1e-11,
                      atol=1e-17).y[:, -1]
    assert worst < 1e-9


def test_integrating_readout_is_the_mean_angle_over_the_conversion_interval():
    sim = SimulatedGripper(SAMPLE, noise=None)
    _grip(sim, seconds=1.0)
    x0 = sim.state
    sim.drive(Drive("torque", offset=-2e-9, amplitude=4e-10, omega=300.0))
    first, second = sim.read(1), sim.read(1)
    p = plant_vector(DEFAULT_GRIPPER, SAMPLE)
    u = np.array([first.tau2[0], 0.0])
    sol = solve_ivp(lambda t, y: rhs(t, y, u, p), (0, 1e-4), x0, method="LSODA", rtol=1e-11,
                    atol=1e-17, dense_output=True)
    ts = np.linspace(0, 1e-4, 2001)
    mean = np.trapezoid(sol.sol(ts), ts, axis=1) / 1e-4
    assert second.theta2[0] == pytest.approx(mean[0], abs=1e-12)
    assert second.theta4[0] == pytest.approx(mean[2], abs=1e-12)


def test_same_seed_replays_identically_and_another_seed_differs():
    def run(seed):
        sim = SimulatedGripper(SAMPLE, rng=np.random.default_rng(seed))
        return _grip(sim, seconds=0.5)

    a, b, c = run(7), run(7), run(8)
    for name in ("theta2", "theta4", "tau2", "v2"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.theta4, c.theta4)


def test_noise_has_the_configured_std_and_resolution_quantises():
    sim = SimulatedGripper(SAMPLE, noise=NoiseConfig(angle_std=2e-6), dac_bits=0)
    block = sim.read(20000)
    assert np.std(block.theta4) == pytest.approx(2e-6, rel=0.03)
    sim = SimulatedGripper(SAMPLE, noise=NoiseConfig(angle_std=1e-6, resolution=1e-6))
    block = sim.read(2000)
    assert np.allclose(block.theta4 / 1e-6, np.round(block.theta4 / 1e-6))


def test_torque_is_one_sided_and_the_voltage_predistorted():
    sim = SimulatedGripper(SAMPLE, noise=None)
    sim.drive(Drive("torque", offset=0.0, amplitude=1e-9, omega=2000.0))
    block = sim.read(1000)
    assert np.all(block.tau2 <= 0)
    kt = DEFAULT_GRIPPER.comb.torque_constant
    assert np.allclose(block.tau2, -kt * block.v2**2, rtol=1e-12, atol=0)


def test_realtime_pacing_uses_the_injected_clock():
    now = [100.0]
    slept = []

    def sleep(dt):
        slept.append(dt)
        now[0] += dt

    sim = SimulatedGripper(SAMPLE, pace="realtime", clock=lambda: now[0], sleep=sleep)
    sim.read(1000)
    sim.read(2000)
    assert sum(slept) == pytest.approx(0.3, rel=1e-9)


def test_regulator_reaches_and_holds_theta4():
    sim = SimulatedGripper(SAMPLE, noise=None)
    sim.configure(RegulatorSettings(ki=2e-5))
    sim.drive(Drive("regulate", offset=-3e-4))
    sim.read(80_000)
    tail = sim.read(5000)
    assert np.max(np.abs(tail.theta4 + 3e-4)) < 1e-9


def _tripped(limits, drive, regulator=None, seconds=5.0, sample=SAMPLE):
    params = dataclasses.replace(DEFAULT_GRIPPER, limits=limits)
    sim = SimulatedGripper(sample, params=params, noise=None)
    sim.configure(regulator or RegulatorSettings())
    sim.drive(drive)
    block = sim.read(int(seconds * 10_000))
    return sim, block


@pytest.mark.parametrize(
    "limits, drive, word",
    [
        (OperatingLimits(max_voltage=20.0), Drive("torque", offset=-2e-9, ramp=0.5), "voltage"),
        (OperatingLimits(max_jaw_angle=1e-3), Drive("torque", offset=-2e-9, ramp=0.5), "jaw-angle"),
        (OperatingLimits(max_compression_strain=0.02), Drive("torque", offset=-2e-9, ramp=0.5),
         "strain"),
        (OperatingLimits(max_voltage=10.0, saturation_timeout=0.2), Drive("regulate", offset=-4e-4),
         "saturation"),
    ],
    ids=["voltage", "angle", "strain", "saturation"],
)
def test_each_interlock_trips_and_leaves_the_voltages_at_zero(limits, drive, word):
    sim, block = _tripped(limits, drive)
    assert block.trip is not None and word in block.trip
    assert len(block) < 50_000  # the block ends at the trip
    assert block.v2[-1] == 0.0 and sim.voltages == (0.0, 0.0)
    after = sim.read(100)
    assert np.all(after.v2 == 0.0)
    with pytest.raises(InterlockTripped, match=word):
        sim.drive(Drive("torque", offset=-1e-9))
    sim.reset()
    assert sim.tripped is None
    sim.drive(Drive("off"))


def test_stop_zeroes_the_voltages_at_once():
    sim = SimulatedGripper(SAMPLE, noise=None)
    _grip(sim, seconds=1.0)
    sim.stop()
    block = sim.read(10)
    assert np.all(block.v2 == 0.0) and sim.voltages == (0.0, 0.0)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="rate_hz"):
        SimulatedGripper(SAMPLE, rate_hz=-1)
    with pytest.raises(ValueError, match="pace"):
        SimulatedGripper(SAMPLE, pace="slow")
    sim = SimulatedGripper(SAMPLE)
    with pytest.raises(ValueError, match="mode"):
        sim.drive(Drive("push"))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="offset"):
        sim.drive(Drive("torque", offset=float("nan")))
    with pytest.raises(ValueError, match="positive number of samples"):
        sim.read(0)


def test_every_drive_mode_of_the_protocol_is_served():
    from instrument.device import DRIVE_MODES

    sim = SimulatedGripper(SAMPLE, noise=None)
    for mode in DRIVE_MODES:
        assert sim.drive(Drive(mode, offset=0.0)) >= 0.0
        assert sim.read(10).trip is None
    with pytest.raises(ValueError, match="position"):  # the message lists the modes
        sim.drive(Drive("hold"))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="amplitude"):
        sim.drive(Drive("position", amplitude=float("inf")))


def test_a_regulate_drive_after_a_position_drive_is_bumpless():
    sim = SimulatedGripper(SAMPLE, noise=None)
    _grip(sim, seconds=3.0)
    sim.drive(Drive("position", offset=float(sim.state[0])))
    held = sim.read(5000)
    sim.drive(Drive("regulate", offset=float(held.theta4[-1])))
    after = sim.read(10)
    assert np.max(np.abs(after.tau2 - held.tau2[-1])) < 1e-4 * 2e-9


def test_strain_interlock_trips_at_the_first_sample_beyond_the_limit():
    """The loop evaluates the closure only when a bound says the strain could be reached: the
    trip still comes at the first recorded sample whose angles give a strain over the limit."""
    from instrument.kinematics import closure

    limits = OperatingLimits(max_compression_strain=0.02)
    _, block = _tripped(limits, Drive("torque", offset=-2e-9, ramp=0.5))
    g = DEFAULT_GRIPPER
    u_t, _ = closure(g.theta2_hat + block.theta2, g.theta4_hat + block.theta4, g.frame_length,
                     g.jaw_length)
    strain = (g.rest_length - u_t) / g.rest_length
    beyond = np.flatnonzero(strain > 0.02)
    assert beyond.size == 1 and beyond[0] == len(block) - 1
