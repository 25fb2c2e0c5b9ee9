"""Exports of a session's traces: every format reads back to the same numbers and metadata."""

import csv
import io
import json

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from server import export

FLOAT_COLUMNS = ("t", "theta2", "theta4", "tau2", "v2", "v4")


def make_traces(n: int, seed: int = 0) -> dict:
    """Traces shaped like the store's: float64 columns and an object array of phase names."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 10_000.0
    phase = np.array(["grip"] * (n // 3) + ["stiffness"] * (n // 3), dtype=object)
    phase = np.concatenate([phase, np.full(n - len(phase), "excitation", dtype=object)])
    return {
        "t": t,
        "theta2": -6.2e-3 + 1e-6 * rng.standard_normal(n),
        "theta4": -4.3e-4 + 1e-6 * rng.standard_normal(n),
        "tau2": -2e-9 * (1 + 0.2 * np.sin(5 * t)),
        "v2": 24.4 + rng.standard_normal(n),
        "v4": np.zeros(n),
        "phase": phase,
    }


SESSION = {
    "id": "0f3c",
    "name": "sample-3",
    "status": "completed",
    "created_at": "2026-01-01T00:00:00Z",
    "finished_at": "2026-01-01T00:00:09Z",
    "config": {
        "sample": {"k": 0.01, "c": 0.001},
        "seed": 7,
        "software_version": "9.9.9",
        "protocol": {"excitation": {"frequencies": [2.0, 5.0]}},
    },
    "result": {
        "stiffness": {"value": 0.01001, "std": 2e-5, "unit": "N/m", "method": "static"},
        "damping": {"value": 0.00099, "std": float("nan"), "unit": "N*s/m", "method": "direct"},
    },
}


@pytest.mark.parametrize("fmt", export.FORMATS)
def test_round_trip_is_exact(fmt):
    traces = make_traces(3001)
    content, media_type = export.export(SESSION, traces, fmt)
    assert isinstance(content, bytes) and media_type == export.MEDIA_TYPES[fmt]
    back = export.read(content, fmt)
    assert back.columns == export.COLUMNS
    assert len(back) == 3001
    for name in FLOAT_COLUMNS:
        assert back.data[name].dtype == np.float64
        np.testing.assert_array_equal(back.data[name], traces[name])  # bit for bit
    assert back.data["phase"].tolist() == list(traces["phase"])


@pytest.mark.parametrize("fmt", export.FORMATS)
def test_metadata_carries_units_config_seed_version_and_result(fmt):
    back = export.read(export.export(SESSION, make_traces(10), fmt)[0], fmt)
    meta = back.metadata
    assert meta["units"] == export.UNITS
    assert meta["units"]["tau2"] == "N*m" and meta["units"]["theta4"] == "rad"
    assert meta["config"] == SESSION["config"]
    assert meta["seed"] == 7
    assert meta["software_version"] == "9.9.9"  # the version that ran, not the reader's
    assert meta["result"]["stiffness"] == SESSION["result"]["stiffness"]
    assert meta["result"]["damping"]["std"] is None  # NaN is not valid JSON: null
    if fmt != "csv":
        assert meta["session"]["id"] == "0f3c" and meta["session"]["status"] == "completed"


def test_version_defaults_to_the_installed_package():
    session = {**SESSION, "config": {"seed": 1}}
    meta = export.session_metadata(session)
    assert meta["software_version"] == export.software_version()
    assert meta["software_version"]


def test_csv_header_is_commented_and_readable_by_a_generic_reader():
    content = export.traces_csv(SESSION, make_traces(50))
    text = content.decode()
    header = [line for line in text.splitlines() if line.startswith("#")]
    assert any(line.startswith("# columns: t [s], theta2 [rad]") for line in header)
    assert any(line.startswith("# config: {") for line in header)
    config_line = next(line for line in header if line.startswith("# config: "))
    assert json.loads(config_line[len("# config: "):]) == SESSION["config"]
    # a generic CSV reader that skips the comment lines sees one header row and 50 rows
    rows = list(csv.DictReader(line for line in text.splitlines() if not line.startswith("#")))
    assert tuple(rows[0]) == export.COLUMNS
    assert len(rows) == 50
    theta4 = np.array([float(r["theta4"]) for r in rows])
    np.testing.assert_array_equal(theta4, make_traces(50)["theta4"])
    assert rows[0]["phase"] == "grip" and rows[-1]["phase"] == "excitation"


def test_json_layout_and_non_finite_samples():
    traces = make_traces(20)
    traces["theta2"] = traces["theta2"].copy()
    traces["theta2"][3] = np.nan
    doc = json.loads(export.traces_json(SESSION, traces))
    assert set(doc) == {"metadata", "columns", "data"}
    assert doc["columns"] == list(export.COLUMNS)
    assert doc["data"]["theta2"][3] is None
    assert all(len(doc["data"][c]) == 20 for c in export.COLUMNS)
    back = export.read_json(json.dumps(doc))
    assert np.isnan(back.data["theta2"][3])
    np.testing.assert_array_equal(np.delete(back.data["theta2"], 3), np.delete(traces["theta2"], 3))


def test_hdf5_layout_follows_the_convention():
    content = export.traces_hdf5(SESSION, make_traces(70_000))
    with h5py.File(io.BytesIO(content), "r") as f:
        assert json.loads(f.attrs["config"]) == SESSION["config"]
        assert json.loads(f.attrs["units"]) == export.UNITS
        group = f["traces"]
        for name in export.COLUMNS:
            assert group[name].attrs["units"] == export.UNITS[name]
            assert group[name].shape == (70_000,)
        assert group["theta4"].compression == "gzip"
        assert group["theta4"].chunks is not None
        assert group["theta4"].dtype == np.float64


@pytest.mark.parametrize("fmt", export.FORMATS)
def test_empty_traces(fmt):
    empty = {name: np.empty(0) for name in FLOAT_COLUMNS} | {"phase": np.empty(0, dtype=object)}
    back = export.read(export.export(SESSION, empty, fmt)[0], fmt)
    assert back.columns == export.COLUMNS
    assert len(back) == 0
    assert back.metadata["seed"] == 7


def test_bad_input_is_refused_clearly():
    with pytest.raises(ValueError, match="format must be one of csv, json, hdf5"):
        export.export(SESSION, make_traces(3), "xlsx")
    with pytest.raises(ValueError, match="format must be one of"):
        export.read(b"", "parquet")
    bad = make_traces(5)
    bad["theta2"] = bad["theta2"][:4]
    with pytest.raises(ValueError, match="differ in length"):
        export.traces_csv(SESSION, bad)
    with pytest.raises(ValueError, match="must be 1-D"):
        export.traces_json(SESSION, {"t": np.zeros((2, 2))})


@settings(max_examples=40, deadline=None)
@given(arrays(np.float64, st.integers(1, 30),
              elements=st.floats(allow_nan=False, allow_infinity=False)))
def test_csv_preserves_any_finite_double(values):
    traces = {"t": np.arange(len(values), dtype=float), "theta4": values}
    back = export.read_csv(export.traces_csv(SESSION, traces))
    np.testing.assert_array_equal(back.data["theta4"], values)


# -- streamed from blocks (as the server reads the store) ----------------------------------


def _blocks_of(traces, sizes):
    """``TraceSource.from_blocks`` over ``traces`` cut in blocks of the given sizes."""
    def chunks():
        start = 0
        for size in sizes:
            part = {f: traces[f][start:start + size] for f in FLOAT_COLUMNS}
            phases = set(traces["phase"][start:start + size].tolist())
            assert len(phases) == 1
            yield phases.pop(), part
            start += size
    phases = tuple(dict.fromkeys(traces["phase"].tolist()))
    return export.TraceSource.from_blocks(sum(sizes), phases, chunks)


@pytest.mark.parametrize("fmt", export.FORMATS)
def test_a_file_streamed_block_by_block_is_the_file_written_at_once(fmt):
    traces = make_traces(300_003)  # three phases of 100_001 samples
    sizes = [7, 99_994, 65_536, 34_465, 1, 100_000]  # odd cuts, one across HDF5 chunks
    source = _blocks_of(traces, sizes)
    if fmt == "hdf5":
        buf = io.BytesIO()
        export.write_hdf5(SESSION, source, buf)
        streamed = buf.getvalue()
    else:
        streamed = b"".join(export.stream(fmt, SESSION, source))
    whole, _ = export.export(SESSION, traces, fmt)
    if fmt != "hdf5":
        assert streamed == whole  # byte for byte
        return
    back, expected = export.read(streamed, fmt), export.read(whole, fmt)
    assert back.columns == expected.columns and back.metadata == expected.metadata
    for name in back.columns:
        assert back.data[name].tobytes() == expected.data[name].tobytes(), name


@pytest.mark.parametrize("max_points", [2, 999, 10_000, 30_003, 10**6])
def test_decimation_keeps_every_nth_sample_across_blocks(max_points):
    traces = make_traces(30_003)  # three phases of 10_001 samples
    source = _blocks_of(traces, [8_000, 2_001, 3, 9_998, 10_001]).at_most(max_points)
    step = max(1, -(-30_003 // max_points))
    back = export.read_json(b"".join(export.stream_json(SESSION, source)))
    assert len(back) == source.samples <= max_points
    for name in FLOAT_COLUMNS:
        np.testing.assert_array_equal(back.data[name], traces[name][::step])
    assert back.data["phase"].tolist() == traces["phase"][::step].tolist()


def test_hdf5_refuses_a_source_shorter_than_announced():
    traces = make_traces(100)
    short = export.TraceSource.from_blocks(
        200, ("grip",), lambda: iter([("grip", {f: traces[f] for f in FLOAT_COLUMNS})]))
    with pytest.raises(ValueError, match="100 samples, 200 were announced"):
        export.write_hdf5(SESSION, short, io.BytesIO())


def test_hdf5_holds_the_spectrum_as_columns_with_units():
    point = {"omega": 5.0, "storage": 0.01, "loss": 0.005, "storage_std": 1e-6, "loss_std": 2e-6,
             "storage_loss_cov": 1e-13, "tan_delta": 0.5, "tan_delta_std": 1e-4,
             "storage_modulus": None, "loss_modulus": None, "storage_modulus_std": None,
             "loss_modulus_std": None}
    session = {**SESSION, "result": {**SESSION["result"], "selected_model": "zener",
                                     "spectrum": [point, {**point, "omega": 10.0}]}}
    content = export.traces_hdf5(session, make_traces(100))
    with h5py.File(io.BytesIO(content), "r") as f:
        spec = f["spectrum"]
        assert list(spec["omega"][:]) == [5.0, 10.0]
        assert spec["storage"].attrs["units"] == "N/m" and spec["omega"].attrs["units"] == "rad/s"
        assert np.isnan(spec["storage_modulus"][:]).all()  # no geometry: null moduli
        assert json.loads(spec.attrs["selected_model"]) == "zener"
    plain = export.traces_hdf5(SESSION, make_traces(100))
    with h5py.File(io.BytesIO(plain), "r") as f:
        assert "spectrum" not in f  # a result without a spectrum writes none
