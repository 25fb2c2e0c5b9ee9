"""MODEL.md's table of reference values, reproduced from the library."""

import numpy as np
import pytest

from instrument.equilibrium import equilibrium_for_torque
from instrument.linearization import coefficients, theta_ratio, w21
from instrument.params import GripperParams, KelvinVoigt

# k, c, omega, theta2, theta4, u, theta3, |W21|, arg W21, |H|, arg H  (MODEL.md)
REFERENCE = [
    (0.01, 0.001, 5, -6.241863e-03, -4.265119e-04, -8.612835e-06, 1.088036e-02,
     2.379400e+05, 0.399380, 0.076333, 0.428971),
    (0.01, 0.01, 10, -6.241863e-03, -4.265119e-04, -8.612835e-06, 1.088036e-02,
     1.319494e+06, 0.564046, 0.565859, 0.870181),
    (0.1, 0.01, 1, -4.690929e-03, -1.983362e-03, -4.004604e-06, 1.044189e-02,
     9.954823e+05, 0.040232, 0.424326, 0.057243),
    (0.001, 0.0001, 50, -6.618668e-03, -4.819373e-05, -9.732385e-06, 1.099083e-02,
     1.224438e+05, 1.300678, 0.037067, 1.336472),
    (1, 0.1, 2, -3.555402e-03, -3.122917e-03, -6.304865e-07, 1.013654e-02,
     1.566337e+06, 0.012279, 0.881054, 0.023075),
]


def _printed(x: float, ref: float, digits: int = 7) -> bool:
    """True where x agrees with ref to 1e-6 relative or to the digits the table prints."""
    if abs(x - ref) <= 1e-6 * abs(ref):
        return True
    # The table prints 7 significant digits (6 decimals for the phases and ratios).
    return f"{x:.{digits - 1}e}" == f"{ref:.{digits - 1}e}" or round(x, 6) == round(ref, 6)


@pytest.mark.parametrize("row", REFERENCE, ids=lambda r: f"k={r[0]},c={r[1]},w={r[2]}")
def test_reference_row(row):
    k, c, omega, th2, th4, u, th3, mag_w, ph_w, mag_h, ph_h = row
    g = GripperParams()
    s = KelvinVoigt(k, c)
    op = equilibrium_for_torque(g, s, -2e-9)
    co = coefficients(g, s, op)
    w = w21(co, omega)
    h = theta_ratio(co, omega)
    got = [op.theta2, op.theta4, op.u, op.theta3, abs(w), np.angle(w), abs(h), np.angle(h)]
    want = [th2, th4, u, th3, mag_w, ph_w, mag_h, ph_h]
    for name, x, ref in zip(
        ["theta2", "theta4", "u", "theta3", "|W21|", "arg W21", "|H|", "arg H"], got, want,
        strict=True,
    ):
        assert _printed(x, ref), f"{name}: {x!r} != {ref!r}"
