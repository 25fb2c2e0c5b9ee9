"""Multisine excitation end to end: the simulated drive, the lock-in of every line, the session."""

import math

import numpy as np
import pytest

from instrument import analysis
from instrument.config import ExcitationConfig, NoiseConfig, ProtocolConfig
from instrument.demodulation import demodulate_lines, demodulate_many
from instrument.device import Drive
from instrument.excitation import design_multisine
from instrument.measurement import run_measurement
from instrument.params import KelvinVoigt
from instrument.simulator import SimulatedGripper

RATE = 10_000.0
TAU0 = -2e-9  # [N m]
SAMPLE = KelvinVoigt(0.01, 0.001)


def test_demodulate_lines_recovers_every_line_without_leakage():
    m = design_multisine((2.0, 5.0, 11.0, 23.0), 1.0)
    t = 3.21 + np.arange(int(round(2 * m.period * RATE))) / RATE  # two fundamental periods
    x = 0.4 + 1e-3 * (t - 4.0) + m(t)
    lines, covs = demodulate_lines(t, [x, 2 * x], m.omegas, drift=1)
    for (w, a, p), line, cov in zip(m.lines, lines, covs, strict=True):
        # a sin(w t + p) = Re(a e^{i (p - pi/2)} e^{i w t})
        expected = a * np.exp(1j * (p - math.pi / 2))
        assert abs(line[0].phasor - expected) < 1e-9 * a
        assert abs(line[1].phasor - 2 * expected) < 2e-9 * a
        assert line[0].omega == w and cov.shape == (4, 4)
    # One line alone, as demodulate_many sees it, is biased by the others: the joint fit is not.
    alone, _ = demodulate_many(t[:12345], [x[:12345]], m.omegas[0], drift=1)
    assert abs(alone[0].phasor - lines[0][0].phasor) > 1e-3


def test_demodulate_lines_covariance_is_calibrated():
    rng = np.random.default_rng(4)
    m = design_multisine((10.0, 30.0), 1e-3)
    t = np.arange(int(round(3 * m.period * RATE))) / RATE
    sigma = 1e-4
    est = []
    for _ in range(300):
        lines, covs = demodulate_lines(t, [m(t) + sigma * rng.standard_normal(t.size)],
                                       m.omegas, drift=1)
        est.append([lines[j][0].phasor for j in range(2)])
    est = np.array(est)
    for j in range(2):
        predicted = math.sqrt(covs[j][0, 0])
        assert np.std(est[:, j].real) == pytest.approx(predicted, rel=0.15)


def _gripped(drive, settle_n, n):
    g = SimulatedGripper(SAMPLE, noise=None)
    g.drive(Drive("torque", offset=TAU0, ramp=0.5))
    g.read(30_000)
    g.drive(drive)
    g.read(settle_n)
    return g.read(n)


def test_simulated_multisine_is_the_superposition_of_its_lines():
    # Noise-free: the torque's lines are the ones commanded to 1e-6, and theta4/theta2,
    # theta4/tau2 of each line are those of a single sine at its frequency (the gripper is
    # linear to that order at 20 % of the grip torque).
    m = design_multisine((10.0, 25.0, 55.0, 115.0), 0.2 * abs(TAU0))
    period_n = int(round(m.period * RATE))
    block = _gripped(Drive("torque", offset=TAU0, lines=m.lines), 5 * period_n, 2 * period_n)
    lines, _ = demodulate_lines(block.t, [block.theta2, block.theta4, block.tau2], m.omegas,
                                drift=1)
    t0 = 3.0  # the multisine started after 30 000 samples
    for (w, a, p), (x2, x4, xt) in zip(m.lines, lines, strict=True):
        expected = a * np.exp(1j * (p - w * t0 - math.pi / 2))
        assert abs(xt.phasor - expected) < 1e-6 * a
        single = _gripped(Drive("torque", offset=TAU0, amplitude=a, omega=w), 5 * period_n,
                          2 * period_n)
        (s2, s4, st), _ = demodulate_many(single.t, [single.theta2, single.theta4, single.tau2],
                                          w, drift=1)
        assert abs((x4.phasor / x2.phasor) / (s4.phasor / s2.phasor) - 1) < 1e-5
        assert abs((x4.phasor / xt.phasor) / (s4.phasor / st.phasor) - 1) < 1e-5


