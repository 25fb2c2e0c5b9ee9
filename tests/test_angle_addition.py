"""cos and sin near a known angle by angle addition (instrument/angle_addition.py)."""

import math

import numba
import numpy as np

from instrument.angle_addition import SMALL_ROTATION, cos_sin_taylor


@numba.njit(cache=False)
def _many(cos_base, sin_base, xs, c, s):
    for k in range(xs.size):  # the branch-free loop the lock-in and the balance compile
        c[k], s[k] = cos_sin_taylor(cos_base, sin_base, xs[k])


def test_cos_sin_near_a_base_angle_are_the_c_librarys_of_the_sum_to_round_off():
    """20 000 steps up to SMALL_ROTATION from base angles small and large (a lock-in's omega t
    reaches 1e4 rad; each step taken so that base + step is exact, as the lock-in's are):
    within 3.4e-16 of math.cos and math.sin of the sum, exact at a zero step; beyond
    SMALL_ROTATION the series is not meant to hold, and does not (a guard is needed)."""
    rng = np.random.default_rng(11)
    for base in (0.0, 1.2, -0.3, math.pi / 2, 2.9, 1234.5678, -15707.9632):
        raw = np.concatenate([rng.uniform(-SMALL_ROTATION, SMALL_ROTATION, 20_000),
                              rng.uniform(-1e-6, 1e-6, 2000), [0.0]])
        xs = (base + raw) - base  # exact: base + xs is a float
        xs = xs[np.abs(xs) <= SMALL_ROTATION]
        cb, sb = math.cos(base), math.sin(base)
        c, s = np.empty(xs.size), np.empty(xs.size)
        _many(cb, sb, xs, c, s)
        ref_c = np.array([math.cos(base + x) for x in xs])
        ref_s = np.array([math.sin(base + x) for x in xs])
        assert np.max(np.abs(c - ref_c)) <= 3.4e-16 and np.max(np.abs(s - ref_s)) <= 3.4e-16
        assert cos_sin_taylor(cb, sb, 0.0) == (cb, sb)
    c, s = cos_sin_taylor(1.0, 0.0, 3.0)
    assert abs(c - math.cos(3.0)) > 1e-6  # outside its range: the callers check |x| first
