"""The campaign specification: its request model and its validation into planned cells.

A campaign is a ``base`` session request (any body of ``POST /api/sessions``), ``axes`` (a
dotted field path of that request each, with the values it takes) and a ``design``
(``grid`` or ``latin-hypercube``). :func:`plan_campaign` expands the design
(:mod:`instrument.campaigns.design`) and validates **every** cell as a session request, the
way ``POST /api/sessions`` does (:class:`~server.schemas.SessionCreate` then
:meth:`~server.spec.SessionSpec.from_request` with the server's bounds), before anything
runs. A refusal is a :class:`~instrument.config.ConfigError` located in the campaign body,
naming the axis and the value (``("axes", 1, "values", 3)``), or ``("axes",)`` for a campaign
of more cells than the server's limit.

This lives in ``server/`` because a cell *is* a session request, and the session request's
model and its bounds live here; ``instrument/campaigns`` holds what needs neither (the
designs, the Dask execution, the dataset).
"""

from __future__ import annotations

import json
import secrets
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from instrument.campaigns.design import (
    Axis,
    axis_values,
    cell_seed,
    count_cells,
    grid_cells,
    latin_hypercube_cells,
    set_path,
)
from instrument.config import ConfigError

from ..schemas.common import MAX_SEED, Text
from ..schemas.requests import SessionCreate
from ..schemas.samples import SAMPLE_MODELS
from ..spec import SERVER_SEED_BITS, SessionLimits, SessionSpec

__all__ = [
    "AxisIn",
    "CampaignCreate",
    "CampaignPlan",
    "plan_campaign",
    "request_paths",
    "MAX_AXES",
    "MAX_AXIS_VALUES",
    "DEFAULT_MAX_CELLS",
]

MAX_AXES = 16
MAX_AXIS_VALUES = 10_000
DEFAULT_MAX_CELLS = 10_000

_Number = Annotated[float, Field(allow_inf_nan=False)]
Scalar = bool | int | float | str | None | list[float]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class SpaceIn(_Strict):
    """``num`` points from ``start`` to ``stop``, both included."""

    start: _Number
    stop: _Number
    num: int = Field(2, ge=1, le=MAX_AXIS_VALUES, description="Number of points (grid)")


class RangeIn(_Strict):
    """``start``, ``start + step``, ... below ``stop`` (integers when start and step are)."""

    start: _Number = 0
    stop: _Number
    step: _Number = Field(1, gt=0)


class RandomIn(_Strict):
    """``size`` draws of a distribution from the campaign's seeded generator."""

    distribution: Literal["uniform", "loguniform", "normal"] = "uniform"
    low: _Number | None = Field(None, description="uniform, loguniform: lower end")
    high: _Number | None = Field(None, description="uniform, loguniform: upper end")
    mean: _Number | None = Field(None, description="normal: mean")
    std: _Number | None = Field(None, gt=0, description="normal: standard deviation")
    size: int = Field(1, ge=1, le=MAX_AXIS_VALUES, description="Number of draws (grid)")

    @model_validator(mode="after")
    def _parameters(self) -> RandomIn:
        if self.distribution == "normal":
            if self.mean is None or self.std is None:
                raise ValueError("a normal distribution needs mean and std")
        else:
            if self.low is None or self.high is None or not self.low < self.high:
                raise ValueError(f"a {self.distribution} distribution needs low < high")
            if self.distribution == "loguniform" and self.low <= 0:
                raise ValueError("a loguniform distribution needs low > 0")
        return self


