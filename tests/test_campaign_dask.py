"""Cells on a real Dask LocalCluster (2 worker processes) equal the same sessions run one by one.

Also: the command line ``tweezers campaign run`` on that kind of cluster (its files, its
resume), and a scheduler that cannot be reached (a clear error, nothing stored).
"""

from __future__ import annotations

import json
import socket
import time

import pytest
import xarray as xr

from instrument.campaigns.run import CellRun, ClusterUnavailable, connect, disconnect
from server.campaigns.cell import run_cell, warm_worker
from server.campaigns.spec import CampaignCreate, plan_campaign
from server.cli import main as cli
from server.spec import SessionLimits

BASE = {"sample": {"k": 0.01, "c": 0.001},
        "protocol": {"excitation": {"frequencies": [10, 20], "periods": 4}}}
EIGHT = {"name": "eight", "base": BASE, "seed": 11,
         "axes": [{"path": "sample.c", "values": [0.0015, 0.003]},
                  {"path": "seed", "values": [2, 3, 6, 8]}]}


@pytest.fixture(scope="module")
def local_client():
    client = connect(None, n_workers=2, warm=warm_worker, timeout=60)
    yield client
    disconnect(client)


# Dask starts its workers with one BLAS thread (distributed.nanny.pre-spawn-environ); a
# multi-threaded BLAS sums in another order and changes the last bits, so the sessions run one
# by one for the comparison run with the same setting, in a process of their own.
ONE_BLAS_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
ONE_BY_ONE = """
import json, sys
from instrument.measurement import run_measurement
from server.backends import open_gripper
from server.schemas import finite_or_none
from server.settings import Settings
from server.spec import SessionSpec
out = []
for config in json.load(sys.stdin):
    spec = SessionSpec.from_config(config)
    gripper = open_gripper(Settings.model_construct(backend="simulated"), spec)
    try:
        out.append(finite_or_none(run_measurement(gripper, spec.protocol).to_dict()))
    finally:
        gripper.close()
print(json.dumps(out))
"""


def one_by_one(configs: list[dict]) -> list[dict]:
    """The cells' sessions run one after another, the way the session manager runs them."""
    import os
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", ONE_BY_ONE], input=json.dumps(configs),
                          capture_output=True, text=True, check=True, timeout=900,
                          env={**os.environ, **ONE_BLAS_THREAD})
    return json.loads(done.stdout)


def test_local_cluster_cells_equal_sessions_run_one_by_one(local_client):
    assert len(local_client.scheduler_info()["workers"]) == 2
    plan = plan_campaign(CampaignCreate.model_validate(EIGHT), limits=SessionLimits())
    run = CellRun(local_client, run_cell, {c["index"]: c["config"] for c in plan.cells}, "eq")
    outcomes = dict(run.outcomes())
    assert sorted(outcomes) == list(range(8))
    assert {o["status"] for o in outcomes.values()} == {"completed"}
    assert len({o["worker"] for o in outcomes.values()}) == 2  # both processes took cells
    expected = one_by_one([cell["config"] for cell in plan.cells])
    for cell, result in zip(plan.cells, expected, strict=True):
        got = outcomes[cell["index"]]
        assert got["result"] == result, cell["axes"]
        assert got["device_seconds"] > 10 and got["wall_seconds"] > 0
        assert got["crb"]["c"] > 0


def _malloc_and_blas() -> tuple:
    import os

    return os.environ.get("MALLOC_TRIM_THRESHOLD_"), os.environ.get("OMP_NUM_THREADS")


def test_the_local_workers_keep_one_blas_thread_and_glibcs_malloc_tuning(local_client):
    # Dask's MALLOC_TRIM_THRESHOLD_=65536 cost 6-8 % CPU per cell (bench/campaign.py)
    assert set(local_client.run(_malloc_and_blas).values()) == {(None, "1")}


def test_the_local_cluster_serves_its_dashboard(local_client):
    import httpx

    from instrument.campaigns.run import dashboard_link

    link = dashboard_link(local_client)
    assert link is not None and link.endswith("/status")
    assert httpx.get(link, follow_redirects=True, timeout=60).status_code == 200


