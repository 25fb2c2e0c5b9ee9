"""The box-constrained Levenberg-Marquardt solver of the model fits."""

import numpy as np
import pytest
from scipy.optimize import least_squares

from instrument.bounded_lm import levenberg_marquardt


def _rosenbrock(x):
    return np.array([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])


def _rosenbrock_jac(x):
    return np.array([[-20.0 * x[0], 10.0], [-1.0, 0.0]])


def test_rosenbrock_valley_is_followed_to_its_minimum():
    res = levenberg_marquardt(_rosenbrock, _rosenbrock_jac, np.array([-1.2, 1.0]),
                              np.full(2, -10.0), np.full(2, 10.0), max_nfev=400)
    assert res.converged, res.reason
    assert np.max(np.abs(res.x - 1.0)) < 1e-8
    assert res.cost < 1e-20
    np.testing.assert_array_equal(res.fun, _rosenbrock(res.x))
    np.testing.assert_array_equal(res.jac, _rosenbrock_jac(res.x))


def test_a_bound_in_the_way_holds_the_parameter_on_it():
    # min (x0 - 2)^2 + (x1 + 1)^2 with x0 <= 1 and x1 >= 0: both end on their bounds
    def fun(x):
        return np.array([x[0] - 2.0, x[1] + 1.0])

    res = levenberg_marquardt(fun, lambda x: np.eye(2), np.array([0.0, 0.5]),
                              np.array([-5.0, 0.0]), np.array([1.0, 5.0]), max_nfev=100)
    assert res.converged
    np.testing.assert_array_equal(res.x, [1.0, 0.0])
    assert res.cost == pytest.approx(0.5 * (1.0 + 1.0))


@pytest.mark.parametrize("seed", range(10))
def test_a_bounded_exponential_fit_agrees_with_scipy(seed):
    # y = a exp(-b t) + d with noise; the box excludes the truth's b: the fit presses on it
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 4.0, 30)
    y = 2.0 * np.exp(-1.3 * t) + 0.5 + 0.01 * rng.standard_normal(t.size)
    lo = np.array([0.0, 0.0, -1.0])
    hi = np.array([10.0, 1.0 if seed % 2 else 10.0, 1.0])

    def fun(p):
        return p[0] * np.exp(-p[1] * t) + p[2] - y

    def jac(p):
        e = np.exp(-p[1] * t)
        return np.stack([e, -p[0] * t * e, np.ones_like(t)], axis=1)

    x0 = np.array([1.0, 0.5, 0.0])
    ours = levenberg_marquardt(fun, jac, x0, lo, hi, max_nfev=500)
    ref = least_squares(fun, x0, jac=jac, bounds=(lo, hi), method="trf", ftol=1e-15,
                        xtol=1e-15, gtol=1e-15)
    assert ours.converged
    assert ours.cost <= ref.cost * (1 + 1e-10)
    np.testing.assert_allclose(ours.x, ref.x, rtol=1e-6, atol=1e-9)
    if seed % 2:
        assert ours.x[1] == 1.0  # held on its bound, not just near it


def test_the_evaluation_budget_ends_it_not_converged():
    res = levenberg_marquardt(_rosenbrock, _rosenbrock_jac, np.array([-1.2, 1.0]),
                              np.full(2, -10.0), np.full(2, 10.0), max_nfev=6)
    assert not res.converged and res.reason == "evaluation budget spent"
    assert res.nfev + res.njev <= 7
    # continuing from where it stopped, with its damping, reaches the minimum
    more = levenberg_marquardt(_rosenbrock, _rosenbrock_jac, res.x, np.full(2, -10.0),
                               np.full(2, 10.0), max_nfev=400, damping=res.damping)
    assert more.converged and np.max(np.abs(more.x - 1.0)) < 1e-8


def test_a_region_of_infinite_residuals_is_stepped_around():
    # the model cannot be built beyond x = 0.7 (the fits return huge or inf residuals there)
    def fun(x):
        return np.array([np.inf if x[0] > 0.7 else x[0] - 1.0])

    res = levenberg_marquardt(fun, lambda x: np.array([[1.0]]), np.array([0.0]),
                              np.array([-2.0]), np.array([2.0]), max_nfev=200)
    assert np.isfinite(res.cost)
    assert 0.69 < res.x[0] <= 0.7


def test_a_search_that_stops_lowering_the_cost_is_stalled():
    # the valley under a constant residual: every chunk of 20 evaluations lowers the cost
    # by less than 1e-4 of it, while each step lowers it by far more than ftol
    def fun(x):
        return np.append(_rosenbrock(x), 1e3)

    def jac(x):
        return np.vstack([_rosenbrock_jac(x), [0.0, 0.0]])

    lo, hi = np.full(2, -10.0), np.full(2, 10.0)
    res = levenberg_marquardt(fun, jac, np.array([-1.2, 1.0]), lo, hi, max_nfev=400,
                              ftol=1e-12, stall=(20, 1e-4))
    assert not res.converged and res.reason == "stalled"
    assert res.nfev + res.njev <= 21
    free = levenberg_marquardt(fun, jac, np.array([-1.2, 1.0]), lo, hi, max_nfev=400,
                               ftol=1e-12)
    assert free.nfev + free.njev > res.nfev + res.njev  # without the rule it goes on


def test_a_non_finite_start_ends_it_not_converged():
    lo, hi = np.full(2, -10.0), np.full(2, 10.0)
    res = levenberg_marquardt(lambda x: np.array([np.nan, 1.0]), _rosenbrock_jac,
                              np.array([0.5, 0.5]), lo, hi, max_nfev=100)
    assert not res.converged and res.reason == "non-finite start"
    res = levenberg_marquardt(_rosenbrock, lambda x: np.array([[np.inf, 1.0], [0.0, 1.0]]),
                              np.array([0.5, 0.5]), lo, hi, max_nfev=100)
    assert not res.converged and res.reason == "non-finite start"


def test_a_step_out_of_the_box_stops_on_the_first_bound_it_meets():
    # from (0, 0) towards (4, 1) in the box [0, 2] x [0, 2]: x0 meets its bound first, at
    # half the step; x1 goes on in later steps to its own optimum, inside
    def fun(x):
        return np.array([x[0] - 4.0, x[1] - 1.0])

    res = levenberg_marquardt(fun, lambda x: np.eye(2), np.zeros(2), np.zeros(2),
                              np.full(2, 2.0), max_nfev=100)
    assert res.converged
    assert res.x[0] == 2.0  # on its bound, exactly
    assert abs(res.x[1] - 1.0) < 1e-6