def test_the_drive_refuses_bad_lines():
    g = SimulatedGripper(SAMPLE, noise=None)
    with pytest.raises(ValueError, match="lines"):
        g.drive(Drive("torque", offset=TAU0, lines=((1.0, math.nan, 0.0),)))
    with pytest.raises(ValueError, match="lines"):
        g.drive(Drive("torque", offset=TAU0, lines=((1.0, 1e-10, 0.0),) * 17))


def _measure(waveform, seed, **kw):
    g = SimulatedGripper(SAMPLE, noise=NoiseConfig(1e-5), rng=np.random.default_rng(seed))
    ex = ExcitationConfig(waveform=waveform, frequencies=(10.0, 25.0, 55.0, 115.0), **kw)
    return run_measurement(g, ProtocolConfig(excitation=ex, fit_models=("kelvin-voigt",)))


def test_multisine_measurement_finds_k_and_c_and_agrees_with_the_stepped_sine():
    zs = []
    for seed in (1, 2, 3):
        r = _measure("multisine", seed, periods=2)
        assert [f.omega for f in r.per_frequency] == [10.0, 25.0, 55.0, 115.0]
        assert len(r.spectrum) == 4
        for est, truth in ((r.stiffness, SAMPLE.k), (r.damping, SAMPLE.c)):
            zs.append((est.value - truth) / est.std)
        assert math.isfinite(r.device_seconds) and r.device_seconds > 0
    assert max(abs(z) for z in zs) < 4.0
    stepped = _measure("sine", 1, periods=4)
    multi = _measure("multisine", 1, periods=2)
    diff = multi.damping.value - stepped.damping.value
    assert abs(diff) < 4 * math.hypot(multi.damping.std, stepped.damping.std)
    # The four lines at once take less device time than one after the other.
    assert multi.device_seconds < stepped.device_seconds


def test_analyse_multisine_gives_the_stepped_sine_objects():
    m = design_multisine((10.0, 25.0), 0.2 * abs(TAU0))
    period_n = int(round(m.period * RATE))
    block = _gripped(Drive("torque", offset=TAU0, lines=m.lines), 5 * period_n, 2 * period_n)
    from instrument.equilibrium import operating_point_from_angles
    from instrument.params import DEFAULT_GRIPPER

    op = operating_point_from_angles(DEFAULT_GRIPPER, float(np.mean(block.theta2)),
                                     float(np.mean(block.theta4)), TAU0)
    out = analysis.analyse_multisine(DEFAULT_GRIPPER, op, block, m.omegas, "torque", SAMPLE.k)
    assert [type(f) for f in out] == [analysis.FrequencyData] * 2
    assert out[0].balance is not None and out[1].balance is None  # one balance per block
    for f, (w, a, _) in zip(out, m.lines, strict=True):
        assert f.omega == w and f.eps == pytest.approx(a, rel=1e-6)
        assert f.result.damping_from_phase == pytest.approx(SAMPLE.c, rel=1e-3)


@pytest.mark.parametrize(("excitation", "names"), [
    ({"waveform": "multisine", "frequencies": [1.0, 1.41421356]}, "excitation.frequencies"),
    ({"waveform": "multisine", "amplitude": 1.0}, "excitation.amplitude"),
    ({"waveform": "square"}, "excitation.waveform"),
])
def test_a_bad_multisine_request_is_422_naming_the_field(tmp_path, excitation, names):
    from fastapi.testclient import TestClient

    from server.main import create_app
    from server.settings import Settings

    app = create_app(Settings(database=tmp_path / "db.sqlite3", viewer=False))
    with TestClient(app) as client:
        r = client.post("/api/sessions", json={"sample": {"k": 0.01, "c": 0.001},
                                               "protocol": {"excitation": excitation}})
        assert r.status_code == 422, r.text
        detail = r.json()["detail"]
        assert names in " | ".join(".".join(map(str, d["loc"])) + ": " + d["msg"]
                                   for d in detail), detail
        assert client.get("/api/sessions").json()["total"] == 0
        ok = client.post("/api/sessions", json={
            "sample": {"k": 0.01, "c": 0.001}, "noise": None,
            "protocol": {"excitation": {"waveform": "multisine", "frequencies": [10, 25]}}})
        assert ok.status_code in (201, 202), ok.text


