"""The analysis entry points on synthetic data from the linear model, with and without noise."""

import functools
import math

import numpy as np
import pytest
from scipy.signal import lfilter

from instrument.analysis import (
    FrequencyData,
    analyse_frequency,
    analyse_grip,
    analyse_measurement,
    ratio,
    with_crb,
)
from instrument.batch_means import batch_mean_cov, batch_trend
from instrument.device import SampleBlock
from instrument.equilibrium import equilibrium_for_torque
from instrument.linearization import coefficients, theta_ratio, w21
from instrument.params import DEFAULT_GRIPPER, KelvinVoigt
from instrument.readout import sampled_data_factor
from instrument.results import Estimate, MeasurementResult

G = DEFAULT_GRIPPER
RATE = 10_000.0
TAU0 = -2e-9


def synthetic(k, c, omegas, noise_std, rng, *, periods=20, static_time=0.5, mode="torque"):
    """Static block and one steady-state block per frequency from the linearized model.

    Torque mode: tau2 = tau0 + eps sin(omega t), eps = 0.2 |tau0|; theta4 = theta4^0 +
    Re(W21 S X_tau e^{i w t}), theta2 = theta2^0 + Re(X4 / H e^{i w t}), with S the device's
    sampled-data factor (zero-order hold and integrating readout); white noise of
    ``noise_std`` rad per sample on both angles (tau2 is the exact applied torque).
    The mean of theta4 over each excitation block is shifted by the second-order amount
    that makes jaw 4's averaged force balance (Eq. 15) hold exactly, as it does for the
    nonlinear plant in periodic steady state (a linear response alone would miss it).
    """
    sample = KelvinVoigt(k, c)
    op = equilibrium_for_torque(G, sample, TAU0)
    co = coefficients(G, sample, op)

    def nz(n):
        return noise_std * rng.standard_normal(n) if noise_std else np.zeros(n)

    n = int(static_time * RATE)
    t = np.arange(n) / RATE
    zero = np.zeros(n)
    static = SampleBlock(t, op.theta2 + nz(n), op.theta4 + nz(n), np.full(n, op.tau2), zero, zero)
    blocks, t0 = [], static_time + 1.0
    for w in omegas:
        n = int(round(periods * 2 * math.pi / w * RATE))
        t = t0 + np.arange(n) / RATE
        t0 = t[-1] + 1.0
        xt = -1j * 0.2 * abs(op.tau2)
        x4 = complex(w21(co, w)) * xt * sampled_data_factor(w, 1 / RATE)  # as the device records
        x2 = x4 / complex(theta_ratio(co, w))
        e = np.exp(1j * w * t)
        th2 = op.theta2 + np.real(x2 * e)
        th4 = op.theta4 + np.real(x4 * e) + _rectification(k, c, w, n, float(t[0]))
        tau = op.tau2 + np.real(xt * e)
        if mode == "reference":
            tau = tau + 1e-3 * abs(op.tau2) * nz(n) / max(noise_std, 1e-300)
        zero = np.zeros(n)
        blocks.append(SampleBlock(t, th2 + nz(n), th4 + nz(n), tau, zero, zero))
    return op, co, static, blocks


