"""Model fits to a complex-stiffness spectrum: exact recovery, calibrated stds, selection."""

import math

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.stats import chi2 as chi2_dist

from instrument import fitting as F
from instrument import samples as S
from instrument.fitting import (
    BIC_MARGIN,
    FIT_MODELS,
    REJECT_P,
    MeasuredSpectrum,
    fit_model,
    fit_models,
)

OMEGA = np.logspace(0, 3, 19)  # three decades, six points a decade [rad/s]
REL_NOISE = 0.01  # std of K' and K'' relative to |K*|
RHO = 0.3  # correlation of the K' and K'' errors

# corners (1/tau) and springpot exponents inside the band: every model distinguishable here
TRUTHS = [
    S.KelvinVoigt(0.01, 1e-4),
    S.Maxwell(0.01, 1e-4),
    S.Zener(0.008, 0.012, 6e-5),
    S.GeneralizedMaxwell(0.005, 0.0, [(0.01, 1e-4), (0.01, 1e-2)]),
    S.FractionalKelvinVoigt(0.01, 1e-3, 0.3),
    S.PowerLaw(0.01, 0.2, 1.0),
]


def _cov(k):
    sig = REL_NOISE * np.abs(k)
    return np.array([[[s**2, RHO * s**2], [RHO * s**2, s**2]] for s in sig])


def _spectrum(truth, rng=None, omega=OMEGA):
    k = truth.complex_stiffness(omega)
    cov = _cov(k)
    k_eq = truth.equilibrium_stiffness
    static = (k_eq, REL_NOISE * k_eq) if k_eq else None
    if rng is not None:
        e = np.array([rng.multivariate_normal([0.0, 0.0], c) for c in cov])
        k = k + e[:, 0] + 1j * e[:, 1]
        if static:
            static = (static[0] + rng.normal() * static[1], static[1])
    return MeasuredSpectrum(omega, k.real, k.imag, cov, static)


def _true_values(truth):
    values = truth.values()
    return {n: values[n] for n in values if not (truth.name == "generalized-maxwell" and n == "c")}


@pytest.mark.parametrize("truth", TRUTHS, ids=lambda m: m.name)
def test_exact_spectrum_gives_true_parameters_and_model(truth):
    fits = fit_models(_spectrum(truth))
    assert fits.selected_model == truth.name
    best = fits[truth.name]
    assert best.selected and best.chi2 < 1e-12
    for name, true in _true_values(truth).items():
        assert best.value(name) == pytest.approx(true, rel=1e-6), name
        assert best.std(name) > 0 or name in best.fixed
    assert sum(f.selected for f in fits.fits) == 1
    np.testing.assert_allclose(best.sample.complex_stiffness(OMEGA),
                               truth.complex_stiffness(OMEGA), rtol=1e-7)


def test_generalized_maxwell_with_a_dashpot():
    truth = S.GeneralizedMaxwell(0.005, 2e-6, [(0.01, 1e-4), (0.01, 1e-2)])
    fit = fit_model(_spectrum(truth), "generalized-maxwell", gm_dashpot=True)
    for name, true in truth.values().items():
        assert fit.value(name) == pytest.approx(true, rel=1e-6), name


def test_chi2_dof_pvalue_aic_bic():
    sp = _spectrum(S.Zener(0.008, 0.012, 6e-5), np.random.default_rng(3))
    fit = fit_model(sp, "zener")
    n = 2 * OMEGA.size + 1
    assert fit.dof == n - 3
    assert fit.p_value == pytest.approx(chi2_dist.sf(fit.chi2, fit.dof), rel=1e-12)
    assert fit.aic == pytest.approx(fit.chi2 + 6)
    assert fit.bic == pytest.approx(fit.chi2 + 3 * math.log(n))
    # the residuals recomputed independently give the same chi2
    k = fit.sample.complex_stiffness(sp.omega) - sp.values
    r = np.stack([k.real, k.imag], axis=1)
    chi2 = sum(float(v @ np.linalg.solve(c, v)) for v, c in zip(r, sp.cov, strict=True))
    chi2 += ((fit.sample.equilibrium_stiffness - sp.static[0]) / sp.static[1]) ** 2
    assert fit.chi2 == pytest.approx(chi2, rel=1e-9)
    corr = fit.correlation
    assert corr.shape == (3, 3) and np.allclose(corr, corr.T) and np.allclose(np.diag(corr), 1)
    assert np.all(np.abs(corr) <= 1 + 1e-12)


