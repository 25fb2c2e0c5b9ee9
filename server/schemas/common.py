"""Names and helpers shared by the request and response models."""

from __future__ import annotations

import math
import re
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel

from instrument.results import Phase, SessionStatus

__all__ = [
    "SessionStatus",
    "PhaseName",
    "Backend",
    "MAX_FREQUENCIES",
    "MAX_SEED",
    "Text",
    "ErrorPublic",
    "finite_or_none",
    "without_surrogates",
]

PhaseName = Phase  # the status words are defined once, in instrument.results
Backend = Literal["simulated", "hardware"]
MAX_FREQUENCIES = 64
MAX_SEED = 2**53 - 1  # exact in every JSON reader (JavaScript numbers)

# A lone UTF-16 surrogate ("\ud800" in JSON) is a Python str that no UTF-8 writer (SQLite,
# the JSON response, a file) can encode.
_SURROGATE = re.compile("[\ud800-\udfff]")


def _storable(value: str) -> str:
    if _SURROGATE.search(value):
        raise ValueError("must be valid Unicode text: a lone surrogate (U+D800 to U+DFFF, "
                         "half of a UTF-16 pair) cannot be stored")
    return value


Text = Annotated[str, AfterValidator(_storable)]
"""A string field that refuses lone surrogates (a 422 naming the field)."""


class ErrorPublic(BaseModel):
    """An error other than a validation error: what went wrong, in words."""

    detail: str


def without_surrogates(value: Any) -> Any:
    """Copy of plain data with lone surrogates in its strings replaced by U+FFFD.

    For echoing a client's input back in an error message (which must be encodable).
    """
    if isinstance(value, str):
        return _SURROGATE.sub("\ufffd", value)
    if isinstance(value, dict):
        return {without_surrogates(k): without_surrogates(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [without_surrogates(v) for v in value]
    return value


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

