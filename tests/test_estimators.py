"""Static stiffness (block B), the direct estimator and the joint damping fits."""

import math

import numpy as np
import pytest

from instrument.equilibrium import equilibrium_for_torque, operating_point_from_angles
from instrument.estimators import (
    complex_matrix,
    creep_corrected_stiffness,
    direct_estimate,
    direct_terms,
    joint_damping,
    mismatch_scale,
    static_balance,
    static_stiffness,
)
from instrument.linearization import coefficients, theta_ratio, w21
from instrument.params import DEFAULT_GRIPPER, KelvinVoigt

G = DEFAULT_GRIPPER
KS = [1e-3, 1e-2, 1e-1, 1.0]
CS = [1e-4, 1e-3, 1e-2, 1e-1]
OMEGAS = np.array([2.0, 5.0, 10.0, 20.0])


def _case(k, c):
    sample = KelvinVoigt(k, c)
    op = equilibrium_for_torque(G, sample, -2e-9)
    return op, coefficients(G, sample, op)


# --------------------------------------------------------------------------- block B


@pytest.mark.parametrize("k", KS + [10.0])
def test_static_stiffness_noise_free(k):
    op, _ = _case(k, 0.0)
    st = static_stiffness(G, op.theta2, op.theta4)
    assert abs(st.k / k - 1) < 1e-9
    assert st.std == 0.0


def test_static_std_matches_monte_carlo():
    rng = np.random.default_rng(10)
    op, _ = _case(1e-2, 0.0)
    cov = np.array([[4e-16, 1e-16], [1e-16, 2e-16]])
    st = static_stiffness(G, op.theta2, op.theta4, cov)
    draws = rng.multivariate_normal([op.theta2, op.theta4], cov, size=4000)
    ks = [static_stiffness(G, a, b).k for a, b in draws]
    assert np.std(ks) == pytest.approx(st.std, rel=0.06)
    assert np.mean(ks) == pytest.approx(st.k, abs=4 * st.std / math.sqrt(len(ks)) + 1e-3 * st.std)


def test_static_std_grows_above_the_tip_stiffness():
    cov = 1e-16 * np.eye(2)
    rel = []
    for k in [1.0, 3.0, 10.0, 30.0]:
        op, _ = _case(k, 0.0)
        st = static_stiffness(G, op.theta2, op.theta4, cov)
        rel.append(st.std / st.k)
    assert all(b > 2 * a for a, b in zip(rel, rel[1:], strict=False))
    assert G.tip_stiffness == pytest.approx(0.134, rel=0.01)


def test_static_bad_input():
    with pytest.raises(ValueError, match="finite"):
        static_stiffness(G, math.nan, -1e-3)
    with pytest.raises(ValueError, match="not deformed"):
        static_stiffness(G, 0.0, 0.0)
    with pytest.raises(ValueError, match="2x2"):
        static_stiffness(G, -6e-3, -4e-4, np.eye(3))


# --------------------------------------------------------------------------- direct


@pytest.mark.parametrize("k", KS)
@pytest.mark.parametrize("c", CS)
def test_direct_terms_vanish_on_model_data(k, c):
    op, co = _case(k, c)
    h = theta_ratio(co, OMEGAS)
    terms = direct_terms(G, op, OMEGAS, h)
    resid = k * terms.gk + c * terms.gc - terms.r  # Eq. 38, second row
    assert np.all(np.abs(resid) <= 1e-12 * np.abs(terms.r))
    # de/dH = p4, the polynomial a42 s^2 + a41 s + a40 of the true sample
    s = 1j * OMEGAS
    p4 = (co.a42 * s + co.a41) * s + co.a40
    assert np.allclose(terms.p4(k, c), p4, rtol=1e-12)


@pytest.mark.parametrize("k", KS)
@pytest.mark.parametrize("c", CS)
def test_direct_estimate_exact_noise_free(k, c):
    op, co = _case(k, c)
    h = theta_ratio(co, OMEGAS)
    fit = direct_estimate(G, op, OMEGAS, h, np.zeros((4, 2, 2)))
    assert abs(fit.k / k - 1) < 1e-9 and abs(fit.c / c - 1) < 1e-9
    one = direct_estimate(G, op, OMEGAS[2:3], h[2:3], np.zeros((1, 2, 2)))
    assert abs(one.k / k - 1) < 1e-9 and abs(one.c / c - 1) < 1e-9  # one frequency suffices
    assert one.dof == 0 and fit.dof == 6


def _noisy_h(rng, h, rel=1e-3):
    covs, draws = [], []
    for z in h:
        s = rel * abs(z)
        cov = np.array([[s**2, 0.3 * s**2], [0.3 * s**2, 0.5 * s**2]])
        d = rng.multivariate_normal([0, 0], cov)
        covs.append(cov)
        draws.append(z + d[0] + 1j * d[1])
    return np.array(draws), np.array(covs)


def test_direct_estimate_covariance_calibrated():
    rng = np.random.default_rng(11)
    k, c = 1e-2, 1e-3
    op, co = _case(k, c)
    h = theta_ratio(co, OMEGAS)
    z = []
    for _ in range(400):
        hn, covs = _noisy_h(rng, h)
        fit = direct_estimate(G, op, OMEGAS, hn, covs)
        z.append([(fit.k - k) / fit.k_std, (fit.c - c) / fit.c_std])
    z = np.array(z)
    assert np.all(np.abs(np.std(z, axis=0) - 1) < 0.12)
    assert np.all(np.abs(np.mean(z, axis=0)) < 0.2)


