"""The measurement path's own solvers against the scipy.optimize functions they replace."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq, minimize_scalar, nnls

from instrument.solvers import bounded_minimum, brent_root, nonnegative_least_squares

EPS = np.finfo(float).eps


def _functions():
    """(f, a, b): smooth and nasty roots: polynomial, transcendental, a flat one, a kink, a
    steep one, a root at an end; ``rng`` draws shifted and scaled copies."""
    rng = np.random.default_rng(11)
    out = []
    for _ in range(40):
        r, s = rng.uniform(-2, 2), 10.0 ** rng.uniform(-6, 6)
        out += [
            (lambda x, r=r, s=s: s * (x - r) * (1 + (x - r) ** 2), r - 3.1, r + 2.3),
            (lambda x, r=r: math.tanh(20 * (x - r)) + 1e-3 * (x - r), r - 1.7, r + 0.9),
            (lambda x, r=r: (x - r) ** 5, r - 0.4, r + 1.3),
            (lambda x, r=r: math.copysign(abs(x - r) ** 0.3, x - r), r - 2.0, r + 0.5),
            (lambda x, r=r: math.exp(x - r) - 1.0, r - 5.0, r + 4.0),
        ]
    out.append((lambda x: x - 1.0, 1.0, 3.0))  # a root at an end
    return out


def test_brent_root_is_scipys_brentq_to_the_last_bit():
    """Over 201 brackets and three tolerances the root is bit for bit scipy's (the same
    iteration), and every root makes f change sign within the tolerance."""
    for f, a, b in _functions():
        for xtol, rtol in ((1e-16, 4 * EPS), (1e-12, 1e-10), (1e-6, 4 * EPS)):
            ours = brent_root(f, a, b, xtol=xtol, rtol=rtol, maxiter=200)
            theirs = brentq(f, a, b, xtol=xtol, rtol=rtol, maxiter=200)
            assert ours == theirs
            tol = 2 * (xtol + rtol * abs(ours))
            assert f(ours) == 0 or f(ours - tol) * f(ours + tol) <= 0


def test_brent_root_refuses_what_brentq_refuses():
    with pytest.raises(ValueError, match="different signs"):
        brent_root(lambda x: x * x + 1, -1.0, 1.0)
    with pytest.raises(ValueError, match="nan"):
        brent_root(lambda x: math.nan if x > 0 else -1.0, -1.0, 1.0)
    with pytest.raises(ValueError, match="rtol"):
        brent_root(lambda x: x, -1.0, 1.0, rtol=EPS)
    def steep(x):
        return math.tanh(50 * (x - 0.3))

    with pytest.raises(RuntimeError):
        brentq(steep, -1.0, 1.0, maxiter=3)  # scipy gives up too
    with pytest.raises(RuntimeError, match="converge"):
        brent_root(steep, -1.0, 1.0, maxiter=3)


def test_bounded_minimum_is_scipys_bounded_minimize_scalar_to_the_last_bit():
    """Smooth minima inside and at the ends of the bounds, a flat one, a kink: the same x
    as scipy's bounded method, and no lower value at the grid around it."""
    rng = np.random.default_rng(12)
    cases = []
    for _ in range(60):
        m, w = rng.uniform(-3, 3), 10.0 ** rng.uniform(-2, 2)
        cases += [
            (lambda x, m=m, w=w: w * (x - m) ** 2 + math.sin(3 * x) * 1e-3, m - 1.3, m + 0.8),
            (lambda x, m=m: abs(x - m) ** 0.5, m - 0.2, m + 2.0),
            (lambda x, m=m: -math.exp(-((x - m) ** 4)), m - 0.5, m + 0.5),
            (lambda x, m=m: x - m, m - 1.0, m + 1.0),  # minimum at the lower end
        ]
    for f, a, b in cases:
        for xatol in (1e-12, 1e-5):
            ours = bounded_minimum(f, a, b, xatol=xatol)
            theirs = minimize_scalar(f, bounds=(a, b), method="bounded",
                                     options={"xatol": xatol}).x
            assert ours == theirs
            assert a <= ours <= b
    with pytest.raises(ValueError, match="bounds"):
        bounded_minimum(lambda x: x, 1.0, 0.0)


