"""The target-driven protocol: the stopping rule, the information-weighted design, the API."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from instrument.config import (
    ConfigError,
    ExcitationConfig,
    NoiseConfig,
    ProtocolConfig,
    TargetConfig,
)
from instrument.excitation import LINE_HARMONICS, design_multisine
from instrument.measurement import run_measurement
from instrument.measurement.target import (
    LEAST_K,
    MARGIN,
    MIN_SHARE,
    first_stage,
    floor_relative_std,
    informative_multisine,
    next_stage,
    noise_from_lines,
    quantity_variance,
)
from instrument.params import DEFAULT_GRIPPER, KelvinVoigt
from instrument.results import MeasurementResult, from_dict
from instrument.simulator import SimulatedGripper

TAU0 = -2e-9  # [N m]
PEAK = 0.2 * 2e-9  # [N m]
NOISE = 1e-5  # [rad]
RATE = 10_000.0  # [Hz]
STATIC_N = 20_000  # samples of the static block
MULTISINE = ExcitationConfig(waveform="multisine")
C_TO_1E3 = TargetConfig("damping", 1e-3, 60.0)


# -- the stopping rule -----------------------------------------------------------------------
def test_next_stage_stops_when_the_prediction_meets_the_target():
    assert next_stage(1.0, 0.9e-6, 1e-6, 0.5, 10.0) == next_stage(1.0, 1e-6, 1e-6, 0.5, 10.0)
    assert next_stage(1.0, 1e-6, 1e-6, 0.5, 10.0).periods == 0
    assert next_stage(1.0, 1e-6, 1e-6, 0.5, 10.0).reason == "met"


def test_next_stage_acquires_what_the_one_over_t_law_says_is_missing():
    # std 2x the target after 1 s: 4 s in all, times MARGIN, whole periods of 0.5 s.
    decision = next_stage(1.0, 2e-6, 1e-6, 0.5, 100.0)
    assert decision.reason == "acquire"
    assert decision.periods == math.ceil((4 * MARGIN - 1) / 0.5)
    assert next_stage(1.0, 1.0001e-6, 1e-6, 0.5, 100.0).periods == 1  # at least one period


def test_next_stage_keeps_inside_the_time_limit():
    assert next_stage(1.0, 2e-6, 1e-6, 0.5, 1.2).periods == 2  # what fits
    limit = next_stage(1.0, 2e-6, 1e-6, 0.5, 0.4)
    assert (limit.periods, limit.reason) == (0, "time limit")
    with pytest.raises(ValueError, match="predicted_std"):
        next_stage(1.0, math.nan, 1e-6, 0.5, 10.0)


def test_first_stage_is_a_pilot_of_half_the_prediction():
    assert first_stage(10.0, 0.5, 100.0).periods == math.ceil(0.5 * 10.0 * MARGIN / 0.5)
    assert first_stage(0.3, 0.5, 100.0).periods == 1  # a short prediction is acquired whole
    assert first_stage(10.0, 0.5, 2.0).periods == 4  # bounded by the time left
    assert first_stage(10.0, 0.5, 0.2).reason == "time limit"


# -- the design --------------------------------------------------------------------------------
@pytest.mark.parametrize("quantity", ["damping", "stiffness"])
def test_the_design_beats_equal_lines_and_single_lines(quantity):
    k, c = 0.017, 0.0029
    target_var = (1e-3 * (k if quantity == "stiffness" else c)) ** 2
    design = informative_multisine(DEFAULT_GRIPPER, k, c, TAU0, PEAK, quantity, target_var,
                                   NOISE, RATE, STATIC_N)
    assert design.signal.peak() == pytest.approx(PEAK, rel=1e-6)  # inside the one-sided range

    def seconds(signal):  # the data acquired for it: the need, with MARGIN, in whole periods
        v = quantity_variance(DEFAULT_GRIPPER, k, c, TAU0, signal.omegas, signal.amplitudes,
                              1.0, NOISE, RATE, STATIC_N, quantity)
        return max(1, math.ceil(v * MARGIN / target_var / signal.period - 1e-9)) * signal.period

    best = design.signal.omegas[int(np.argmax(design.signal.amplitudes))]
    equal = design_multisine([n * float(f"{best / 5:.3g}") for n in LINE_HARMONICS], PEAK)
    assert design.acquired == pytest.approx(seconds(design.signal), rel=1e-9)
    assert design.seconds == pytest.approx(design.variance_per_second / target_var, rel=1e-12)
    assert design.acquired <= seconds(equal) * 1.0001
    for omega in np.geomspace(1, 600, 9):
        assert design.acquired <= seconds(design_multisine([float(omega)], PEAK)) * 1.0001


def test_given_lines_are_kept_and_weighted_by_their_information():
    k, c, lines = 0.017, 0.0029, (5.0, 20.0, 40.0, 200.0)
    design = informative_multisine(DEFAULT_GRIPPER, k, c, TAU0, PEAK, "damping",
                                   (1e-3 * c) ** 2, NOISE, RATE, STATIC_N, lines=lines)
    assert design.signal.omegas == pytest.approx(lines)
    shares = np.square(design.signal.amplitudes) / np.sum(np.square(design.signal.amplitudes))
    assert np.all(shares >= MIN_SHARE * 0.999)
    equal = design_multisine(lines, PEAK)
    v_equal = quantity_variance(DEFAULT_GRIPPER, k, c, TAU0, equal.omegas, equal.amplitudes,
                                1.0, NOISE, RATE, STATIC_N, "damping")
    assert design.variance_per_second < 0.9 * v_equal  # the weights carry information
    assert design.signal.peak() == pytest.approx(PEAK, rel=1e-6)


def test_noise_from_lines_reads_the_lock_in_residuals():
    line = SimpleNamespace(phasors=(SimpleNamespace(noise_var=1e-10),
                                    SimpleNamespace(noise_var=3e-10), SimpleNamespace(noise_var=1)))
    assert noise_from_lines([line, line]) == pytest.approx(math.sqrt(2e-10))


def test_the_floor_scales_with_the_noise_and_the_time():
    config = ProtocolConfig(excitation=MULTISINE, target=TargetConfig("damping", 1e-3, 12.0))
    floor = floor_relative_std(DEFAULT_GRIPPER, config, 1e-5)
    longer = ProtocolConfig(excitation=MULTISINE, target=TargetConfig("damping", 1e-3, 42.0))
    assert 0 < floor < 1e-3
    assert floor_relative_std(DEFAULT_GRIPPER, config, 2e-5) == pytest.approx(2 * floor)
    assert floor_relative_std(DEFAULT_GRIPPER, longer, 1e-5) == pytest.approx(floor / 2)
    assert floor_relative_std(DEFAULT_GRIPPER, config, 0.0) == 0.0


# -- the configuration and the API -------------------------------------------------------------
@pytest.mark.parametrize(("config", "loc"), [
    (ProtocolConfig(excitation=MULTISINE, target=TargetConfig(relative_std=0.0)),
     ("target", "relative_std")),
    (ProtocolConfig(excitation=MULTISINE, target=TargetConfig(relative_std=1.0)),
     ("target", "relative_std")),
    (ProtocolConfig(excitation=MULTISINE, target=TargetConfig(relative_std=math.nan)),
     ("target", "relative_std")),
    (ProtocolConfig(excitation=MULTISINE, target=TargetConfig(quantity="mass")),
     ("target", "quantity")),
    (ProtocolConfig(excitation=MULTISINE, target=TargetConfig(time_limit=3.0)),
     ("target", "time_limit")),
    (ProtocolConfig(target=TargetConfig()), ("excitation", "waveform")),
    (ProtocolConfig(excitation=ExcitationConfig(waveform="multisine", mode="reference"),
                    target=TargetConfig()), ("excitation", "mode")),
])
def test_a_bad_target_is_refused_at_its_field(config, loc):
    with pytest.raises(ConfigError) as err:
        config.validate()
    assert err.value.loc == loc


@pytest.mark.parametrize(("target", "loc"), [
    ({"relative_std": 0}, "target.relative_std"),
    ({"relative_std": 1}, "target.relative_std"),
    ({"relative_std": 1e-7, "time_limit": 10}, "target.relative_std"),  # below the floor
    ({"time_limit": 700}, "target.time_limit"),  # above TWEEZERS_MAX_DEVICE_SECONDS
    ({"quantity": "mass"}, "target.quantity"),
])
def test_a_bad_target_request_is_422_naming_the_field(tmp_path, target, loc):
    from fastapi.testclient import TestClient

    from server.main import create_app
    from server.settings import Settings
    from server.spec import SessionSpec

    app = create_app(Settings(database=tmp_path / "db.sqlite3", viewer=False))
    body = {"sample": {"k": 0.01, "c": 0.001}, "noise": {"angle_std": 1e-5},
            "protocol": {"excitation": {"waveform": "multisine"}}}
    with TestClient(app) as client:
        r = client.post("/api/sessions", json={
            **body, "protocol": {**body["protocol"], "target": target}})
        assert r.status_code == 422, r.text
        assert any(".".join(map(str, d["loc"])).endswith(loc) for d in r.json()["detail"]), r.text
        assert client.get("/api/sessions").json()["total"] == 0
        ok = client.post("/api/sessions", json={**body, "protocol": {
            **body["protocol"], "target": {"relative_std": 1e-3, "time_limit": 30}}})
        assert ok.status_code == 201, ok.text
        client.post(f"/api/sessions/{ok.json()['id']}/abort")
    stored = SessionSpec.from_config(ok.json()["config"]).protocol.target
    assert stored == TargetConfig("damping", 1e-3, 30.0)


# -- the whole protocol ------------------------------------------------------------------------
def _run(sample, seed, target=C_TO_1E3):
    g = SimulatedGripper(sample, noise=NoiseConfig(NOISE), rng=np.random.default_rng(seed))
    return run_measurement(g, ProtocolConfig(excitation=MULTISINE, target=target,
                                             fit_models=("kelvin-voigt",)))


def test_a_target_session_reports_how_it_ended():
    result = _run(KelvinVoigt(0.017, 0.0029), 1)
    t = result.target
    assert t.met and t.reached <= 1e-3
    assert t.reached == pytest.approx(result.damping.std / result.damping.value)
    assert result.device_seconds < 20.0  # the adaptive multisine took 9.3 s for 7e-4
    assert len(result.per_frequency) == len(t.lines)
    assert from_dict(MeasurementResult, result.to_dict()).target == t  # the client reads it back


def test_a_reported_std_above_the_prediction_acquires_until_it_meets_the_target(monkeypatch):
    # A prediction the record's std belies (here the bound made 2 times too optimistic, and
    # no inefficiency believed: ETA_MAX = 1) said "met" after the pilot while the reported std
    # was about twice the target; the reported std asks for more data then.
    from instrument.measurement import sequence

    variance = sequence.quantity_variance
    monkeypatch.setattr(sequence, "quantity_variance", lambda *a: variance(*a) / 4)
    monkeypatch.setattr(sequence, "ETA_MAX", 1.0)
    result = _run(KelvinVoigt(0.002, 2e-4), 1)  # a pilot of half the need, then the rest
    t = result.target
    assert t.met and t.reached <= 1e-3 and t.stages >= 2, t
    assert t.reached == pytest.approx(result.damping.std / result.damping.value)
    assert t.predicted < 0.6 * t.reached  # the prediction stopped on was the optimistic one
    assert t.note == "the predicted std met the target"


def test_a_target_beyond_the_time_limit_stops_there_and_says_so():
    result = _run(KelvinVoigt(0.2, 0.02), 1, TargetConfig("damping", 1e-4, 12.0))
    assert not result.target.met
    assert "time limit" in result.target.note
    assert result.device_seconds <= 12.0 + 1e-9


@pytest.mark.slow
def test_target_sessions_meet_the_target_with_calibrated_z():
    # 20 seeds of the k = 0.002 N/m sample (about 1.5 s each): every session meets c to 1e-3,
    # and z of c has std in 0.6-1.45 (the 99 % range of the sample std of 20 normal z's).
    sample = KelvinVoigt(0.002, 2e-4)
    zs = []
    for seed in range(20):
        r = _run(sample, seed)
        assert r.target.met, (seed, r.target)
        zs.append((r.damping.value - sample.c) / r.damping.std)
    assert 0.6 < np.std(zs, ddof=1) < 1.45, zs
    assert abs(np.mean(zs)) < 3 / math.sqrt(20) * 1.45, zs


def test_a_time_limit_the_grip_already_reaches_ends_before_the_excitation():
    result = _run(KelvinVoigt(0.2, 0.02), 1, TargetConfig("damping", 1e-3, 5.0))
    assert (result.target.met, result.target.stages) == (False, 0)
    assert "before the excitation" in result.target.note
    assert result.damping is None and result.per_frequency == []


@pytest.mark.parametrize("residual", [0.0, math.nan])
def test_residuals_without_noise_leave_the_bound_on_the_noise_floor(monkeypatch, residual):
    # A noise-free device's lock-in residuals: exactly 0, or nan for no line; the bound is
    # computed at NOISE_FLOOR instead (cramer_rao refuses a noise <= 0).
    from instrument.measurement import sequence

    monkeypatch.setattr(sequence, "noise_from_lines", lambda fdatas: residual)
    g = SimulatedGripper(KelvinVoigt(0.017, 0.0029), noise=None, rng=np.random.default_rng(1))
    result = run_measurement(g, ProtocolConfig(excitation=MULTISINE, target=C_TO_1E3,
                                               fit_models=("kelvin-voigt",)))
    assert result.target.stages >= 1 and result.target.met, result.target
    assert math.isfinite(result.target.predicted) and result.target.predicted > 0


def test_a_creeping_grip_plays_the_target_on_the_position_drive(monkeypatch):
    # Every grip taken for creeping: jaw 2 is held in position, the target's lines play on
    # theta2's reference, and c comes out right (5 stds) with the position loop's noise model.
    from instrument import analysis

    drives = []

    class Recording(SimulatedGripper):
        def drive(self, command):
            drives.append(command)
            return super().drive(command)

    monkeypatch.setattr(analysis, "CREEP_SIGMA", -1.0)
    truth = KelvinVoigt(0.017, 0.0029)
    g = Recording(truth, noise=NoiseConfig(NOISE), rng=np.random.default_rng(1))
    result = run_measurement(g, ProtocolConfig(excitation=MULTISINE, fit_models=("kelvin-voigt",),
                                               target=TargetConfig("damping", 1e-2, 30.0)))
    first = next(i for i, d in enumerate(drives) if d.mode == "position")
    excitation = next(d for d in drives[first:] if d.lines)
    assert excitation.mode == "position"
    assert excitation.offset == pytest.approx(result.operating_point.theta2)
    assert result.target.stages >= 1 and len(result.per_frequency) == len(result.target.lines)
    assert abs(result.damping.value - truth.c) < 5 * result.damping.std, result.damping


def test_no_period_left_after_the_transient_ends_before_the_excitation(monkeypatch):
    from instrument.measurement import sequence
    from instrument.measurement.target import StageDecision

    monkeypatch.setattr(sequence, "first_stage", lambda *a: StageDecision(0, "time limit"))
    result = _run(KelvinVoigt(0.017, 0.0029), 1)
    assert (result.target.met, result.target.stages) == (False, 0)
    assert "before the excitation" in result.target.note
    assert result.target.reached == math.inf and result.per_frequency == []


def test_a_fluid_whose_grip_holds_no_force_is_designed_at_the_least_k(monkeypatch):
    # A Maxwell fluid relaxes to no force: its static k is about 0 (here of either sign), where
    # the design's linearized model has no bound; it is designed at LEAST_K and measured.
    from instrument.measurement import sequence
    from instrument.samples import Maxwell

    static, designed_at = [], []
    grip, design = sequence.analysis.analyse_grip, sequence.informative_multisine

    def spy_grip(*args, **kwargs):
        out = grip(*args, **kwargs)
        static.append(out[0].value)
        return out

    def spy_design(params, k, *args, **kwargs):
        designed_at.append(k)
        return design(params, k, *args, **kwargs)

    monkeypatch.setattr(sequence.analysis, "analyse_grip", spy_grip)
    monkeypatch.setattr(sequence, "informative_multisine", spy_design)
    g = SimulatedGripper(Maxwell(0.1, 1e-3), noise=NoiseConfig(NOISE), rng=np.random.default_rng(1))
    result = run_measurement(g, ProtocolConfig(excitation=MULTISINE, fit_models=("kelvin-voigt",),
                                               target=TargetConfig("damping", 1e-2, 30.0)))
    assert len(static) == 1 and static[0] < LEAST_K, static  # no static stiffness (seed 1: < 0)
    assert designed_at == [LEAST_K]
    assert result.target.met and result.target.stages >= 1, result.target
    assert len(result.per_frequency) == len(result.target.lines) >= 1


def test_a_design_that_fails_ends_before_the_excitation_and_says_why(monkeypatch):
    from instrument.measurement import sequence

    def no_design(*args, **kwargs):
        raise ValueError("no frequency of the adaptive range gives information")

    monkeypatch.setattr(sequence, "informative_multisine", no_design)
    result = _run(KelvinVoigt(0.017, 0.0029), 1)
    assert (result.target.met, result.target.stages) == (False, 0)
    assert "no excitation could be designed" in result.target.note
    assert "no frequency of the adaptive range" in result.target.note
    assert result.stiffness is not None and result.per_frequency == []


@pytest.mark.parametrize("k", [0.0, -1e-3, math.nan])
def test_a_static_k_not_positive_ends_a_stiffness_target_before_the_excitation(monkeypatch, k):
    import dataclasses

    from instrument import analysis

    grip = analysis.analyse_grip

    def no_stiffness(*args, **kwargs):
        k_static, op, fit = grip(*args, **kwargs)
        return dataclasses.replace(k_static, value=k), op, fit

    monkeypatch.setattr(analysis, "analyse_grip", no_stiffness)
    result = _run(KelvinVoigt(0.017, 0.0029), 1, TargetConfig("stiffness", 1e-3, 30.0))
    assert (result.target.met, result.target.stages) == (False, 0)
    assert "not a positive value" in result.target.note
    if not k < 0:  # std / |0| and a nan k: no relative std reached
        assert result.target.reached == math.inf


def test_a_target_over_the_sample_limit_is_refused_at_its_time_limit():
    from server.spec import SessionLimits, check_limits

    protocol = ProtocolConfig(excitation=MULTISINE, target=TargetConfig("damping", 1e-3, 60.0))
    with pytest.raises(ConfigError) as err:  # 60 s at 10 kHz: 600 000 samples
        check_limits(protocol, SessionLimits(max_samples=500_000))
    assert err.value.loc == ("protocol", "target", "time_limit")
    check_limits(protocol, SessionLimits(max_samples=700_000))


def test_the_target_schema_states_its_bounds():
    from server.schemas.requests import TargetIn

    props = TargetIn.model_json_schema()["properties"]
    assert (props["relative_std"]["exclusiveMinimum"], props["relative_std"]["exclusiveMaximum"]) \
        == (0, 1)
    assert props["time_limit"]["exclusiveMinimum"] == 0
