"""The uncertainty budget: tolerances, sensitivities by re-analysis, Monte Carlo, readout modes."""

import dataclasses
import math

import numpy as np
import pytest

import instrument.measurement.sequence as sequence
from instrument import uncertainty as U
from instrument.calibration import rotor_response
from instrument.config import ExcitationConfig, ProtocolConfig
from instrument.inversion import response
from instrument.measurement import run_measurement
from instrument.params import DEFAULT_GRIPPER, CalibrationUncertainty, KelvinVoigt, Tolerances
from instrument.readout import INSTANTANEOUS, INTEGRATING, ReadoutConventions, sampled_data_factor
from instrument.simulator import SimulatedGripper

K, C = 0.01, 0.001
QUICK = ProtocolConfig(excitation=ExcitationConfig(frequencies=(10.0, 40.0, 160.0), periods=4,
                                                   settle_periods=2))


@pytest.fixture(scope="module")
def recorded():
    """A quick measurement with its final result and the data the budget re-analyses."""
    grabbed = {}
    original = sequence.with_budget

    def grab(result, rec, inputs):
        grabbed["rec"], grabbed["inputs"] = rec, list(inputs)
        return original(result, rec, inputs)

    sequence.with_budget = grab
    try:
        gripper = SimulatedGripper(KelvinVoigt(K, C), rng=np.random.default_rng(4))
        result = run_measurement(gripper, QUICK)
    finally:
        sequence.with_budget = original
    return result, grabbed["rec"], grabbed["inputs"]


# --------------------------------------------------------------------------- tolerances


@pytest.mark.parametrize("name", ["hinge_width", "comb_gap", "theta_hat", "inertia_fabrication"])
@pytest.mark.parametrize("bad", [0.0, -1e-7, math.nan, math.inf])
def test_a_tolerance_that_is_not_positive_is_refused_by_name(name, bad):
    with pytest.raises(ValueError, match=f"Tolerances.{name} must be a finite number > 0"):
        Tolerances(**{name: bad})


def test_hinge_tolerance_follows_the_cube_of_its_width():
    tol = Tolerances()
    # 0.1 um on 5 um is 2 % in width, 6 % in stiffness (with the radius' 0.16 % beside it)
    assert tol.hinge_stiffness_rel == pytest.approx(math.hypot(0.06, 0.1 / 62.5), rel=1e-12)
    assert Tolerances().theta_hat == pytest.approx(0.005 / math.sqrt(3))  # half a last digit


def test_calibration_uncertainty_refuses_a_zero_std():
    with pytest.raises(ValueError, match="inertia_std"):
        CalibrationUncertainty(1e-9, 1e-15, 1e-15, 0.0)


# --------------------------------------------------------------------------- the budget


def test_reanalysis_with_shared_orbits_is_the_reanalysis_without(recorded):
    _, rec, inputs = recorded
    orbits = U._Orbits.of(rec)
    for item in inputs[:4]:
        moved = item.shift(rec.params, item.u)
        a = U.reanalyse(rec, moved, models=False)
        b = U.reanalyse(rec, moved, models=False, orbits=orbits)
        assert U._values(a) == U._values(b)


def test_a_reanalysis_without_the_fits_has_the_same_values_and_no_spectrum_stds(recorded):
    """The budget's re-analyses (models=False) skip stds, not values: the spectrum's stds are
    nan, the estimates' leave out the grip angles' and k's propagation (never larger), and
    the best k and c are read by their method (whose value is the best one's)."""
    _, rec, inputs = recorded
    moved = inputs[0].shift(rec.params, inputs[0].u)
    short, full = U.reanalyse(rec, moved, models=False), U.reanalyse(rec, moved)
    assert [(p.omega, p.storage, p.loss, p.tan_delta) for p in short.spectrum] == \
        [(p.omega, p.storage, p.loss, p.tan_delta) for p in full.spectrum]
    assert all(math.isnan(p.storage_std) and math.isnan(p.loss_std) for p in short.spectrum)
    assert all(p.storage_std > 0 and p.loss_std > 0 for p in full.spectrum)
    for a, b in zip(short.estimates, full.estimates, strict=True):
        assert (a.quantity, a.method, a.value) == (b.quantity, b.method, b.value)
        assert a.std <= b.std
    direct = [(a.std, b.std) for a, b in zip(short.estimates, full.estimates, strict=True)
              if a.method == "direct"]
    assert direct and all(a < b for a, b in direct)  # the grip angles' part is left out
    values = U._values(short)
    for best in (full.stiffness, full.damping):
        assert values[U._key(best)] == best.value


