"""The one formatter of estimates: digits set by the std, units, unresolved values."""

import math

import pytest

from instrument.formatting import (
    estimate_line,
    format_estimate,
    format_std,
    format_value,
    significant_digits,
)
from instrument.results import Estimate


def test_the_std_sets_the_digits_of_the_value():
    assert significant_digits(0.0100000383, 3.7e-8) == 8  # down to the std's second digit
    assert significant_digits(1234.5, 12.0) == 4
    assert significant_digits(1.0, 5.0) == 2  # a std larger than the value: two digits still
    assert significant_digits(1.0, 0.0) == 5 and significant_digits(1.0, math.inf) == 5
    est = Estimate("stiffness", 0.0100000383, 3.7e-8, "direct")
    assert format_value(est) == "0.010000038"
    assert format_std(est) == "3.7e-08"


def test_significant_trailing_zeros_are_kept():
    est = Estimate("stiffness", 0.01, 1e-7, "static")
    assert format_value(est) == "0.01000000"  # resolved to 1e-7: the zeros are measured


def test_unicode_units_and_the_quantity_names_the_line():
    c = Estimate("damping", 1.0e-3, 4.1e-8, "direct", note="chi2 ok")
    assert format_estimate(c) == "0.001000000 ± 4.1e-08 N s/m (direct)  (chi2 ok)"
    assert format_estimate(c, unicode=True, note=False) == "0.001000000 ± 4.1e-08 N·s/m (direct)"
    assert estimate_line("damping", c).startswith("c = 0.001000000 ± 4.1e-08 N s/m")
    with pytest.raises(ValueError, match="damping estimate given for the stiffness"):
        estimate_line("stiffness", c)


def test_unresolved_estimates_say_so():
    assert estimate_line("damping", None) == "c = not resolved"
    nan = Estimate("damping", math.nan, math.inf, "phase", note="two branches")
    assert format_estimate(nan) == "not resolved (phase)  (two branches)"
    unknown = Estimate("stiffness", 0.01, math.inf, "static")
    assert format_estimate(unknown, method=False) == "0.01 ± unknown N/m"