def test_kelvin_voigt_rejected_in_words():
    sp = _spectrum(S.PowerLaw(0.01, 0.2, 1.0), np.random.default_rng(1))
    fits = fit_models(sp)
    kv = fits["kelvin-voigt"]
    assert kv.rejected and not kv.selected
    # K' of the selected power law rises (1000)^0.2 - 1 = 299 % over three decades
    assert "Kelvin–Voigt rejected, p < 1e-300: K′ rises by a factor 4 over the band" in fits.summary
    sp = _spectrum(S.FractionalKelvinVoigt(0.01, 3e-4, 0.3), np.random.default_rng(1),
                   omega=np.logspace(1, 2, 6))
    fits = fit_models(sp, ["kelvin-voigt", "fractional-kelvin-voigt"])
    expected = float(fits.selected.sample.storage(100.0) / fits.selected.sample.storage(10.0)) - 1
    assert f"K′ rises {expected * 100:.0f} % over the band" in fits.summary
    assert fits["kelvin-voigt"].p_value < REJECT_P


def test_kelvin_voigt_consistent():
    fits = fit_models(_spectrum(S.KelvinVoigt(0.01, 1e-4), np.random.default_rng(2)))
    assert fits.selected_model == "kelvin-voigt"
    assert "Kelvin–Voigt consistent with the spectrum" in fits.summary


def test_every_model_rejected_selects_none():
    # a spectrum no model describes: K' oscillating across the band
    omega = np.logspace(0, 3, 19)
    k = 0.01 * (1 + 0.5 * np.sin(3 * np.log(omega))) + 1j * 1e-4 * omega
    sp = MeasuredSpectrum(omega, k.real, k.imag, _cov(k))
    fits = fit_models(sp)
    assert fits.selected_model is None and fits.selected is None
    assert "every model rejected" in fits.summary


def test_parsimony_margin():
    # a richer model whose BIC is lower by less than the margin does not replace a simpler one
    found = 0
    for seed in range(40):
        sp = _spectrum(S.KelvinVoigt(0.01, 1e-4), np.random.default_rng(seed))
        fits = fit_models(sp, ["kelvin-voigt", "fractional-kelvin-voigt"])
        kv, fkv = fits["kelvin-voigt"], fits["fractional-kelvin-voigt"]
        if kv.bic - BIC_MARGIN <= fkv.bic < kv.bic:
            found += 1
            assert fits.selected_model == "kelvin-voigt"
        elif fkv.bic < kv.bic - BIC_MARGIN:
            assert fits.selected_model == "fractional-kelvin-voigt"
    assert found >= 1


def test_more_parameters_than_data_are_skipped():
    sp = _spectrum(S.Zener(0.008, 0.012, 6e-5), omega=np.array([10.0]))
    fits = fit_models(sp)
    assert "generalized-maxwell" in fits.skipped
    assert {f.model for f in fits.fits} == set(FIT_MODELS) - {"generalized-maxwell"}