@functools.lru_cache(maxsize=256)
def _rectification(k, c, w, n, t0):
    """Offset d of theta4 with k <u l s4> + c <du/dt l s4> = k4 <theta4> (Eq. 15 averaged).

    Noise-free trajectories of the block (the same for every seed, hence cached); the
    balance is affine in d to round-off, so a few secant steps converge.
    """
    from instrument.demodulation import lockin_rate_map, lockin_regressors
    from instrument.estimators import block_balance

    sample = KelvinVoigt(k, c)
    op = equilibrium_for_torque(G, sample, TAU0)
    co = coefficients(G, sample, op)
    t = t0 + np.arange(n) / RATE
    xt = -1j * 0.2 * abs(op.tau2)
    x4 = complex(w21(co, w)) * xt * sampled_data_factor(w, 1 / RATE)
    x2 = x4 / complex(theta_ratio(co, w))
    e = np.exp(1j * w * t)
    th2, th4 = op.theta2 + np.real(x2 * e), op.theta4 + np.real(x4 * e)
    design = lockin_regressors(t, w, 0)
    rates = lockin_rate_map([w], 0, 0.5 * (t[-1] - t[0]))
    zero = np.zeros((2, 2))

    def residual(d):
        c2 = np.array([op.theta2, x2.real, -x2.imag])
        c4 = np.array([op.theta4 + d, x4.real, -x4.imag])
        b = block_balance(G, th2, th4 + d, c2, c4, design, rates, zero)
        return k * b.A + c * b.B - b.R

    d0, d1 = 0.0, 1e-9
    r0, r1 = residual(d0), residual(d1)
    for _ in range(4):
        if r1 == r0:
            break
        d0, d1 = d1, d1 - r1 * (d1 - d0) / (r1 - r0)
        r0, r1 = r1, residual(d1)
    return d1


def run(k, c, omegas, noise_std, seed, **kw):
    rng = np.random.default_rng(seed)
    op_true, co, static, blocks = synthetic(k, c, omegas, noise_std, rng, **kw)
    k_est, op, grip = analyse_grip(G, static)
    mode = kw.get("mode", "torque")
    per = [analyse_frequency(G, op, b, w, mode, k_est.value) for b, w in zip(blocks, omegas, strict=True)]
    return analyse_measurement(G, k_est, op, per, grip=grip, finite_amplitude=False), per, co


def test_the_finite_amplitude_correction_moves_c_by_half_its_model_error_std():
    """On the gripper's own data H is corrected by linearisation_error's estimate; data of
    the linearized model have no such error, so there the correction shows as a shift of c by
    exactly the change the model-error std is twice of (noise-free: that std is all of it)."""
    from instrument.estimators import MODEL_ERROR_FACTOR

    k, c = 0.01, 0.01
    rng = np.random.default_rng(0)
    _, _, static, blocks = synthetic(k, c, [2.0, 8.0], 0.0, rng, periods=3)
    k_est, op, grip = analyse_grip(G, static)
    per = [analyse_frequency(G, op, b, w, "torque", k_est.value)
           for b, w in zip(blocks, [2.0, 8.0], strict=True)]
    linear = analyse_measurement(G, k_est, op, per, grip=grip, finite_amplitude=False)
    device = analyse_measurement(G, k_est, op, per, grip=grip)
    assert abs(linear.damping.value / c - 1) < 1e-9  # the linear data, read as linear
    shift = device.damping.value - linear.damping.value
    assert 1e-7 * c < abs(shift) < 1e-4 * c  # O(eps^2): a few 1e-6 relative
    assert abs(shift) == pytest.approx(device.damping.std / MODEL_ERROR_FACTOR, rel=0.05)
    assert device.damping.std == pytest.approx(linear.damping.std, rel=0.05)


KS = [1e-3, 1e-2, 1e-1, 1.0]
CS = [1e-4, 1e-3, 1e-2, 1e-1]


