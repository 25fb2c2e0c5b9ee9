"""The measurement sequence end to end on the simulated gripper."""

import dataclasses
import itertools
import json
import math

import numpy as np
import pytest

from instrument.config import ExcitationConfig, GripConfig, ProtocolConfig
from instrument.device import InterlockTripped
from instrument.events import Frames, FrequencyEstimate, ResultReady, Status, StiffnessEstimate
from instrument.measurement import MeasurementAborted, run_measurement
from instrument.params import DEFAULT_GRIPPER, KelvinVoigt, OperatingLimits
from instrument.simulator import SimulatedGripper

GRID = list(itertools.product([1e-3, 3e-2, 1.0], [1e-4, 3e-3, 1e-1]))


def _estimate(result, method, quantity):
    return next(e for e in result.estimates if e.method == method and e.quantity == quantity)


@pytest.mark.parametrize("k, c", GRID, ids=[f"k={k:g},c={c:g}" for k, c in GRID])
def test_noise_free_default_protocol_returns_the_true_sample(k, c):
    result = run_measurement(SimulatedGripper(KelvinVoigt(k, c), noise=None), ProtocolConfig())
    assert result.stiffness.value == pytest.approx(k, rel=1e-3)
    assert result.damping.method == "direct"
    assert result.damping.value == pytest.approx(c, rel=5e-3)
    amp = _estimate(result, "amplitude", "damping")
    # The paper's amplitude inversion, noise free: the true c (largest error on this grid
    # 2.4e-4, at k = 1, c = 1e-4) with a finite, positive std.
    assert abs(amp.value - c) <= 1e-3 * c, amp
    assert math.isfinite(amp.std) and 0 < amp.std < 0.01 * c, amp


def test_the_adaptive_protocol_moves_the_frequencies_to_the_sample():
    """Stiff and barely viscous: high frequencies; soft and very viscous: low ones."""
    from instrument.equilibrium import equilibrium_for_torque
    from instrument.measurement import ADAPTIVE_RANGE, choose_frequencies

    def chosen(k, c):
        op = equilibrium_for_torque(DEFAULT_GRIPPER, KelvinVoigt(k, c), -2e-9)
        return choose_frequencies(DEFAULT_GRIPPER, op, k, c)

    stiff, soft = chosen(1.0, 1e-4), chosen(1e-3, 1e-1)
    assert len(stiff) == len(soft) == 4
    assert min(stiff) > 50 and max(soft) < 10
    for f in (*stiff, *soft):
        assert ADAPTIVE_RANGE[0] <= f <= ADAPTIVE_RANGE[1]


def test_explicit_frequencies_are_used_as_given():
    config = ProtocolConfig(excitation=ExcitationConfig(frequencies=(2.0, 5.0, 10.0, 20.0)))
    result = run_measurement(SimulatedGripper(KelvinVoigt(1.0, 1e-2), noise=None), config)
    assert [f.omega for f in result.per_frequency] == [2.0, 5.0, 10.0, 20.0]
    assert result.damping.value == pytest.approx(1e-2, rel=5e-3)


def test_reference_mode_and_a_theta4_grip_target():
    k, c = 0.01, 0.001
    config = ProtocolConfig(
        grip=GripConfig(theta4_ref=-4e-4),
        excitation=ExcitationConfig(mode="reference", frequencies=(5.0, 10.0), periods=10),
    )
    result = run_measurement(SimulatedGripper(KelvinVoigt(k, c), noise=None), config)
    assert result.operating_point.theta4 == pytest.approx(-4e-4, rel=1e-2)
    assert result.stiffness.value == pytest.approx(k, rel=1e-3)
    assert result.damping.value == pytest.approx(c, rel=5e-3)


