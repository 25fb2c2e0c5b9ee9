"""Kinematics of the four-bar linkage (Eqs. 5-13): closure, its partials, the deformation rate."""

import numpy as np
import pytest
from numba import njit

from instrument.kinematics import closure, closure_partials, deformation_rate, sample_state
from instrument.params import DEFAULT_GRIPPER as G

D, L = G.frame_length, G.jaw_length
RNG = np.random.default_rng(20180115)
TH2 = G.theta2_hat + RNG.uniform(-0.02, 0.01, 20)
TH4 = G.theta4_hat + RNG.uniform(-0.01, 0.02, 20)


def test_closure_satisfies_the_loop_equation():
    u_t, th3 = closure(TH2, TH4, D, L)
    loop = L * np.exp(1j * TH2) + u_t * np.exp(1j * th3) - L * np.exp(1j * TH4) - D  # Eq. 5
    assert np.max(np.abs(loop)) < 1e-15
    assert np.all(u_t > 0)


def test_rest_configuration():
    u, th3 = sample_state(0.0, 0.0, G)
    assert u == pytest.approx(0.0, abs=1e-18)
    assert th3 == pytest.approx(closure(G.theta2_hat, G.theta4_hat, D, L)[1])


def test_closing_a_jaw_compresses_the_sample():
    # theta2 < 0 moves B towards C; theta4 > 0 moves C towards B.
    assert sample_state(-1e-3, 0.0, G)[0] < 0
    assert sample_state(0.0, 1e-3, G)[0] < 0
    assert sample_state(1e-3, -1e-3, G)[0] > 0


def test_partials_equal_central_differences():
    h = 1e-7
    du2, du4, dt2, dt4 = closure_partials(TH2, TH4, D, L)  # Eqs. 33-36
    up, tp = closure(TH2 + h, TH4, D, L)
    um, tm = closure(TH2 - h, TH4, D, L)
    np.testing.assert_allclose(du2, (up - um) / (2 * h), rtol=1e-7)
    np.testing.assert_allclose(dt2, (tp - tm) / (2 * h), rtol=1e-7)
    up, tp = closure(TH2, TH4 + h, D, L)
    um, tm = closure(TH2, TH4 - h, D, L)
    np.testing.assert_allclose(du4, (up - um) / (2 * h), rtol=1e-7)
    np.testing.assert_allclose(dt4, (tp - tm) / (2 * h), rtol=1e-7)


def test_deformation_rate_is_the_time_derivative_of_the_length():
    w2, w4, h = -0.7, 0.3, 1e-7
    _, th3 = closure(TH2, TH4, D, L)
    rate = deformation_rate(TH2, TH4, th3, w2, w4, L)  # Eq. 13
    up, _ = closure(TH2 + w2 * h, TH4 + w4 * h, D, L)
    um, _ = closure(TH2 - w2 * h, TH4 - w4 * h, D, L)
    np.testing.assert_allclose(rate, (up - um) / (2 * h), rtol=1e-7)


def test_same_code_compiles_under_numba():
    @njit(cache=False)
    def length(a, b):
        return closure(a, b, D, L)[0]

    assert length(G.theta2_hat, G.theta4_hat) == pytest.approx(G.rest_length, rel=1e-15)


def test_closure_partials_from_the_angle_differences():
    """Eqs. 33-36 with sin and cos of th2 - th4 taken directly (not expanded) agree."""
    d, l = G.frame_length, G.jaw_length
    th2 = G.theta2_hat + np.linspace(-5e-3, 5e-3, 11)
    th4 = G.theta4_hat + np.linspace(4e-3, -6e-3, 11)
    u, _ = closure(th2, th4, d, l)
    s24, c24 = np.sin(th2 - th4), np.cos(th2 - th4)
    want = [(d * l * np.sin(th2) + l * l * s24) / u, (-d * l * np.sin(th4) - l * l * s24) / u,
            (-d * l * np.cos(th2) + l * l - l * l * c24) / u**2,
            (d * l * np.cos(th4) + l * l - l * l * c24) / u**2]
    got = closure_partials(th2, th4, d, l)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-12)
