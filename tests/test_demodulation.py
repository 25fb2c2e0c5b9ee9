"""Lock-in demodulation and the paper's blocks A, C, D."""

import doctest
import math

import numpy as np
import pytest
from scipy.signal import lfilter

from instrument import demodulation
from instrument.demodulation import (
    amplitude_ratio,
    average,
    demodulate,
    demodulate_many,
    peak_amplitude,
    periods_in,
    polar_std,
    rms_amplitude,
    whole_periods,
)

RATE = 10_000.0


def _t(periods: float, omega: float, t0: float = 0.0) -> np.ndarray:
    n = int(round(periods * 2 * math.pi / omega * RATE))
    return t0 + np.arange(n) / RATE


@pytest.mark.parametrize("omega", [1.0, 5.0, 31.4, 400.0])
@pytest.mark.parametrize("phase", [-2.5, 0.0, 0.7, 3.0])
@pytest.mark.parametrize("drift", [False, True])
def test_recovers_sinusoid_to_1e9(omega, phase, drift):
    t = _t(3, omega, t0=12.345)
    amp, x0 = 3.2e-4, -6.2e-3
    x = x0 + amp * np.cos(omega * t + phase)
    d = demodulate(t, x, omega, drift=drift)
    assert abs(d.amplitude / amp - 1) < 1e-9
    assert abs(np.angle(np.exp(1j * (d.phase - phase)))) < 1e-9
    assert abs(d.offset / x0 - 1) < 1e-9
    assert d.phasor == pytest.approx(amp * np.exp(1j * phase), rel=1e-9)


def test_phasor_convention_sine():
    t = _t(2, 5.0)
    d = demodulate(t, 2.0 * np.sin(5.0 * t), 5.0)
    assert d.phasor == pytest.approx(-2.0j, abs=1e-9)  # sin = Re(-i e^{i w t})


def test_drift_is_absorbed():
    omega = 10.0
    t = _t(5, omega)
    x = 1e-3 + 4e-5 * (t - t.mean()) + 2e-4 * np.cos(omega * t + 0.3)
    with_drift = demodulate(t, x, omega, drift=True)
    without = demodulate(t, x, omega, drift=False)
    assert with_drift.drift == pytest.approx(4e-5, rel=1e-9)
    assert abs(with_drift.amplitude / 2e-4 - 1) < 1e-9
    assert abs(without.amplitude / 2e-4 - 1) > 1e-4  # the drift leaks without its term


def _z_scores(noise_fn, noise: str, trials: int, seed: int):
    rng = np.random.default_rng(seed)
    omega = 2 * math.pi * 5
    t = _t(10, omega)
    true = 1e-5 * np.exp(0.4j)
    clean = 1e-3 + np.real(true * np.exp(1j * omega * t))
    signals = clean[None, :] + np.array([noise_fn(rng, t.size) for _ in range(trials)])
    results, _ = demodulate_many(t, signals, omega, noise=noise)  # trials side by side
    z = []
    for d in results:
        err = np.array([(d.phasor - true).real, (d.phasor - true).imag])
        z.append(err / np.sqrt(np.diag(d.cov)))
    return np.array(z)


@pytest.mark.parametrize("noise", ["white", "local", "readout"])
def test_covariance_calibrated_on_white_noise(noise):
    z = _z_scores(lambda rng, n: 1e-6 * rng.standard_normal(n), noise, 400, seed=1)
    assert np.all(np.abs(np.std(z, axis=0) - 1) < 0.12)
    assert np.all(np.abs(np.mean(z, axis=0)) < 0.2)


def test_local_noise_estimate_honest_on_coloured_noise():
    from scipy.signal import lfilter

    def coloured(rng, n):
        return lfilter([1.0], [1.0, -0.995], 1e-7 * rng.standard_normal(n))

    z_local = _z_scores(coloured, "local", 200, seed=2)
    z_white = _z_scores(coloured, "white", 200, seed=2)
    assert np.all(np.abs(np.std(z_local, axis=0) - 1) < 0.25)
    assert np.all(np.std(z_white, axis=0) > 3)  # the white estimate is over-confident here


