"""Pydantic response models derived from the dataclasses of :mod:`instrument.results`.

The instrument's result types are the one definition; the API's models are built from their
fields here, so the two cannot drift apart. Two rules adapt them to JSON:

- every ``float`` becomes ``float | None``: a value the instrument could not resolve is
  ``nan`` (or an infinite std), and JSON writes it as ``null``;
- a nested dataclass becomes its own derived model, named ``<Name>Public`` unless a name is
  given (``public_model(cls, name)``), and reused wherever it appears.

The dataclass's docstring is the model's description in the OpenAPI schema, and the
comment-free field names are the JSON keys.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import types
from collections.abc import Callable
from typing import Any, Union, get_args, get_origin, get_type_hints

from pydantic import BaseModel, ConfigDict, Field, create_model, model_validator

__all__ = ["public_model", "derived_models"]

_MODELS: dict[type, type[BaseModel]] = {}


def derived_models() -> dict[type, type[BaseModel]]:
    """Every dataclass derived so far, with its model."""
    return dict(_MODELS)


def _public_type(tp: Any) -> Any:
    origin = get_origin(tp)
    if tp is float:
        return float | None
    if origin in (Union, types.UnionType):
        args = tuple(_public_type(a) for a in get_args(tp))
        return Union[args]  # noqa: UP007 (built at run time from a tuple)
    if origin in (list, tuple):
        (item,) = get_args(tp)[:1]
        return list[_public_type(item)]
    if origin is dict:
        key, item = get_args(tp)
        return dict[key, _public_type(item)]
    if dataclasses.is_dataclass(tp):
        return public_model(tp)
    return tp


def public_model(cls: type, name: str | None = None, *,
                 before: Callable[[Any], Any] | None = None) -> type[BaseModel]:
    """The pydantic model of the dataclass ``cls`` (built once, then reused).

    ``before`` is an optional function applied to the raw data before validation (to read
    data stored by an earlier version).
    """
    if cls in _MODELS:
        return _MODELS[cls]
    hints = get_type_hints(cls)
    definitions: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        tp = _public_type(hints[f.name])
        if f.default is not dataclasses.MISSING:
            finite = not isinstance(f.default, float) or math.isfinite(f.default)
            default = Field(f.default if finite else None)
        elif f.default_factory is not dataclasses.MISSING:
            default = Field(default_factory=f.default_factory)
        else:
            default = ...
        definitions[f.name] = (tp, default)
    validators = {}
    if before is not None:
        validators["_before"] = model_validator(mode="before")(classmethod(
            lambda _cls, data: before(data)))
    model = create_model(
        name or f"{cls.__name__}Public",
        __config__=ConfigDict(extra="ignore"),
        __doc__=inspect.cleandoc(cls.__doc__ or ""),
        __validators__=validators or None,
        **definitions,
    )
    _MODELS[cls] = model
    return model