@pytest.mark.parametrize("k", KS)
@pytest.mark.parametrize("c", CS)
def test_noise_free_exact(k, c):
    omegas = [5.0, 20.0]
    res, per, co = run(k, c, omegas, 0.0, 0, periods=3)
    assert isinstance(res, MeasurementResult)
    assert abs(res.stiffness.value / k - 1) < 1e-9 and res.stiffness.method == "static"
    assert abs(res.damping.value / c - 1) < 1e-9 and res.damping.method == "direct"
    methods = {(e.method, e.quantity) for e in res.estimates}
    assert methods == {("static", "stiffness"), ("direct", "stiffness"), ("direct", "damping"),
                       ("amplitude", "damping"), ("phase", "damping")}
    for e in res.estimates:
        truth = k if e.quantity == "stiffness" else c
        assert abs(e.value / truth - 1) < 1e-5, e  # amplitude/phase: conditioning of |W21|(c)
    for fd, w in zip(per, omegas, strict=True):
        r = fd.result
        wz, hz = complex(w21(co, w)), complex(theta_ratio(co, w))
        assert r.theta4_over_tau2.magnitude == pytest.approx(abs(wz), rel=1e-9)
        assert r.theta4_over_tau2.phase == pytest.approx(np.angle(wz), abs=1e-9)
        assert r.theta4_over_theta2.magnitude == pytest.approx(abs(hz), rel=1e-9)
        assert r.theta4_over_theta2.phase == pytest.approx(np.angle(hz), abs=1e-9)
        recorded = abs(wz * sampled_data_factor(w, 1 / RATE))  # theta4 as the device records it
        assert r.amplitude_theta4 == pytest.approx(recorded * 0.2 * 2e-9, rel=1e-9)
        assert abs(r.damping_from_amplitude / c - 1) < 1e-4
        assert r.phase_branch in ("low-c", "high-c")
        assert abs(r.damping_from_phase / c - 1) < 1e-4
        assert fd.eps == pytest.approx(0.4e-9, rel=1e-9)
        # Eqs. 47-49 over the whole periods that fit the sampled block (period not a whole sample count)
        assert fd.amplitude_rms == pytest.approx(r.amplitude_theta4, rel=1e-4)


def test_calibrated_with_white_noise_over_50_seeds():
    k, c = 1e-2, 1e-3
    z = {}
    for seed in range(50):
        res, _, _ = run(k, c, [10.0, 20.0], 1e-6, 100 + seed)
        for e in [res.stiffness, res.damping, *res.estimates]:
            truth = k if e.quantity == "stiffness" else c
            z.setdefault((e.method, e.quantity), []).append((e.value - truth) / e.std)
    assert len(z) == 5
    for key, values in z.items():
        values = np.array(values)
        assert 0.7 <= np.std(values) <= 1.4, (key, np.std(values))
        assert np.mean(np.abs(values) <= 3) >= 0.97, key


def test_noisy_result_is_close_and_std_is_small():
    res, per, _ = run(1e-2, 1e-3, [10.0, 20.0], 1e-6, 7)
    assert res.stiffness.std / 1e-2 < 1e-3
    assert res.damping.std / 1e-3 < 1e-2
    assert abs(res.damping.value / 1e-3 - 1) < 5 * res.damping.std / 1e-3
    for fd in per:
        assert fd.result.theta4_over_theta2.phase_std > 0
        assert fd.result.theta4_over_tau2.magnitude_std > 0


def test_stiff_sample_says_it_is_not_resolved():
    soft, _, _ = run(1e-2, 1e-3, [10.0, 20.0], 1e-6, 3)
    stiff, _, _ = run(10.0, 1e-3, [10.0, 20.0], 1e-6, 3)
    assert "tip stiffness" in stiff.stiffness.note
    assert "tip stiffness" not in soft.stiffness.note
    assert stiff.stiffness.std / 10.0 > 5 * soft.stiffness.std / 1e-2


def test_weak_damping_says_it_is_not_resolved():
    res, _, _ = run(1.0, 1e-6, [2.0, 5.0], 1e-6, 4)
    assert res.damping.std > 0.3 * 1e-6
    assert "c is not resolved" in res.damping.note and "higher frequencies" in res.damping.note


def test_direct_k_is_taken_when_more_precise():
    # a short, noisy static block and long, clean excitation blocks
    rng = np.random.default_rng(5)
    op, _, static, blocks = synthetic(1e-2, 1e-2, [10.0, 20.0], 1e-6, rng, static_time=0.02)
    k_est, op2, grip = analyse_grip(G, static)
    per = [analyse_frequency(G, op2, b, w, "torque", k_est.value)
           for b, w in zip(blocks, [10.0, 20.0], strict=True)]
    res = analyse_measurement(G, k_est, op2, per, grip=grip, finite_amplitude=False)
    direct = next(e for e in res.estimates if e.method == "direct" and e.quantity == "stiffness")
    if direct.std < k_est.std:
        assert res.stiffness.method == "direct" and "more precise" in res.stiffness.note
    else:
        assert res.stiffness.method == "static"