def test_cross_covariance_of_correlated_signals():
    rng = np.random.default_rng(3)
    omega = 20.0
    t = _t(10, omega)
    n = t.size
    errs, covs = [], []
    for _ in range(300):
        common = 1e-6 * rng.standard_normal(n)
        a = common + 0.5e-6 * rng.standard_normal(n)
        b = -common + 0.5e-6 * rng.standard_normal(n)
        (da, db), cov = demodulate_many(t, [a, b], omega)
        errs.append([da.phasor.real, da.phasor.imag, db.phasor.real, db.phasor.imag])
        covs.append(cov)
    emp = np.cov(np.array(errs).T)
    pred = np.mean(covs, axis=0)
    # predicted correlation between Re X_a and Re X_b is -1/1.25 = -0.8
    corr_pred = pred[0, 2] / math.sqrt(pred[0, 0] * pred[2, 2])
    corr_emp = emp[0, 2] / math.sqrt(emp[0, 0] * emp[2, 2])
    assert corr_pred == pytest.approx(-0.8, abs=0.02)
    assert corr_emp == pytest.approx(corr_pred, abs=0.06)
    assert np.allclose(np.diag(emp), np.diag(pred), rtol=0.2)


def test_polar_std_matches_monte_carlo():
    rng = np.random.default_rng(4)
    z = 2.0 + 1.0j
    cov = np.array([[0.01, 0.004], [0.004, 0.02]])
    s = rng.multivariate_normal([z.real, z.imag], cov, size=20000)
    zs = s[:, 0] + 1j * s[:, 1]
    mag_std, ph_std = polar_std(z, cov)
    assert np.std(np.abs(zs)) == pytest.approx(mag_std, rel=0.05)
    assert np.std(np.angle(zs)) == pytest.approx(ph_std, rel=0.05)


def test_blocks_a_c_d():
    omega = 7.0
    t = _t(4.6, omega)  # not a whole number of periods: blocks A and C trim
    x = 2e-3 + 3e-4 * np.sin(omega * t + 0.2)
    sl = whole_periods(t, omega)
    assert periods_in(t[sl], omega) == pytest.approx(4.0, abs=1e-3)
    assert average(t, x, omega) == pytest.approx(2e-3, rel=1e-6)
    assert rms_amplitude(t, x, omega) == pytest.approx(3e-4, rel=1e-6)  # Eqs. 47-49
    assert peak_amplitude(x[sl]) == pytest.approx(3e-4, rel=1e-5)
    assert amplitude_ratio(3e-4, -4e-10) == pytest.approx(7.5e5)  # Eq. 49, |eps|


def test_bad_input_is_refused():
    t = _t(2, 5.0)
    x = np.sin(5 * t)
    with pytest.raises(ValueError, match="omega"):
        demodulate(t, x, -1.0)
    with pytest.raises(ValueError, match="samples"):
        demodulate(t, x[:-1], 5.0)
    with pytest.raises(ValueError, match="increasing"):
        demodulate(t[::-1], x, 5.0)
    with pytest.raises(ValueError, match="finite"):
        demodulate(t, np.where(t > 0.5, np.nan, x), 5.0)
    with pytest.raises(ValueError, match="noise"):
        demodulate(t, x, 5.0, noise="pink")
    with pytest.raises(ValueError, match="eps"):
        amplitude_ratio(1.0, 0.0)
    with pytest.raises(ValueError, match="less than one period"):
        whole_periods(t[:100], 5.0)


def test_local_falls_back_to_white_on_a_short_window():
    rng = np.random.default_rng(5)
    t = _t(1.02, 5.0)
    x = np.sin(5 * t) + 1e-3 * rng.standard_normal(t.size)
    assert np.allclose(demodulate(t, x, 5.0, noise="local").cov, demodulate(t, x, 5.0).cov)


def test_docstrings():
    result = doctest.testmod(demodulation)
    assert result.attempted > 0 and result.failed == 0


def test_trend_polynomial_absorbs_a_slow_transient():
    omega = 30.0
    t = _t(20, omega)
    creep = 5e-6 * np.exp(-(t - t[0]) / 2.0)  # slow relaxation, 2 s against a 4 s window
    x = 1e-3 + 2e-5 * np.cos(omega * t + 0.4) + creep
    linear = demodulate(t, x, omega, drift=1)
    cubic = demodulate(t, x, omega, drift=3)
    err_lin = abs(linear.phasor / (2e-5 * np.exp(0.4j)) - 1)
    err_cub = abs(cubic.phasor / (2e-5 * np.exp(0.4j)) - 1)
    assert err_cub < err_lin / 10
    base = cubic.baseline(t)
    assert np.max(np.abs(base - (1e-3 + creep))) < 1e-2 * 5e-6  # the trend follows the creep
    assert cubic.baseline_rate(cubic.t_mid) == pytest.approx(cubic.drift, rel=1e-12)
    assert cubic.drift == pytest.approx(-5e-6 / 2.0 * np.exp(-(t.mean() - t[0]) / 2.0), rel=0.05)
    with pytest.raises(ValueError, match="degree"):
        demodulate(t, x, omega, drift=12)


