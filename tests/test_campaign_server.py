"""Campaigns through the real server (uvicorn subprocess) on a Dask cluster started by the
``dask`` command line (a scheduler and a worker, separate processes).

Killed (SIGKILL) in the middle of a campaign, while a cell runs in the worker, and
restarted, the server keeps the finished cells, runs the rest, and runs nothing twice but
the cell cut by the kill, which runs again exactly once (the runs of each cell counted in
the store from the workers' start events); three of the cells (the cut one, one finished before
the kill, one not started at it) equal the same sessions run one by one through
``POST /api/sessions``; bad input and an unreachable scheduler are refused with nothing
stored.
"""

from __future__ import annotations

import io
import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time

import httpx
import pytest
import xarray as xr
from conftest import ROOT

from server.schemas import SessionCreate

BASE = {"sample": {"k": 0.01, "c": 0.001},
        "protocol": {"excitation": {"frequencies": [10, 20], "periods": 4}}}
EIGHT = {"name": "eight", "base": BASE, "seed": 11,
         "axes": [{"path": "sample.c", "values": [0.0015, 0.003]},
                  {"path": "seed", "values": [2, 3, 6, 8]}]}
CLUSTER_TIMEOUT = 120.0  # [s] for the scheduler and the worker to start (2 loaded cores)
RUN_TIMEOUT = 400.0  # [s] for 8 short cells on one worker, with generous margin


def _stop(process: subprocess.Popen) -> None:
    """End a process we started and its children (its own session), TERM then KILL."""
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGTERM)
        try:
            process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait(timeout=10)


