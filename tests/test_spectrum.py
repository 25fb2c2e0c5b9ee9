"""Model-free K*(omega) from theta4/theta2 through jaw 4's linearized equation."""

import dataclasses

import numpy as np
import pytest

from instrument.equilibrium import equilibrium_for_theta4, equilibrium_for_torque
from instrument.estimators import direct_estimate
from instrument.linearization import coefficients, geometry_terms, theta_ratio
from instrument.params import DEFAULT_GRIPPER, KelvinVoigt
from instrument.samples import PowerLaw, Zener
from instrument.spectrum import (
    complex_stiffness_from_ratio,
    static_force,
    theta_ratio_for_stiffness,
)

G = DEFAULT_GRIPPER
OMEGA = np.logspace(-1, 3.5, 10)


@pytest.mark.parametrize("k, c", [(1e-3, 1e-5), (1e-2, 1e-3), (0.1, 1e-4), (1.0, 1e-2)])
def test_kelvin_voigt_ratio_gives_k_plus_i_omega_c(k, c):
    sample = KelvinVoigt(k, c)
    op = equilibrium_for_torque(G, sample, -2e-9)
    h = theta_ratio(coefficients(G, sample, op), OMEGA)  # the linearized model (Eq. 38)
    out = complex_stiffness_from_ratio(G, op, OMEGA, h, np.zeros((OMEGA.size, 2, 2)))
    expected = k + 1j * OMEGA * c
    assert np.max(np.abs(out.value / expected - 1)) < 1e-9
    np.testing.assert_allclose(out.tan_delta, OMEGA * c / k, rtol=1e-9)
    assert np.all(out.cov == 0) and np.all(out.tan_delta_std == 0)


def test_static_force_is_k_u0_at_equilibrium():
    sample = KelvinVoigt(0.02, 1e-3)
    op = equilibrium_for_theta4(G, sample, -5e-3)
    assert static_force(G, op) == pytest.approx(0.02 * op.u, rel=1e-9)
    assert static_force(G, op) < 0  # a gripped sample is compressed


def test_matches_the_direct_estimator_frequency_by_frequency():
    sample = KelvinVoigt(0.01, 1e-3)
    op = equilibrium_for_torque(G, sample, -2e-9)
    h = theta_ratio(coefficients(G, sample, op), OMEGA)
    h = h * (1 + 1e-3 * np.cos(np.arange(OMEGA.size)))  # a perturbed, non-model ratio
    out = complex_stiffness_from_ratio(G, op, OMEGA, h, np.zeros((OMEGA.size, 2, 2)),
                                       force=None)
    for j, w in enumerate(OMEGA):
        # one frequency: two equations, two unknowns; F0 = k u0 in the direct estimator,
        # so compare with K* computed at F0 = k_direct u0
        fit = direct_estimate(G, op, [w], [h[j]], np.zeros((1, 2, 2)), iterations=0)
        again = complex_stiffness_from_ratio(G, op, [w], [h[j]], np.zeros((1, 2, 2)),
                                             force=fit.k * op.u)
        assert complex(again.value[0]) == pytest.approx(fit.k + 1j * w * fit.c, rel=1e-8)
    assert np.max(np.abs(out.value / (0.01 + 1j * OMEGA * 1e-3) - 1)) < 5e-2


def test_non_kelvin_voigt_sample_against_the_linearization():
    """A Zener sample: at each omega a Kelvin-Voigt pair (K', K''/omega) with the Zener's own
    static force, built from linearization.coefficients, gives H; K* comes back exactly."""
    zener = Zener(0.008, 0.012, 6e-4)
    op = equilibrium_for_torque(G, KelvinVoigt(zener.k_inf, 0.0), -2e-9)
    f0 = zener.k_inf * op.u
    gt = geometry_terms(G, op.theta2, op.theta4)
    h = []
    for w in OMEGA:
        ks = complex(zener.complex_stiffness(w))
        kd, cd = ks.real, ks.imag / w
        co = coefficients(G, KelvinVoigt(kd, cd), op)
        extra = (f0 - kd * op.u) * gt.l
        co = dataclasses.replace(co, b40=co.b40 + extra * gt.cos4 * gt.T2,
                                 a40=co.a40 - extra * gt.cos4 * (1 - gt.T4))
        h.append(complex(theta_ratio(co, w)))
    h = np.array(h)
    out = complex_stiffness_from_ratio(G, op, OMEGA, h, np.zeros((OMEGA.size, 2, 2)))
    assert np.max(np.abs(out.value / zener.complex_stiffness(OMEGA) - 1)) < 1e-9
    back = theta_ratio_for_stiffness(G, op, OMEGA, zener.complex_stiffness(OMEGA))
    assert np.max(np.abs(back / h - 1)) < 1e-12