def _own_difference(rec, item):
    """d output / d input by the input's own central difference over +-u (the re-analyses
    holding the measurement's linearization error, as the budget's do)."""
    held = U.held_shift(rec)
    plus = U._values(U.reanalyse(rec, item.shift(rec.params, item.u), models=False,
                                 h_shift=held))
    minus = U._values(U.reanalyse(rec, item.shift(rec.params, -item.u), models=False,
                                  h_shift=held))
    return {key: (plus[key] - minus[key]) / (2 * item.u) for key in plus}


def test_inputs_that_move_one_parameter_share_its_difference_by_the_chain_rule(recorded):
    """k2's digits, the hinge's width and radius move k2 alone: one central difference (over
    the smallest change) serves the three; each input's own difference agrees with it to the
    finite difference's second-order error, and an input moving several parameters (the
    calibrated inertia, which scales J, k2, c2 and K_T) keeps its own."""
    _, rec, inputs = recorded
    moved = [U._moved(rec.params, item) for item in inputs]
    assert all(m is not None for m in moved)  # a device known by its drawing: one each
    groups = {}
    for i, m in enumerate(moved):
        groups.setdefault(m[0], []).append(i)
    assert [inputs[i].source for i in groups["hinge_stiffness"]] == [
        "hinge_stiffness (Table 1 digits)", "hinge width b (DRIE)", "hinge radius r_b"]
    assert len(groups) == 8  # 14 inputs, 8 parameters: 16 re-analyses
    sens = U.sensitivities(rec, inputs)
    for members in groups.values():
        lead = min(members, key=lambda i: moved[i][2])
        assert sens[lead] == _own_difference(rec, inputs[lead])
        for i in members:
            ratio = moved[i][1] / moved[lead][1]
            assert sens[i] == {key: v * ratio for key, v in sens[lead].items()}
            own = _own_difference(rec, inputs[i])
            # the direct fit's k and c are close to linear over the inputs' u; every output
            # (the amplitude and phase c and the spectrum too) within 1 %
            for key in ("stiffness:static", "stiffness:direct", "damping:direct"):
                assert sens[i][key] == pytest.approx(own[key], rel=1e-6)
            for key, value in own.items():
                if math.isfinite(value) and abs(value) > 0:
                    assert sens[i][key] == pytest.approx(value, rel=1e-2), (inputs[i].source, key)
    scaled = U.calibrated_inputs(rec.params, CalibrationUncertainty(
        hinge_stiffness_std=1e-9, damping_std=1e-15, torque_constant_std=1e-12, inertia_std=1e-18))
    inertia = next(item for item in scaled if item.source.startswith("inertia"))
    assert U._moved(rec.params, inertia) is None  # several parameters: its own difference


def test_a_balance_moved_by_the_hinges_alone_is_its_full_re_evaluation(recorded):
    """_rebalance keeps A and B when the four-bar's geometry is unchanged: the same balance
    as evaluating every term again on the orbit."""
    _, rec, inputs = recorded
    fd = next(f for f in rec.per_frequency if f.balance is not None)
    orbit = U._orbit(fd)
    hinge = [i for i in inputs if U._geometry(i.shift(rec.params, i.u)) == U._geometry(rec.params)]
    assert len(hinge) >= 8  # inertia, hinge stiffness, damping, torque constant
    for item in hinge:
        moved = item.shift(rec.params, item.u)
        fast = U._rebalance(fd, rec.params, moved, orbit)
        a0, b0, r0 = U.balance_terms(rec.params, *orbit)
        a1, b1, r1 = U.balance_terms(moved, *orbit)
        assert (fast.A, fast.B) == (fd.balance.A + a1 - a0, fd.balance.B + b1 - b0)
        assert fast.R == fd.balance.R + r1 - r0


def test_reanalysis_with_the_same_parameters_reproduces_the_result(recorded):
    result, rec, _ = recorded
    again = U.reanalyse(rec, rec.params)
    assert again.stiffness.value == pytest.approx(result.stiffness.value, rel=1e-12)
    assert again.damping.value == pytest.approx(result.damping.value, rel=1e-12)
    assert [p.storage for p in again.spectrum] == pytest.approx(
        [p.storage for p in result.spectrum], rel=1e-12)