@pytest.mark.parametrize("kwargs, match", [
    (dict(omega=[1.0, -2.0]), "omega"),
    (dict(storage=[1.0]), "storage"),
    (dict(loss=[1.0, math.nan]), "loss"),
    (dict(cov=np.zeros((2, 2, 2))), "cov"),
    (dict(cov=np.array([[[1, 2], [2, 1]]] * 2)), "cov"),
    (dict(static=(0.01, 0.0)), "static"),
    (dict(omega=np.ones(2000), storage=np.ones(2000), loss=np.ones(2000),
          cov=np.tile(np.eye(2), (2000, 1, 1))), "omega"),
])
def test_bad_spectrum(kwargs, match):
    base = dict(omega=[1.0, 2.0], storage=[1.0, 1.0], loss=[0.1, 0.2],
                cov=np.tile(np.eye(2), (2, 1, 1)), static=None)
    with pytest.raises(ValueError, match=match):
        MeasuredSpectrum(**{**base, **kwargs})


def test_bad_model_names():
    sp = _spectrum(S.KelvinVoigt(0.01, 1e-4))
    with pytest.raises(ValueError, match="models"):
        fit_models(sp, ["kelvin"])
    with pytest.raises(ValueError, match="models"):
        fit_models(sp, [])
    with pytest.raises(ValueError, match="gm_arms"):
        fit_model(sp, "generalized-maxwell", gm_arms=9)


@pytest.mark.slow
@pytest.mark.parametrize("truth", TRUTHS, ids=lambda m: m.name)
def test_parameter_z_scores_are_calibrated(truth):
    """Over 100 seeds the z-scores (estimate - truth) / std have std in [0.8, 1.25]."""
    z = []
    for seed in range(100):
        fit = fit_model(_spectrum(truth, np.random.default_rng(seed)), truth.name)
        true = _true_values(truth)
        z.append([(fit.value(n) - true[n]) / fit.std(n) for n in fit.names])
    z = np.array(z)
    assert np.all(z.std(axis=0) > 0.8) and np.all(z.std(axis=0) < 1.25), z.std(axis=0)
    assert np.all(np.abs(z.mean(axis=0)) < 0.35), z.mean(axis=0)


@pytest.mark.slow
@pytest.mark.parametrize("truth", TRUTHS, ids=lambda m: m.name)
def test_true_model_selected_in_95_percent(truth):
    """Over 30 seeds at 1 % noise the true model is selected at least 95 % of the time."""
    chosen = [fit_models(_spectrum(truth, np.random.default_rng(1000 + s))).selected_model
              for s in range(30)]
    assert chosen.count(truth.name) >= 0.95 * len(chosen), chosen


@pytest.mark.parametrize("model", FIT_MODELS)
def test_the_compiled_model_is_the_sample_models_own(model):
    """The fits' compiled K* and equilibrium stiffness (``_Spec.kstar``) against the sample
    model the spec builds (its complex_stiffness, equilibrium_stiffness or 0), at 50 random
    parameter sets over 12 decades a parameter and 3e-2..3e4 rad/s: within 1e-13 of |K*|
    (the generalized Maxwell with one to four arms, with and without its dashpot); parameters
    outside the ranges are left to the model class (``_plain``)."""
    rng = np.random.default_rng(9)
    w = np.logspace(-1.5, 4.5, 25)
    shapes = [(2, False)] if model != "generalized-maxwell" else [
        (n, dash) for n in (1, 2, 3, 4) for dash in (False, True)]
    for arms, dashpot in shapes:
        spec = F._spec(model, gm_arms=arms, gm_dashpot=dashpot, omega0=2.0)
        for _ in range(50):
            p = np.array([rng.uniform(0.02, 0.98) if kd == "a" else 10 ** rng.uniform(-8, 4)
                          for kd in spec.kinds])
            assert F._plain(p, spec.kinds)
            got, k_eq = spec.kstar(w, p)
            built = spec.build(p)
            ref = built.complex_stiffness(w)
            assert np.max(np.abs(got - ref) / np.abs(ref)) <= 1e-13
            assert k_eq == (built.equilibrium_stiffness or 0.0)
    kinds = spec.kinds
    edge = np.array([1.0 if kd == "a" else 0.0 for kd in kinds])
    assert not F._plain(edge, kinds) and not F._plain(np.full(len(kinds), np.nan), kinds)