def test_fluid_at_a_held_grip():
    # a power-law sample whose static force has relaxed: F0 = 0 and theta4 = 0
    sample = PowerLaw(0.01, 0.2)
    op = equilibrium_for_theta4(G, KelvinVoigt(1e-9, 0.0), 0.0)
    assert static_force(G, op) == 0.0
    h = theta_ratio_for_stiffness(G, op, OMEGA, sample.complex_stiffness(OMEGA))
    out = complex_stiffness_from_ratio(G, op, OMEGA, h, np.zeros((OMEGA.size, 2, 2)))
    np.testing.assert_allclose(out.value, sample.complex_stiffness(OMEGA), rtol=1e-9)


def test_covariance_matches_monte_carlo():
    rng = np.random.default_rng(4)
    sample = KelvinVoigt(0.01, 1e-3)
    op = equilibrium_for_torque(G, sample, -2e-9)
    w = np.array([3.0, 100.0])
    h = theta_ratio(coefficients(G, sample, op), w)
    h_cov = np.array([[[4e-6, 1e-6], [1e-6, 2e-6]], [[1e-6, -3e-7], [-3e-7, 3e-6]]])
    out = complex_stiffness_from_ratio(G, op, w, h, h_cov)
    for j in range(2):
        draws = rng.multivariate_normal([h[j].real, h[j].imag], h_cov[j], size=4000)
        ks = complex_stiffness_from_ratio(G, op, np.full(4000, w[j]), draws[:, 0] + 1j * draws[:, 1],
                                          np.zeros((4000, 2, 2)))
        emp = np.cov(np.stack([ks.storage, ks.loss]))
        np.testing.assert_allclose(emp, out.cov[j], rtol=0.08, atol=0.08 * np.sqrt(
            out.cov[j, 0, 0] * out.cov[j, 1, 1]))
        assert np.std(ks.tan_delta) == pytest.approx(out.tan_delta_std[j], rel=0.08)


def test_operating_point_covariance_adds():
    sample = KelvinVoigt(0.01, 1e-3)
    op = equilibrium_for_torque(G, sample, -2e-9)
    h = theta_ratio(coefficients(G, sample, op), OMEGA)
    h_cov = np.tile(1e-8 * np.eye(2), (OMEGA.size, 1, 1))
    base = complex_stiffness_from_ratio(G, op, OMEGA, h, h_cov)
    more = complex_stiffness_from_ratio(G, op, OMEGA, h, h_cov, op_cov=1e-14 * np.eye(2))
    assert np.all(more.storage_std > base.storage_std)
    np.testing.assert_array_equal(more.value, base.value)


@pytest.mark.parametrize("kwargs, match", [
    (dict(omega=[-1.0]), "omega"),
    (dict(h=[np.nan]), "h"),
    (dict(h_cov=np.zeros((2, 2, 2))), "same"),
    (dict(op_cov=np.eye(3)), "op_cov"),
    (dict(force=float("inf")), "force"),
])
def test_bad_input(kwargs, match):
    op = equilibrium_for_torque(G, KelvinVoigt(0.01, 1e-3), -2e-9)
    base = dict(omega=[10.0], h=[0.5 + 0.1j], h_cov=np.zeros((1, 2, 2)))
    with pytest.raises(ValueError, match=match):
        complex_stiffness_from_ratio(G, op, **{**base, **kwargs})