def test_every_estimate_carries_its_budget(recorded):
    result, _, inputs = recorded
    assert len(inputs) == len(U.tolerance_inputs(DEFAULT_GRIPPER))
    for est in [result.stiffness, result.damping, *result.estimates]:
        if not est.resolved:
            continue
        assert len(est.budget) == len(inputs)
        total = math.sqrt(sum(e.contribution**2 for e in est.budget))
        assert est.calibration_std == pytest.approx(total, rel=1e-12)
        assert est.combined_std == pytest.approx(math.hypot(est.std, est.calibration_std))
        contributions = [e.contribution for e in est.budget]
        assert contributions == sorted(contributions, reverse=True)
    # k is proportional to k4 (Eq. 18): the hinge width's 6 % leads k's budget
    top = result.stiffness.budget[0]
    assert top.source.startswith("hinge width")
    assert top.contribution == pytest.approx(0.06 * result.stiffness.value, rel=0.02)
    for point in result.spectrum:  # at least the hinge's scale; where c omega >> k the
        # geometry's digits rotate some of K'' into K' as well
        assert point.storage_calibration_std >= 0.059 * point.storage
        if point.omega * C < K:
            assert point.storage_calibration_std == pytest.approx(0.06 * point.storage, rel=0.05)
    kv = next(m for m in result.models if m.model == "kelvin-voigt")
    assert kv.parameters["k"].calibration_std == pytest.approx(
        result.stiffness.calibration_std, rel=0.02)


def test_model_parameters_follow_a_refit_of_the_moved_spectrum(recorded):
    """The linearized propagation into the fitted parameters equals refitting (to 1 %)."""
    result, rec, inputs = recorded
    item = next(i for i in inputs if i.source.startswith("hinge width"))
    sens = U.sensitivities(rec, [item])
    kv = next(m for m in result.models if m.model == "kelvin-voigt")
    linear = U.model_sensitivities(result, rec, kv, sens)
    moved = [next(m for m in U.reanalyse(rec, item.shift(rec.params, s * item.u)).models
                  if m.model == "kelvin-voigt") for s in (1, -1)]
    for name in ("k", "c"):
        refit = (moved[0].parameters[name].value - moved[1].parameters[name].value) / (2 * item.u)
        assert linear[name][0] == pytest.approx(refit, rel=1e-2)


def _draw(rng, inputs, params):
    """One Monte Carlo draw of every input (rectangular for Table 1's digits)."""
    p = params
    for item in inputs:
        if "digits" in item.source:
            half = math.sqrt(3) * item.u
            delta = rng.uniform(-half, half)
        else:
            delta = rng.normal(0.0, item.u)
        p = item.shift(p, delta)
    return p


def test_linear_propagation_agrees_with_monte_carlo(recorded):
    """Draw the gripper's parameters, re-analyse the same data, compare the spread (GUM S1)."""
    result, rec, inputs = recorded
    rng = np.random.default_rng(11)
    draws = 300
    k, c = [], []
    for _ in range(draws):
        res = U.reanalyse(rec, _draw(rng, inputs, rec.params), models=False)
        k.append(res.stiffness.value)
        c.append(res.damping.value)
    # the std of a std from 300 draws is 4 %: 15 % is a generous margin, a missing input is not
    assert np.std(k, ddof=1) == pytest.approx(result.stiffness.calibration_std, rel=0.15)
    assert np.std(c, ddof=1) == pytest.approx(result.damping.calibration_std, rel=0.15)
    assert np.mean(k) == pytest.approx(result.stiffness.value, abs=0.2 * np.std(k))


def test_calibrated_inputs_scale_with_the_inertia():
    cal = CalibrationUncertainty(1e-12, 1e-17, 1e-17, 3e-17)
    inputs = U.calibrated_inputs(DEFAULT_GRIPPER, cal)
    scale = next(i for i in inputs if i.source.startswith("inertia"))
    moved = scale.shift(DEFAULT_GRIPPER, 0.01 * DEFAULT_GRIPPER.inertia)
    for name in ("inertia", "hinge_stiffness", "hinge_damping"):
        assert getattr(moved, name) == pytest.approx(1.01 * getattr(DEFAULT_GRIPPER, name))
    assert moved.comb.torque_constant == pytest.approx(1.01 * DEFAULT_GRIPPER.comb.torque_constant)


