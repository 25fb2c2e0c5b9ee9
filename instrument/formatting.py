"""Estimates as text: ``value ± std unit (method)``, the digits of the value set by its std.

One formatter for every place that shows a result to a person: ``tweezers measure``,
``tweezers run`` and the 3D view. It works on :class:`instrument.results.Estimate`, whose
``quantity`` gives the symbol (k or c) and the unit: nothing here guesses a quantity from a
unit string.

Conventions
-----------
- The value shows the significant digits that two digits of its std resolve (at least 2, at
  most 12); trailing zeros that are significant are kept (``0.0100000``); without a usable
  std it shows 5 digits, trailing zeros dropped.
- The std has two significant digits; an infinite std reads ``± unknown``; a value that is
  not finite reads ``not resolved``.
- ``unicode=True`` writes units with a middle dot (``N·s/m``) for rich output and the 3D
  view; ``unicode=False`` keeps the contract's spelling (``N s/m``).
"""

from __future__ import annotations

import math

from .results import SYMBOLS, UNITS, Estimate, Quantity

__all__ = [
    "NOT_RESOLVED",
    "significant_digits",
    "format_number",
    "format_unit",
    "format_value",
    "format_std",
    "format_estimate",
    "estimate_line",
]

NOT_RESOLVED = "not resolved"
MIN_DIGITS, MAX_DIGITS = 2, 12  # significant digits of a value
DEFAULT_DIGITS = 5  # digits when the std says nothing (zero, unknown or not finite)


def significant_digits(value: float, std: float) -> int:
    """Significant digits of ``value`` that two digits of its ``std`` resolve.

    Parameters
    ----------
    value, std : float
        The estimate and its one-sigma uncertainty, in the same unit.

    Returns
    -------
    int
        Between 2 and 12; :data:`DEFAULT_DIGITS` when ``std`` is zero or either is not finite.
    """
    if not (math.isfinite(value) and math.isfinite(std)) or value == 0 or std <= 0:
        return DEFAULT_DIGITS
    digits = math.floor(math.log10(abs(value))) - math.floor(math.log10(std)) + 2
    return max(MIN_DIGITS, min(MAX_DIGITS, digits))


def format_number(value: float | None, digits: int = DEFAULT_DIGITS, missing: str = "-") -> str:
    """``value`` with ``digits`` significant digits, or ``missing`` for None or non-finite."""
    if value is None or not math.isfinite(value):
        return missing
    return f"{value:.{digits}g}"


def format_unit(unit: str, unicode: bool = False) -> str:
    """``unit`` as written (``N s/m``), or with a middle dot (``N·s/m``) when ``unicode``."""
    return unit.replace(" ", "·") if unicode else unit


def format_value(est: Estimate) -> str:
    """The estimate's value with the digits its std resolves (significant zeros kept)."""
    if not math.isfinite(est.value):
        return NOT_RESOLVED
    # significant zeros are kept only when a std says they are significant
    measured = math.isfinite(est.std) and est.std > 0
    text = f"{est.value:{'#' if measured else ''}.{significant_digits(est.value, est.std)}g}"
    mantissa, e, exponent = text.partition("e")
    return mantissa.rstrip(".") + e + exponent


def format_std(est: Estimate) -> str:
    """The estimate's std with two significant digits, ``unknown`` when infinite."""
    if math.isnan(est.std):
        return "unknown"
    return "unknown" if math.isinf(est.std) else f"{est.std:.2g}"


def format_estimate(est: Estimate | None, *, method: bool = True, note: bool = True,
                    unicode: bool = False) -> str:
    """``value ± std unit (method)  (note)`` of one estimate.

    Parameters
    ----------
    est : Estimate or None
        The estimate; None reads ``not resolved``.
    method, note : bool
        Whether to append the estimator's name and the estimate's note.
    unicode : bool
        Units with a middle dot (``N·s/m``), for rich terminals and the 3D view.
    """
    if est is None or not math.isfinite(est.value):
        text = NOT_RESOLVED
    else:
        text = f"{format_value(est)} ± {format_std(est)} {format_unit(est.unit, unicode)}"
    if est is not None:
        if method:
            text += f" ({est.method})"
        if note and est.note:
            text += f"  ({est.note})"
    return text


def estimate_line(quantity: Quantity, est: Estimate | None, *, unicode: bool = False,
                  note: bool = True) -> str:
    """``k = value ± std N/m (method)``: one line for the best estimate of ``quantity``.

    ``quantity`` names the line when there is no estimate (``c = not resolved``).
    """
    if quantity not in UNITS:
        raise ValueError(f"quantity must be one of {sorted(UNITS)}, got {quantity!r}")
    if est is not None and est.quantity != quantity:
        raise ValueError(f"a {est.quantity} estimate given for the {quantity} line")
    return f"{SYMBOLS[quantity]} = {format_estimate(est, unicode=unicode, note=note)}"
