"""Type A uncertainties: the covariance formulas against Monte Carlo, the misfit test, the CRB.

The fast tests work on synthetic blocks (exact sinusoids plus white or correlated noise) and
compare each reported covariance with the scatter of many replicas; the slow one runs the
simulated instrument over many seeds.
"""

import math

import numpy as np
import pytest

from instrument.analysis import analyse_grip
from instrument.batch_means import batch_trend, difference_cov, line_fit, residual_cov
from instrument.demodulation import demodulate_many, lockin_rate_map, lockin_regressors
from instrument.device import SampleBlock
from instrument.equilibrium import equilibrium_for_torque
from instrument.estimators import block_balance, mismatch_scale
from instrument.estimators.misfit import misfit_p_value
from instrument.params import DEFAULT_GRIPPER, KelvinVoigt

G = DEFAULT_GRIPPER
RATE = 10_000.0
SIGMA = 1e-6  # [rad] per sample


SAMPLE = KelvinVoigt(0.01, 0.001)


def _orbit(omega=300.0, periods=20, sample=SAMPLE):
    op = equilibrium_for_torque(G, sample, -2e-9)
    n = int(round(periods * 2 * math.pi / omega * RATE))
    t = 1.0 + np.arange(n) / RATE
    x2 = 0.2 * op.theta2 * np.exp(-0.3j)
    x4 = 0.2 * op.theta4 * np.exp(-0.9j)
    e = np.exp(1j * omega * t)
    return op, t, op.theta2 + np.real(x2 * e), op.theta4 + np.real(x4 * e)


def _balance(t, th2, th4, omega, noise="white"):
    """The analysis' own path: lock-in with a cubic trend, then the block's balance."""
    (d2, d4, _), _ = demodulate_many(t, [th2, th4, th2], omega, drift=3)
    design = lockin_regressors(t, omega, 3)
    rates = lockin_rate_map([omega], 3, 0.5 * (t[-1] - t[0]))
    coefs = [np.array([d.offset, d.phasor.real, -d.phasor.imag, *d.trend]) for d in (d2, d4)]
    resid = np.vstack([th2 - coefs[0] @ design, th4 - coefs[1] @ design])
    s, _ = residual_cov(resid, design, noise)
    return block_balance(G, th2, th4, coefs[0], coefs[1], design, rates, s), s


def test_block_balance_covariance_matches_monte_carlo():
    """cov(A, B, R) of an excitation block, from all the lock-in residuals, is the scatter's.

    The old rows took the rate variance of a straight-line slope of batch means while the
    rate is the cubic trend's: var(B) was about 10/3 too small, and var(A) 6-14 % too small.
    """
    rng = np.random.default_rng(3)
    omega = 300.0
    _, t, th2, th4 = _orbit(omega)
    vals, covs = [], []
    for _ in range(400):
        b, _ = _balance(t, th2 + SIGMA * rng.standard_normal(t.size),
                        th4 + SIGMA * rng.standard_normal(t.size), omega)
        vals.append([b.A, b.B, b.R])
        covs.append(b.cov)
    emp = np.cov(np.array(vals).T)
    rep = np.mean(covs, axis=0)
    for i in range(3):  # 400 replicas: the sample variance is within +-14 % (2 sigma)
        assert emp[i, i] / rep[i, i] == pytest.approx(1.0, abs=0.16), (i, emp[i, i], rep[i, i])
    # the reported covariance is nearly exact (tens of thousands of residuals)
    assert np.std([c[1, 1] for c in covs]) < 0.05 * rep[1, 1]


