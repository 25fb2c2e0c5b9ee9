"""Export of a session's raw traces and result: CSV, JSON and HDF5, with their metadata.

Every format carries the same three things: the traces (one column per signal, in the
order of :data:`COLUMNS`), the unit of every column, and the session's metadata (its
configuration with the seed and the software version, so the run can be replayed, and its
result). The writers are pure functions of the session's public dict (as served by
``GET /api/sessions/{id}``) and the traces; the readers invert them, so a file written here
parses back to the same numbers.

The traces come as a :class:`TraceSource`: blocks of consecutive samples read one at a time
(from the store, :meth:`TraceSource.from_blocks`, or from arrays in memory,
:meth:`TraceSource.from_arrays`), so an export of any length holds a few blocks in memory:
:func:`stream_csv` and :func:`stream_json` yield the file piece by piece, :func:`write_hdf5`
writes a file chunk by chunk. :func:`export` (whole files as bytes) uses the same writers.

- CSV: a ``#``-commented header (``# key: value`` lines, the structured values as JSON),
  then a header row and one row per sample. ``numpy.genfromtxt(..., comments="#")`` and
  ``pandas.read_csv(..., comment="#")`` read it.
- JSON: ``{"metadata": {...}, "columns": [...], "data": {column: [values]}}``; non-finite
  numbers become ``null``.
- HDF5 (the field's convention for long traces): one dataset per column under ``/traces``
  with a ``units`` attribute, gzip-compressed in chunks; the metadata as JSON string
  attributes of the root group (``session``, ``config``, ``result``, ``units``).
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from importlib import metadata as _metadata
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "COLUMNS",
    "UNITS",
    "FORMATS",
    "MEDIA_TYPES",
    "Traces",
    "TraceSource",
    "software_version",
    "session_metadata",
    "stream_csv",
    "stream_json",
    "write_hdf5",
    "stream",
    "traces_csv",
    "traces_json",
    "traces_hdf5",
    "export",
    "read_csv",
    "read_json",
    "read_hdf5",
    "read",
]

# Columns of the raw traces, in file order (API.md: t, theta2, theta4, tau2, v2, v4, phase).
COLUMNS = ("t", "theta2", "theta4", "tau2", "v2", "v4", "phase")

# Unit of every column ("-" for the phase label: grip, stiffness, excitation, ...).
UNITS = {
    "t": "s",
    "theta2": "rad",
    "theta4": "rad",
    "tau2": "N*m",
    "v2": "V",
    "v4": "V",
    "phase": "-",
}

MEDIA_TYPES = {
    "csv": "text/csv; charset=utf-8",
    "json": "application/json",
    "hdf5": "application/x-hdf5",
}
FORMATS = tuple(MEDIA_TYPES)

FORMAT_NAME = "mems-tweezers-traces"  # identifies the files written here
FORMAT_VERSION = 1


@dataclass(frozen=True)
class Traces:
    """A session's traces read back from a file.

    ``metadata``: the dict written by :func:`session_metadata` (``units``, ``config``,
    ``result``, ``session``, ``software_version``); ``columns``: column names in file order;
    ``data``: column name to 1-D array (float64, the ``phase`` column as str).
    """

    metadata: dict
    columns: tuple[str, ...]
    data: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.data[self.columns[0]]) if self.columns else 0


def software_version() -> str:
    """The installed package's version, or ``"unknown"`` from a bare checkout."""
    try:
        return _metadata.version("mems-tweezers")
    except _metadata.PackageNotFoundError:
        return "unknown"