def test_reference_mode_uses_the_readout_noise_estimate():
    res, per, _ = run(1e-2, 1e-3, [10.0], 1e-6, 6, mode="reference")
    assert per[0].extra["noise"] == "readout" and per[0].mode == "reference"
    # the recorded torque is the command applied: no readout noise on it
    assert not np.any(per[0].cov[4:, :]) and not np.any(per[0].phasors[2].cov)
    assert np.all(np.diag(per[0].cov)[:4] > 0)
    assert abs(res.damping.value / 1e-3 - 1) < 5 * res.damping.std / 1e-3


def test_no_frequencies_gives_no_damping():
    rng = np.random.default_rng(0)
    _, _, static, _ = synthetic(1e-2, 1e-3, [], 1e-6, rng)
    k_est, op, grip = analyse_grip(G, static)
    assert isinstance(k_est, Estimate) and k_est.method == "static" and k_est.quantity == "stiffness" and k_est.unit == "N/m"
    res = analyse_measurement(G, k_est, op, [], grip=grip, finite_amplitude=False)
    assert res.damping is None and res.stiffness == k_est
    assert grip.angle_cov.shape == (2, 2) and grip.n == static.t.size


def test_frequency_data_type_and_settle_periods():
    rng = np.random.default_rng(1)
    op, _, _, blocks = synthetic(1e-2, 1e-3, [20.0], 0.0, rng, periods=2)
    fd = analyse_frequency(G, op, blocks[0], 20.0, "torque", 1e-2, settle_periods=7)
    assert isinstance(fd, FrequencyData) and fd.result.settle_periods == 7


def test_a_frequency_analysed_without_its_balance_has_the_same_result():
    """What the settling test asks for (balance=False): the result alone, no block balance."""
    rng = np.random.default_rng(1)
    op, _, _, blocks = synthetic(1e-2, 1e-3, [20.0], 1e-6, rng, periods=8)
    full = analyse_frequency(G, op, blocks[0], 20.0, "torque", 1e-2)
    bare = analyse_frequency(G, op, blocks[0], 20.0, "torque", 1e-2, balance=False)
    assert full.balance is not None and bare.balance is None
    assert bare.result == full.result


def test_a_frequency_analysed_without_its_inversions_has_the_same_ratios():
    """The settling test's one-period estimates (inversions=False): the ratios of the full
    analysis, to the last bit, and no damping (None, branch "none"), nor block C's peak and rms
    amplitudes (nan)."""
    rng = np.random.default_rng(1)
    op, _, _, blocks = synthetic(1e-2, 1e-3, [20.0], 1e-6, rng, periods=8)
    full_data = analyse_frequency(G, op, blocks[0], 20.0, "torque", 1e-2)
    bare_data = analyse_frequency(G, op, blocks[0], 20.0, "torque", 1e-2, balance=False,
                                  inversions=False)
    full, bare = full_data.result, bare_data.result
    assert math.isnan(bare_data.amplitude_rms) and math.isnan(bare_data.amplitude_peak)
    assert full_data.amplitude_rms == pytest.approx(full.amplitude_theta4, rel=1e-2)
    assert full.damping_from_amplitude == pytest.approx(1e-3, rel=0.05)
    assert bare.damping_from_amplitude is None and bare.damping_from_phase is None
    assert bare.phase_branch == "none"
    assert (bare.theta4_over_theta2, bare.theta4_over_tau2, bare.amplitude_theta4) == (
        full.theta4_over_theta2, full.theta4_over_tau2, full.amplitude_theta4)


def test_bad_input_is_refused():
    rng = np.random.default_rng(2)
    op, _, static, blocks = synthetic(1e-2, 1e-3, [20.0], 1e-6, rng, periods=2)
    with pytest.raises(ValueError, match="mode"):
        analyse_frequency(G, op, blocks[0], 20.0, "voltage", 1e-2)
    with pytest.raises(ValueError, match="k_static"):
        analyse_frequency(G, op, blocks[0], 20.0, "torque", "0.01")
    empty = SampleBlock.concatenate([])
    with pytest.raises(ValueError, match="empty"):
        analyse_grip(G, empty)
    short = SampleBlock(*(getattr(static, f)[:10] for f in ("t", "theta2", "theta4", "tau2", "v2", "v4")))
    with pytest.raises(ValueError, match="samples"):
        analyse_grip(G, short)


