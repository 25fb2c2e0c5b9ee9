"""Request models of the virtual sample and the sample's geometry, derived from instrument.samples.

Each sample model of :mod:`instrument.samples` (its parameter names, units, bounds and
meanings are defined there once) becomes one pydantic model here, and ``sample`` in a
session request is their union, discriminated by ``model`` (``kelvin-voigt`` when absent, so
that ``{"k": 0.01, "c": 0.001}`` keeps working). The instrument's own validation runs last
and its message, which names the parameter, becomes the 422.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal, Union

from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, create_model, model_validator

from instrument import moduli, samples

__all__ = ["SampleIn", "GeometryIn", "PrismIn", "SphereIn", "SAMPLE_MODELS", "untagged"]

DEFAULT_MODEL = samples.KelvinVoigt.name
MAX_PARAMETER = 1e6  # [N/m] or [N s^alpha/m]: far beyond any soft sample the gripper can hold


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


def _field(p: samples.Parameter, default: Any = ...) -> Any:
    bounds = {"ge" if p.lower_inclusive else "gt": p.lower}
    bounds["lt" if math.isfinite(p.upper) else "le"] = p.upper if math.isfinite(p.upper) else MAX_PARAMETER
    return Field(default, description=f"{p.description} [{p.unit}]", **bounds)


class MaxwellArmIn(_Strict):
    """One arm of a generalized Maxwell body: spring ``k`` [N/m] in series with dashpot ``c`` [N s/m]."""

    k: float = Field(gt=0, le=MAX_PARAMETER, description="arm spring [N/m]")
    c: float = Field(gt=0, le=MAX_PARAMETER, description="arm dashpot [N s/m]")


def _to_sample(self) -> samples.SampleModel:
    data = self.model_dump(exclude={"model"})
    return samples.make_sample(self.model, **data)


def _checked(self):
    try:
        self.to_sample()
    except ValueError as exc:  # the instrument names the parameter, e.g. "Zener.c1 must be ..."
        raise ValueError(str(exc)) from None
    return self


def _model_for(cls: type) -> type[BaseModel]:
    fields: dict[str, Any] = {"model": (Literal[cls.name], Field(cls.name, description="Sample model"))}
    optional = {"omega0"} if cls is samples.PowerLaw else set()
    for p in cls.parameters:
        has_default = p.name in optional or cls is samples.GeneralizedMaxwell
        fields[p.name] = (float, _field(p, getattr(cls, p.name) if has_default else ...))
    if cls is samples.GeneralizedMaxwell:
        fields["arms"] = (list[MaxwellArmIn], Field(min_length=1, max_length=samples.MAX_ARMS,
                                                    description="Maxwell arms {k, c}"))
    name = "".join(part.capitalize() for part in cls.name.split("-")) + "SampleIn"
    model = create_model(name, __base__=_Strict, __doc__=(cls.__doc__ or "").strip().split("\n")[0],
                         __validators__={"_check": model_validator(mode="after")(_checked)},
                         **fields)
    model.to_sample = _to_sample
    return model


SAMPLE_MODELS: dict[str, type[BaseModel]] = {name: _model_for(cls) for name, cls in samples.MODELS.items()}


def _which(value: Any) -> str:
    if isinstance(value, dict):
        return value.get("model", DEFAULT_MODEL)
    return getattr(value, "model", DEFAULT_MODEL)


SampleIn = Annotated[
    Union[tuple(Annotated[m, Tag(name)] for name, m in SAMPLE_MODELS.items())],  # noqa: UP007
    Discriminator(_which),
]


class PrismIn(_Strict):
    """A prism along the jaws' axis: E* = K* L / A."""

    kind: Literal["prism"] = "prism"
    length: float = Field(gt=0, le=1e-2, description="Unstressed length between the jaws [m]")
    area: float = Field(gt=0, le=1e-4, description="Cross-section [m^2]")

    def to_geometry(self) -> moduli.Prism:
        return moduli.Prism(self.length, self.area)


class SphereIn(_Strict):
    """A sphere squeezed between flat jaws: linearised Hertz contact at the grip's indentation."""

    kind: Literal["sphere"] = "sphere"
    radius: float = Field(gt=0, le=1e-2, description="Radius [m]")
    poisson: float = Field(0.5, ge=0, le=0.5, description="Poisson ratio")

    def to_geometry(self) -> moduli.Sphere:
        return moduli.Sphere(self.radius, self.poisson)


GeometryIn = Annotated[PrismIn | SphereIn, Field(discriminator="kind")]


def untagged(loc, kind: str = "") -> list:
    """A validation error's location without the union's tag: ``sample.zener.k1`` -> ``sample.k1``.

    An unknown tag (``kind`` ``union_tag_invalid``) is located at the tag's own field
    (``sample.model``, ``geometry.kind``).
    """
    loc = list(loc)
    if kind == "union_tag_invalid" and loc and loc[-1] in ("sample", "geometry"):
        return [*loc, "model" if loc[-1] == "sample" else "kind"]
    tags = {"sample": set(SAMPLE_MODELS), "geometry": {"prism", "sphere"}}
    out = []
    for i, part in enumerate(loc):
        if i > 0 and loc[i - 1] in tags and part in tags[loc[i - 1]]:
            continue
        out.append(part)
    return out