def _loop(rng, n: int, sigma: float, g: float):
    """Readout noises (n2, n4) and the motion a loop adds against n4: x4 = g x2 = -L n4,
    L a first-order low-pass at 300 rad/s (10 kHz samples)."""
    n2, n4 = sigma * rng.standard_normal((2, n))
    a = math.exp(-300.0 / RATE)
    x4 = -lfilter([1 - a], [1, -a], n4)
    return n2, n4, x4, x4 / g


def test_readout_noise_model_gives_the_ratio_its_honest_covariance():
    """Closed loop: the motion the loop adds obeys the plant's relation (x4 = g x2 here) and
    drops out of the ratio of phasors, which the readout noise alone disturbs.

    The loop's motion in theta2 is ten times the readout noise below 300 rad/s; over 300 trials
    the ratio X4/X2 scatters as the "readout" covariance (first differences of the residuals)
    says: std(z) within 12 % of 1, mean within 0.2.
    """
    rng = np.random.default_rng(3)
    omega, g, sigma = 2 * math.pi * 5, 0.1, 1e-6
    t = _t(6, omega)
    z = []
    for _ in range(300):
        n2, n4, x4, x2 = _loop(rng, t.size, sigma, g)
        drive = 2e-4 * np.cos(omega * t + 0.2)
        (d2, d4), cov = demodulate_many(t, [drive + x2 + n2, g * drive + x4 + n4], omega,
                                        drift=3, noise="readout")
        h = d4.phasor / d2.phasor
        jac = np.hstack([_cmat(-h / d2.phasor), _cmat(1 / d2.phasor)])
        var = jac @ cov @ jac.T
        z.append([(h - g).real / math.sqrt(var[0, 0]), (h - g).imag / math.sqrt(var[1, 1])])
    assert np.all(np.abs(np.std(z, axis=0) - 1) < 0.12)
    assert np.all(np.abs(np.mean(z, axis=0)) < 0.2)


def _cmat(z: complex) -> np.ndarray:
    return np.array([[z.real, -z.imag], [z.imag, z.real]])


@pytest.mark.parametrize("omegas, degree", [([3.0], 0), ([3.0], 1), ([3.0], 3),
                                            ([3.0, 30.0, 62.0], 3), ([7.0, 21.0], 5)])
def test_the_rate_map_gives_the_regressors_time_derivatives(omegas, degree):
    # against the derivatives written out: -w sin, w cos, and legder of each Legendre row
    from instrument.demodulation import lockin_line_regressors, lockin_rate_map

    t = np.linspace(0.3, 2.7, 24001)
    a = lockin_line_regressors(t, omegas, degree)
    half = 0.5 * (t[-1] - t[0])
    tau = (t - 0.5 * (t[0] + t[-1])) / half
    ref = np.zeros_like(a)
    for i, w in enumerate(omegas):
        ref[1 + 2 * i] = -w * np.sin(w * t)
        ref[2 + 2 * i] = w * np.cos(w * t)
    for j in range(1, degree + 1):
        unit = np.zeros(j + 1)
        unit[j] = 1.0
        ref[2 * len(omegas) + j] = np.polynomial.legendre.legval(
            tau, np.polynomial.legendre.legder(unit)) / half
    d = lockin_rate_map(omegas, degree, half)
    np.testing.assert_allclose(d @ a, ref, rtol=0, atol=1e-13 * np.max(np.abs(ref)))
    np.testing.assert_allclose(lockin_line_regressors(t, omegas, degree, derivative=True), ref,
                               rtol=0, atol=1e-13 * np.max(np.abs(ref)))
    # a trajectory's rate, against its central difference in time
    coef = np.random.default_rng(3).standard_normal(a.shape[0])
    x, rate = coef @ a, (coef @ d) @ a
    dt = t[1] - t[0]
    np.testing.assert_allclose(rate[1:-1], (x[2:] - x[:-2]) / (2 * dt),
                               atol=1e-4 * np.max(np.abs(rate)))