@pytest.mark.parametrize("omega, periods", [(3.0, 4), (30.0, 7), (300.0, 20)])  # 84k-4k samples
def test_block_balance_covariance_on_cell_midpoints_is_the_full_sums(monkeypatch, omega, periods):
    """The balance's covariance summed on COV_POINTS cells' midpoints (the last cell holding
    the rest) is the one summed on every sample: variances within 1e-4, covariances within
    1e-3 of sqrt(var_i var_j) (on the instrument's final blocks: 4e-6 and 4e-4)."""
    from instrument.estimators import direct

    rng = np.random.default_rng(11)
    _, t, th2, th4 = _orbit(omega, periods)
    th2 = th2 + SIGMA * rng.standard_normal(t.size)
    th4 = th4 + SIGMA * rng.standard_normal(t.size)
    assert t.size > 4 * direct.COV_POINTS  # cut in cells of 4 samples or more
    cells, _ = _balance(t, th2, th4, omega)
    monkeypatch.setattr(direct, "COV_POINTS", 10**9)  # every sample
    full, _ = _balance(t, th2, th4, omega)
    d = np.sqrt(np.diag(full.cov))
    assert np.allclose(np.diag(cells.cov) / d**2, 1.0, rtol=0, atol=1e-4)
    assert np.max(np.abs(cells.cov - full.cov) / np.outer(d, d)) < 1e-3
    assert (cells.A, cells.B, cells.R) == (full.A, full.B, full.R)  # the means are every sample's


def test_rate_variance_is_the_cubic_trends_not_a_lines():
    """The mean rate of the cubic trend has about 10/3 the variance of a straight-line slope."""
    omega = 300.0
    _, t, _, _ = _orbit(omega)
    design = lockin_regressors(t, omega, 3)
    g = lockin_regressors(t, omega, 3, derivative=True).mean(axis=1)
    cubic = g @ np.linalg.solve(design @ design.T, g)
    dt = t - t.mean()
    line = 1.0 / float(dt @ dt)
    assert cubic / line == pytest.approx(10 / 3, rel=0.02)


def test_batch_means_of_lockin_residuals_count_the_regressions_dof():
    """On white noise the batch-means estimate of the residuals is unbiased; batches - 2 was not.

    The lock-in removed a constant, a cubic trend and cos/sin from the residuals: their batch
    means have about batches - 6 degrees of freedom, not batches - 2.
    """
    rng = np.random.default_rng(5)
    omega = 300.0
    _, t, _, _ = _orbit(omega)
    design = lockin_regressors(t, omega, 3)
    hat = np.linalg.solve(design @ design.T, design)
    new, old = [], []
    for _ in range(1500):
        e = SIGMA * rng.standard_normal(t.size)
        resid = e - (hat @ e) @ design
        s, dof = residual_cov(resid[None, :], design, "batch")
        new.append(s[0, 0])
        old.append(batch_trend(t, resid[None, :])[2][0, 0] * t.size)  # the old formula
    assert 24 < dof < 28
    assert np.mean(new) / SIGMA**2 == pytest.approx(1.0, abs=0.025)
    assert np.mean(old) / SIGMA**2 < 0.95  # what the old rows used: 6-14 % low


def test_batch_means_stay_honest_on_correlated_noise():
    """AR(1) noise (correlation ~ 20 samples): the long-run variance from batch means holds."""
    rng = np.random.default_rng(7)
    omega = 300.0
    _, t, _, _ = _orbit(omega)
    design = lockin_regressors(t, omega, 3)
    hat = np.linalg.solve(design @ design.T, design)
    phi = 0.95
    est, means = [], []
    for _ in range(600):
        w = rng.standard_normal(t.size + 200)
        e = np.empty_like(w)
        e[0] = w[0]
        for i in range(1, w.size):
            e[i] = phi * e[i - 1] + w[i]
        e = e[200:]
        means.append(e.mean())
        resid = e - (hat @ e) @ design
        est.append(residual_cov(resid[None, :], design, "batch")[0][0, 0])
    # the true variance of a mean over the block, against the estimate's mean
    assert np.mean(est) / t.size / np.var(means) == pytest.approx(1.0, abs=0.15)


