"""A campaign's cells as one labelled :class:`xarray.Dataset`, its summaries and its files.

:func:`build_dataset` turns the cells' records (plain dicts: the axes' values, the status,
the session result, the truth of the virtual sample, timings) into a Dataset whose
dimensions are the axes (grid design: one dimension per axis path, e.g. ``"sample.k"``) or
one ``cell`` dimension (Latin hypercube, each axis a coordinate along it). Its variables,
for ``k`` (the stiffness) and ``c`` (the damping):

- ``k``, ``k_std``, ``k_calibration_std``, ``k_combined_std``, ``k_crb``: the estimate and
  its uncertainties, as in the session result [N/m, N s/m];
- ``k_true``: the virtual sample's value; ``k_z`` = (k - k_true) / k_std;

and ``status``, ``error``, ``selected_model``, ``noise_seed`` (the session's ``seed``), ``wall_seconds`` (one cell, as the
worker timed it) and ``device_seconds`` (the simulated device time). A cell that did not
complete has ``nan`` estimates. The campaign's spec (JSON), the software version and the
campaign seed are attributes.

:func:`summarize` reduces groups of cells (those that share every coordinate but the
dimensions reduced over, e.g. ``seed``) to the figures of merit of an estimator: bias,
relative RMS error, empirical std, mean reported std, std of z, coverage (fraction of cells
with the truth within 2 reported std; 95.4 % for honest Gaussian errors) and efficiency
(reported std over the Cramér-Rao bound; 1 is the best any unbiased estimator can do).

:func:`write_zarr` and :func:`to_netcdf` store a Dataset (Zarr: one store per campaign;
NetCDF-4 through h5netcdf).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import xarray as xr

__all__ = [
    "QUANTITIES",
    "ESTIMATE_FIELDS",
    "build_dataset",
    "summarize",
    "write_zarr",
    "read_zarr",
    "to_netcdf",
    "coordinate_value",
    "heatmap",
    "MAP_QUANTITIES",
]

QUANTITIES = {"k": "stiffness", "c": "damping"}
UNITS = {"k": "N/m", "c": "N s/m"}
ESTIMATE_FIELDS = ("std", "calibration_std", "combined_std", "crb")
_LHS_DIM = "cell"


def _xarray():
    """xarray, imported on first use: with pandas it takes about 1 s to import, which every
    server start and command-line call would pay otherwise, campaign or not."""
    import xarray

    return xarray


def coordinate_value(value: Any) -> Any:
    """``value`` as a coordinate label: numbers and text as they are, anything else as JSON."""
    if isinstance(value, bool | int | float | str):
        return value
    return json.dumps(value)


def _number(value: Any) -> float:
    return math.nan if value is None else float(value)


def _estimate(result: Mapping[str, Any] | None, quantity: str) -> Mapping[str, Any]:
    if not result:
        return {}
    return result.get(quantity) or {}


def build_dataset(
    records: Sequence[Mapping[str, Any]],
    axes: Sequence[tuple[str, Sequence[Any]]],
    *,
    design: str,
    attrs: Mapping[str, Any] | None = None,
) -> xr.Dataset:
    """The Dataset of a campaign's cells.

    Parameters
    ----------
    records : sequence of dict
        One per cell: ``index``, ``axes`` ({path: value}), ``status``, ``error``,
        ``result`` (the session result dict, or None), ``truth`` ({"k", "c"}), ``seed``,
        ``crb`` ({"k", "c"}: the bounds of the cell's design, used where the result has none),
        ``wall_seconds`` [s], ``device_seconds`` [s]. Cells not yet run may be absent
        (their status is ``pending``).
    axes : sequence of (path, values)
        The axes in order, with the values they take (grid) or the cells' values (LHS).
    design : {"grid", "latin-hypercube"}
    attrs : dict, optional
        Attributes (the spec as JSON, the software version, the campaign seed); values
        that are not numbers or text are written as JSON.
    """
    if design == "grid":
        dims = [path for path, _ in axes]
        shape = tuple(len(values) for _, values in axes)
        coords = {path: [coordinate_value(v) for v in values] for path, values in axes}
        size = math.prod(shape) if shape else 1
    else:
        size = len(axes[0][1]) if axes else 0
        dims, shape = [_LHS_DIM], (size,)
        coords = {_LHS_DIM: np.arange(size)}
        for path, values in axes:
            coords[path] = (_LHS_DIM, [coordinate_value(v) for v in values])
    by_index = {int(r["index"]): r for r in records}

    def column(get, dtype=float, fill: Any = math.nan) -> np.ndarray:
        out = np.full(size, fill, dtype=dtype)
        for i, record in by_index.items():
            if 0 <= i < size:
                value = get(record)
                out[i] = fill if value is None else value
        return out.reshape(shape)

    data: dict[str, Any] = {}
    for symbol, quantity in QUANTITIES.items():
        unit = UNITS[symbol]
        value = column(lambda r, q=quantity: _number(_estimate(r.get("result"), q).get("value")))
        std = column(lambda r, q=quantity: _number(_estimate(r.get("result"), q).get("std")))
        truth = column(lambda r, s=symbol: _number((r.get("truth") or {}).get(s)))
        data[symbol] = (dims, value, {"units": unit, "long_name": f"{quantity} estimate"})
        for name in ESTIMATE_FIELDS:
            data[f"{symbol}_{name}"] = (dims, column(
                lambda r, q=quantity, n=name: _number(_estimate(r.get("result"), q).get(n))),
                {"units": unit})
        # The session's own bound where it reports one, else the cell's (record "crb").
        own = data[f"{symbol}_crb"][1]
        cell = column(lambda r, s=symbol: _number((r.get("crb") or {}).get(s)))
        data[f"{symbol}_crb"] = (dims, np.where(np.isfinite(own), own, cell),
                                 {"units": unit, "long_name": "Cramér-Rao bound of the std"})
        data[f"{symbol}_true"] = (dims, truth, {"units": unit,
                                                "long_name": f"{quantity} of the virtual sample"})
        with np.errstate(divide="ignore", invalid="ignore"):
            data[f"{symbol}_z"] = (dims, (value - truth) / std,
                                   {"long_name": f"z-score of the {quantity} against the truth"})
    data["status"] = (dims, column(lambda r: r.get("status") or "pending", dtype=object,
                                   fill="pending").astype(str))
    data["error"] = (dims, column(lambda r: r.get("error") or "", dtype=object,
                                  fill="").astype(str))
    data["selected_model"] = (dims, column(
        lambda r: (r.get("result") or {}).get("selected_model") or "", dtype=object,
        fill="").astype(str))
    data["noise_seed"] = (dims, column(lambda r: r.get("seed"), dtype=np.int64, fill=-1),
                    {"long_name": "seed of the cell's noise (-1: not run)"})
    data["wall_seconds"] = (dims, column(lambda r: r.get("wall_seconds")),
                            {"units": "s", "long_name": "wall time of the cell in its worker"})
    data["device_seconds"] = (dims, column(lambda r: r.get("device_seconds")),
                              {"units": "s", "long_name": "simulated device time"})
    plain = {key: value if isinstance(value, int | float | str) else json.dumps(value)
             for key, value in (attrs or {}).items()}
    return _xarray().Dataset(data, coords=coords, attrs={"design": design, **plain})


def summarize(ds: xr.Dataset, over: Sequence[str] | None = None) -> xr.Dataset:
    """Figures of merit per group of cells, reduced over the dimensions ``over``.

    Parameters
    ----------
    ds : xarray.Dataset
        From :func:`build_dataset`.
    over : sequence of str, optional
        Dimensions reduced over (default: ``seed`` when it is a dimension, ``cell`` for a
        Latin hypercube, else none: one group per cell).

    Returns
    -------
    xarray.Dataset
        For each of ``k`` and ``c``: ``{q}_bias`` (mean estimate - truth), ``{q}_rel_error``
        (RMS of (estimate - truth)/truth), ``{q}_emp_std`` (the estimates' std, ddof 1),
        ``{q}_mean_std`` (mean reported std), ``{q}_std_z`` (std of the z-scores, ddof 1;
        1 for honest errors), ``{q}_coverage`` (fraction with |z| <= 2), ``{q}_std_over_crb``
        (mean reported std / mean CRB); and ``n`` (completed cells per group).
    """
    if over is None:
        over = [d for d in ("seed", _LHS_DIM) if d in ds.dims]
    over = [d for d in over if d in ds.dims]
    completed = ds["status"] == "completed"
    out: dict[str, xr.DataArray] = {"n": completed.sum(over) if over else completed.astype(int)}

    def reduce(x: xr.DataArray, how: str) -> xr.DataArray:
        if not over:
            return x
        return getattr(x, how)(over, skipna=True) if how != "std" else x.std(over, ddof=1)

    for q in QUANTITIES:
        value = ds[q].where(completed)
        truth = ds[f"{q}_true"]
        z = ds[f"{q}_z"].where(completed)
        error = value - truth
        out[f"{q}_bias"] = reduce(error, "mean")
        out[f"{q}_rel_error"] = np.sqrt(reduce((error / truth) ** 2, "mean"))
        out[f"{q}_emp_std"] = reduce(value, "std") if over else _xarray().full_like(value, np.nan)
        out[f"{q}_mean_std"] = reduce(ds[f"{q}_std"].where(completed), "mean")
        out[f"{q}_std_z"] = reduce(z, "std") if over else np.abs(z)
        inside = (np.abs(z) <= 2).where(z.notnull())
        out[f"{q}_coverage"] = reduce(inside, "mean")
        out[f"{q}_std_over_crb"] = (out[f"{q}_mean_std"]
                                    / reduce(ds[f"{q}_crb"].where(completed), "mean"))
    return _xarray().Dataset(out, attrs={"reduced_over": json.dumps(list(over))})


MAP_QUANTITIES = ("rel_error", "std_over_crb", "coverage", "std_z", "bias")


def heatmap(ds: xr.Dataset, x: str, y: str, quantity: str = "rel_error",
            parameter: str = "c") -> xr.DataArray:
    """One figure of merit over two axes of a grid campaign, the other axes reduced over.

    Parameters
    ----------
    ds : xarray.Dataset
        From :func:`build_dataset`, grid design.
    x, y : str
        Two of its dimensions (axis paths).
    quantity : {"rel_error", "std_over_crb", "coverage", "std_z", "bias"}
        The figure of merit (see :func:`summarize`).
    parameter : {"k", "c"}

    Returns
    -------
    xarray.DataArray
        Dimensions (y, x).

    Raises
    ------
    ValueError
        Not a grid, an axis that is not a dimension, or an unknown quantity.
    """
    if ds.attrs.get("design") != "grid":
        raise ValueError("a heatmap needs a grid campaign (a Latin hypercube has no axes "
                         "to map over)")
    for name, axis in (("x", x), ("y", y)):
        if axis not in ds.dims:
            raise ValueError(f"{name}: {axis!r} is not an axis of the campaign "
                             f"(axes: {', '.join(map(str, ds.dims))})")
    if x == y:
        raise ValueError("x and y must be two different axes")
    if quantity not in MAP_QUANTITIES:
        raise ValueError(f"quantity must be one of {', '.join(MAP_QUANTITIES)}")
    if parameter not in QUANTITIES:
        raise ValueError("parameter must be k or c")
    summary = summarize(ds, over=[d for d in ds.dims if d not in (x, y)])
    return summary[f"{parameter}_{quantity}"].transpose(y, x)


def _storable(ds: xr.Dataset) -> xr.Dataset:
    """Text variables as fixed-width unicode (what Zarr and NetCDF both write)."""
    ds = ds.copy()
    for name, var in ds.variables.items():
        if var.dtype == object:
            ds[name] = var.astype(str)
    return ds


def write_zarr(ds: xr.Dataset, path: str | Path) -> Path:
    """Write ``ds`` as a Zarr store at ``path`` (replacing what was there)."""
    path = Path(path)
    _storable(ds).to_zarr(path, mode="w", zarr_format=2, consolidated=True)
    return path


def read_zarr(path: str | Path) -> xr.Dataset:
    """A campaign's Zarr store, loaded into memory."""
    with _xarray().open_zarr(path, consolidated=True) as ds:
        return ds.load()


def to_netcdf(ds: xr.Dataset, path: str | Path) -> Path:
    """Write ``ds`` as NetCDF-4 (HDF5, through h5netcdf) at ``path``."""
    path = Path(path)
    _storable(ds).to_netcdf(path, engine="h5netcdf")
    return path