def test_a_stepped_sine_of_one_period_per_frequency_completes():
    # A block rounded one sample short of its single period used to fail the lock-in.
    g = SimulatedGripper(SAMPLE, noise=NoiseConfig(1e-5), rng=np.random.default_rng(2))
    ex = ExcitationConfig(frequencies=(47.7,), periods=1)
    r = run_measurement(g, ProtocolConfig(excitation=ex, fit_models=("kelvin-voigt",)))
    assert r.per_frequency[0].omega == 47.7
    assert abs(r.damping.value - SAMPLE.c) < 5 * r.damping.std


def test_the_adaptive_multisine_probes_while_the_grip_relaxes():
    g = SimulatedGripper(KelvinVoigt(0.017, 0.0029), noise=NoiseConfig(1e-5),
                         rng=np.random.default_rng(1))
    result = run_measurement(g, ProtocolConfig(
        excitation=ExcitationConfig(waveform="multisine", periods=2),
        fit_models=("kelvin-voigt",)))
    # Grip (about 2.5 s), probe (two periods of 6 rad/s), static block (2 s), the lines: no
    # wait for the 13 s relaxation of the most viscous sample of the range.
    assert result.device_seconds < 20.0
    assert len(result.per_frequency) == 4  # the probe plans, it is not in the result
    assert abs(result.damping.value - 0.0029) < 4 * result.damping.std


def test_the_stored_config_keeps_the_multisine_and_replays_it(tmp_path):
    from fastapi.testclient import TestClient

    from server.main import create_app
    from server.settings import Settings
    from server.spec import SessionSpec

    app = create_app(Settings(database=tmp_path / "db.sqlite3", viewer=False))
    with TestClient(app) as client:
        created = client.post("/api/sessions", json={
            "sample": {"k": 0.01, "c": 0.001}, "noise": None,
            "protocol": {"excitation": {"waveform": "multisine", "frequencies": [10, 25]}}}).json()
        client.post(f"/api/sessions/{created['id']}/abort")
    stored = created["config"]
    assert stored["protocol"]["excitation"]["waveform"] == "multisine"
    assert SessionSpec.from_config(stored).protocol.excitation.waveform == "multisine"


def test_the_static_block_after_the_probe_leaves_out_the_probes_decay():
    # Switching the probe off leaves its response to decay freely; averaged, it made the
    # noise-free static k wrong by -2.6e-3, and at 1e-6 rad of readout noise the block's
    # first differences said 9.3e-12 rad^2 per sample, so the crb came out 3 times too large.
    from instrument.measurement import MeasurementRun

    def run(noise):
        gripper = SimulatedGripper(KelvinVoigt(0.01, 0.001), noise=noise,
                                   rng=np.random.default_rng(3))
        config = ProtocolConfig(excitation=ExcitationConfig(waveform="multisine"),
                                fit_models=("kelvin-voigt",))
        measurement = MeasurementRun.start(gripper, config, lambda e: None, lambda: False)
        return measurement, measurement.run()

    clean, _ = run(None)
    assert abs(clean.k_static.value - 0.01) < 1e-6 * 0.01, clean.k_static
    noisy, result = run(NoiseConfig(1e-6))
    assert noisy.grip.noise_var == pytest.approx(1e-12, rel=0.1)
    for estimate in (result.stiffness, result.damping):
        assert 0.85 < estimate.std / estimate.crb < 1.2, estimate
