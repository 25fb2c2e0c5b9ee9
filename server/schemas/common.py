"""Names and helpers shared by the request and response models."""

from __future__ import annotations

import math
from typing import Any, Literal

from instrument.results import Phase, SessionStatus

__all__ = ["SessionStatus", "PhaseName", "Backend", "MAX_FREQUENCIES", "MAX_SEED", "finite_or_none"]

PhaseName = Phase  # the status words are defined once, in instrument.results
Backend = Literal["simulated", "hardware"]
MAX_FREQUENCIES = 64
MAX_SEED = 2**53 - 1  # exact in every JSON reader (JavaScript numbers)


def finite_or_none(value: Any) -> Any:
    """Copy of plain data with NaN and infinities replaced by None (JSON has neither)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite_or_none(v) for v in value]
    if hasattr(value, "item") and callable(value.item):  # numpy scalar
        return finite_or_none(value.item())
    return value