def _finite_or_none(obj: Any) -> Any:
    """A copy of a JSON-like value with NaN/inf replaced by None (strict JSON has neither)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite_or_none(v) for v in obj]
    if isinstance(obj, np.generic):
        return _finite_or_none(obj.item())
    return obj


def _dumps(obj: Any) -> str:
    return json.dumps(_finite_or_none(obj), allow_nan=False, default=str, separators=(",", ":"))


def session_metadata(session: Mapping[str, Any]) -> dict:
    """The metadata block written into every export.

    Parameters
    ----------
    session : mapping
        The session's public dict (``id``, ``name``, ``status``, ``created_at``,
        ``finished_at``, ``config``, ``result``, ...). Unknown keys are kept under
        ``session``.

    Returns
    -------
    dict
        ``format``, ``format_version``, ``software_version`` (the config's own if it records
        one, else the installed package's), ``seed``, ``units``, ``config``, ``result`` and
        ``session`` (the remaining public fields: id, name, status, timestamps).
    """
    session = dict(session)
    config = session.pop("config", None) or {}
    result = session.pop("result", None)
    version = config.get("software_version") if isinstance(config, Mapping) else None
    seed = config.get("seed") if isinstance(config, Mapping) else None
    return _finite_or_none(
        {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "software_version": version or session.get("software_version") or software_version(),
            "seed": seed,
            "units": dict(UNITS),
            "config": config,
            "result": result,
            "session": session,
        }
    )


def _columns(traces: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Validate the traces: the known columns (in order) then any extra, all the same length."""
    names = [c for c in COLUMNS if c in traces] + [c for c in traces if c not in COLUMNS]
    out: dict[str, np.ndarray] = {}
    for name in names:
        arr = np.asarray(traces[name])
        if arr.ndim != 1:
            raise ValueError(f"trace column {name!r} must be 1-D, got shape {arr.shape}")
        if arr.dtype.kind in "OSU":
            arr = arr.astype(str)
        else:
            arr = arr.astype(np.float64, copy=False)
        out[name] = arr
    lengths = {len(a) for a in out.values()}
    if len(lengths) > 1:
        raise ValueError(f"trace columns differ in length: { {k: len(v) for k, v in out.items()} }")
    return out


def _unit(name: str) -> str:
    return UNITS.get(name, "")


BLOCK = 65_536  # samples per block when traces in memory are cut for the writers
_ROWS = 16_384  # CSV rows formatted at once (a few MB of text)

Block = dict[str, np.ndarray]


@dataclass(frozen=True)
class TraceSource:
    """The traces of one export, as blocks of consecutive samples.

    ``columns``: column names in file order; ``samples``: the total number of samples;
    ``phases``: the phase names present (in order of first appearance); ``blocks()``: a new
    pass over the data, an iterator of ``{column: 1-D array}`` (float64, ``phase`` as str
    or object), all together ``samples`` long. JSON is written column by column and reads
    the blocks once per column.
    """

    columns: tuple[str, ...]
    samples: int
    phases: tuple[str, ...]
    blocks: Callable[[], Iterable[Block]]

    @classmethod
    def from_arrays(cls, traces: Mapping[str, object]) -> TraceSource:
        """Traces in memory: column name to 1-D array, :data:`COLUMNS` first in that order."""
        cols = _columns(traces)
        n = len(next(iter(cols.values()))) if cols else 0
        phases = tuple(dict.fromkeys(cols["phase"].tolist())) if "phase" in cols else ()

        def blocks() -> Iterator[Block]:
            for start in range(0, n, BLOCK):
                yield {name: a[start:start + BLOCK] for name, a in cols.items()}

        return cls(tuple(cols), n, phases, blocks)

    @classmethod
    def from_blocks(
        cls,
        samples: int,
        phases: Iterable[str],
        chunks: Callable[[], Iterable[tuple[str, Mapping[str, np.ndarray]]]],
    ) -> TraceSource:
        """Blocks as the store gives them: ``chunks()`` yields ``(phase, {field: array})``."""

        def blocks() -> Iterator[Block]:
            for phase, arrays in chunks():
                n = len(arrays["t"])
                yield {**{c: arrays[c] for c in COLUMNS[:-1]},
                       "phase": np.full(n, phase, dtype=object)}

        return cls(COLUMNS, int(samples), tuple(phases), blocks)

    def every(self, step: int) -> TraceSource:
        """Every ``step``-th sample (the first one kept), for plotting."""
        if step <= 1:
            return self

        def blocks() -> Iterator[Block]:
            offset = 0
            for block in self.blocks():
                n = len(next(iter(block.values()))) if block else 0
                first = -offset % step
                offset += n
                if first < n:
                    yield {name: a[first::step] for name, a in block.items()}

        return TraceSource(self.columns, -(-self.samples // step), self.phases, blocks)

    def at_most(self, max_points: int | None) -> TraceSource:
        """Every n-th sample so that at most ``max_points`` remain (all when None)."""
        if max_points is None or self.samples <= max_points:
            return self
        return self.every(-(-self.samples // max_points))


def _block_columns(source: TraceSource) -> Iterator[dict[str, np.ndarray]]:
    """The source's blocks with every column checked and typed (float64, phase as str)."""
    expected = list(source.columns)
    for block in source.blocks():
        cols = _columns(block)
        if list(cols) != expected:
            raise ValueError(f"a block has columns {list(cols)}, expected {expected}")
        yield cols


# -- CSV -----------------------------------------------------------------------------------


def stream_csv(session: Mapping[str, Any], source: TraceSource) -> Iterator[bytes]:
    """The traces as CSV with a ``#``-commented metadata header, piece by piece.

    Parameters
    ----------
    session : mapping
        The session's public dict (see :func:`session_metadata`).
    source : TraceSource
        The traces.

    Yields
    ------
    bytes
        UTF-8 text: ``# key: value`` lines (``units``, ``config``, ``result`` and
        ``session`` as one-line JSON), a header row, then one row per sample. Floats are
        written as the shortest text that reads back to the same double.
    """
    meta = session_metadata(session)
    head = io.StringIO()
    head.write(f"# {FORMAT_NAME} v{FORMAT_VERSION}: raw traces of one measurement session\n")
    head.write(f"# software_version: {meta['software_version']}\n")
    head.write(f"# seed: {_dumps(meta['seed'])}\n")
    head.write("# columns: " + ", ".join(f"{c} [{_unit(c)}]" for c in source.columns) + "\n")
    for key in ("units", "config", "result", "session"):
        head.write(f"# {key}: {_dumps(meta[key])}\n")
    head.write(",".join(source.columns) + "\n")
    yield head.getvalue().encode("utf-8")
    for cols in _block_columns(source):
        n = len(next(iter(cols.values()))) if cols else 0
        for start in range(0, n, _ROWS):
            # repr of a Python float is the shortest text that reads back to the same double
            text = [list(map(repr, a[start:start + _ROWS].tolist())) if a.dtype.kind == "f"
                    else a[start:start + _ROWS].tolist() for a in cols.values()]
            yield ("\n".join(map(",".join, zip(*text, strict=True))) + "\n").encode("utf-8")


def traces_csv(session: Mapping[str, Any], traces: Mapping[str, Any]) -> bytes:
    """The traces (column name to 1-D array) as one CSV document; see :func:`stream_csv`."""
    return b"".join(stream_csv(session, TraceSource.from_arrays(traces)))


def read_csv(content: bytes | str) -> Traces:
    """Parse a CSV written by :func:`traces_csv` back into :class:`Traces`."""
    text = content.decode("utf-8") if isinstance(content, bytes) else content
    lines = text.splitlines()
    meta: dict[str, Any] = {}
    i = 0
    while i < len(lines) and lines[i].startswith("#"):
        body = lines[i][1:].strip()
        key, sep, value = body.partition(": ")
        if sep and key in ("units", "config", "result", "session", "seed"):
            meta[key] = json.loads(value)
        elif sep and key == "software_version":
            meta[key] = value
        i += 1
    if i >= len(lines):
        raise ValueError("CSV has no header row")
    columns = tuple(lines[i].split(","))
    body = lines[i + 1 :]
    data: dict[str, np.ndarray] = {}
    for j, name in enumerate(columns):
        dtype = str if name == "phase" else np.float64
        if body:
            data[name] = np.loadtxt(body, delimiter=",", usecols=[j], dtype=dtype, ndmin=1)
        else:
            data[name] = np.empty(0, dtype=dtype)
    return Traces(meta, columns, data)


# -- JSON ----------------------------------------------------------------------------------


def stream_json(session: Mapping[str, Any], source: TraceSource) -> Iterator[bytes]:
    """The traces as one JSON document, piece by piece (one pass over the blocks per column).

    Yields
    ------
    bytes
        ``{"metadata": {...}, "columns": [...], "data": {column: [values]}}`` (UTF-8,
        strict JSON: non-finite samples become ``null``).
    """
    meta = json.dumps(session_metadata(session), allow_nan=False, separators=(",", ":"))
    columns = json.dumps(list(source.columns), separators=(",", ":"))
    yield f'{{"metadata":{meta},"columns":{columns},"data":{{'.encode()
    for j, name in enumerate(source.columns):
        yield (("," if j else "") + json.dumps(name) + ":[").encode()
        first = True
        for cols in _block_columns(source):
            a = cols[name]
            if not len(a):
                continue
            values = a.tolist() if a.dtype.kind != "f" else _float_list(a)
            text = json.dumps(values, allow_nan=False, separators=(",", ":"))[1:-1]
            yield (text if first else "," + text).encode()
            first = False
        yield b"]"
    yield b"}}"


def traces_json(session: Mapping[str, Any], traces: Mapping[str, Any]) -> bytes:
    """The traces (column name to 1-D array) as one JSON document; see :func:`stream_json`."""
    return b"".join(stream_json(session, TraceSource.from_arrays(traces)))


def _float_list(a: np.ndarray) -> list:
    values = a.tolist()
    if not np.isfinite(a).all():
        values = [v if math.isfinite(v) else None for v in values]
    return values


def read_json(content: bytes | str) -> Traces:
    """Parse a JSON document written by :func:`traces_json` back into :class:`Traces`."""
    doc = json.loads(content)
    columns = tuple(doc["columns"])
    data: dict[str, np.ndarray] = {}
    for name in columns:
        values = doc["data"][name]
        if name == "phase":
            data[name] = np.array(values, dtype=str)
        else:
            data[name] = np.array([np.nan if v is None else v for v in values], dtype=np.float64)
    return Traces(doc["metadata"], columns, data)


# -- HDF5 ----------------------------------------------------------------------------------

_CHUNK = 65_536  # samples per HDF5 chunk (6.5 s at 10 kHz; 512 kB of float64)


SPECTRUM_UNITS = {
    "omega": "rad/s", "storage": "N/m", "loss": "N/m", "storage_std": "N/m", "loss_std": "N/m",
    "storage_loss_cov": "(N/m)^2", "tan_delta": "1", "tan_delta_std": "1",
    "storage_modulus": "Pa", "loss_modulus": "Pa", "storage_modulus_std": "Pa",
    "loss_modulus_std": "Pa",
}


def _write_spectrum(f, result: Mapping[str, Any] | None) -> None:
    """``/spectrum/<column>``: the result's K*(omega) as float64 columns (null: nan)."""
    points = (result or {}).get("spectrum") or []
    if not points:
        return
    group = f.create_group("spectrum")
    for name, unit in SPECTRUM_UNITS.items():
        values = [p.get(name) for p in points]
        column = np.array([np.nan if v is None else v for v in values], dtype=np.float64)
        group.create_dataset(name, data=column).attrs["units"] = unit
    group.attrs["selected_model"] = _dumps((result or {}).get("selected_model"))


def write_hdf5(session: Mapping[str, Any], source: TraceSource, file: str | Path | io.IOBase
               ) -> None:
    """Write the traces as an HDF5 file, :data:`_CHUNK` samples at a time.

    Layout: ``/traces/<column>`` datasets (float64, the phase as fixed-length ASCII) with a
    ``units`` attribute (and ``/spectrum/<column>``, the result's K*(omega), when it has one), gzip level 4 with shuffle in chunks of :data:`_CHUNK` samples; the
    root group's attributes ``format``, ``format_version``, ``software_version``, ``seed``,
    and ``units``, ``config``, ``result``, ``session`` as JSON strings.

    Parameters
    ----------
    session : mapping
        The session's public dict.
    source : TraceSource
        The traces.
    file : str, Path or binary file object
        Where to write (created or truncated).
    """
    import h5py  # imported here: only the HDF5 export needs it

    meta = session_metadata(session)
    n = source.samples
    width = max((len(p.encode("ascii")) for p in source.phases), default=1)
    # no chunk cache: whole chunks are written once each (a cache of 1 MB per dataset held
    # ~50 MB over a 4 M-sample export)
    with h5py.File(file, "w", rdcc_nbytes=0) as f:
        f.attrs["format"] = meta["format"]
        f.attrs["format_version"] = meta["format_version"]
        f.attrs["software_version"] = meta["software_version"]
        f.attrs["seed"] = _dumps(meta["seed"])
        for key in ("units", "config", "result", "session"):
            f.attrs[key] = _dumps(meta[key])
        _write_spectrum(f, meta.get("result"))
        group = f.create_group("traces")
        group.attrs["columns"] = _dumps(list(source.columns))
        datasets = {}
        for name in source.columns:
            dtype = np.dtype(f"S{width}") if name == "phase" else np.float64
            kwargs = {}
            if n:
                kwargs = dict(chunks=(min(n, _CHUNK),), compression="gzip",
                              compression_opts=4, shuffle=True)
            datasets[name] = group.create_dataset(name, shape=(n,), dtype=dtype, **kwargs)
            datasets[name].attrs["units"] = _unit(name)
        written = 0
        pending: list[dict[str, np.ndarray]] = []
        held = 0

        def put(parts: list[dict[str, np.ndarray]], count: int) -> None:
            nonlocal written
            if written + count > n:
                raise ValueError(f"the traces hold more than the {n} samples announced")
            for name, ds in datasets.items():
                column = np.concatenate([p[name] for p in parts])
                if column.dtype.kind == "U":
                    column = np.char.encode(column, "ascii").astype(ds.dtype)
                ds[written:written + count] = column
            written += count

        for cols in _block_columns(source):
            pending.append(cols)
            held += len(cols[source.columns[0]])
            if held >= _CHUNK:  # whole chunks: each one compressed once
                whole = held - held % _CHUNK
                merged = {c: np.concatenate([p[c] for p in pending]) for c in source.columns}
                put([{c: a[:whole] for c, a in merged.items()}], whole)
                pending = [{c: a[whole:] for c, a in merged.items()}]
                held -= whole
        if held:
            put(pending, held)
        if written != n:
            raise ValueError(f"the traces hold {written} samples, {n} were announced")


def traces_hdf5(session: Mapping[str, Any], traces: Mapping[str, Any]) -> bytes:
    """The traces (column name to 1-D array) as an HDF5 file's bytes; see :func:`write_hdf5`."""
    buf = io.BytesIO()
    write_hdf5(session, TraceSource.from_arrays(traces), buf)
    return buf.getvalue()


def read_hdf5(content: bytes) -> Traces:
    """Parse an HDF5 file written by :func:`traces_hdf5` back into :class:`Traces`."""
    import h5py

    with h5py.File(io.BytesIO(content), "r") as f:
        meta: dict[str, Any] = {
            "format": str(f.attrs["format"]),
            "format_version": int(f.attrs["format_version"]),
            "software_version": str(f.attrs["software_version"]),
            "seed": json.loads(f.attrs["seed"]),
        }
        for key in ("units", "config", "result", "session"):
            meta[key] = json.loads(f.attrs[key])
        group = f["traces"]
        columns = tuple(json.loads(group.attrs["columns"]))
        data: dict[str, np.ndarray] = {}
        for name in columns:
            raw = group[name][()]
            data[name] = raw.astype(str) if raw.dtype.kind == "S" else np.asarray(raw, np.float64)
    return Traces(meta, columns, data)


# -- dispatch ------------------------------------------------------------------------------

_WRITERS = {"csv": traces_csv, "json": traces_json, "hdf5": traces_hdf5}
_READERS = {"csv": read_csv, "json": read_json, "hdf5": read_hdf5}


def export(
    session: Mapping[str, Any], traces: Mapping[str, Any], format: str = "csv"
) -> tuple[bytes, str]:
    """Write the traces in ``format`` (one of :data:`FORMATS`); return (content, media type).

    Raises
    ------
    ValueError
        For an unknown format.
    """
    if format not in _WRITERS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {format!r}")
    return _WRITERS[format](session, traces), MEDIA_TYPES[format]


def stream(format: str, session: Mapping[str, Any], source: TraceSource) -> Iterator[bytes]:
    """The file of ``format`` (``csv`` or ``json``) piece by piece; HDF5 is written to a file
    (:func:`write_hdf5`: its index comes last)."""
    writers = {"csv": stream_csv, "json": stream_json}
    if format not in writers:
        raise ValueError(f"format must be csv or json to be streamed, got {format!r}")
    return writers[format](session, source)


def read(content: bytes, format: str) -> Traces:
    """Parse an export of ``format`` back into :class:`Traces`."""
    if format not in _READERS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {format!r}")
    return _READERS[format](content)