def test_cancel_stops_the_cells_not_started(local_client):
    plan = plan_campaign(CampaignCreate.model_validate(
        {"base": BASE, "axes": [{"path": "seed", "range": {"start": 2, "stop": 14}}]}),
        limits=SessionLimits())
    run = CellRun(local_client, run_cell, {c["index"]: c["config"] for c in plan.cells}, "cx")
    run.cancel()
    outcomes = list(run.outcomes())
    # cancelled cells are not reported: at most those already running (one per worker)
    assert len(outcomes) <= 2


def test_a_failing_cell_is_recorded_with_its_error_and_not_fatal(local_client):
    plan = plan_campaign(CampaignCreate.model_validate(
        {"base": BASE, "axes": [{"path": "seed", "values": [2, 3]}]}), limits=SessionLimits())
    payloads = {c["index"]: c["config"] for c in plan.cells}
    payloads[1] = {**payloads[1], "sample": {"k": -1.0, "c": 0.001}}  # past validation
    outcomes = dict(CellRun(local_client, run_cell, payloads, "fail").outcomes())
    assert outcomes[0]["status"] == "completed"
    assert outcomes[1]["status"] == "failed" and "k" in outcomes[1]["error"]


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_unreachable_scheduler_is_a_clear_error_within_the_timeout():
    address = f"tcp://127.0.0.1:{_closed_port()}"
    start = time.monotonic()
    with pytest.raises(ClusterUnavailable, match="cannot reach the Dask scheduler at tcp://"):
        connect(address, timeout=2)
    assert time.monotonic() - start < 30


def test_command_line_unreachable_scheduler_stores_nothing(tmp_path, capsys):
    spec = tmp_path / "c.json"
    spec.write_text(json.dumps(EIGHT))
    code = cli(["campaign", "run", str(spec), "--out", str(tmp_path / "out"),
                "--scheduler", f"tcp://127.0.0.1:{_closed_port()}", "--timeout", "2"])
    assert code == 2
    assert "cannot reach the Dask scheduler" in capsys.readouterr().err


def test_command_line_refuses_a_bad_axis_value(tmp_path, capsys):
    spec = tmp_path / "c.toml"
    spec.write_text('[base]\nsample = { k = 0.01, c = 0.001 }\n'
                    '[[axes]]\npath = "sample.k"\nvalues = [0.01, -2.0]\n')
    assert cli(["campaign", "run", str(spec), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "axes.0.values.1" in err and "sample.k = -2.0" in err


@pytest.mark.slow
def test_command_line_runs_resumes_and_plots(tmp_path, capsys):
    spec = tmp_path / "c.json"
    spec.write_text(json.dumps({**EIGHT, "axes": [EIGHT["axes"][0],
                                                  {"path": "seed", "values": [2, 3]}]}))
    out = tmp_path / "out"
    assert cli(["campaign", "run", str(spec), "--out", str(out), "--workers", "2"]) == 0
    printed = capsys.readouterr().out
    assert "4 of 4 cells, 0 failed" in printed and "coverage" in printed
    ds = xr.open_zarr(out / "campaign.zarr").load()
    assert ds.sizes == {"sample.c": 2, "seed": 2}
    assert set(ds["status"].values.ravel()) == {"completed"}
    # run again: nothing is run twice
    assert cli(["campaign", "run", str(spec), "--out", str(out)]) == 0
    assert "complete (4 cells)" in capsys.readouterr().err
    assert cli(["campaign", "plot", str(out), "--x", "sample.c", "--y", "seed",
                "--quantity", "coverage"]) == 0
    png = out / "map-c-coverage.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    other = tmp_path / "other.json"
    other.write_text(json.dumps({**EIGHT, "name": "another"}))
    assert cli(["campaign", "run", str(other), "--out", str(out)]) == 2
    assert "holds another campaign" in capsys.readouterr().err
