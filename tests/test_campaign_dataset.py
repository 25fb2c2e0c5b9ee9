"""A campaign's dataset: dimensions from the axes, z-scores, summaries, Zarr and NetCDF files."""

from __future__ import annotations

import json

import numpy as np
import pytest
import xarray as xr

from instrument.campaigns.dataset import (
    build_dataset,
    heatmap,
    read_zarr,
    summarize,
    to_netcdf,
    write_zarr,
)

K_VALUES = (0.01, 0.1)
SEEDS = tuple(range(40))


def _records(rng, rel_std=0.01, crb_ratio=0.8):
    """Cells whose k estimates scatter as their reported std says (honest errors)."""
    out = []
    for i, (k, seed) in enumerate((k, s) for k in K_VALUES for s in SEEDS):
        std = rel_std * k
        failed = i == 3
        out.append({
            "index": i, "axes": {"sample.k": k, "seed": seed},
            "status": "failed" if failed else "completed",
            "error": "interlock tripped: angle" if failed else None,
            "result": None if failed else {
                "stiffness": {"value": k + std * rng.standard_normal(), "std": std,
                              "calibration_std": 0.0, "combined_std": std, "crb": None},
                "damping": {"value": 0.001, "std": 1e-5, "calibration_std": 0,
                            "combined_std": 1e-5, "crb": 1e-5},
                "selected_model": "kelvin-voigt"},
            "truth": {"k": k, "c": 0.001}, "seed": seed,
            "crb": {"k": crb_ratio * std, "c": 2e-5},
            "wall_seconds": 1.5, "device_seconds": 20.0,
        })
    return out


@pytest.fixture
def ds():
    return build_dataset(_records(np.random.default_rng(1)),
                         [("sample.k", K_VALUES), ("seed", SEEDS)], design="grid",
                         attrs={"spec": {"name": "t"}, "software_version": "9.9",
                                "campaign_seed": 4})


def test_dimensions_are_the_axes_and_variables_the_estimates(ds):
    assert ds.sizes == {"sample.k": 2, "seed": 40}
    assert list(ds["sample.k"].values) == list(K_VALUES)
    for name in ("k", "k_std", "k_calibration_std", "k_combined_std", "k_crb", "k_z",
                 "k_true", "c", "c_z", "status", "error", "selected_model", "noise_seed",
                 "wall_seconds", "device_seconds"):
        assert name in ds
    assert ds["status"].sel({"sample.k": 0.01, "seed": 3}).item() == "failed"
    assert np.isnan(ds["k"].sel({"sample.k": 0.01, "seed": 3}).item())
    one = ds.sel({"sample.k": 0.1, "seed": 7})
    assert one["k_z"].item() == pytest.approx((one["k"].item() - 0.1) / one["k_std"].item())
    # the result's own CRB where it has one (c), the cell's otherwise (k)
    assert one["c_crb"].item() == 1e-5
    assert one["k_crb"].item() == pytest.approx(0.8 * 0.001)
    assert json.loads(ds.attrs["spec"]) == {"name": "t"} and ds.attrs["software_version"] == "9.9"


def test_summary_over_seeds_gives_honest_figures_for_honest_errors(ds):
    s = summarize(ds)
    assert s.sizes == {"sample.k": 2}
    assert list(s["n"].values) == [39, 40]  # the failed cell is left out
    # relative scatter 1 %: std(z) near 1, coverage near 95 %, efficiency 1/0.8
    assert np.all(np.abs(s["k_std_z"].values - 1) < 0.35)
    assert np.all(s["k_coverage"].values > 0.8)
    assert s["k_std_over_crb"].values == pytest.approx([1.25, 1.25])
    assert s["k_mean_std"].values == pytest.approx([1e-4, 1e-3])
    assert np.all(np.abs(s["k_bias"].values) < 4 * np.array([1e-4, 1e-3]) / np.sqrt(39))
    assert s["k_rel_error"].values == pytest.approx([0.01, 0.01], rel=0.35)


def test_summary_flags_dishonest_errors():
    records = _records(np.random.default_rng(2))
    for r in records:  # reported std 4x too small
        if r["result"]:
            r["result"]["stiffness"]["std"] /= 4
    ds = build_dataset(records, [("sample.k", K_VALUES), ("seed", SEEDS)], design="grid")
    s = summarize(ds)
    assert np.all(s["k_std_z"].values > 2.5)
    assert np.all(s["k_coverage"].values < 0.7)


def test_zarr_and_netcdf_keep_everything(ds, tmp_path):
    back = read_zarr(write_zarr(ds, tmp_path / "c.zarr"))
    xr.testing.assert_identical(back, ds)
    with xr.open_dataset(to_netcdf(ds, tmp_path / "c.nc"), engine="h5netcdf") as nc:
        nc = nc.load()
    xr.testing.assert_equal(nc, ds)
    assert nc.attrs["software_version"] == "9.9"


def test_latin_hypercube_has_a_cell_dimension():
    records = _records(np.random.default_rng(3))[:5]
    for i, r in enumerate(records):
        r["index"] = i
    ds = build_dataset(records, [("sample.k", [r["axes"]["sample.k"] for r in records]),
                                 ("seed", [r["axes"]["seed"] for r in records])],
                       design="latin-hypercube")
    assert ds.sizes == {"cell": 5}
    assert list(ds["seed"].values) == [r["axes"]["seed"] for r in records]
    assert summarize(ds)["n"].item() == 4
    with pytest.raises(ValueError, match="grid"):
        heatmap(ds, "sample.k", "seed")


def test_heatmap_over_two_axes_and_its_errors(ds):
    grid = heatmap(ds, "seed", "sample.k", "coverage", "k")
    assert grid.dims == ("sample.k", "seed") and grid.shape == (2, 40)
    with pytest.raises(ValueError, match="x: 'sample.kk'"):
        heatmap(ds, "sample.kk", "seed")
    with pytest.raises(ValueError, match="quantity"):
        heatmap(ds, "sample.k", "seed", "accuracy")