def _propagated_cov(op, h, covs, step=1e-7):
    """J cov(H) J^T with J = d(k, c)/d(Re H, Im H) of the estimator, by central differences."""
    jac = np.zeros((2, 2 * len(h)))
    for j in range(len(h)):
        for part, unit in enumerate((1.0, 1j)):
            dz = step * abs(h[j]) * unit
            hp, hm = h.copy(), h.copy()
            hp[j] += dz
            hm[j] -= dz
            fp = direct_estimate(G, op, OMEGAS, hp, covs)
            fm = direct_estimate(G, op, OMEGAS, hm, covs)
            jac[:, 2 * j + part] = (np.array([fp.k, fp.c]) - np.array([fm.k, fm.c])) / (
                2 * step * abs(h[j]))
    big = np.zeros((2 * len(h), 2 * len(h)))
    for j, cov in enumerate(covs):
        big[2 * j:2 * j + 2, 2 * j:2 * j + 2] = cov
    return jac @ big @ jac.T


@pytest.mark.parametrize("k, c", [(1e-2, 1e-3), (1.0, 1e-1), (1e-3, 1e-1)])
def test_direct_estimate_covariance_is_the_propagated_covariance(k, c):
    """The reported cov equals J cov(H) J^T of the estimator itself (weights right: GLS).

    With anisotropic, correlated errors in H, rotated from one frequency to the next, a fit
    weighted by anything but the inverse covariance of its equations' errors reports a cov
    that is not what its own sensitivity to H propagates (deterministic, no draws).
    """
    op, co = _case(k, c)
    h = theta_ratio(co, OMEGAS)
    covs = []
    for j, z in enumerate(h):
        s = 1e-4 * abs(z)
        rot = np.array([[np.cos(0.7 * j), -np.sin(0.7 * j)], [np.sin(0.7 * j), np.cos(0.7 * j)]])
        covs.append(rot @ np.diag([s**2, 0.01 * s**2]) @ rot.T)
    covs = np.array(covs)
    fit = direct_estimate(G, op, OMEGAS, h, covs)
    assert fit.scale == 1.0  # exact data: no misfit widening
    expected = _propagated_cov(op, h, covs)
    for i in range(2):
        assert fit.cov[i, i] == pytest.approx(expected[i, i], rel=1e-3), (fit.cov, expected)
    corr = fit.cov[0, 1] / math.sqrt(fit.cov[0, 0] * fit.cov[1, 1])
    assert corr == pytest.approx(expected[0, 1] / math.sqrt(expected[0, 0] * expected[1, 1]),
                                 abs=1e-3)


def test_direct_estimate_propagates_the_operating_point():
    rng = np.random.default_rng(12)
    k, c = 1e-2, 1e-3
    op, co = _case(k, c)
    h = theta_ratio(co, OMEGAS)
    covs = np.array([1e-22 * np.eye(2)] * 4)  # almost exact H: the grip point dominates
    op_cov = np.array([[1e-14, 3e-15], [3e-15, 5e-15]])
    fit = direct_estimate(G, op, OMEGAS, h, covs, op_cov=op_cov)
    bare = direct_estimate(G, op, OMEGAS, h, covs)
    assert fit.k_std > 3 * bare.k_std
    ks, cs = [], []
    for a, b in rng.multivariate_normal([op.theta2, op.theta4], op_cov, size=300):
        f = direct_estimate(G, operating_point_from_angles(G, a, b, op.tau2), OMEGAS, h, covs)
        ks.append(f.k)
        cs.append(f.c)
    assert np.std(ks) == pytest.approx(math.sqrt(fit.k_std**2 - bare.k_std**2), rel=0.15)
    assert np.std(cs) == pytest.approx(math.sqrt(fit.c_std**2 - bare.c_std**2), rel=0.15)


def test_direct_estimate_bad_input():
    op, co = _case(1e-2, 1e-3)
    h = theta_ratio(co, OMEGAS)
    with pytest.raises(ValueError, match="same"):
        direct_estimate(G, op, OMEGAS, h[:2], np.zeros((4, 2, 2)))
    with pytest.raises(ValueError, match="finite"):
        direct_estimate(G, op, OMEGAS, h * np.nan, np.zeros((4, 2, 2)))
    with pytest.raises(ValueError, match="> 0"):
        direct_estimate(G, op, -OMEGAS, h, np.zeros((4, 2, 2)))


def test_complex_matrix():
    z, w = 1.5 - 0.3j, -0.2 + 2.0j
    assert complex_matrix(z) @ np.array([w.real, w.imag]) == pytest.approx(
        np.array([(z * w).real, (z * w).imag])
    )


# --------------------------------------------------------------------------- joint


@pytest.mark.parametrize("k", KS)
@pytest.mark.parametrize("c", CS)
def test_joint_damping_noise_free(k, c):
    op, co = _case(k, c)
    mag = np.abs(w21(co, OMEGAS))
    fit = joint_damping(G, op, k, OMEGAS, mag, np.zeros(4))
    assert abs(fit.c / c - 1) < 1e-6
    ph = np.angle(theta_ratio(co, OMEGAS))
    fit = joint_damping(G, op, k, OMEGAS, ph, np.zeros(4), observable="phase", quantity="h",
                        hint=c)
    assert abs(fit.c / c - 1) < 1e-6


def test_joint_damping_std_calibrated_and_includes_k():
    rng = np.random.default_rng(13)
    k, c = 1e-2, 1e-3
    op, co = _case(k, c)
    mag = np.abs(w21(co, OMEGAS))
    sig = 2e-3 * mag
    z = []
    for _ in range(300):
        fit = joint_damping(G, op, k, OMEGAS, mag + sig * rng.standard_normal(4), sig)
        z.append((fit.c - c) / fit.std)
    assert abs(np.std(z) - 1) < 0.13
    base = joint_damping(G, op, k, OMEGAS, mag, sig)
    with_k = joint_damping(G, op, k, OMEGAS, mag, sig, k_std=1e-3 * k)
    assert with_k.std > base.std
    assert not base.ambiguous