def test_batch_means_honest_on_correlated_noise():
    rng = np.random.default_rng(8)
    n, phi = 20_000, 0.95  # correlation time ~ 20 samples, batches of 625
    means, stds = [], []
    for _ in range(300):
        x = lfilter([1.0], [1.0, -phi], rng.standard_normal(n))
        means.append(x.mean())
        stds.append(math.sqrt(batch_mean_cov(x)[0, 0]))
    assert np.mean(stds) == pytest.approx(np.std(means), rel=0.12)
    naive = np.std(x) / math.sqrt(n)
    assert np.mean(stds) > 4 * naive  # the naive std would be far too small


def test_ratio_propagation():
    rng = np.random.default_rng(9)
    num, den = 1.0 + 0.5j, 0.3 - 2.0j
    cov = np.diag([1e-4, 2e-4, 1e-4, 3e-4])
    cov[0, 2] = cov[2, 0] = 5e-5
    z, zc = ratio(num, den, cov)
    assert z == num / den
    d = rng.multivariate_normal([num.real, num.imag, den.real, den.imag], cov, size=20000)
    zs = (d[:, 0] + 1j * d[:, 1]) / (d[:, 2] + 1j * d[:, 3])
    emp = np.cov(np.vstack([zs.real, zs.imag]))
    assert np.allclose(emp, zc, rtol=0.1, atol=0.05 * np.max(zc))
    with pytest.raises(ValueError, match="zero"):
        ratio(num, 0j, cov)


def test_without_a_usable_static_k_the_direct_estimate_still_works():
    rng = np.random.default_rng(3)
    op, _, static, blocks = synthetic(1e-2, 1e-3, [10.0, 20.0], 0.0, rng, periods=3)
    _, op2, grip = analyse_grip(G, static)
    per = [analyse_frequency(G, op2, b, w, "torque", -1.0)
           for b, w in zip(blocks, [10.0, 20.0], strict=True)]
    for fd in per:
        assert fd.result.damping_from_amplitude is None and fd.result.phase_branch == "none"
    bad_k = Estimate("stiffness", -1.0, 1e-12, "static")
    res = analyse_measurement(G, bad_k, op2, per, grip=grip, finite_amplitude=False)
    assert abs(res.stiffness.value / 1e-2 - 1) < 1e-9 and res.stiffness.method == "direct"
    assert "instead of the static" in res.stiffness.note
    assert abs(res.damping.value / 1e-3 - 1) < 1e-9
    amp = next(e for e in res.estimates if e.method == "amplitude")
    assert math.isnan(amp.value) and math.isinf(amp.std) and "static k" in amp.note


def test_creeping_grip_is_flagged_and_corrected():
    k, c = 1e-3, 0.1
    rng = np.random.default_rng(14)
    op, _, _, blocks = synthetic(k, c, [2.0, 5.0], 1e-6, rng)
    # A grip not yet at equilibrium: theta4 off by 2 %, creeping as Eq. 15 says (theta2 held).
    from instrument.linearization import geometry_terms

    th2, th4 = op.theta2, 1.02 * op.theta4
    gt = geometry_terms(G, th2, th4)
    l_s4 = G.jaw_length * float(gt.s4)
    w4 = (G.hinge_stiffness * th4 / l_s4 - k * float(gt.u0)) / (c * float(gt.U4)
                                                                  - G.hinge_damping / l_s4)
    n = 20_000
    t = np.arange(n) / RATE
    zero = np.zeros(n)
    static = SampleBlock(t, th2 + 1e-6 * rng.standard_normal(n),
                         th4 + w4 * (t - t.mean()) + 1e-6 * rng.standard_normal(n),
                         np.full(n, op.tau2), zero, zero)
    k_est, op2, grip = analyse_grip(G, static)
    assert grip.creep_sigma > 4 and "creeps" in k_est.note
    assert abs(k_est.value - k) > 5 * k_est.std  # Eq. 18 alone is biased
    per = [analyse_frequency(G, op2, b, w, "torque", k_est.value)
           for b, w in zip(blocks, [2.0, 5.0], strict=True)]
    res = analyse_measurement(G, k_est, op2, per, grip=grip, finite_amplitude=False)
    static_k = next(e for e in res.estimates if e.method == "static")
    assert "corrected for the creep" in static_k.note
    assert abs(static_k.value - k) < 4 * static_k.std
    assert abs(static_k.value - k) < 0.1 * abs(k_est.value - k)