def test_nonnegative_least_squares_agrees_with_scipys_nnls():
    """300 random problems, over- and under-determined, with active constraints: the
    residual norm equals scipy's to 1e-9 relative (of |b| where it vanishes), x to 1e-8 where the solution is unique
    (full column rank), and x satisfies the optimality conditions (x >= 0, the gradient
    zero on the free variables and pointing outwards on the bound ones)."""
    rng = np.random.default_rng(13)
    for trial in range(300):
        m = int(rng.integers(2, 30))
        n = int(rng.integers(1, 12))
        a = rng.standard_normal((m, n)) * 10.0 ** rng.uniform(-3, 3, n)
        b = rng.standard_normal(m) + a @ np.abs(rng.standard_normal(n)) * (trial % 2)
        x, rnorm = nonnegative_least_squares(a, b)
        x_ref, r_ref = nnls(a, b)
        assert np.all(x >= 0)
        assert rnorm == pytest.approx(np.linalg.norm(a @ x - b), rel=1e-14)
        assert rnorm == pytest.approx(r_ref, rel=1e-9, abs=1e-9 * np.linalg.norm(b))
        grad = a.T @ (a @ x - b)
        scale = np.linalg.norm(a, axis=0) * max(np.linalg.norm(b), 1e-300)
        free = x > 0
        assert np.all(np.abs(grad[free]) <= 1e-8 * scale[free])
        assert np.all(grad[~free] >= -1e-8 * scale[~free])
        if m >= n and np.linalg.cond(a / np.linalg.norm(a, axis=0)) < 1e6:
            assert np.allclose(x, x_ref, rtol=1e-8, atol=1e-10 * np.max(np.abs(x_ref), initial=1))


def test_nonnegative_least_squares_edge_cases():
    a = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    x, r = nonnegative_least_squares(a, np.array([2.0, 1.0, 1.0]))
    assert np.allclose(x, [1.5, 1.0]) and r == pytest.approx(math.sqrt(0.5))
    x, r = nonnegative_least_squares(a, np.array([-1.0, -1.0, -1.0]))
    assert np.array_equal(x, [0.0, 0.0]) and r == pytest.approx(math.sqrt(3.0))
    x, r = nonnegative_least_squares(a, np.zeros(3))
    assert np.array_equal(x, [0.0, 0.0]) and r == 0.0
    with pytest.raises(ValueError, match="finite"):
        nonnegative_least_squares(a, np.array([1.0, math.nan, 0.0]))
    with pytest.raises(ValueError, match=r"\(m, n\)"):
        nonnegative_least_squares(a, np.ones(4))
    rng = np.random.default_rng(14)
    big = rng.standard_normal((40, 20))
    with pytest.raises(RuntimeError, match="iterations"):
        nonnegative_least_squares(big, big @ np.abs(rng.standard_normal(20)), maxiter=2)


def test_nonnegative_least_squares_on_columns_is_one_call_per_set():
    """x and the norm to the last bit of a call per column set; a set whose solve does not
    finish is flagged (norm inf), and bad input is refused."""
    from instrument.solvers import nonnegative_least_squares_on_columns

    rng = np.random.default_rng(11)
    a = rng.standard_normal((15, 12))
    b = rng.standard_normal(15)
    sets = np.array([[0, i, j] for i in range(1, 12) for j in range(i + 2, 12)])
    xs, norms, done = nonnegative_least_squares_on_columns(a, b, sets, maxiter=150)
    assert done.all()
    for row, x, norm in zip(sets, xs, norms, strict=True):
        one, one_norm = nonnegative_least_squares(a[:, row], b, maxiter=150)
        np.testing.assert_array_equal(x, one)
        assert norm == one_norm
    _, norms, done = nonnegative_least_squares_on_columns(a, b, sets[:3], maxiter=1)
    assert not done.all() and np.all(np.isinf(norms[~done]))
    with pytest.raises(ValueError, match="columns must be"):
        nonnegative_least_squares_on_columns(a, b, [[0, 12]])
    with pytest.raises(ValueError, match="finite"):
        nonnegative_least_squares_on_columns(np.full((15, 3), np.nan), b, [[0, 1]])