def _slow_joint(op, k, values, stds, observable, quantity, c_near):
    """c and its curvature std at the stationary point of chi2 near ``c_near``, independently:
    chi2's gradient in log10 c through inversion.response (the full Eqs. 37-42 at every
    evaluation), its root by brentq, the std from the residuals' derivative there."""
    from scipy.optimize import brentq

    from instrument.inversion import response

    def resid(lc):
        z = response(G, op, k, OMEGAS, 10.0**lc, quantity)
        model = np.abs(z) if observable == "magnitude" else np.angle(z)
        diff = model - values
        if observable == "phase":
            diff = np.angle(np.exp(1j * diff))
        return diff / stds

    def jac(lc, h=1e-5):
        return (resid(lc + h) - resid(lc - h)) / (2 * h)

    lc0 = math.log10(c_near)
    root = brentq(lambda lc: jac(lc) @ resid(lc), lc0 - 0.05, lc0 + 0.05, xtol=1e-15,
                  rtol=1e-15)
    j = jac(root)
    c = 10.0**root
    return c, c * math.log(10) / math.sqrt(j @ j)


def _noisy_draws(co, rng, draws: int = 5):
    """(observable, quantity, values, stds): ``draws`` noisy copies of |W21| and of arg H at
    OMEGAS (std 3e-3 relative and 3e-3 rad)."""
    for _ in range(draws):
        for observable, quantity, clean in (
                ("magnitude", "w21", np.abs(w21(co, OMEGAS))),
                ("phase", "h", np.angle(theta_ratio(co, OMEGAS)))):
            sig = 3e-3 * np.abs(clean) if observable == "magnitude" else np.full(4, 3e-3)
            yield observable, quantity, clean + sig * rng.standard_normal(4), sig


@pytest.mark.parametrize("k, c", [(1e-2, 1e-3), (1.0, 1e-2), (1e-3, 1e-4)])
def test_joint_damping_lands_on_the_stationary_point_found_independently(k, c):
    """Over 5 noisy draws per sample and both observables the Gauss-Newton fit (the c-affine
    form, its stopping rule) gives the c of the independent slow path to 1e-9 (or 1e-7 of the
    std, where chi2 is flat) and its std to 1e-6."""
    op, co = _case(k, c)
    for observable, quantity, values, sig in _noisy_draws(co, np.random.default_rng(21)):
        fit = joint_damping(G, op, k, OMEGAS, values, sig, observable=observable,
                            quantity=quantity, hint=c)
        assert fit.chi2 < 30  # a fit without misfit: its std is the curvature's
        slow_c, slow_std = _slow_joint(op, k, values, sig, observable, quantity, fit.c)
        # where chi2 is flat (|W21| at k = 1 N/m barely moves with c) round-off in the model
        # limits where either path puts the root: a 1e-7 part of the std
        assert abs(fit.c - slow_c) <= 1e-9 * slow_c + 1e-7 * slow_std
        assert fit.std == pytest.approx(slow_std, rel=1e-6)


def test_joint_damping_single_phase_is_ambiguous():
    k, c = 1e-2, 1e-2
    op, co = _case(k, c)
    ph = np.angle(theta_ratio(co, OMEGAS[3:]))
    fit = joint_damping(G, op, k, OMEGAS[3:], ph, [1e-3], observable="phase", quantity="h")
    assert fit.ambiguous and "ambiguous" in fit.note
    picked = joint_damping(G, op, k, OMEGAS[3:], ph, [1e-3], observable="phase", quantity="h",
                           hint=c)
    assert abs(picked.c / c - 1) < 1e-6


def test_joint_damping_from_a_start_is_the_searched_fit_and_stays_in_its_basin():
    """``start`` skips the grid search: from the searched fit's own c (or 5 % off it) the
    Gauss-Newton lands on the same c (to 1e-12) and std, over 5 noisy draws and both
    observables; in the single-phase case that has two minima, a start near each gives that
    one, never ambiguous; a start outside the bracket is taken into it; a c <= 0 is refused."""
    k, c = 1e-2, 1e-3
    op, co = _case(k, c)
    for observable, quantity, values, sig in _noisy_draws(co, np.random.default_rng(8)):
        kw = dict(observable=observable, quantity=quantity, k_std=1e-3 * k)
        searched = joint_damping(G, op, k, OMEGAS, values, sig, hint=c, **kw)
        for start in (searched.c, 1.05 * searched.c, 0.95 * searched.c):
            fit = joint_damping(G, op, k, OMEGAS, values, sig, start=start, **kw)
            assert fit.c == pytest.approx(searched.c, rel=1e-12)
            assert fit.std == pytest.approx(searched.std, rel=1e-6)
            assert not fit.ambiguous
    c2 = 1e-2
    op2, co2 = _case(k, c2)
    ph = np.angle(theta_ratio(co2, OMEGAS[3:]))
    kw = dict(observable="phase", quantity="h")
    both = joint_damping(G, op2, k, OMEGAS[3:], ph, [1e-3], **kw)
    assert both.ambiguous
    basins = []
    for near in (c2, 3e-5):
        hinted = joint_damping(G, op2, k, OMEGAS[3:], ph, [1e-3], hint=near, **kw)
        started = joint_damping(G, op2, k, OMEGAS[3:], ph, [1e-3], start=hinted.c, **kw)
        assert started.c == pytest.approx(hinted.c, rel=1e-12) and not started.ambiguous
        basins.append(started.c)
    assert basins[0] == pytest.approx(c2, rel=1e-6) and basins[1] < 0.5 * c2  # two minima
    edge = joint_damping(G, op, k, OMEGAS, np.abs(w21(co, OMEGAS)), np.zeros(4), start=1e9)
    assert edge.c == pytest.approx(c, rel=1e-6)  # taken into the bracket, then descended
    with pytest.raises(ValueError, match="start"):
        joint_damping(G, op, k, OMEGAS, np.abs(w21(co, OMEGAS)), np.zeros(4), start=0.0)