def test_events_cover_every_sample_in_order_and_the_phases_in_sequence():
    events = []
    config = ProtocolConfig(excitation=ExcitationConfig(frequencies=(10.0, 20.0), periods=5))
    result = run_measurement(SimulatedGripper(KelvinVoigt(0.01, 0.001)), config, events.append)
    t = np.concatenate([e.block.t for e in events if isinstance(e, Frames)])
    assert np.allclose(np.diff(t), 1e-4) and t[0] == 0.0
    phases = [e.phase for e in events if isinstance(e, Status)]
    order = ["grip", "stiffness", "excitation", "analysis", "done"]
    assert [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]] == order
    progress = [e.progress for e in events if isinstance(e, Status)]
    assert progress == sorted(progress) and progress[-1] == 1.0
    assert sum(isinstance(e, StiffnessEstimate) for e in events) == 1
    final = [e for e in events if isinstance(e, FrequencyEstimate) and e.converged]
    assert [e.result.omega for e in final] == [10.0, 20.0]
    results = [e for e in events if isinstance(e, ResultReady)]
    assert results[-1].final and results[-1].result == result
    assert not any(e.final for e in results[:-1])


def _shown_estimates(events):
    """(frequency index, settle period, device time [s]) of every one-period estimate."""
    shown, t = [], 0.0
    for e in events:
        if isinstance(e, Frames) and len(e.block.t):
            t = float(e.block.t[-1])
        elif isinstance(e, FrequencyEstimate) and not e.converged:
            shown.append((e.index, e.result.settle_periods, t))
    return shown


@pytest.mark.parametrize("drifting", [False, True], ids=["waits its least", "waits longer"])
def test_the_least_wait_shows_estimates_at_a_display_pace_and_decides_the_same(monkeypatch,
                                                                              drifting):
    """Within the least wait a one-period estimate is analysed and emitted at most once per
    SHOW_INTERVAL of device time (and the first period's); from period least - 1 on, every
    one (the convergence test compares p with p - 1 from p = least). Against analysing every
    period (SHOW_INTERVAL = 0), the same periods are waited and the result is the same to the
    last bit (noise, seed 3): where the wait ends at its least, and where the one-period
    estimates are made to drift by 1 % a period up to period 15, so that it goes on to 17."""
    from instrument import analysis
    from instrument.measurement import sequence, settling

    if drifting:
        analyse = analysis.analyse_frequency

        def drifted(*args, settle_periods=0, balance=True, **kwargs):
            fd = analyse(*args, settle_periods=settle_periods, balance=balance, **kwargs)
            if balance or settle_periods > 15:
                return fd
            h = fd.result.theta4_over_theta2
            h = dataclasses.replace(h, magnitude=h.magnitude * (1 + 0.01 * settle_periods))
            return dataclasses.replace(fd, result=dataclasses.replace(
                fd.result, theta4_over_theta2=h))

        monkeypatch.setattr(analysis, "analyse_frequency", drifted)
    # 300 rad/s: 21 ms periods and a least wait of 13 of them; 3 rad/s: 2.1 s periods
    config = ProtocolConfig(excitation=ExcitationConfig(frequencies=(3.0, 300.0)))
    leasts = []
    settle = sequence.settle_excitation

    def recorded(reader, params, op, omega, k, cfg, index, least=0):
        ex = cfg.excitation
        leasts.append(min(max(ex.settle_periods, least), ex.max_settle_periods))
        return settle(reader, params, op, omega, k, cfg, index, least)

    monkeypatch.setattr(sequence, "settle_excitation", recorded)

    def run():
        events = []
        sim = SimulatedGripper(KelvinVoigt(0.01, 0.001), rng=np.random.default_rng(3))
        return run_measurement(sim, config, events.append), _shown_estimates(events)

    paced, shown = run()
    least = list(leasts)
    monkeypatch.setattr(settling, "SHOW_INTERVAL", 0.0)
    every, all_shown = run()
    assert leasts[2:] == least  # the same least waits
    assert json.dumps(paced.to_dict()) == json.dumps(every.to_dict())  # nan as nan
    assert set(shown) < set(all_shown)
    waited = [fr.settle_periods for fr in paced.per_frequency]
    assert waited == ([17, 17] if drifting else least)
    for index in (0, 1):
        periods = [p for i, p, _ in all_shown if i == index]
        assert periods == list(range(1, waited[index] + 1))  # every one, when all are shown
        mine = [(p, t) for i, p, t in shown if i == index]
        assert mine[0][0] == 1
        assert [p for p, _ in mine if p >= least[index] - 1] == list(
            range(max(least[index] - 1, 1), waited[index] + 1))
        early = [t for p, t in mine if p < least[index] - 1]
        assert all(b - a >= settling.SHOW_INTERVAL for a, b in itertools.pairwise(early))
    # the slow frequency's periods are longer than the interval: each one is shown
    assert [p for i, p, _ in shown if i == 0] == list(range(1, waited[0] + 1))
    skipped = least[1] - 2 - len([1 for i, p, _ in shown if i == 1 and p < least[1] - 1])
    assert skipped >= least[1] / 2  # most of the fast frequency's least wait is not analysed