def test_crb_takes_the_white_readout_noise_not_a_creeping_grip_s_batch_means():
    """The result's crb uses the static block's first-difference noise (1e-6 rad here), which
    a creep's curvature, counted as correlated noise by batch means, does not inflate."""
    import dataclasses

    from instrument.config import ProtocolConfig

    k, c, sigma = 1e-2, 1e-3, 1e-6
    rng = np.random.default_rng(16)
    op, _, _, blocks = synthetic(k, c, [5.0, 20.0], sigma, rng)
    n = 20_000
    t = np.arange(n) / RATE
    zero = np.zeros(n)
    bend = 2e-5 * np.exp(-t / 0.7)  # a relaxing grip: a creep that is not a straight line
    static = SampleBlock(t, op.theta2 + sigma * rng.standard_normal(n),
                         op.theta4 + bend + sigma * rng.standard_normal(n),
                         np.full(n, op.tau2), zero, zero)
    k_est, op2, grip = analyse_grip(G, static)
    assert abs(grip.noise_var / sigma**2 - 1) < 0.05
    assert np.mean(np.diag(grip.angle_cov)) * grip.n > 10 * sigma**2  # batch means inflated
    per = [analyse_frequency(G, op2, b, w, "torque", k_est.value)
           for b, w in zip(blocks, [5.0, 20.0], strict=True)]
    res = analyse_measurement(G, k_est, op2, per, grip=grip, finite_amplitude=False)
    crb = with_crb(res, G, ProtocolConfig(), per, grip, RATE)
    exact = dataclasses.replace(grip, noise_var=sigma**2)
    ref = with_crb(res, G, ProtocolConfig(), per, exact, RATE)
    for got, want in ((crb.stiffness, ref.stiffness), (crb.damping, ref.damping)):
        assert got.crb is not None and abs(got.crb / want.crb - 1) < 0.03
    old = with_crb(res, G, ProtocolConfig(), per, dataclasses.replace(grip, noise_var=math.nan),
                   RATE)  # the former noise, the means' covariance times n
    assert old.damping.crb > 3 * crb.damping.crb


def test_settled_grip_is_not_flagged():
    rng = np.random.default_rng(15)
    _, _, static, _ = synthetic(1e-2, 1e-3, [], 1e-6, rng, static_time=2.0)
    k_est, _, grip = analyse_grip(G, static)
    assert grip.creep_sigma < 4 and "creeps" not in k_est.note
    assert grip.rate_cov.shape == (2, 2)


def test_batch_trend_recovers_slopes_with_calibrated_std():
    rng = np.random.default_rng(16)
    t = np.arange(10_000) / RATE
    z = []
    for _ in range(200):
        x = np.vstack([3e-6 * t + 1e-6 * rng.standard_normal(t.size),
                       -2e-6 * t + 1e-6 * rng.standard_normal(t.size)])
        mean, slope, mean_cov, slope_cov = batch_trend(t, x)
        z.append((slope - [3e-6, -2e-6]) / np.sqrt(np.diag(slope_cov)))
    z = np.array(z)
    assert np.all(np.abs(np.std(z, axis=0) - 1) < 0.15)
    assert mean_cov.shape == (2, 2) and mean[0] == pytest.approx(3e-6 * t.mean(), abs=1e-7)