def test_the_direct_fits_2x2_pseudo_inverse_is_numpys():
    """``direct._pinv_2x2`` against numpy's pinv: 2000 Gram matrices of columns scaled 1e5
    apart (to 1e-14 of the largest element), a singular one and an ill-conditioned one
    (numpy's own path there)."""
    from instrument.estimators.direct import _pinv_2x2

    rng = np.random.default_rng(2)
    for _ in range(2000):
        a = rng.standard_normal((9, 2)) * np.array([1e3, 1e-2])
        m = a.T @ a
        ref = np.linalg.pinv(m)
        assert np.max(np.abs(_pinv_2x2(m) - ref)) <= 1e-14 * np.max(np.abs(ref))
    for m in (np.array([[1.0, 1.0], [1.0, 1.0]]), np.array([[1.0, 1.0], [1.0, 1.0 + 1e-13]])):
        np.testing.assert_array_equal(_pinv_2x2(m), np.linalg.pinv(m))
    for scale in (1e-8, 1e-20):  # a column of round-off: numpy's cut-off, not a huge inverse
        a = rng.standard_normal((9, 2)) * np.array([1.0, scale])
        m = a.T @ a
        np.testing.assert_array_equal(_pinv_2x2(m), np.linalg.pinv(m))


def test_misfit_widens_the_covariance():
    k, c = 1e-2, 1e-3
    op, co = _case(k, c)
    h = theta_ratio(co, OMEGAS)
    covs = np.array([(1e-6 * abs(z)) ** 2 * np.eye(2) for z in h])
    clean = direct_estimate(G, op, OMEGAS, h, covs)
    assert clean.scale == 1.0
    bent = h * np.array([1.0, 1.0, 1.0, 1.0 + 1e-4])  # one frequency off the model
    fit = direct_estimate(G, op, OMEGAS, bent, covs)
    assert fit.scale == pytest.approx(fit.chi2 / fit.dof) and fit.scale > 10
    assert fit.k_std > 3 * clean.k_std
    assert mismatch_scale(5.0, 6) == 1.0 and mismatch_scale(60.0, 6) == 10.0
    assert mismatch_scale(1e9, 0) == 1.0


def test_creep_correction_reduces_to_eq18_and_recovers_k():
    from instrument.linearization import geometry_terms

    k, c = 1e-3, 0.1
    op, _ = _case(k, c)
    still = creep_corrected_stiffness(G, op.theta2, op.theta4, 0.0, 0.0, c)
    assert still.k == pytest.approx(static_stiffness(G, op.theta2, op.theta4).k, rel=1e-12)
    th2, th4 = op.theta2, 1.05 * op.theta4  # off equilibrium, creeping per Eq. 15
    gt = geometry_terms(G, th2, th4)
    l_s4 = G.jaw_length * float(gt.s4)
    w4 = (G.hinge_stiffness * th4 / l_s4 - k * float(gt.u0)) / (c * float(gt.U4)
                                                                  - G.hinge_damping / l_s4)
    cov = np.diag([1e-18, 1e-18, 1e-16, 1e-16, (1e-3 * c) ** 2])
    moving = creep_corrected_stiffness(G, th2, th4, 0.0, w4, c, cov)
    assert moving.k == pytest.approx(k, rel=1e-9)
    assert abs(static_stiffness(G, th2, th4).k / k - 1) > 0.04  # Eq. 18 alone is off
    assert moving.std > 0
    with pytest.raises(ValueError, match="5x5"):
        creep_corrected_stiffness(G, th2, th4, 0.0, w4, c, np.eye(2))


def test_creep_corrected_std_matches_monte_carlo():
    """The creep-corrected k's std against the spread of k over draws of its five inputs."""
    rng = np.random.default_rng(12)
    k, c = 1e-3, 0.1
    op, _ = _case(k, c)
    x0 = np.array([op.theta2, 1.05 * op.theta4, 2e-7, 5e-7, c])
    # Correlated angles, noisy rates, c known to 2 %: every input contributes.
    cov = np.diag([4e-16, 2e-16, 1e-14, 4e-14, (0.02 * c) ** 2])
    cov[0, 1] = cov[1, 0] = 1e-16
    st = creep_corrected_stiffness(G, *x0, cov)
    draws = rng.multivariate_normal(x0, cov, size=3000)
    ks = np.array([creep_corrected_stiffness(G, *d).k for d in draws])
    # 3000 draws: the sample std is within 4 % of the truth with probability > 0.99.
    assert np.std(ks) == pytest.approx(st.std, rel=0.05)
    assert st.std > 1e-3 * abs(st.k)  # a spread the check can see