# --------------------------------------------------------------------------- readout


@pytest.mark.parametrize("readout", [INTEGRATING, INSTANTANEOUS,
                                     ReadoutConventions("integrating", latency=3e-5)])
def test_sampled_data_factor_is_the_exact_sampled_response_of_a_slow_plant(readout):
    """For a plant slow next to the loop, the exact sampled response is W(i w) times the
    factor (aliasing is negligible); the factor is the device's convention, not a guess."""
    a, b, q, dt = 2000.0**2, 40.0, 1e8, 1e-4
    for w in (50.0, 300.0, 1000.0):
        exact = complex(rotor_response([w], a, b, q, dt, readout)[0])
        continuous = q / (a - w * w + 1j * b * w)
        factor = sampled_data_factor(w, dt, readout)
        assert exact / continuous == pytest.approx(factor, abs=2e-3 * abs(factor))
    x = 0.5 * 1000.0 * dt
    assert sampled_data_factor(1000.0, dt, INSTANTANEOUS) != pytest.approx(
        sampled_data_factor(1000.0, dt, INTEGRATING), abs=0.5 * x)


def test_readout_conventions_are_validated():
    with pytest.raises(ValueError, match="sampling"):
        ReadoutConventions("averaged")
    with pytest.raises(ValueError, match="latency"):
        ReadoutConventions(latency=-1e-6)


@pytest.mark.parametrize("readout", ["integrating", "instantaneous"])
def test_the_recorded_theta4_over_tau2_is_corrected_for_either_readout(readout):
    """Noise-free: W21 after the correction is the continuous one, phase within 5 % of the
    sampled-data lag the other convention would leave."""
    omega = 600.0
    gripper = SimulatedGripper(KelvinVoigt(K, C), noise=None, readout=readout)
    assert gripper.info.readout.sampling == readout
    config = ProtocolConfig(excitation=ExcitationConfig(frequencies=(omega,), periods=20,
                                                        settle_periods=5))
    result = run_measurement(gripper, config)
    measured = result.per_frequency[0].theta4_over_tau2
    model = complex(response(DEFAULT_GRIPPER, result.operating_point, K, omega, C))
    lag = 0.5 * omega / gripper.info.rate_hz  # what one sample interval's convention moves
    assert abs(measured.phase - math.atan2(model.imag, model.real)) < 0.05 * lag
    assert measured.magnitude == pytest.approx(abs(model), rel=1e-3)


def test_a_device_without_a_budget_input_cannot_be_built():
    with pytest.raises(ValueError, match="u must be a finite number > 0"):
        U.Input("x", 1.0, 0.0, "1", lambda p, d: p)


def test_with_budget_leaves_the_values_alone(recorded):
    result, rec, inputs = recorded
    bare = dataclasses.replace(result, stiffness=dataclasses.replace(result.stiffness, budget=[]))
    again = U.with_budget(bare, rec, inputs[:2])
    assert again.stiffness.value == result.stiffness.value
    assert len(again.stiffness.budget) == 2


def test_a_devices_inputs_are_kept_and_an_unhashable_info_still_gets_them():
    """device_inputs gives the same inputs (the same objects) for the same device info, so
    what the budget derives from them is kept; an info that cannot be hashed gets equal ones."""
    from instrument.simulator import SimulatedGripper

    info = SimulatedGripper(KelvinVoigt(0.01, 1e-3)).info
    first = U.device_inputs(info)
    assert U.device_inputs(info) is first and len(first) == len(U.tolerance_inputs(info.params))

    class Unhashable:
        __hash__ = None

        def __init__(self, base):
            for f in dataclasses.fields(base):
                setattr(self, f.name, getattr(base, f.name))

    again = U.device_inputs(Unhashable(info))
    assert [(i.source, i.value, i.u) for i in again] == [(i.source, i.value, i.u) for i in first]


