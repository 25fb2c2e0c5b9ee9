"""The cells of a campaign: its axes expanded and combined by a design.

An axis is a dotted field path of a session request (``"sample.k"``, ``"noise.angle_std"``,
``"seed"``) and the values it takes, given in one of four ways:

- ``values``: a list;
- ``linear`` / ``log``: ``num`` points from ``start`` to ``stop`` (both included), evenly
  spaced or geometrically spaced;
- ``range``: the integers ``start, start + step, ...`` below ``stop`` (e.g. seeds);
- ``random``: ``size`` draws of a distribution (``uniform`` or ``loguniform`` on
  [``low``, ``high``], ``normal`` with ``mean`` and ``std``), from the campaign's seeded
  generator.

Designs: ``grid`` is the product of the axes' values (the first axis varies slowest, as in
:func:`numpy.ndindex`); ``latin-hypercube`` draws ``samples`` cells, each axis's range cut
into ``samples`` equally probable strata, one cell per stratum of every axis, the strata
paired at random (McKay, Beckman and Conover, Technometrics 21, 1979): a ``values`` or
``range`` axis is sampled among its values, ``linear``/``log``/``random`` over their
continuous range or distribution.

Everything here is plain data (dicts, lists, floats): a cell is ``{"index", "axes":
{path: value}}``; :func:`set_path` writes an axis value into a request dict. The random
generator is passed in (``numpy.random.Generator``), never global.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from statistics import NormalDist
from typing import Any, Literal

import numpy as np

__all__ = [
    "Axis",
    "Cell",
    "Design",
    "axis_values",
    "grid_shape",
    "grid_cells",
    "latin_hypercube_cells",
    "count_cells",
    "set_path",
    "get_path",
    "cell_seed",
]

Design = Literal["grid", "latin-hypercube"]
MAX_LENGTH = 10**12  # values an axis is counted up to (more: reported as MAX_LENGTH + 1)
Kind = Literal["values", "linear", "log", "range", "random"]


@dataclass(frozen=True)
class Axis:
    """One axis of a campaign: a request field and the values it takes.

    Parameters
    ----------
    path : str
        Dotted path of the field in a session request (``"sample.k"``).
    kind : {"values", "linear", "log", "range", "random"}
        How the values are given (see the module's docstring).
    values : tuple
        ``values``: the values themselves.
    start, stop : float
        ``linear``/``log``: the end points (included); ``range``: start, and stop (excluded).
    num : int
        ``linear``/``log``: number of points.
    step : float
        ``range``: the step.
    distribution : {"uniform", "loguniform", "normal"}
        ``random``: the distribution.
    low, high : float
        ``random`` uniform or loguniform: the interval.
    mean, std : float
        ``random`` normal: the parameters.
    size : int
        ``random``: number of draws (grid design).
    """

    path: str
    kind: Kind
    values: tuple = ()
    start: float = 0.0
    stop: float = 0.0
    num: int = 0
    step: float = 1.0
    distribution: str = "uniform"
    low: float = 0.0
    high: float = 1.0
    mean: float = 0.0
    std: float = 1.0
    size: int = 0

    @property
    def length(self) -> int:
        """Number of values the axis takes in a grid."""
        if self.kind == "values":
            return len(self.values)
        if self.kind in ("linear", "log"):
            return int(self.num)
        if self.kind == "range":
            n = (self.stop - self.start) / self.step if self.step else 0.0
            if not math.isfinite(n) or n > MAX_LENGTH:  # a step too small to count
                return MAX_LENGTH + 1
            return max(math.ceil(n), 0)
        return int(self.size)

    @property
    def is_integer(self) -> bool:
        """True for a ``range`` of integers (seeds, periods)."""
        return self.kind == "range" and all(
            float(v).is_integer() for v in (self.start, self.step))

    def quantile(self, u: np.ndarray) -> list[Any]:
        """The values at probabilities ``u`` in [0, 1) (Latin-hypercube sampling)."""
        u = np.asarray(u, dtype=float)
        if self.kind in ("values", "range"):
            grid = axis_values(self, None)
            return [grid[int(i)] for i in np.minimum(np.floor(u * len(grid)), len(grid) - 1)]
        if self.kind == "linear":
            return [float(v) for v in self.start + u * (self.stop - self.start)]
        if self.kind == "log":
            lo, hi = math.log(self.start), math.log(self.stop)
            return [float(v) for v in np.exp(lo + u * (hi - lo))]
        return _distribution_quantile(self, u)


Cell = dict[str, Any]  # {"index": int, "axes": {path: value}}


def _distribution_quantile(axis: Axis, u: np.ndarray) -> list[float]:
    if axis.distribution == "uniform":
        return [float(v) for v in axis.low + u * (axis.high - axis.low)]
    if axis.distribution == "loguniform":
        lo, hi = math.log(axis.low), math.log(axis.high)
        return [float(v) for v in np.exp(lo + u * (hi - lo))]
    normal = NormalDist(axis.mean, axis.std)
    return [float(normal.inv_cdf(min(max(float(p), 1e-12), 1 - 1e-12))) for p in u]


def axis_values(axis: Axis, rng: np.random.Generator | None) -> list[Any]:
    """The values of ``axis`` in a grid (``rng`` draws a ``random`` axis)."""
    if axis.kind == "values":
        return list(axis.values)
    if axis.kind == "linear":
        return [float(v) for v in np.linspace(axis.start, axis.stop, axis.num)]
    if axis.kind == "log":
        return [float(v) for v in np.geomspace(axis.start, axis.stop, axis.num)]
    if axis.kind == "range":
        values = [axis.start + i * axis.step for i in range(axis.length)]
        return [int(v) for v in values] if axis.is_integer else [float(v) for v in values]
    if rng is None:
        raise ValueError(f"{axis.path}: a random axis needs the campaign's generator")
    return _distribution_quantile(axis, rng.random(axis.size))


def grid_shape(axes: Sequence[Axis]) -> tuple[int, ...]:
    """The grid's shape: one length per axis."""
    return tuple(a.length for a in axes)


def count_cells(axes: Sequence[Axis], design: Design, samples: int | None) -> int:
    """How many cells the design makes (without making them)."""
    if design == "grid":
        return math.prod(grid_shape(axes)) if axes else 1
    return int(samples or 0)


def grid_cells(axes: Sequence[Axis], rng: np.random.Generator) -> Iterator[Cell]:
    """The cells of the product of the axes, first axis slowest."""
    values = [axis_values(a, rng) for a in axes]
    for index, position in enumerate(np.ndindex(*(len(v) for v in values))):
        yield {"index": index,
               "axes": {a.path: v[i] for a, v, i in zip(axes, values, position, strict=True)}}


def latin_hypercube_cells(axes: Sequence[Axis], samples: int,
                          rng: np.random.Generator) -> Iterator[Cell]:
    """``samples`` cells, one per stratum of every axis, strata paired at random."""
    columns = []
    for axis in axes:
        u = (rng.permutation(samples) + rng.random(samples)) / samples
        columns.append(axis.quantile(u))
    for index in range(samples):
        yield {"index": index, "axes": {a.path: col[index] for a, col in zip(axes, columns,
                                                                            strict=True)}}


def get_path(data: Mapping[str, Any], path: str) -> Any:
    """The value at the dotted ``path`` of nested dicts (KeyError if absent)."""
    node: Any = data
    for part in path.split("."):
        if not isinstance(node, Mapping):
            raise KeyError(path)
        node = node[part]
    return node


def set_path(data: dict[str, Any], path: str, value: Any) -> None:
    """Write ``value`` at the dotted ``path`` of nested dicts, creating the dicts on the way.

    A ``None`` on the way (``"noise": null``) is replaced by a dict.
    """
    parts = path.split(".")
    node = data
    for part in parts[:-1]:
        child = node.get(part)
        if not isinstance(child, dict):
            child = node[part] = {}
        node = child
    node[parts[-1]] = value


def cell_seed(campaign_seed: int, index: int, bits: int = 32) -> int:
    """The noise seed of cell ``index``, derived from the campaign's seed (reproducible).

    ``numpy.random.SeedSequence((campaign_seed, index))``: independent streams per cell.
    """
    state = np.random.SeedSequence((int(campaign_seed), int(index))).generate_state(1, np.uint64)
    return int(state[0] >> np.uint64(64 - bits))