def test_static_balance_is_eq18_and_sharpens_k():
    rng = np.random.default_rng(17)
    k, c = 1e-2, 1e-3
    op, co = _case(k, c)
    mean_cov = np.array([[4e-16, 1e-16], [1e-16, 2e-16]])
    bal = static_balance(G, op.theta2, op.theta4, 0.0, 0.0, mean_cov, np.zeros((2, 2)))
    assert k * bal.A == pytest.approx(bal.R, rel=1e-12)  # Eq. 18 at rest
    h = theta_ratio(co, OMEGAS)
    exact = direct_estimate(G, op, OMEGAS, h, np.zeros((4, 2, 2)), balances=(bal,))
    assert abs(exact.k / k - 1) < 1e-9 and abs(exact.c / c - 1) < 1e-9
    z, stds, bare_stds = [], [], []
    for _ in range(300):
        hn, covs = _noisy_h(rng, h)
        a, b = rng.multivariate_normal([op.theta2, op.theta4], mean_cov)
        noisy = static_balance(G, a, b, 0.0, 0.0, mean_cov, np.zeros((2, 2)))
        fit = direct_estimate(G, op, OMEGAS, hn, covs, balances=(noisy,))
        z.append([(fit.k - k) / fit.k_std, (fit.c - c) / fit.c_std])
        stds.append(fit.k_std)
        bare_stds.append(direct_estimate(G, op, OMEGAS, hn, covs).k_std)
    z = np.array(z)
    assert np.all(np.abs(np.std(z, axis=0) - 1) < 0.13)
    assert np.mean(stds) < 0.5 * np.mean(bare_stds)  # the balance carries k


def test_closed_form_whitening_is_the_cholesky_factor_of_the_inverse():
    """_solve's closed-form 2x2 whitening: W^T W = C^-1, W the transposed Cholesky factor."""
    from instrument.estimators.direct import _whiten2

    rng = np.random.default_rng(3)
    x = rng.normal(size=(50, 2, 2)) * np.logspace(-12, 3, 50)[:, None, None]
    cov = x @ np.swapaxes(x, 1, 2) + 1e-3 * np.abs(x).max(axis=(1, 2))[:, None, None] ** 2 * np.eye(2)
    w = np.zeros_like(cov)
    for i, c in enumerate(cov):
        w[i, 0, 0], w[i, 0, 1], w[i, 1, 1] = _whiten2(c[0, 0], c[0, 1], c[1, 0], c[1, 1])
    ref = np.swapaxes(np.linalg.cholesky(np.linalg.inv(cov)), 1, 2)
    assert np.allclose(w, ref, rtol=1e-10, atol=0.0)
    assert np.allclose(np.swapaxes(w, 1, 2) @ w @ cov, np.eye(2), rtol=0, atol=1e-10)


def test_the_arms_on_arrays_are_the_one_point_ones_to_the_last_bit():
    """``_arm`` and ``_rate_arm`` (through geometry_terms' array path) on a noisy orbit,
    strided and 2-D inputs included, against the same at one point (its scalar path) for 200
    of the points; the shapes follow the inputs'."""
    from instrument.estimators import direct

    rng = np.random.default_rng(3)
    n = 20_000
    t = np.arange(n) * 1e-4
    th2 = -6.2e-3 + 1e-4 * np.sin(30 * t) + 1e-6 * rng.standard_normal(n)
    th4 = -4.3e-4 + 1e-4 * np.cos(30 * t) + 1e-6 * rng.standard_normal(n)
    for a, b in ((th2, th4), (th2[::3], th4[::3]), (th2.reshape(100, -1), th4.reshape(100, -1))):
        arm = direct._arm(DEFAULT_GRIPPER, a, b)[0]
        rates = direct._rate_arm(DEFAULT_GRIPPER, a, b)
        assert arm.shape == a.shape and rates.shape == (2,) + a.shape
        for i in rng.choice(a.size, 200, replace=False):
            x2, x4 = float(a.reshape(-1)[i]), float(b.reshape(-1)[i])
            assert arm.reshape(-1)[i] == direct._arm(DEFAULT_GRIPPER, x2, x4)[0]
            assert np.array_equal(rates.reshape(2, -1)[:, i],
                                  direct._rate_arm(DEFAULT_GRIPPER, x2, x4))


