"""Exports and deletions of long sessions over real HTTP: bounded memory, a server that answers.

The store is filled directly through its API (a real SQLite file), then a real uvicorn server
in a subprocess serves it. While a client downloads the export (or deletes the session), one
thread reads the server's resident memory from ``/proc`` and another asks ``/api/health``.
Before the exports were streamed, a 14.8 M-sample HDF5 export took 4.7 GB and stalled health
for 19 s; a deletion blocked the event loop for 7 s and the file never shrank.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from instrument.device import TRACE_FIELDS
from server import export
from server.store import Store

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="reads the server's memory from /proc (Linux)")

MEMORY_LIMIT = 150e6  # [bytes] an export may add to the server's resident memory
HEALTH_LIMIT = 3.0  # [s] the longest /api/health may take meanwhile (a loaded 2-core host
# answers in about 0.6 s while an export runs; an export that blocked the server took many s)
BLOCK = 50_000
CONFIG = {"backend": "simulated", "seed": 3, "software_version": "0.1.0",
          "sample": {"k": 0.01, "c": 0.001}, "controller": {"rate_hz": 10_000.0}}


def _fill(path: Path, samples: int, session_id: str = "long") -> None:
    """A completed session of ``samples`` noisy samples, written as a session would."""
    rng = np.random.default_rng(11)
    store = Store(path)
    try:
        store.create_session(session_id, "long", "simulated", CONFIG)
        phases = ("grip", "stiffness", "excitation")
        for start in range(0, samples, BLOCK):
            n = min(BLOCK, samples - start)
            t = (start + np.arange(n)) * 1e-4
            arrays = {"t": t, "theta2": -6.2e-3 + 1e-6 * rng.standard_normal(n),
                      "theta4": -4.3e-4 + 1e-6 * rng.standard_normal(n),
                      "tau2": -2e-9 * (1 + 0.2 * np.sin(30 * t)), "v2": np.full(n, 24.4),
                      "v4": np.zeros(n)}
            store.append_traces(session_id, [(phases[3 * start // samples], arrays)])
        store.set_status(session_id, "completed", phase="done", progress=1.0)
    finally:
        store.close()


def _rss(pid: int) -> int:
    """Resident memory [bytes] of process ``pid``."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS")


class _Watch:
    """Peak resident memory and slowest /api/health (and any non-200) while it runs."""

    def __init__(self, server):
        self.server, self.pid = server, server.process.pid
        self.base = _rss(self.pid)
        self.peak = self.base
        self.slowest = 0.0
        self.answers: list[int] = []
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._memory), threading.Thread(target=self._health)]

    def __enter__(self):
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        for t in self._threads:
            t.join()

    def _memory(self):
        while not self._stop.wait(0.05):
            self.peak = max(self.peak, _rss(self.pid))

    def _health(self):
        with httpx.Client(base_url=self.server.url, timeout=30) as client:
            while True:  # one question at least, asked as the operation starts
                started = time.monotonic()
                status = client.get("/api/health").status_code
                self.slowest = max(self.slowest, time.monotonic() - started)
                self.answers.append(status)
                if self._stop.wait(0.2):
                    return

    def check(self, questions: int = 3):
        assert len(self.answers) >= questions, "health was not asked during the operation"
        assert set(self.answers) == {200}, self.answers
        assert self.slowest < HEALTH_LIMIT, f"/api/health took {self.slowest:.2f} s"
        grown = self.peak - self.base
        print(f"peak memory +{grown / 1e6:.0f} MB, slowest health {self.slowest:.3f} s, "
              f"{len(self.answers)} asked")
        assert grown < MEMORY_LIMIT, f"the server grew by {grown / 1e6:.0f} MB"


def _download(server, fmt: str, sink=None) -> int:
    """Stream the export to ``sink`` (a list of bytes pieces) or nowhere; its size [bytes]."""
    size = 0
    with httpx.stream("GET", f"{server.url}/api/sessions/long/data", params={"format": fmt},
                      timeout=600) as response:
        assert response.status_code == 200, response.read()
        assert response.headers["content-type"].startswith(export.MEDIA_TYPES[fmt].split(";")[0])
        for piece in response.iter_bytes():
            size += len(piece)
            if sink is not None:
                sink.append(piece)
    return size


def _export_and_delete(tmp_path, server_factory, samples, formats, check_content):
    path = tmp_path / "tweezers.sqlite3"
    _fill(path, samples)
    server = server_factory(database=path)
    for fmt in formats:
        pieces = [] if check_content else None
        started = time.monotonic()
        with _Watch(server) as watch:
            size = _download(server, fmt, pieces)
        print(f"{fmt}: {size / 1e6:.0f} MB in {time.monotonic() - started:.1f} s")
        watch.check()
        assert size > samples * (10 if fmt == "hdf5" else 60)  # every sample is there
        if check_content:
            back = export.read(b"".join(pieces), fmt)
            assert len(back) == samples
            with httpx.Client(base_url=server.url) as client:
                small = client.get("/api/sessions/long/data",
                                   params={"format": "json", "max_points": 1000}).json()
            step = -(-samples // 1000)
            for f in TRACE_FIELDS:
                assert np.array_equal(np.asarray(small["data"][f]), back.data[f][::step])
            assert back.data["t"].tobytes() == ((np.arange(samples)) * 1e-4).tobytes()
            assert back.metadata["session"]["id"] == "long"
    before = path.stat().st_size
    with _Watch(server) as watch:
        response = httpx.delete(f"{server.url}/api/sessions/long", timeout=600)
    assert response.status_code == 204
    watch.check(questions=1)
    assert path.stat().st_size < 0.1 * before  # the space went back to the disk


def test_exports_and_delete_of_a_session_stream_and_keep_the_server_answering(
        tmp_path, server_factory):
    _export_and_delete(tmp_path, server_factory, 400_000, ("csv", "json", "hdf5"),
                       check_content=True)


@pytest.mark.slow
def test_exports_of_a_4_million_sample_session_stay_within_150_mb(tmp_path, server_factory):
    _export_and_delete(tmp_path, server_factory, 4_000_000, ("hdf5", "csv"),
                       check_content=False)