def test_an_input_whose_shift_cannot_be_hashed_still_gets_its_sensitivity_path():
    """_moved keeps what it derives by (params, input); an input whose shift is an unhashable
    callable is worked out without the store, to the same answer as a hashable twin."""

    class Shift:  # a callable that is not hashable
        __hash__ = None

        def __call__(self, p, d):
            return dataclasses.replace(p, hinge_stiffness=p.hinge_stiffness + d)

    params = DEFAULT_GRIPPER
    odd = U.Input("k2 (unhashable shift)", params.hinge_stiffness, 1e-9, "N m/rad", Shift())
    twin = U.Input("k2", params.hinge_stiffness, 1e-9, "N m/rad",
                   lambda p, d: dataclasses.replace(p, hinge_stiffness=p.hinge_stiffness + d))
    assert U._moved(params, odd) == U._moved(params, twin)
    assert U._moved(params, twin)[0] == "hinge_stiffness"


def test_the_torque_constants_sensitivities_from_the_amplitude_fit_alone_are_the_full_ones(
        recorded):
    """With the measured c to start at, the torque constant's inputs are propagated by the
    amplitude fit alone (K_T reaches the analysis only through |W21|): the same
    sensitivities as the full re-analyses, which search the fits' grids, within 1e-6 of
    the amplitude c's (the two fits' convergence), and exactly 0 for every other output."""
    result, rec, inputs = recorded
    starts = U._joint_starts(result)
    assert "amplitude" in starts
    fast = U.sensitivities(rec, inputs, starts)
    full = U.sensitivities(rec, inputs)  # no starts: every group re-analysed whole
    torque = [i for i, item in enumerate(inputs)
              if (U._moved(rec.params, item) or ("",))[0] == U.TORQUE_CONSTANT]
    assert len(torque) == 2  # the comb gap and Eq. 16's model
    for i in torque:
        assert fast[i].keys() == full[i].keys()
        assert fast[i]["damping:amplitude"] == pytest.approx(full[i]["damping:amplitude"],
                                                             rel=1e-6)
        assert fast[i]["damping:amplitude"] != 0
        assert all(v == 0 for k, v in full[i].items() if k != "damping:amplitude")
        assert all(v == 0 for k, v in fast[i].items() if k != "damping:amplitude")
    for i in set(range(len(inputs))) - set(torque):  # the rest: the same re-analyses
        assert fast[i].keys() == full[i].keys()


def test_holding_the_measurements_linearisation_error_gives_the_budget_of_re_estimating_it(
        recorded, monkeypatch):
    """The re-analyses hold the measurement's linearization error of H (its change with the
    device's parameters is of second order): against estimating it anew in each, every
    calibration std within 1e-5 and every budget entry above 1e-3 of its total within 2e-3."""
    result, rec, inputs = recorded
    held = U.held_shift(rec)
    assert held is not None and np.all(np.isfinite(held)) and np.all(held != 0)
    # held at the recorded parameters, a values-only re-analysis is the measurement itself
    mine, measured = U._values(U.reanalyse(rec, rec.params, models=False, h_shift=held)), \
        U._values(result)
    for key in ("stiffness:direct", "damping:direct", "damping:amplitude", "damping:phase"):
        assert mine[key] == pytest.approx(measured[key], rel=1e-12), key
    flipped = U._values(U.reanalyse(rec, rec.params, models=False, h_shift=-held))
    assert flipped["damping:direct"] != pytest.approx(measured["damping:direct"], rel=1e-7)
    fast = U.with_budget(result, rec, inputs)
    monkeypatch.setattr(U, "held_shift", lambda rec: None)  # each re-analysis estimates its own
    anew = U.with_budget(result, rec, inputs)
    checked = 0
    for a, b in zip(fast.estimates, anew.estimates, strict=True):
        if not (b.calibration_std and math.isfinite(b.calibration_std)):
            continue
        assert a.calibration_std == pytest.approx(b.calibration_std, rel=1e-5), a
        for x, y in zip(a.budget, b.budget, strict=True):
            if y.contribution > 1e-3 * b.calibration_std:
                assert x.contribution == pytest.approx(y.contribution, rel=2e-3), (a, x)
                checked += 1
    assert checked >= 10


@pytest.mark.parametrize("bad", [np.zeros(2), np.full(3, np.nan), 1e-6])
def test_a_held_shift_that_is_not_one_finite_number_per_frequency_is_refused(recorded, bad):
    _, rec, _ = recorded
    assert len(rec.per_frequency) == 3
    with pytest.raises(ValueError, match="h_shift must be 3 finite complex numbers"):
        U.reanalyse(rec, rec.params, models=False, h_shift=bad)