@pytest.fixture(scope="module")
def dask_cli_cluster(tmp_path_factory):
    """``dask scheduler --port 0`` and ``dask worker`` (one process, one thread); its address."""
    folder = tmp_path_factory.mktemp("dask")
    file = folder / "scheduler.json"
    log = open(folder / "dask.log", "ab")  # noqa: SIM115
    common = dict(cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    scheduler = subprocess.Popen(
        [sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
         "--scheduler-file", str(file), "--no-dashboard"], **common)
    worker = None
    try:
        deadline = time.monotonic() + CLUSTER_TIMEOUT
        while not file.exists() or not file.read_text().strip():
            assert scheduler.poll() is None, (folder / "dask.log").read_text()
            assert time.monotonic() < deadline, "the scheduler did not start"
            time.sleep(0.2)
        time.sleep(0.2)
        address = json.loads(file.read_text())["address"]
        worker = subprocess.Popen(
            [sys.executable, "-m", "dask", "worker", "--scheduler-file", str(file),
             "--nthreads", "1", "--nworkers", "1", "--no-dashboard",
             "--local-directory", str(folder / "worker")], **common)
        from distributed import Client

        with Client(address, timeout=30) as client:
            client.wait_for_workers(1, timeout=CLUSTER_TIMEOUT)
        yield address
    finally:
        if worker is not None:
            _stop(worker)
        _stop(scheduler)
        log.close()


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(url: str, campaign_id: str, until, timeout: float = RUN_TIMEOUT) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        state = httpx.get(f"{url}/api/campaigns/{campaign_id}", timeout=10).json()
        if until(state):
            return state
        assert time.monotonic() < deadline, state
        time.sleep(0.2)


def _cells(database) -> dict[int, dict]:
    with sqlite3.connect(database) as conn:
        conn.row_factory = sqlite3.Row
        return {r["idx"]: dict(r) for r in conn.execute("SELECT * FROM campaign_cells")}


def _running(database) -> bool:
    """Whether a worker has started a cell whose result is not stored yet."""
    return any(c["status"] == "pending" and c["runs"] >= 1 for c in _cells(database).values())


def test_killed_server_resumes_the_campaign_and_runs_nothing_twice(dask_cli_cluster,
                                                                   server_factory,
                                                                   monkeypatch):
    # Dask's workers run with one BLAS thread; the server's own sessions, run below for the
    # comparison, do too (a multi-threaded BLAS changes the last bits of the fits)
    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        monkeypatch.setenv(name, "1")
    server = server_factory(dask_scheduler=dask_cli_cluster, dask_connect_timeout=30)
    created = httpx.post(f"{server.url}/api/campaigns", json=EIGHT, timeout=60)
    assert created.status_code == 201, created.text
    campaign = created.json()
    assert campaign["cells_total"] == 8 and campaign["scheduler"] == dask_cli_cluster
    cid = campaign["id"]
    _wait(server.url, cid, lambda s: s["cells_done"] >= 2)
    deadline = time.monotonic() + RUN_TIMEOUT
    while not _running(server.database):  # a cell in the worker: kill in the middle of it
        assert time.monotonic() < deadline, _cells(server.database)
        time.sleep(0.05)
    server.kill()  # SIGKILL, mid-campaign and mid-cell
    at_kill = _cells(server.database)
    before = {i: c for i, c in at_kill.items() if c["status"] != "pending"}
    assert 2 <= len(before) < 7, "the kill came too late to show a resume"  # a cell waits
    assert all(c["submitted"] == 1 and c["runs"] == 1 for c in before.values())
    cut = [i for i, c in at_kill.items() if c["status"] == "pending" and c["runs"] == 1]
    # one worker thread: the cell running at the kill, and on a loaded host perhaps the one
    # before it, which the worker had finished but whose result the server had not stored
    assert 1 <= len(cut) <= 2, at_kill
    waiting = [i for i, c in at_kill.items() if c["status"] == "pending" and c["runs"] == 0]

    server.start()  # same database: the unfinished campaign resumes
    done = _wait(server.url, cid, lambda s: s["status"] not in ("queued", "running"))
    assert done["status"] == "completed", done
    assert done["cells_done"] == 8 and done["cells_failed"] == 0 and done["progress"] == 1
    after = _cells(server.database)
    for i, cell in before.items():  # finished before the kill: kept, never run again
        assert after[i]["result"] == cell["result"]
        assert after[i]["finished_at"] == cell["finished_at"]
        assert after[i]["submitted"] == 1 and after[i]["runs"] == 1
    # the cells cut by the kill ran again exactly once; those not started, once in all
    assert all(after[i]["runs"] == 2 and after[i]["submitted"] == 2 for i in cut)
    assert all(after[i]["runs"] == 1 and after[i]["submitted"] == 2 for i in waiting)
    assert sum(c["runs"] for c in after.values()) == 8 + len(cut)

    results = httpx.get(f"{server.url}/api/campaigns/{cid}/results", timeout=30).json()
    assert results["total"] == 8 and [c["index"] for c in results["cells"]] == list(range(8))
    assert results["cells"][5]["axes"] == {"sample.c": 0.003, "seed": 3}

    # the same sessions, one by one, through POST /api/sessions: identical results, for the
    # cell cut by the kill, one finished before it and one not started at it
    for cell in (results["cells"][i] for i in (cut[0], min(before), waiting[0])):
        config = {k: v for k, v in json.loads(after[cell["index"]]["config"]).items()
                  if k in SessionCreate.model_fields}  # the stored form, as a request
        session = httpx.post(f"{server.url}/api/sessions", json=config, timeout=30).json()
        deadline = time.monotonic() + RUN_TIMEOUT
        while session["status"] in ("queued", "running"):
            assert time.monotonic() < deadline
            time.sleep(0.2)
            session = httpx.get(f"{server.url}/api/sessions/{session['id']}", timeout=10).json()
        assert session["status"] == "completed"
        assert session["result"] == cell["result"], cell["axes"]  # the cut cell's included
    assert results["cells"][cut[0]]["runs"] == 2

    netcdf = httpx.get(f"{server.url}/api/campaigns/{cid}/results",
                       params={"format": "netcdf"}, timeout=60)
    assert netcdf.status_code == 200
    ds = xr.open_dataset(io.BytesIO(netcdf.content), engine="h5netcdf").load()
    assert ds.sizes == {"sample.c": 2, "seed": 4}
    assert ds["c"].sel({"sample.c": 0.003, "seed": 3}).item() == \
        results["cells"][5]["result"]["damping"]["value"]
    assert json.loads(ds.attrs["spec"])["name"] == "eight"
    heat = httpx.get(f"{server.url}/api/campaigns/{cid}/map",
                     params={"x": "sample.c", "y": "seed", "quantity": "coverage"}).json()
    assert len(heat["values"]) == 4 and len(heat["values"][0]) == 2
    assert (server.database.parent / "campaigns" / f"{cid}.zarr").is_dir()
    assert httpx.get(f"{server.url}/api/campaigns/{cid}").json()["zarr"] is True


def test_abort_cancels_the_cells_not_finished(dask_cli_cluster, server_factory):
    server = server_factory(dask_scheduler=dask_cli_cluster)
    body = {"base": BASE, "axes": [{"path": "seed", "range": {"start": 2, "stop": 30}}]}
    cid = httpx.post(f"{server.url}/api/campaigns", json=body, timeout=60).json()["id"]
    _wait(server.url, cid, lambda s: s["cells_done"] >= 1)
    assert httpx.post(f"{server.url}/api/campaigns/{cid}/abort").status_code == 202
    done = _wait(server.url, cid, lambda s: s["status"] not in ("queued", "running"), 120)
    assert done["status"] == "aborted" and done["cells_done"] < 28
    assert httpx.post(f"{server.url}/api/campaigns/{cid}/resume").status_code == 409


def test_bad_campaigns_are_refused_and_nothing_is_stored(server_factory):
    server = server_factory(max_campaign_cells=6,
                            dask_scheduler=f"tcp://127.0.0.1:{_closed_port()}",
                            dask_connect_timeout=2)
    url = f"{server.url}/api/campaigns"

    def refused(body, status=422):
        r = httpx.post(url, json=body, timeout=60)
        assert r.status_code == status, r.text
        return r.json()["detail"]

    unknown = refused({"base": BASE, "axes": [{"path": "sample.kk", "values": [1]}]})
    assert unknown[0]["loc"] == ["body", "axes", 0, "path"] and "sample.kk" in unknown[0]["msg"]
    bad = refused({"base": BASE, "axes": [{"path": "seed", "values": [1, 2]},
                                          {"path": "sample.k", "values": [0.01, -1.0]}]})
    assert bad[0]["loc"] == ["body", "axes", 1, "values", 1]
    assert "sample.k = -1.0" in bad[0]["msg"]
    many = refused({"base": BASE, "axes": [{"path": "seed", "range": {"stop": 7}}]})
    assert many[0]["loc"] == ["body", "axes"] and "limit of 6" in many[0]["msg"]
    shape = refused({"base": BASE, "axes": [{"path": "seed"}]})
    assert shape[0]["loc"][:3] == ["body", "axes", 0]
    # a valid campaign, but the scheduler cannot be reached: 503, nothing stored
    unreachable = refused({"base": BASE, "axes": [{"path": "seed", "values": [1]}]}, 503)
    assert "cannot reach the Dask scheduler" in unreachable
    listing = httpx.get(url).json()
    assert listing["total"] == 0 and listing["items"] == []
    assert httpx.get(f"{url}/nope").status_code == 404
    assert httpx.get(f"{server.url}/api/health").status_code == 200  # still serving


# -- tweezers serve --scheduler ---------------------------------------------------------------


def _serve(tmp_path, *args: str, **settings: str) -> tuple[subprocess.Popen, int]:
    port = _closed_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("TWEEZERS_")}
    env.update({f"TWEEZERS_{k.upper()}": v for k, v in settings.items()})
    env["XDG_DATA_HOME"] = str(tmp_path)
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "serve", "--db", str(tmp_path / "s.sqlite3"),
         "--port", str(port), "--no-viewer", "--log-level", "warning", *args],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True)
    return proc, port