@pytest.mark.parametrize("model", FIT_MODELS)
def test_analytic_jacobian_matches_finite_differences(model):
    sp = _spectrum(S.Zener(0.008, 0.012, 6e-5), np.random.default_rng(4))
    spec = F._spec(model, gm_arms=2, gm_dashpot=True, omega0=2.0)
    w = sp.whitening()
    th = F._to_theta(spec.starts(sp)[0], spec.kinds)
    analytic = F._jacobian(spec, sp, w, th)
    numeric = np.empty_like(analytic)
    for i in range(th.size):
        h = np.zeros(th.size)
        h[i] = 1e-6
        numeric[:, i] = (F._residuals(spec, sp, w, th + h) - F._residuals(spec, sp, w, th - h)) / 2e-6
    np.testing.assert_allclose(analytic, numeric, rtol=0, atol=1e-6 * np.abs(numeric).max())


def _reference_fit(sp, truth):
    """The true model fitted by the plain path: 3-point finite differences, tight tolerances,
    no stopping rule, started from the true parameters."""
    spec = F._spec(truth.name, gm_arms=2, gm_dashpot=False, omega0=1.0)
    w = sp.whitening()
    lo, hi = F._bounds(spec, sp)
    values = _true_values(truth)
    p0 = np.array([values[n] for n in spec.names])
    res = least_squares(lambda th: F._residuals(spec, sp, w, th), F._to_theta(p0, spec.kinds),
                        bounds=(lo, hi), method="trf", ftol=1e-15, xtol=1e-15, gtol=1e-15,
                        jac="3-point", max_nfev=5000)
    return dict(zip(spec.names, F._from_theta(res.x, spec.kinds), strict=True)), 2 * res.cost


@pytest.mark.parametrize("truth", TRUTHS, ids=lambda m: m.name)
def test_well_determined_fits_agree_with_the_plain_least_squares(truth):
    # 3 seeds a model: the stopping rule and the analytic Jacobian leave the optimum in place
    for seed in range(3):
        sp = _spectrum(truth, np.random.default_rng(700 + seed))
        fit = fit_model(sp, truth.name)
        ref, chi2 = _reference_fit(sp, truth)
        assert fit.converged and not fit.unresolved and fit.note == ""
        assert fit.chi2 <= chi2 * (1 + 1e-9) + 1e-12
        for name, value in ref.items():
            assert abs(fit.value(name) - value) < 1e-3 * fit.std(name), (seed, name)


def test_two_arms_on_a_one_arm_spectrum_are_cheap_and_unresolved():
    # a Kelvin-Voigt spectrum at 7 frequencies as the default protocol measures it: a two-arm
    # generalized Maxwell body is degenerate (one arm a dashpot, the other anything)
    omega = np.array([3.0, 30.0, 31.1, 62.3, 125.0, 249.0, 300.0])
    cut_short = 0
    for seed in range(5):
        sp = _spectrum(S.KelvinVoigt(0.01, 1e-3), np.random.default_rng(seed), omega=omega)
        all_fits = fit_models(sp)
        assert all_fits.selected_model == "kelvin-voigt"
        gm = all_fits["generalized-maxwell"]
        assert gm.evaluations <= F.N_STARTS * F.MAX_NFEV * len(gm.names)
        assert gm.unresolved and gm.unresolved[0] != "k_inf"
        for name in gm.unresolved:
            assert math.isnan(gm.std(name))
        assert ", ".join(gm.unresolved) + " unresolved" in gm.note
        # k_inf stays determined: it is the Kelvin-Voigt k
        kv = all_fits["kelvin-voigt"]
        assert abs(gm.value("k_inf") - kv.value("k")) < 3 * gm.std("k_inf")
        if not gm.converged:  # a start crawling along the flat valley, cut short
            assert gm.note in all_fits.summary and "stopped after" in gm.note
            cut_short += 1
        else:
            assert "stopped after" not in gm.note
    assert cut_short < 5  # the note of a cut-short fit: test_a_fit_cut_short_says_so


