"""cos and sin of an angle near a known one, by angle addition, without a branch.

A jaw turns by a few mrad about its rest angle, and a lock-in's carrier advances by a small
step from one sample to the next: both need cos and sin of ``base + x`` with |x| small and
cos, sin of ``base`` known. :func:`cos_sin_taylor` takes cos x and sin x from their Taylor
series and adds the angles: a few multiply-adds instead of a trigonometric call, and, having
no branch, a loop of them compiles to vector instructions (the C library's cos and sin do
not). Within 3.4e-16 of math's cos and sin of the sum for |x| <= SMALL_ROTATION
(``tests/test_angle_addition.py``).

The compiled functions that use it (``demodulation._fill_regressors``, the balance's kernels
in ``estimators/direct.py``) inline it, and numba's cache of each is keyed on its own file:
after editing this file alone in a source tree, clear those files' ``__pycache__``.
"""

from __future__ import annotations

import numba

__all__ = ["SMALL_ROTATION", "cos_sin_taylor"]

#: The largest |x| [rad] for which :func:`cos_sin_taylor` holds.
SMALL_ROTATION = 0.1
_R = tuple(1.0 / v for v in (2.0, 12.0, 30.0, 56.0, 90.0, 132.0, 6.0, 20.0, 42.0, 72.0, 110.0,
                             156.0))  # the Taylor series' ratios of successive terms


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def cos_sin_taylor(cos_base, sin_base, x):
    """cos and sin of ``base + x`` for |x| <= SMALL_ROTATION, from the base angle's: the
    angle-addition formula with cos x and sin x from their Taylor series to x^12 and x^13
    (truncated below 1e-25)."""
    r = _R
    x2 = x * x
    cx = 1.0 - x2 * r[0] * (1.0 - x2 * r[1] * (1.0 - x2 * r[2] * (1.0 - x2 * r[3] * (
        1.0 - x2 * r[4] * (1.0 - x2 * r[5])))))
    sx = x * (1.0 - x2 * r[6] * (1.0 - x2 * r[7] * (1.0 - x2 * r[8] * (1.0 - x2 * r[9] * (
        1.0 - x2 * r[10] * (1.0 - x2 * r[11]))))))
    return cos_base * cx - sin_base * sx, sin_base * cx + cos_base * sx