@pytest.mark.parametrize("noise", ["white", "readout", "local"])
def test_the_balance_from_the_lock_in_s_residuals_is_the_one_it_would_compute(noise):
    """The lock-in hands its residuals to jaw 4's balance: the same A, B, R, and the same
    covariance to round-off, as with the residuals recomputed from the coefficients."""
    from instrument.analysis import _block_balance
    from instrument.demodulation import demodulate_many, lockin_line_regressors

    rng = np.random.default_rng(4)
    n, w = 40000, 31.4
    t = 2.0 + np.arange(n) / 1e4
    th2 = -4e-3 + 2e-4 * np.sin(w * t) + 1e-6 * rng.standard_normal(n)
    th4 = 3e-3 + 1e-4 * np.sin(w * t - 0.3) + 1e-6 * rng.standard_normal(n)
    tau = -2e-9 + 2e-10 * np.sin(w * t)
    block = SampleBlock(t, th2, th4, tau, np.zeros(n), np.zeros(n))
    design = lockin_line_regressors(t, [w], 3)
    resid = np.empty((3, n))
    (x2, x4, _), _ = demodulate_many(t, [th2, th4, tau], w, drift=3, noise=noise,
                                     regressors=design, residuals=resid)
    given = _block_balance(DEFAULT_GRIPPER, block, [w], [x2], [x4], noise, design, resid[:2])
    coefs = [np.array([d.offset, d.phasor.real, -d.phasor.imag, *d.trend]) for d in (x2, x4)]
    recomputed = np.vstack([th2 - coefs[0] @ design, th4 - coefs[1] @ design])
    own = _block_balance(DEFAULT_GRIPPER, block, [w], [x2], [x4], noise, design, recomputed)
    assert (given.A, given.B, given.R) == (own.A, own.B, own.R)
    np.testing.assert_allclose(given.cov, own.cov, rtol=0, atol=1e-12 * np.max(np.abs(own.cov)))
    # and its Gram matrix: A A^T to round-off, the balance the same (R through the regressors'
    # means from the constant row, to round-off)
    gram = np.empty((6, 6))
    demodulate_many(t, [th2, th4, tau], w, drift=3, noise=noise, regressors=design,
                    residuals=resid, gram=gram)
    np.testing.assert_allclose(gram, design @ design.T, rtol=1e-13, atol=1e-9)
    with_gram = _block_balance(DEFAULT_GRIPPER, block, [w], [x2], [x4], noise, design,
                               resid[:2], gram)
    assert (with_gram.A, with_gram.B) == (given.A, given.B)
    assert with_gram.R == pytest.approx(given.R, rel=1e-14)
    np.testing.assert_allclose(with_gram.cov, given.cov, rtol=0,
                               atol=1e-12 * np.max(np.abs(given.cov)))
    with pytest.raises(ValueError, match="gram must be"):
        demodulate_many(t, [th2, th4, tau], w, drift=3, regressors=design, gram=np.empty((5, 5)))


def test_a_blocks_sampling_step_ignores_a_gap_and_is_bounded_in_cost():
    """The sampled-data correction's step: the median of the first STEP_SAMPLES steps, the
    clock's own step through a lost stretch of samples and on a long block alike."""
    from instrument.analysis import STEP_SAMPLES, _sampling_step

    t = 3.0 + np.arange(50_000) * 1e-4
    assert _sampling_step(t) == pytest.approx(1e-4, rel=1e-9)
    gapped = np.concatenate([t[:100], t[130:]])  # 30 samples lost
    assert _sampling_step(gapped) == pytest.approx(1e-4, rel=1e-9)
    assert _sampling_step(t[:5]) == pytest.approx(1e-4, rel=1e-9)
    assert STEP_SAMPLES < t.size
    rng = np.random.default_rng(3)
    for n in (2, 3, 10, 4096, 4097, 5000):  # numpy's median, odd and even counts
        clock = np.sort(rng.uniform(0, 1, n))
        assert _sampling_step(clock) == float(np.median(np.diff(clock[:STEP_SAMPLES + 1])))
