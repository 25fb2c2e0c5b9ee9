"""MODEL.md's table of reference values, reproduced from the library to the printed digits.

The table is read from ``docs/MODEL.md`` itself, so the test and the specification cannot
drift apart. Each entry must agree with the library to half a unit of its last printed digit,
a *relative* tolerance of at most 5e-5 for every entry (the smallest printed numbers have
seven significant digits, the phases six decimals): no absolute fallback lets a small
quantity such as u or theta4 at k = 1e-3 be wrong by a percent.
"""

from decimal import Decimal
from pathlib import Path

import numpy as np
import pytest

from instrument.equilibrium import equilibrium_for_torque
from instrument.linearization import coefficients, theta_ratio, w21
from instrument.params import GripperParams, KelvinVoigt

MODEL = Path(__file__).resolve().parents[1] / "docs" / "MODEL.md"
COLUMNS = ["k", "c", "omega", "theta2", "theta4", "u", "theta3", "|W21|", "arg W21", "|H|",
           "arg H"]
MAX_REL = 5e-5  # the coarsest relative precision the table prints (arg W21 = 0.012279)


def reference_rows() -> list[list[str]]:
    """The rows of MODEL.md's reference table, as the printed strings."""
    text = MODEL.read_text()
    section = text.split("## Reference values", 1)[1].split("\n## ", 1)[0]
    rows = []
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == len(COLUMNS) and cells[0][:1].isdigit():
            rows.append(cells)
    return rows


def half_unit(printed: str) -> float:
    """Half a unit of the last digit of a printed number (``-6.241863e-03`` -> 5e-10)."""
    return 0.5 * 10.0 ** Decimal(printed).as_tuple().exponent


ROWS = reference_rows()


def test_the_table_is_read_whole():
    assert len(ROWS) == 5
    for row in ROWS:
        for printed in row[3:]:
            assert half_unit(printed) / abs(float(printed)) <= MAX_REL, printed


def test_half_unit_is_relative_to_the_printed_digits():
    assert half_unit("-8.612835e-06") == pytest.approx(5e-13)
    assert half_unit("0.012279") == pytest.approx(5e-7)
    assert half_unit("2.379400e+05") == pytest.approx(0.05)


@pytest.mark.parametrize("row", ROWS, ids=lambda r: f"k={r[0]},c={r[1]},w={r[2]}")
def test_reference_row(row):
    k, c, omega = (float(x) for x in row[:3])
    g = GripperParams()
    s = KelvinVoigt(k, c)
    op = equilibrium_for_torque(g, s, -2e-9)
    co = coefficients(g, s, op)
    w = w21(co, omega)
    h = theta_ratio(co, omega)
    got = [op.theta2, op.theta4, op.u, op.theta3, abs(w), np.angle(w), abs(h), np.angle(h)]
    for name, x, printed in zip(COLUMNS[3:], got, row[3:], strict=True):
        ref = float(printed)
        # Half a unit of the last printed digit, plus 1e-9 relative for the rounding itself.
        tol = half_unit(printed) + 1e-9 * abs(ref)
        assert abs(x - ref) <= tol, f"{name}: {x!r} != {printed} (|diff| {abs(x - ref):.2e})"