def test_regressors_given_are_the_ones_it_would_build_and_are_checked():
    from instrument.demodulation import demodulate_lines, demodulate_many, lockin_line_regressors

    t = np.arange(20000) / 1e4
    rng = np.random.default_rng(5)
    x = [np.sin(31.4 * t) + 1e-3 * rng.standard_normal(t.size), np.cos(31.4 * t + 0.3)]
    own, own_cov = demodulate_many(t, x, 31.4, drift=3)
    given, given_cov = demodulate_many(t, x, 31.4, drift=3,
                                       regressors=lockin_line_regressors(t, [31.4], 3))
    same = [(a.phasor, a.offset, a.trend, a.noise_var) == (b.phasor, b.offset, b.trend, b.noise_var)
            and np.array_equal(a.cov, b.cov) for a, b in zip(own, given, strict=True)]
    assert all(same)
    np.testing.assert_array_equal(own_cov, given_cov)
    lines = [31.4, 62.8]
    own_l, _ = demodulate_lines(t, x, lines, drift=1)
    given_l, _ = demodulate_lines(t, x, lines, drift=1,
                                  regressors=lockin_line_regressors(t, lines, 1))
    assert [[(d.phasor, d.offset, d.trend) for d in ln] for ln in own_l] == [
        [(d.phasor, d.offset, d.trend) for d in ln] for ln in given_l]
    with pytest.raises(ValueError, match="regressors must have shape"):
        demodulate_many(t, x, 31.4, drift=3, regressors=lockin_line_regressors(t, [31.4], 1))


@pytest.mark.parametrize("omegas, degree", [([3.0], 0), ([3.0], 1), ([31.1], 3),
                                            ([3.0, 30.0, 62.0], 3), ([7.0, 21.0], 5),
                                            ([300.0], 8)])
def test_the_compiled_regressors_are_numpy_s(omegas, degree):
    """cos and sin of omega t within 3.4e-16 of numpy's (angle addition from the C library's
    at the start of each run; numpy's may differ from the C library's by an ulp on AVX-512),
    P1..Pd as numpy's legvander to the last bit (same operations): on a regular clock, on one
    with a gap of 0.3 s (the run across it from the C library alone) and on a jittered one."""
    from instrument.demodulation import lockin_line_regressors

    rng = np.random.default_rng(4)
    regular = 12.3 + np.arange(40001) / 1e4
    gap = np.concatenate([regular[:20000], regular[20000:] + 0.3])
    jitter = regular + 2e-6 * rng.uniform(-1, 1, regular.size)
    for t in (regular, gap, jitter):
        tau = (t - 0.5 * (t[0] + t[-1])) / (0.5 * (t[-1] - t[0]))
        ref = [np.ones_like(t)]
        for w in omegas:
            ref += [np.cos(w * t), np.sin(w * t)]
        ref += list(np.polynomial.legendre.legvander(tau, degree).T[1:])
        got, ref = lockin_line_regressors(t, omegas, degree), np.array(ref)
        trig = slice(1, 1 + 2 * len(omegas))
        assert np.max(np.abs(got[trig] - ref[trig])) <= 3.4e-16
        np.testing.assert_array_equal(np.delete(got, np.s_[trig], axis=0),
                                      np.delete(ref, np.s_[trig], axis=0))


@pytest.mark.parametrize("n, lines, degree", [(1201, [314.0], 0), (2001, [31.4], 1),
                                              (20000, [31.4], 3), (83777, [3.0], 3),
                                              (30000, [10.0, 20.0, 40.0], 3)])