def test_serve_with_a_scheduler_runs_campaigns_on_that_cluster(dask_cli_cluster, tmp_path):
    from distributed import Client

    with Client(dask_cli_cluster, timeout=30) as client:
        worker_pids = set(client.run(os.getpid).values())
    proc, port = _serve(tmp_path, "--scheduler", dask_cli_cluster)
    try:
        lines: list[str] = []
        deadline = time.monotonic() + RUN_TIMEOUT
        while not any(line.startswith("ready") for line in lines):
            assert time.monotonic() < deadline and proc.poll() is None, lines
            lines.append(proc.stdout.readline().strip())
        assert lines[0] == f"Dask scheduler {dask_cli_cluster}: 1 worker"
        url = f"http://127.0.0.1:{port}"
        body = {"base": BASE, "axes": [{"path": "seed", "values": [4, 5]}]}
        created = httpx.post(f"{url}/api/campaigns", json=body, timeout=60)
        assert created.status_code == 201, created.text
        assert created.json()["scheduler"] == dask_cli_cluster
        done = _wait(url, created.json()["id"], lambda s: s["status"] not in ("queued",
                                                                              "running"))
        assert done["status"] == "completed" and done["cells_done"] == 2, done
        with sqlite3.connect(tmp_path / "s.sqlite3") as conn:
            workers = {w for (w,) in conn.execute("SELECT worker FROM campaign_cells")}
        # run by the `dask worker` process, not by a local cluster of the server's own
        assert {int(w.rsplit(":", 1)[1]) for w in workers} <= worker_pids
    finally:
        _stop(proc)


@pytest.mark.parametrize("address", ["closed", "not-an-address"])
def test_serve_with_an_unreachable_scheduler_starts_nothing(address, tmp_path):
    if address == "closed":
        address = f"tcp://127.0.0.1:{_closed_port()}"
    proc, port = _serve(tmp_path, "--scheduler", address, dask_connect_timeout="2")
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 2 and "http://" not in out
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: --scheduler: cannot reach the Dask scheduler at "
                               f"{address}"), lines[0]
    assert "dask scheduler" in lines[0]
    assert not (tmp_path / "s.sqlite3").exists()  # no store opened
    with socket.socket() as s:  # the port was never bound
        s.bind(("127.0.0.1", port))