def test_a_fit_cut_short_says_so(monkeypatch):
    # a budget of 3 evaluations per parameter and start: the two-arm fit (150-250 evaluations
    # when free) cannot converge in it; every fit cut short says so, in its note and in the
    # summary, within the budget, and a fit that converged says nothing of the kind
    sp = _spectrum(S.Maxwell(0.01, 1e-4), np.random.default_rng(502))
    monkeypatch.setattr(F, "MAX_NFEV", 3)
    fits = fit_models(sp)
    assert not fits["generalized-maxwell"].converged
    for fit in fits.fits:
        assert 0 < fit.evaluations <= F.N_STARTS * (3 * len(fit.names) + 1)
        if fit.converged:
            assert "stopped after" not in fit.note
            continue
        assert fit.note.startswith(f"{fit.model}: stopped after {fit.evaluations} evaluations")
        assert fit.note in fits.summary
    # the cut-short fits still choose the model the data were made with
    assert fits.selected_model == "maxwell"


def test_a_start_that_stops_lowering_chi2_is_cut_short():
    # Rosenbrock's valley under a residual of 1e3 that no parameter moves: a chunk of
    # evaluations lowers chi2 by less than STALL_REL of it, long before the valley's floor
    # (each step still lowers it by far more than FTOL of it: no convergence)
    def fun(x):
        return np.array([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0], 1e3])

    def jac(x):
        return np.array([[-20.0 * x[0], 10.0], [-1.0, 0.0], [0.0, 0.0]])

    res, spent, converged = F._minimise(fun, jac, np.array([-1.2, 1.0]),
                                        (np.full(2, -10.0), np.full(2, 10.0)), 2)
    assert not converged and res.reason == "stalled"
    # the first check of progress (CHUNK_NFEV residuals and as many Jacobians a parameter)
    assert spent <= 2 * F.CHUNK_NFEV * 2 + 1
    assert 0.5e6 < res.cost < 0.5e6 + 12.1  # lower than at the start, not at the floor
    assert np.max(np.abs(res.x - 1.0)) > 1e-3


@pytest.mark.parametrize("static", [None, (0.01, 1e-4)])
def test_the_compiled_whitening_is_numpy_s_einsum_to_the_last_bit(static):
    """The residuals and the Jacobian's rows: W_j (Re, Im) at each frequency, as numpy's
    einsum computes them, then the static point's row; columns times dp/dtheta."""
    from instrument.fitting import _whitened_jacobian, _whitened_residuals

    rng = np.random.default_rng(7)
    n, m = 9, 5
    cov = np.array([np.cov(rng.standard_normal((2, 6))) for _ in range(n)])
    w = np.linalg.inv(np.linalg.cholesky(cov))
    diff = rng.standard_normal(n) + 1j * rng.standard_normal(n)
    dk = rng.standard_normal((n, m)) + 1j * rng.standard_normal((n, m))
    dk_eq, d = rng.standard_normal(m), rng.uniform(0.1, 2.0, m)
    n_data = 2 * n + (static is not None)
    term = math.nan if static is None else 0.37
    ref = np.einsum("nij,nj->ni", w, diff.view(float).reshape(-1, 2)).reshape(-1)
    rows = np.einsum("nij,nmj->nim", w, dk.view(float).reshape(n, m, 2)).reshape(-1, m)
    if static is not None:
        ref = np.append(ref, term)
        rows = np.vstack([rows, dk_eq[None, :] / static[1]])
    std = math.nan if static is None else static[1]
    np.testing.assert_array_equal(_whitened_residuals(w, diff, term, n_data), ref)
    np.testing.assert_array_equal(_whitened_jacobian(w, dk, dk_eq, std, d, n_data), rows * d)