def test_static_block_std_from_all_residuals_matches_monte_carlo():
    """analyse_grip's white-noise covariance: k's z-scores have unit spread."""
    rng = np.random.default_rng(11)
    sample = KelvinVoigt(0.01, 0.001)
    op = equilibrium_for_torque(G, sample, -2e-9)
    n = 4000
    t = np.arange(n) / RATE
    z, stds = [], []
    from instrument.equilibrium import stiffness_from_angles
    k_true = float(stiffness_from_angles(G, op.theta2, op.theta4))
    for _ in range(300):
        block = SampleBlock(t, op.theta2 + SIGMA * rng.standard_normal(n),
                            op.theta4 + SIGMA * rng.standard_normal(n),
                            np.full(n, op.tau2), np.zeros(n), np.zeros(n))
        est, _, grip = analyse_grip(G, block)
        z.append((est.value - k_true) / est.std)
        stds.append(est.std)
    assert np.std(z) == pytest.approx(1.0, abs=0.1)
    assert np.std(stds) < 0.05 * np.mean(stds)  # n - 2 dof: the std itself is precise
    # and the line fit's covariances are sigma^2 / n and sigma^2 / sum dt^2
    t2 = np.arange(40_000) / RATE
    mean, slope, mean_cov, slope_cov = line_fit(t2, SIGMA * rng.standard_normal((1, t2.size)))
    assert mean_cov[0, 0] * t2.size / SIGMA**2 == pytest.approx(1.0, abs=0.03)
    assert slope_cov[0, 0] * float(np.sum((t2 - t2.mean()) ** 2)) / SIGMA**2 == pytest.approx(
        1.0, abs=0.03)


def test_misfit_needs_a_p_value_and_three_dof():
    assert mismatch_scale(100.0, 2) == 1.0  # the old rule widened this 50-fold
    assert mismatch_scale(1e9, 1) == 1.0
    chi2_99 = 16.811894  # chi2.ppf(0.99, 6)
    assert mismatch_scale(chi2_99 * 0.99, 6) == 1.0
    assert mismatch_scale(chi2_99 * 1.01, 6) == pytest.approx(chi2_99 * 1.01 / 6)
    # with estimated variances (few dof) the F law asks for more before widening
    assert misfit_p_value(20.0, 6, 10) > misfit_p_value(20.0, 6)
    assert mismatch_scale(20.0, 6, noise_dof=10) == 1.0 and mismatch_scale(20.0, 6) > 1.0


def test_misfit_widens_pure_noise_at_the_stated_rate():
    rng = np.random.default_rng(13)
    chi2 = rng.chisquare(8, 20_000)
    rate = np.mean([mismatch_scale(x, 8) > 1 for x in chi2])
    assert rate == pytest.approx(0.01, abs=0.003)


def _honest_run(seed: int) -> tuple[list[float], list[float], bool]:
    """z of (k, c), their std over the CRB, and whether both carry a crb: one seeded run."""
    from conftest import measure_statistics_only

    from instrument.config import NoiseConfig, ProtocolConfig
    from instrument.fisher import cramer_rao
    from instrument.measurement import PROBE_PERIODS
    from instrument.simulator import SimulatedGripper

    k, c = HONEST_SAMPLE
    config = ProtocolConfig()
    sim = SimulatedGripper(KelvinVoigt(k, c), noise=NoiseConfig(SIGMA),
                           rng=np.random.default_rng(500 + seed))
    r = measure_statistics_only(sim, config)  # k, c, stds and crb as with the fits and budget
    omegas = [f.omega for f in r.per_frequency]
    periods = [PROBE_PERIODS] * (len(omegas) - 4) + [config.excitation.periods] * 4
    bound = np.sqrt(np.diag(cramer_rao(G, KelvinVoigt(k, c), config, SIGMA,
                                       grip_torque=r.operating_point.tau2,
                                       frequencies=omegas, periods=periods)))
    est = (r.stiffness, r.damping)
    return ([(e.value - t) / e.std for e, t in zip(est, (k, c), strict=True)],
            [e.std / b for e, b in zip(est, bound, strict=True)],
            all(e.crb is not None and e.crb > 0 for e in est))


HONEST_SAMPLE = (0.1, 0.01)  # k [N/m], c [N s/m]


@pytest.mark.slow
def test_simulated_instrument_reports_honest_stds_above_the_bound():
    """Over 40 seeds of the simulated instrument: unit z spread, no std below the CRB.

    The runs are spread over the cores this pytest worker has (at most 2) by a process pool."""
    from concurrent.futures import ProcessPoolExecutor

    from conftest import pool_workers

    workers = pool_workers()
    with ProcessPoolExecutor(max_workers=workers) as pool:
        runs = list(pool.map(_honest_run, range(40)))
    assert all(has_crb for _, _, has_crb in runs)
    z = np.array([zs for zs, _, _ in runs])
    ratio = np.array([rs for _, rs, _ in runs])
    assert np.all(np.abs(np.std(z, axis=0, ddof=1) - 1) < 0.25), np.std(z, axis=0)
    assert np.min(ratio) >= 0.97, ratio.min(axis=0)