class AxisIn(_Strict):
    """One axis: a field of the session request and its values (exactly one way of giving them)."""

    path: str = Field(max_length=100, pattern=r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$",
                      description="Dotted field path in a session request, e.g. sample.k",
                      examples=["sample.k"])
    values: list[Scalar] | None = Field(None, min_length=1, max_length=MAX_AXIS_VALUES)
    linear: SpaceIn | None = None
    log: SpaceIn | None = None
    range: RangeIn | None = None
    random: RandomIn | None = None

    @model_validator(mode="after")
    def _one_kind(self) -> AxisIn:
        given = [k for k in ("values", "linear", "log", "range", "random")
                 if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError("give exactly one of values, linear, log, range, random "
                             f"(got {', '.join(given) or 'none'})")
        if self.log is not None and (self.log.start <= 0 or self.log.stop <= 0):
            raise ValueError("log: start and stop must be > 0")
        if self.range is not None and self.range.stop <= self.range.start:
            raise ValueError("range: stop must be > start")
        return self

    def to_axis(self) -> Axis:
        """The axis as :class:`instrument.campaigns.design.Axis`."""
        if self.values is not None:
            return Axis(self.path, "values", values=tuple(self.values))
        if self.linear is not None or self.log is not None:
            space = self.linear or self.log
            return Axis(self.path, "linear" if self.linear else "log", start=space.start,
                        stop=space.stop, num=space.num)
        if self.range is not None:
            r = self.range
            return Axis(self.path, "range", start=r.start, stop=r.stop, step=r.step)
        r = self.random
        return Axis(self.path, "random", distribution=r.distribution,
                    low=r.low if r.low is not None else 0.0,
                    high=r.high if r.high is not None else 1.0,
                    mean=r.mean if r.mean is not None else 0.0,
                    std=r.std if r.std is not None else 1.0, size=r.size)


class CampaignCreate(_Strict):
    """Body of ``POST /api/campaigns`` (and the file of ``tweezers campaign run``)."""

    name: Text = Field("", max_length=200, description="Free label")
    base: SessionCreate = Field(default_factory=SessionCreate,
                                description="The session request every cell starts from")
    axes: list[AxisIn] = Field(default_factory=list, max_length=MAX_AXES)
    design: Literal["grid", "latin-hypercube"] = Field(
        "grid", description="grid: the product of the axes; latin-hypercube: `samples` cells")
    samples: int | None = Field(None, ge=1, le=10**9,
                                description="Cells of a Latin-hypercube design")
    seed: int | None = Field(None, ge=0, le=MAX_SEED,
                             description="Seed of the design's draws and of the cells' noise "
                                         "(null: drawn and stored)")

    @model_validator(mode="after")
    def _design(self) -> CampaignCreate:
        if self.design == "latin-hypercube" and self.samples is None:
            raise ValueError("samples: required with design 'latin-hypercube'")
        if self.design == "grid" and self.samples is not None:
            raise ValueError("samples: only with design 'latin-hypercube' (a grid has the "
                             "product of its axes)")
        paths = [a.path for a in self.axes]
        for path in paths:
            if paths.count(path) > 1:
                raise ValueError(f"axes: {path!r} appears twice")
        return self


@dataclass(frozen=True)
class CampaignPlan:
    """A validated campaign: its axes with their values and every cell's session config.

    ``cells`` are dicts ``{"index", "axes": {path: value}, "config": <SessionSpec.to_config()>}``;
    ``axis_values`` the axes' values in order (grid: the coordinates; Latin hypercube: each
    cell's value).
    """

    name: str
    design: str
    seed: int
    spec: dict[str, Any]
    axes: tuple[Axis, ...]
    axis_values: tuple[tuple[str, tuple[Any, ...]], ...]
    cells: list[dict[str, Any]] = field(default_factory=list)


def _models_of(annotation: Any) -> list[type[BaseModel]]:
    """The pydantic models in an annotation (``SampleIn | None``, a tagged union of models)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    origin = typing.get_origin(annotation)
    if origin is typing.Annotated:
        return _models_of(typing.get_args(annotation)[0])
    if origin in (typing.Union, types.UnionType):
        return [m for arg in typing.get_args(annotation) for m in _models_of(arg)]
    return []


def request_paths(model: type[BaseModel] = SessionCreate, prefix: str = "") -> list[str]:
    """Every leaf field path of a session request (``sample.k``, ``protocol.grip.tau2``, ...).

    A field that is one of several models (the sample models, the geometries) has the
    leaves of all of them.
    """
    out: dict[str, None] = {}
    try:
        hints = typing.get_type_hints(model, include_extras=True)
    except (NameError, TypeError):  # unresolvable annotations: pydantic's own
        hints = {}
    for name, info in model.model_fields.items():
        subs = _models_of(hints.get(name, info.annotation))
        if not subs:
            out[prefix + name] = None
        for sub in subs:
            out.update(dict.fromkeys(request_paths(sub, f"{prefix}{name}.")))
    return list(out)


def _check_path(index: int, path: str) -> None:
    if path == "backend":
        raise ConfigError(("axes", index, "path"), f"axes[{index}].path: a campaign's cells are "
                          "simulated sessions; 'backend' cannot vary")
    if path not in request_paths():
        raise ConfigError(("axes", index, "path"),
                          f"axes[{index}].path: {path!r} is not a field of a session request "
                          f"(one of {', '.join(request_paths())})")


def _value_loc(index: int, axis: AxisIn, value: Any) -> tuple:
    """Where ``value`` of axis ``index`` sits in the campaign body."""
    if axis.values is not None:
        position = next((j for j, v in enumerate(axis.values) if v == value), None)
        if position is not None:
            return ("axes", index, "values", position)
    kind = next(k for k in ("values", "linear", "log", "range", "random")
                if getattr(axis, k) is not None)
    return ("axes", index, kind)


_TAGS = frozenset({*SAMPLE_MODELS, "prism", "sphere"})  # union tags pydantic puts in a loc


def _untagged(loc: tuple) -> tuple:
    """``loc`` without the tag of a tagged union (``sample.kelvin-voigt.c`` is ``sample.c``)."""
    if len(loc) > 1 and loc[0] in ("sample", "geometry") and loc[1] in _TAGS:
        return (loc[0], *loc[2:])
    return tuple(loc)


def _culprit(loc: tuple, request: CampaignCreate, cell: dict[str, Any]) -> tuple | None:
    """The axis whose path is (a prefix of) the failing field ``loc``, as a body location."""
    dotted = ".".join(str(p) for p in loc)
    for i, axis in enumerate(request.axes):
        if dotted == axis.path or dotted.startswith(axis.path + ".") \
                or axis.path.startswith(dotted + "."):
            return _value_loc(i, axis, cell["axes"][axis.path])
    return None


def _refuse(request: CampaignCreate, cell: dict[str, Any], loc: tuple, msg: str) -> ConfigError:
    where = _culprit(loc, request, cell)
    field_name = ".".join(str(p) for p in loc)
    named = ", ".join(f"{p} = {json.dumps(v)}" for p, v in cell["axes"].items())
    if where is None:
        return ConfigError(("base", *loc), f"base.{field_name}: {msg} (in the cell {named})")
    i = where[1]
    return ConfigError(where, f"axes[{i}] ({request.axes[i].path} = "
                       f"{json.dumps(cell['axes'][request.axes[i].path])}) makes an invalid "
                       f"session: {field_name}: {msg}")


def plan_campaign(
    request: CampaignCreate,
    *,
    limits: SessionLimits,
    max_cells: int = DEFAULT_MAX_CELLS,
    draw_seed: Callable[[], int] = lambda: secrets.randbits(SERVER_SEED_BITS),
) -> CampaignPlan:
    """Expand the design and validate every cell as a session request.

    Raises
    ------
    instrument.config.ConfigError
        Located in the campaign body: an unknown path, a value that makes an invalid session
        (the axis and the value named), more cells than ``max_cells``, a hardware base.
    """
    import numpy as np

    if request.base.backend == "hardware":
        raise ConfigError(("base", "backend"), "base.backend: a campaign runs virtual "
                          "experiments on the simulated gripper")
    for i, axis in enumerate(request.axes):
        _check_path(i, axis.path)
    axes = tuple(a.to_axis() for a in request.axes)
    total = count_cells(axes, request.design, request.samples)
    if total > max_cells:
        raise ConfigError(("axes",) if request.design == "grid" else ("samples",),
                          f"the campaign has {total} cells, above this server's limit of "
                          f"{max_cells} (TWEEZERS_MAX_CAMPAIGN_CELLS)")
    if total < 1:
        raise ConfigError(("axes",), "the campaign has no cell")
    seed = draw_seed() if request.seed is None else int(request.seed)
    rng = np.random.default_rng(seed)
    if request.design == "grid":
        values = [axis_values(a, rng) for a in axes]
        axes = tuple(Axis(a.path, "values", values=tuple(v)) if a.kind == "random" else a
                     for a, v in zip(axes, values, strict=True))
        cells = list(grid_cells(axes, rng))
        axis_table = tuple((a.path, tuple(v)) for a, v in zip(axes, values, strict=True))
    else:
        cells = list(latin_hypercube_cells(axes, int(request.samples), rng))
        axis_table = tuple((a.path, tuple(c["axes"][a.path] for c in cells)) for a in axes)
    base = request.base.model_dump(mode="json")
    base["backend"] = "simulated"
    checked: dict[str, SessionSpec | ConfigError] = {}  # by request without seed and name
    for cell in cells:
        body = json.loads(json.dumps(base))
        for path, value in cell["axes"].items():
            set_path(body, path, value)
        if body.get("seed") is None:
            body["seed"] = cell_seed(seed, cell["index"])
        if not body.get("name"):
            body["name"] = _cell_name(request.name, cell)
        key = json.dumps({**body, "seed": None, "name": None}, sort_keys=True)
        known = checked.get(key)
        if isinstance(known, ConfigError):
            raise _refuse(request, cell, known.loc, known.msg)
        try:
            session = SessionCreate.model_validate(body)
        except ValidationError as exc:
            first = exc.errors()[0]
            raise _refuse(request, cell, _untagged(tuple(first["loc"])), first["msg"]) from None
        if known is None:
            try:
                known = SessionSpec.from_request(session, default_backend="simulated",
                                                 hardware_configured=False, limits=limits)
            except ConfigError as exc:
                checked[key] = exc
                raise _refuse(request, cell, exc.loc, exc.msg) from None
            checked[key] = known
        spec = replace(known, seed=int(session.seed), name=session.name)
        cell["config"] = spec.to_config()
    return CampaignPlan(name=request.name, design=request.design, seed=seed,
                        spec=request.model_dump(mode="json"), axes=axes,
                        axis_values=axis_table, cells=cells)


def _cell_name(name: str, cell: dict[str, Any]) -> str:
    label = " ".join(f"{p}={v}" for p, v in cell["axes"].items())
    return (f"{name} [{cell['index']}] {label}" if name else f"[{cell['index']}] {label}")[:200]
