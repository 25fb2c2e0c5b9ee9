"""Moduli from the complex stiffness: prism and Hertz sphere."""

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from instrument.moduli import Prism, Sphere, moduli


def test_prism_is_k_length_over_area():
    # a 100 um cube of a 1 kPa gel: k = E A / L = 0.1 N/m
    k = np.array([0.1 + 0.02j])
    out = moduli(Prism(length=100e-6, area=1e-8), k, np.diag([1e-6, 4e-6])[None])
    assert out.storage[0] == pytest.approx(1000.0)
    assert out.loss[0] == pytest.approx(200.0)
    assert out.storage_std[0] == pytest.approx(1e-3 * 1e4)
    assert out.loss_std[0] == pytest.approx(2e-3 * 1e4)


def test_sphere_matches_a_numerical_derivative_of_two_hertz_contacts_in_series():
    radius, nu, e_mod = 50e-6, 0.45, 2e3  # [m], [-], [Pa]
    e_r = e_mod / (1 - nu**2)

    def force(delta):  # one sphere-on-flat Hertz contact (Johnson 1985, Eq. 4.22)
        return 4.0 / 3.0 * e_r * math.sqrt(radius) * delta**1.5

    def approach(f):  # the two contacts share the force; the approach is the sum
        return 2 * brentq(lambda dl: force(dl) - f, 0, radius)

    d = 4e-6
    f0 = force(d / 2)
    df = 1e-6 * f0
    k = 2 * df / (approach(f0 + df) - approach(f0 - df))  # dF/dd numerically [N/m]
    out = moduli(Sphere(radius, nu), np.array([k + 0j]), np.zeros((1, 2, 2)), indentation=d)
    assert out.storage[0] == pytest.approx(e_mod, rel=1e-6)


def test_geometry_uncertainty_scales_both_moduli():
    k = np.array([0.01 + 0.005j])
    out = moduli(Sphere(50e-6, 0.5, radius_std=5e-6), k, np.zeros((1, 2, 2)), indentation=2e-6,
                 indentation_std=0.2e-6)
    rel = 0.5 * math.hypot(0.1, 0.1)
    assert out.storage_std[0] == pytest.approx(rel * out.storage[0])
    assert out.cov[0, 0, 1] == pytest.approx(rel**2 * out.storage[0] * out.loss[0])


@pytest.mark.parametrize("build, match", [
    (lambda: Prism(-1e-4, 1e-8), "Prism.length"),
    (lambda: Prism(1e-4, 0.0), "Prism.area"),
    (lambda: Sphere(50e-6, 0.6), "Sphere.poisson"),
    (lambda: Sphere(float("nan")), "Sphere.radius"),
    (lambda: moduli(Sphere(50e-6), [0.01], np.zeros((1, 2, 2))), "indentation"),
    (lambda: moduli(Sphere(50e-6), [0.01], np.zeros((1, 2, 2)), indentation=30e-6), "Hertz"),
    (lambda: moduli(Prism(1e-4, 1e-8), [0.01, 0.02], np.zeros((1, 2, 2))), "k_cov"),
])
def test_bad_geometry(build, match):
    with pytest.raises(ValueError, match=match):
        build()