def test_the_balances_one_pass_sums_are_the_numpy_means_of_the_arms():
    """``direct._balance_sums`` (A on the samples, B on the fitted orbit, in one pass, the
    jaws' cosines by angle addition) against their numpy specification on ``_arm`` and
    ``_rate_arm`` (to round-off of a sum over 200 000 samples), and ``_balance_gradients`` against
    ``_arm_grad`` and central differences of ``_rate_arm`` (to the round-off a step of 1e-6 of
    the angle amplifies: 2e-6 and 2e-5 of the largest value; 4e-7 and 5e-6 seen); with
    rotations beyond ``SMALL_ROTATION`` too (math's trigonometry there)."""
    from instrument.demodulation import lockin_rate_map, lockin_regressors
    from instrument.estimators import direct

    rng = np.random.default_rng(5)
    n, omega = 200_000, 30.0
    t = np.arange(n) * 1e-4
    design = lockin_regressors(t, omega, 3)
    dmap = lockin_rate_map([omega], 3, 0.5 * (t[-1] - t[0]))
    p = DEFAULT_GRIPPER
    geom = direct._near_geometry(p)
    # jaw rotations of a few mrad; up to 0.25 rad; and a few mrad fitted with raw samples
    # beyond SMALL_ROTATION in a middle stretch only (the runs there sample by sample)
    bump = np.where((np.arange(n) > n // 3) & (np.arange(n) < n // 2), 0.2, 0.0)
    for scale, extra in ((1.0, 0.0), (40.0, 0.0), (1.0, bump)):
        c2 = np.array([-6.2e-3, 1e-4, -2e-5, 1e-7, -3e-8, 2e-9]) * scale
        c4 = np.array([-4.3e-4, 3e-5, 1e-4, -2e-7, 1e-8, 0.0]) * scale
        th2 = c2 @ design + 1e-6 * rng.standard_normal(n) + extra
        th4 = c4 @ design + 1e-6 * rng.standard_normal(n)
        r2, r4 = c2 @ dmap, c4 @ dmap
        big_a, big_b, max2, max4 = direct._balance_sums(th2, th4, design, c2, c4, r2, r4, geom)
        fit2, fit4 = c2 @ design, c4 @ design
        arm = direct._arm(p, th2, th4)[0]
        rarm = direct._rate_arm(p, fit2, fit4)
        ref_b = np.mean(rarm[0] * (r2 @ design) + rarm[1] * (r4 @ design))
        assert big_a == pytest.approx(np.mean(arm), rel=1e-13, abs=0)
        assert big_b == pytest.approx(ref_b, rel=1e-11, abs=0)
        assert (max2, max4) == pytest.approx((np.max(np.abs(fit2)), np.max(np.abs(fit4))),
                                             rel=1e-15)
        fs2, fs4 = fit2[::40], fit4[::40]
        h = (1e-6 * max2 + 1e-12, 1e-6 * max4 + 1e-12)
        ga, rarm_s, drarm = (np.empty((2, fs2.size)), np.empty((2, fs2.size)),
                             np.empty((2, 2, fs2.size)))
        direct._balance_gradients(fs2, fs4, h[0], h[1], geom, ga, rarm_s, drarm)
        ref_ga = direct._arm_grad(p, fs2, fs4)
        # a 1-ulp change of a cosine moves u - rest (a difference of near-equal lengths) by
        # ~1e-13 of itself, which a step of 1e-6 of the angle turns into ~1e-7 of the slope
        print("ga", scale, np.max(np.abs(ga - ref_ga)) / np.max(np.abs(ref_ga)))
        assert np.allclose(ga, ref_ga, rtol=1e-6, atol=1e-6 * np.max(np.abs(ref_ga)))
        assert np.allclose(rarm_s, direct._rate_arm(p, fs2, fs4), rtol=1e-14, atol=0)
        for i, shifted in enumerate(((fs2 + h[0], fs4), (fs2, fs4 + h[1]))):
            minus = (fs2 - h[0], fs4) if i == 0 else (fs2, fs4 - h[1])
            ref = (direct._rate_arm(p, *shifted) - direct._rate_arm(p, *minus)) / (2 * h[i])
            assert np.max(np.abs(drarm[i] - ref)) <= 2e-5 * np.max(np.abs(ref))


def test_the_balance_terms_on_an_orbit_are_the_numpy_means():
    """``balance_terms`` (one compiled pass, vectorised where the rotations are small) against
    the means of ``_arm`` and ``_rate_arm`` (numpy, through geometry_terms) on 20 periods of
    an orbit of a few mrad and on one reaching 0.25 rad (math's trigonometry there): A to
    1e-13, B (a near-cancelling mean of rates) to 1e-11 of its terms' scale, R exact; arrays
    that broadcast are taken whole, none gives nan, arrays that do not broadcast are refused."""
    from instrument.estimators import direct

    p = DEFAULT_GRIPPER
    t = np.linspace(0, 2 * np.pi * 20, 1280, endpoint=False)
    for scale in (1.0, 40.0):
        f2 = (-6.2e-3 + 1e-4 * np.cos(t) + 2e-6 * t) * scale
        f4 = (-4.3e-4 + 1e-4 * np.sin(t - 0.3)) * scale
        r2, r4 = (-3e-4 * np.sin(t) + 2e-6) * scale, 3e-4 * np.cos(t - 0.3) * scale
        big_a, big_b, big_r = direct.balance_terms(p, f2, f4, r2, r4)
        arm = direct._arm(p, f2, f4)[0]
        rarm = direct._rate_arm(p, f2, f4)
        terms = rarm[0] * r2 + rarm[1] * r4
        assert big_a == pytest.approx(np.mean(arm), rel=1e-13, abs=0)
        assert abs(big_b - np.mean(terms)) <= 1e-11 * np.max(np.abs(terms))
        assert big_r == direct.hinge_balance(p, f4, r4)
    two_d = direct.balance_terms(p, f2.reshape(32, 40), f4.reshape(32, 40), r2.reshape(32, 40),
                                 r4[0])
    flat = direct.balance_terms(p, f2, f4, r2, np.full(f2.size, r4[0]))
    assert two_d == pytest.approx(flat, rel=1e-12)  # any shapes that broadcast
    assert all(math.isnan(v) for v in direct.balance_terms(p, [], [], [], []))
    with pytest.raises(ValueError):
        direct.balance_terms(p, f2, f4[:-1], r2, r4)


def test_the_static_balance_is_its_numpy_definition():
    """``static_balance`` (one compiled evaluation of the arms and their slopes) against the
    same quantities through geometry_terms (``_arm``, ``_rate_arm``, ``_arm_grad``) at five
    grip points: A to 1e-14, B to 1e-13, the covariance to 1e-6 (the slopes' central
    differences amplify round-off)."""
    from instrument.estimators import direct

    p = DEFAULT_GRIPPER
    mean_cov = np.array([[2e-12, 3e-13], [3e-13, 1e-12]])
    rate_cov = np.array([[4e-10, 0.0], [0.0, 2e-10]])
    for th2, th4 in ((-6.2e-3, -4.3e-4), (-1e-3, -1e-4), (-2e-2, -3e-3), (-0.08, -0.01),
                     (-3e-3, 0.0)):
        bal = direct.static_balance(p, th2, th4, 2e-6, -1e-6, mean_cov, rate_cov)
        arm = float(direct._arm(p, th2, th4)[0])
        rates = direct._rate_arm(p, th2, th4)
        grad = direct._arm_grad(p, th2, th4)
        jm = np.array([grad, [0.0, 0.0], [0.0, p.hinge_stiffness]])
        jr = np.array([[0.0, 0.0], rates, [0.0, p.hinge_damping]])
        cov = jm @ mean_cov @ jm.T + jr @ rate_cov @ jr.T
        assert bal.A == pytest.approx(arm, rel=1e-14)
        assert bal.B == pytest.approx(float(rates @ [2e-6, -1e-6]), rel=1e-13)
        assert bal.R == p.hinge_stiffness * th4 + p.hinge_damping * -1e-6
        np.testing.assert_allclose(bal.cov, cov, rtol=1e-6, atol=1e-6 * np.max(np.abs(cov)))


def test_cos_sin_near_a_base_angle_are_maths_to_round_off():
    """The balance's angle addition against math.cos and math.sin of the sum: within 3e-16
    for 20 000 rotations up to SMALL_ROTATION about five base angles (a right angle
    included), and math's own values beyond it."""
    from instrument.estimators.direct import SMALL_ROTATION, _cos_sin_near

    rng = np.random.default_rng(6)
    xs = np.concatenate([rng.uniform(-SMALL_ROTATION, SMALL_ROTATION, 20_000),
                         rng.uniform(-1e-4, 1e-4, 2000), [0.0, SMALL_ROTATION, -SMALL_ROTATION]])
    for base in (1.2, -0.3, 2.9, 0.0, math.pi / 2):
        cb, sb = math.cos(base), math.sin(base)
        worst = max(max(abs(c - math.cos(base + x)), abs(s - math.sin(base + x)))
                    for c, s, x in ((*_cos_sin_near(base, cb, sb, float(x)), x) for x in xs))
        assert worst <= 3e-16
        for x in (0.3, -2.0):
            assert _cos_sin_near(base, cb, sb, x) == (math.cos(base + x), math.sin(base + x))


def test_block_balance_refuses_samples_that_do_not_match_its_design():
    """The compiled sums read every sample and design column unchecked: mismatched lengths,
    2-D angles and coefficients of another design are refused before them."""
    from instrument.demodulation import lockin_rate_map, lockin_regressors
    from instrument.estimators import block_balance

    t = np.arange(2000) * 1e-4
    design = lockin_regressors(t, 30.0, 3)
    dmap = lockin_rate_map([30.0], 3, 0.5 * (t[-1] - t[0]))
    coef = np.array([-1e-3, 1e-4, 0.0, 0.0, 0.0, 0.0])
    th = coef @ design
    cov = np.eye(2) * 1e-10
    ok = block_balance(DEFAULT_GRIPPER, th, th, coef, coef, design, dmap, cov)
    assert math.isfinite(ok.A) and math.isfinite(ok.B)
    for bad in ((th, th[:-5], coef, coef), (th.reshape(40, 50), th.reshape(40, 50), coef, coef)):
        with pytest.raises(ValueError, match="1-D with the design's 2000 samples"):
            block_balance(DEFAULT_GRIPPER, *bad, design, dmap, cov)
    with pytest.raises(ValueError, match="6 rows"):
        block_balance(DEFAULT_GRIPPER, th, th, coef[:4], coef[:4], design, dmap, cov)


def _solve_reference(terms, h_cov, theta, balances):
    """The direct solve written in numpy (the compiled _solve's specification)."""
    abr, bcov = balances
    nb, n = abr.shape[0], terms.gk.size
    var = (bcov @ np.array([theta[0], theta[1], -1.0])) @ np.array(
        [theta[0], theta[1], -1.0]) if theta is not None and nb else np.zeros(nb)
    ok = (var > 0) & np.isfinite(var)
    wb = np.where(ok, 1.0 / np.sqrt(np.where(ok, var, 1.0)),
                  1.0 / np.maximum(np.abs(abr[:, 2]), 1e-300))
    a = np.stack([np.stack([terms.gk.real, terms.gc.real], -1),
                  np.stack([terms.gk.imag, terms.gc.imag], -1)], axis=1)
    b = np.stack([terms.r.real, terms.r.imag], axis=1)
    p4 = terms.p0 if theta is None else terms.p4(theta[0], theta[1])
    w = np.eye(2)[None] / np.maximum(np.abs(p4), 1e-300)[:, None, None]
    if theta is not None:
        m = np.stack([np.stack([p4.real, -p4.imag], -1), np.stack([p4.imag, p4.real], -1)], 1)
        cov_e = m @ h_cov @ np.swapaxes(m, 1, 2)
        scale = cov_e[:, 0, 0] + cov_e[:, 1, 1]
        good = (scale > 0) & np.isfinite(scale)
        for j in np.flatnonzero(good):
            c = cov_e[j] + 1e-12 * scale[j] * np.eye(2)
            w[j] = np.linalg.cholesky(np.linalg.inv(c)).T
    a_w = np.vstack([wb[:, None] * abr[:, :2], (w @ a).reshape(2 * n, 2)])
    b_w = np.concatenate([wb * abr[:, 2], np.einsum("nij,nj->ni", w, b).reshape(2 * n)])
    colscale = np.sqrt(np.sum(a_w * a_w, axis=0))  # columns of unit norm
    sol = np.linalg.lstsq(a_w / colscale, b_w, rcond=None)[0] / colscale
    return sol, a_w, float(np.sum((b_w - a_w @ sol) ** 2))


@pytest.mark.parametrize("seed", range(12))
def test_the_compiled_direct_solve_is_its_numpy_specification(seed):
    """_solve against the same weighted least squares in numpy: unweighted and weighted,
    a frequency of zero residual covariance (weighted by 1/|p4|), balances of zero variance
    (weighted by 1/|R|), and dependent columns (the minimum-norm solution)."""
    from instrument.estimators.direct import DirectTerms, _solve

    rng = np.random.default_rng(seed)
    n, nb = 1 + seed % 4, seed % 3 if seed != 11 else 0

    def cplx(*shape):
        return rng.normal(size=shape) + 1j * rng.normal(size=shape)

    gk, gc = cplx(n), cplx(n)
    if seed == 11:
        gc = 2.0 * gk  # dependent columns (exactly: no balance rows)
    terms = DirectTerms(gk=gk, gc=gc, r=cplx(n), p0=cplx(n), pk=cplx(n), pc=cplx(n))
    x = rng.normal(size=(n, 2, 2))
    h_cov = x @ np.swapaxes(x, 1, 2) * 1e-6
    if n > 1:
        h_cov[0] = 0.0
    y = rng.normal(size=(nb, 3, 3))
    bcov = y @ np.swapaxes(y, 1, 2)
    if nb > 1:
        bcov[1] = 0.0
    balances = (rng.normal(size=(nb, 3)), bcov)
    for theta in (None, rng.normal(size=2)):
        sol, a_w, chi2 = _solve(terms, h_cov, theta, balances)
        ref_sol, ref_a, ref_chi2 = _solve_reference(terms, h_cov, theta, balances)
        np.testing.assert_allclose(a_w, ref_a, rtol=1e-12, atol=0)
        np.testing.assert_allclose(sol, ref_sol, rtol=1e-9, atol=1e-12 * np.max(np.abs(ref_sol)))
        assert chi2 == pytest.approx(ref_chi2, rel=1e-8, abs=1e-20)


def _joint_residuals_reference(params, op, k, omega, values, sigma, c, observable, quantity):
    """Residuals (n, len(c)) of the joint fit at the dampings ``c``, written in numpy on the
    DampingAffine model (the compiled residuals' specification)."""
    from instrument.inversion import response_in_c

    affine = response_in_c(params, op, k, omega[:, None])
    z = (affine.w21 if quantity == "w21" else affine.theta_ratio)(np.asarray(c)[None, :])
    model = np.abs(z) if observable == "magnitude" else np.angle(z)
    diff = model - values[:, None]
    if observable == "phase":
        diff = np.angle(np.exp(1j * diff))
    return diff / sigma[:, None]


def test_the_joint_fits_compiled_chi2_is_numpys_and_its_minimum_a_minimum():
    """On noisy amplitudes and phases of 24 samples, four observables each: the compiled
    chi2 over a log grid of c equals the numpy model's to 1e-12 relative; the fit's c is a
    minimum of that numpy chi2 (none lower at c (1 +- 1e-6)) unless it is on the range's
    edge (2 of 96), and, for the 64 of 96 fits that are unambiguous and well determined
    (std < 10 %), its std is the Gauss-Newton curvature's of the numpy residuals (widened by
    the misfit as the estimator says)."""
    from instrument.estimators import joint
    from instrument.estimators.misfit import mismatch_scale
    from instrument.inversion import response_in_c

    rng = np.random.default_rng(21)
    omega = np.array([3.0, 7.0, 15.0, 31.0, 62.0])
    for _ in range(24):
        k, c = 10.0 ** rng.uniform(-3, 0), 10.0 ** rng.uniform(-5, -1)
        op = equilibrium_for_torque(G, KelvinVoigt(k, c), -2e-9)
        for observable, quantity in (("magnitude", "w21"), ("phase", "h"), ("phase", "w21"),
                                     ("magnitude", "h")):
            affine = response_in_c(G, op, k, omega)
            z = (affine.w21 if quantity == "w21" else affine.theta_ratio)(c)
            clean = np.abs(z) if observable == "magnitude" else np.angle(z)
            sigma = (1e-3 * np.abs(clean) if observable == "magnitude"
                     else np.full(omega.size, 1e-3))
            values = clean + sigma * rng.standard_normal(omega.size)

            def resid(cs, values=values, sigma=sigma, op=op, k=k, observable=observable,
                      quantity=quantity):
                return _joint_residuals_reference(G, op, k, omega, values, sigma, cs,
                                                  observable, quantity)

            grid = np.linspace(-7.0, 1.0, 321)
            ours = joint._chi2_on(joint._affine(G, op, k, omega), quantity == "h",
                                  observable == "phase", values, sigma, grid)
            assert np.allclose(ours, np.sum(resid(10.0**grid) ** 2, axis=0), rtol=1e-12, atol=0)
            fit = joint_damping(G, op, k, omega, values, sigma, observable=observable,
                                quantity=quantity)
            around = np.sum(resid(fit.c * np.array([1.0, 1 - 1e-6, 1 + 1e-6])) ** 2, axis=0)
            assert fit.chi2 == pytest.approx(around[0], rel=1e-12)
            if "edge" in fit.note:
                continue  # the best c on the searched range's edge: no interior minimum
            assert around[0] <= min(around[1:]) * (1 + 1e-12)
            if fit.ambiguous or not fit.std < 0.1 * fit.c:
                continue  # the curvature test is for a well-determined minimum
            lc, h = math.log10(fit.c), 1e-6
            jac = (resid(10.0 ** np.array([lc + h]))[:, 0]
                   - resid(10.0 ** np.array([lc - h]))[:, 0]) / (2 * h)
            scale = mismatch_scale(fit.chi2, omega.size - 1)
            std = fit.c * math.log(10) * math.sqrt(scale / (jac @ jac))
            assert fit.std == pytest.approx(std, rel=1e-4)  # its Jacobian: the last iterate's