def _noise_free(k, c):
    from instrument.config import ProtocolConfig
    from instrument.measurement import run_measurement
    from instrument.simulator import SimulatedGripper

    sim = SimulatedGripper(KelvinVoigt(k, c), noise=None, rng=np.random.default_rng(1))
    return run_measurement(sim, ProtocolConfig())


def _assert_covers(result, k, c):
    dc = abs(result.damping.value - c)
    # Noise-free the statistical part is ~1e-17: the std is the model-error term (a few 1e-6
    # relative), twice the finite-amplitude correction the fit made; what is left of the bias
    # after the correction (1e-9 to 3e-6 relative) must lie within 2 combined stds.
    assert result.damping.std > 1e-7 * c
    assert dc <= 2 * result.damping.combined_std, (dc / c, result.damping.combined_std / c)
    assert abs(result.stiffness.value - k) <= max(2 * result.stiffness.combined_std, 1e-12 * k)


def test_noise_free_uncertainty_covers_the_linearisation_bias():
    """Without noise the statistical std is ~1e-17: only the model-error term covers c's bias."""
    k, c = 1e-3, 1e-4
    _assert_covers(_noise_free(k, c), k, c)


@pytest.mark.slow
@pytest.mark.parametrize(("k", "c"), [(0.01, 0.001), (0.1, 0.01), (1.0, 0.1), (1e-3, 0.1)])
def test_noise_free_uncertainty_covers_the_bias_across_the_range(k, c):
    _assert_covers(_noise_free(k, c), k, c)


def test_first_differences_see_the_readout_noise_not_a_slow_motion():
    """difference_cov: white noise's covariance per sample (within 3 % on 20 000 samples, and
    the cross term) whatever slow motion rides on it; its stated dof match the scatter of the
    estimate over 400 trials (within 15 %)."""
    rng = np.random.default_rng(5)
    n = 20_000
    t = np.arange(n) * 1e-4
    mix = np.array([[1.0, 0.0], [0.5, 0.8]])  # cross-covariance 0.5, variances 1 and 0.89
    e = mix @ rng.standard_normal((2, n))
    slow = 20 * np.vstack([np.sin(3 * t + 1), np.cos(7 * t)])
    cov, dof = difference_cov(e + slow)
    truth = mix @ mix.T
    assert np.allclose(cov, truth, atol=0.03)
    assert dof == pytest.approx(2 * (n - 1) / 3)
    draws = [difference_cov(rng.standard_normal((1, 3000)))[0][0, 0] for _ in range(400)]
    expected_var = 2 / (2 * 2999 / 3)  # chi-square: var of the estimate = 2 s^4 / dof
    assert np.var(draws) == pytest.approx(expected_var, rel=0.15)
    with pytest.raises(ValueError, match="3 samples"):
        difference_cov(np.zeros((1, 2)))


def test_closed_loop_mean_error_is_the_readout_noise_not_the_long_run_variance():
    """A loop that holds theta4 drives the jaw against the readout noise below its bandwidth
    (x4 = -L n4), so the measured m4 = x4 + n4 hardly moves at low frequency and its batch
    means see almost no noise; yet mean(m4) misses mean(x4) by mean(n4), what jaw 4's balance
    errs by. Over 300 trials: the first differences' variance / n predicts that scatter (within
    15 %), the batch means' long-run variance under-states it more than twofold."""
    from scipy.signal import lfilter

    rng = np.random.default_rng(11)
    n, a = 8000, math.exp(-300.0 / 1e4)
    err, v_diff, v_batch = [], [], []
    for _ in range(300):
        n4 = rng.standard_normal(n)
        x4 = -lfilter([1 - a], [1, -a], n4)
        m4 = x4 + n4
        err.append(m4.mean() - x4.mean())
        resid = (m4 - m4.mean())[None, :]
        v_diff.append(difference_cov(resid)[0][0, 0] / n)
        v_batch.append(residual_cov(resid, np.ones((1, n)), "batch")[0][0, 0] / n)
    assert np.var(err) / np.mean(v_diff) == pytest.approx(1.0, abs=0.15)
    assert np.var(err) / np.mean(v_batch) > 2