def test_abort_stops_the_drive_and_keeps_the_data():
    sim = SimulatedGripper(KelvinVoigt(0.01, 0.001))
    frames = []
    calls = {"n": 0}

    def cancelled():
        calls["n"] += 1
        return calls["n"] > 60  # about 3 s of device time

    with pytest.raises(MeasurementAborted):
        run_measurement(sim, ProtocolConfig(), frames.append, cancelled)
    blocks = [e.block for e in frames if isinstance(e, Frames)]
    assert sum(len(b) for b in blocks) == 60 * 500
    assert sim.voltages == (0.0, 0.0)


def test_an_interlock_trip_ends_the_run_with_voltages_at_zero_and_the_data_kept():
    params = dataclasses.replace(
        DEFAULT_GRIPPER, limits=OperatingLimits(max_compression_strain=0.03)
    )
    sim = SimulatedGripper(KelvinVoigt(1e-3, 1e-3), params=params)
    frames = []
    with pytest.raises(InterlockTripped, match="compression-strain limit"):
        run_measurement(sim, ProtocolConfig(), frames.append)
    blocks = [e.block for e in frames if isinstance(e, Frames)]
    assert blocks and blocks[-1].trip is not None and blocks[-1].v2[-1] == 0.0
    assert sim.voltages == (0.0, 0.0)


def test_invalid_configuration_is_refused_before_driving():
    sim = SimulatedGripper(KelvinVoigt(0.01, 0.001))
    bad = ProtocolConfig(excitation=ExcitationConfig(amplitude=1.5))
    with pytest.raises(ValueError, match="amplitude"):
        run_measurement(sim, bad)
    assert sim.read(1).t[0] == 0.0  # nothing ran


def test_replay_with_the_same_seed_gives_the_same_result():
    def run(seed):
        sim = SimulatedGripper(KelvinVoigt(0.02, 0.002), rng=np.random.default_rng(seed))
        config = ProtocolConfig(excitation=ExcitationConfig(frequencies=(10.0,), periods=5))
        return run_measurement(sim, config)

    assert run(3) == run(3)
    assert run(3).damping.value != run(4).damping.value


def test_a_grip_torque_beyond_the_drive_limit_is_refused_before_driving():
    sim = SimulatedGripper(KelvinVoigt(0.01, 0.001))
    with pytest.raises(ValueError, match="grip.tau2 must be >= -4.8"):
        run_measurement(sim, ProtocolConfig(grip=GripConfig(tau2=-1e-3)))
    assert sim.read(1).t[0] == 0.0  # nothing ran


def test_theta4_over_tau2_matches_the_continuous_model_after_the_sampled_data_correction():
    """Zero-order hold and integrating readout delay theta4/tau2 by one sample: undone."""
    from instrument.equilibrium import operating_point_from_angles
    from instrument.linearization import coefficients, w21

    k, c = 0.5, 5e-4
    config = ProtocolConfig(excitation=ExcitationConfig(frequencies=(150.0, 600.0), periods=20))
    result = run_measurement(SimulatedGripper(KelvinVoigt(k, c), noise=None), config)
    o = result.operating_point
    op = operating_point_from_angles(DEFAULT_GRIPPER, o.theta2, o.theta4, o.tau2)
    for f in result.per_frequency:
        model = w21(coefficients(DEFAULT_GRIPPER, KelvinVoigt(k, c), op), f.omega)
        assert f.theta4_over_tau2.phase == pytest.approx(np.angle(model), abs=2e-4)
        assert f.theta4_over_tau2.magnitude == pytest.approx(abs(model), rel=2e-4)
    amp = _estimate(result, "amplitude", "damping")
    assert amp.value == pytest.approx(c, rel=0.02)