def test_the_compiled_fit_is_the_normal_equations_in_numpy(n, lines, degree):
    """Coefficients, residuals, their covariance and that of their first differences against
    numpy's algebra (centred signals, normal equations), to round-off, over one period or
    more (where the lock-in is used: the regressors nearly orthogonal)."""
    from instrument.batch_means import difference_cov
    from instrument.demodulation import _least_squares, lockin_line_regressors

    rng = np.random.default_rng(n)
    t = 4.2 + np.arange(n) / 1e4
    a = lockin_line_regressors(t, lines, degree)
    x = np.array([0.01 + 1e-4 * np.sin(lines[0] * t + 0.3) + 1e-6 * rng.standard_normal(n),
                  0.03 + 2e-4 * np.cos(lines[-1] * t) + 1e-6 * rng.standard_normal(n),
                  -1e-9 + 1e-11 * np.sin(lines[0] * t) + 1e-13 * rng.standard_normal(n)])
    centre = x.mean(axis=1)
    xc = x - centre[:, None]
    gram = a @ a.T
    coef = np.linalg.solve(gram, a @ xc.T)
    resid = xc - coef.T @ a
    coef[0] += centre
    out = np.empty_like(x)
    got_coef, got_resid, s, noise_s, inv = _least_squares(a, tuple(x), "readout", out)
    assert got_resid is out
    for j in range(3):  # each signal's coefficients to round-off of the largest
        np.testing.assert_allclose(got_coef[:, j], coef[:, j], rtol=0,
                                   atol=1e-12 * np.max(np.abs(coef[:, j])))
    for j in range(3):  # each signal's residuals to round-off of the signal itself
        np.testing.assert_allclose(got_resid[j], resid[j], rtol=0,
                                   atol=1e-12 * np.max(np.abs(x[j])))
    p = a.shape[0]
    scale = np.sqrt(np.outer(np.diag(s), np.diag(s)))
    np.testing.assert_allclose(s / scale, resid @ resid.T / (n - p) / scale, atol=1e-11)
    np.testing.assert_allclose(noise_s / scale, difference_cov(resid)[0] / scale, atol=1e-11)
    np.testing.assert_allclose(inv, np.linalg.inv(gram), rtol=0,
                               atol=1e-12 * np.max(np.abs(inv)))
    white = _least_squares(a, tuple(x), "white", None)
    assert white[3] is white[2]  # the white model's noise is the residual covariance
    with pytest.raises(ValueError, match="residuals must be a writeable C-contiguous float"):
        _least_squares(a, tuple(x), "white", np.empty((2, n)))



@pytest.mark.parametrize("n", [60, 255, 256, 257])
def test_the_compiled_fit_of_one_short_signal_is_numpy_s(n):
    """One signal, fewer samples than a run of the sums (or just around one)."""
    from instrument.demodulation import _least_squares, lockin_line_regressors

    t = np.arange(n) / 1e4
    w = 2 * np.pi / (t[-1] - t[0] + 1e-4)  # one period over the block
    a = lockin_line_regressors(t, [w], 1)
    x = 0.02 + 1e-4 * np.sin(w * t + 0.4) + 1e-6 * np.random.default_rng(n).standard_normal(n)
    coef = np.linalg.solve(a @ a.T, a @ (x - x.mean()))
    resid = x - x.mean() - coef @ a
    coef[0] += x.mean()
    got_coef, got_resid, s, _, _ = _least_squares(a, (x,), "white", None)
    np.testing.assert_allclose(got_coef[:, 0], coef, rtol=0, atol=1e-12 * np.max(np.abs(coef)))
    np.testing.assert_allclose(got_resid[0], resid, rtol=0, atol=1e-12 * np.max(np.abs(x)))
    assert s[0, 0] == pytest.approx(resid @ resid / (n - a.shape[0]), rel=1e-11)


def test_read_only_and_mixed_signals_are_demodulated_like_writable_ones():
    from instrument.demodulation import demodulate_many

    t = np.arange(4000) / 1e4
    x = [np.sin(31.4 * t), 0.3 + np.cos(31.4 * t + 0.2)]
    frozen = [v.copy() for v in x]
    frozen[0].flags.writeable = False
    ref, ref_cov = demodulate_many(t, x, 31.4)
    got, got_cov = demodulate_many(t, frozen, 31.4)
    assert [d.phasor for d in got] == [d.phasor for d in ref]
    np.testing.assert_array_equal(got_cov, ref_cov)
    stacked, _ = demodulate_many(t, np.array(x), 31.4)  # a 2-D array of the signals
    assert [d.phasor for d in stacked] == [d.phasor for d in ref]
    with pytest.raises(ValueError, match=r"signals must be a sequence of arrays"):
        demodulate_many(t, x[0], 31.4)
    with pytest.raises(ValueError, match=r"the 4000 samples of t, got shape \(3999,\)"):
        demodulate_many(t, [x[0], x[1][:-1]], 31.4)
    out = np.empty((2, t.size))
    out.flags.writeable = False
    with pytest.raises(ValueError, match="residuals must be a writeable"):
        demodulate_many(t, x, 31.4, residuals=out)
