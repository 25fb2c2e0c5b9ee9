"""The headless client and ``tweezers run``, end to end against a real uvicorn server."""

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import LiveServer, free_port

from server import export
from server.client import ClientError, ServerUnreachable, TweezersClient

ROOT = Path(__file__).resolve().parents[1]

# Short measurements: two frequencies, 10 periods each.
EXCITATION = {"frequencies": [5.0, 10.0], "periods": 10, "settle_periods": 3}

# MODEL.md, reference values, first row (k = 0.01, c = 0.001, omega = 5, tau2 = -2e-9).
REFERENCE = {"theta2": -6.241863e-03, "theta4": -4.265119e-04, "u": -8.612835e-06,
             "theta3": 1.088036e-02, "abs_t4_tau2": 2.379400e05, "arg_t4_tau2": 0.399380,
             "abs_t4_t2": 0.076333, "arg_t4_t2": 0.428971}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """One server for the module (sessions are cheap, a server start is not), running one
    simulated session at a time (the tests here run one after another; ``finished`` queues)."""
    folder = tmp_path_factory.mktemp("client-server")
    live = LiveServer(folder / "tweezers.sqlite3", folder / "server.log",
                      {"max_simulated_sessions": 1}).start()
    yield live
    live.stop()


@pytest.fixture
def tw(server):
    with TweezersClient(server.url, timeout=60.0) as client:  # a loaded 2-core machine exports slowly
        yield client


@pytest.fixture(scope="module")
def finished(server):
    """A completed session with k = 0.01 N/m, c = 0.001 N s/m, and its progress reports.

    Followed over the WebSocket: every phase is reported, however short (polling may miss a
    grip that lasts a fraction of a second).
    """
    seen = []
    with TweezersClient(server.url) as client:
        ahead = client.create_session(sample={"k": 0.01, "c": 0.001}, seed=12, pace="realtime")
        try:
            s = client.create_session(name="reference", sample={"k": 0.01, "c": 0.001}, seed=11,
                                      protocol={"excitation": EXCITATION})
            assert s.status == "queued"
            s = _wait_from_the_start(client, s.id, ahead.id, on_progress=seen.append,
                                     timeout=120)
        finally:  # a fixture failing early must not leave it holding the only session slot
            if not client.get_session(ahead.id).done:
                client.abort(ahead.id)
        assert seen[0].status == "queued" and client.get_session(ahead.id).status == "aborted"
    return s, seen


def _wait_from_the_start(client, session_id: str, ahead_id: str, **wait_args):
    """``client.wait`` over the stream of a session queued behind the real-time ``ahead_id``,
    which is aborted once the stream's first message has come: a fast-paced grip of some
    50 ms of wall time cannot end before the stream is open, however loaded the host."""
    opened = client.stream

    def stream(sid, timeout=None):
        messages = opened(sid, timeout=timeout)
        try:
            first = next(messages)  # the server has subscribed this stream
        finally:
            client.abort(ahead_id)
        yield first
        yield from messages

    client.stream = stream
    try:
        return client.wait(session_id, stream=True, **wait_args)
    finally:
        del client.stream  # the method again


def assert_agrees(estimate, truth, rel=0.01, sigmas=5.0):
    """The estimate is within ``rel`` of the truth and within ``sigmas`` of its own std."""
    assert estimate.value is not None and estimate.std is not None and estimate.std > 0
    error = abs(estimate.value - truth)
    assert error < rel * truth, (estimate, truth)
    assert error < sigmas * estimate.std, (estimate, truth)


def test_session_completes_with_the_true_k_and_c(finished):
    s, seen = finished
    assert s.status == "completed" and s.done and s.error is None
    assert s.result is not None
    assert s.result.stiffness.quantity == "stiffness" and s.result.damping.quantity == "damping"
    assert s.result.stiffness.unit == "N/m" and s.result.damping.unit == "N s/m"
    assert_agrees(s.result.stiffness, 0.01)
    assert_agrees(s.result.damping, 0.001)
    assert [p.omega for p in s.result.per_frequency] == EXCITATION["frequencies"]
    methods = {e.method for e in s.result.estimates}
    assert {"amplitude", "phase"} <= methods  # the paper's estimates are reported beside
    assert s.config["seed"] == 11 and s.config["software_version"]


def test_progress_reports_phases_in_order(finished):
    _, seen = finished
    progress = [s.progress for s in seen]
    assert progress == sorted(progress) and progress[-1] == 1.0
    phases = [s.phase for s in seen if s.phase]
    order = ["grip", "stiffness", "excitation", "analysis", "done"]
    runs = [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]]
    # Each phase once, in the protocol's order (a phase seen again after a later one fails).
    assert [order.index(p) for p in runs] == sorted(set(order.index(p) for p in runs)), runs
    assert runs[0] == "grip" and runs[-1] == "done"
    assert {"grip", "stiffness", "excitation"} <= set(runs)
    assert seen[-1].status == "completed"


@pytest.mark.parametrize("fmt", export.FORMATS)
def test_data_in_every_format_parses_back(tw, finished, fmt):
    s, _ = finished
    traces = tw.data(s.id, fmt)
    assert traces.columns == export.COLUMNS
    assert len(traces) == s.samples > 0
    rate = s.config["controller"]["rate_hz"]
    np.testing.assert_allclose(np.diff(traces.data["t"]), 1 / rate, rtol=1e-6)
    assert set(traces.data["phase"]) >= {"grip", "excitation"}
    assert np.all(traces.data["tau2"] <= 0)  # comb drive 2 only pulls
    meta = traces.metadata
    assert meta["units"]["theta4"] == "rad" and meta["units"]["tau2"] == "N*m"
    assert meta["config"] == s.config and meta["seed"] == 11
    assert meta["result"]["stiffness"]["value"] == s.result.stiffness.value


def test_every_format_holds_the_same_numbers(tw, finished):
    s, _ = finished
    parsed = {fmt: tw.data(s.id, fmt) for fmt in export.FORMATS}
    for name in ("t", "theta2", "theta4", "tau2"):
        np.testing.assert_array_equal(parsed["csv"].data[name], parsed["hdf5"].data[name])
        np.testing.assert_array_equal(parsed["json"].data[name], parsed["hdf5"].data[name])
    raw = tw.data(s.id, "csv", parse=False)
    assert isinstance(raw, bytes) and raw.startswith(b"# ")


def test_listed_newest_first(tw, finished):
    s, _ = finished
    newer = tw.create_session(sample={"k": 0.02, "c": 0.002}, seed=3,
                              protocol={"excitation": {"frequencies": [20.0], "periods": 5}})
    ids = [x.id for x in tw.list_sessions(limit=50)]
    assert ids.index(newer.id) < ids.index(s.id)
    tw.wait(newer.id, timeout=120)


def test_stream_delivers_frames_and_the_result(tw):
    s = tw.create_session(sample={"k": 0.01, "c": 0.001}, seed=4,
                          protocol={"excitation": {"frequencies": [20.0], "periods": 5}})
    kinds: dict[str, int] = {}
    final = None
    for message in tw.stream(s.id, timeout=60):
        kinds[message["type"]] = kinds.get(message["type"], 0) + 1
        if message["type"] == "result" and message.get("final"):
            final = message["result"]
    assert kinds.get("frame", 0) > 0 and kinds.get("status", 0) > 0
    assert final is not None
    done = tw.wait(s.id, stream=True, timeout=30)
    assert done.status == "completed"
    assert final["stiffness"]["value"] == done.result.stiffness.value


def test_wait_over_the_websocket_reports_progress(tw):
    ahead = tw.create_session(sample={"k": 0.01, "c": 0.001}, seed=7, pace="realtime")
    s = tw.create_session(sample={"k": 0.01, "c": 0.001}, seed=6,
                          protocol={"excitation": {"frequencies": [20.0], "periods": 5}})
    seen = []
    # polling every 30 s would see the start and the end only: the phases come from the stream
    try:
        done = _wait_from_the_start(tw, s.id, ahead.id, on_progress=seen.append, poll=30.0,
                                    timeout=60)
    finally:
        if not tw.get_session(ahead.id).done:
            tw.abort(ahead.id)
    assert done.status == "completed" and done.result is not None
    running = [x for x in seen if x.status == "running"]
    assert len(running) >= 3
    assert {"grip", "excitation"} <= {x.phase for x in running}
    assert seen[-1].status == "completed"


def test_abort_stops_and_keeps_the_data(tw):
    s = tw.create_session(sample={"k": 0.01, "c": 0.001}, seed=5, pace="realtime")
    deadline = time.monotonic() + 30
    while tw.get_session(s.id).samples == 0:
        assert time.monotonic() < deadline, "the session never stored a sample"
        time.sleep(0.1)
    tw.abort(s.id)
    done = tw.wait(s.id, timeout=10)
    assert done.status == "aborted"
    assert done.samples > 0
    assert len(tw.data(s.id, "json")) == done.samples
    tw.delete(s.id)
    with pytest.raises(ClientError) as err:
        tw.get_session(s.id)
    assert err.value.status == 404


def test_refused_request_is_a_client_error_with_the_detail(tw):
    with pytest.raises(ClientError) as err:
        tw.create_session(sample={"k": -1.0, "c": 0.001})
    assert err.value.status == 422
    assert "sample.k" in err.value.message
    with pytest.raises(ClientError) as err:
        tw.create_session(sample={"k": 0.01, "c": 0.001},
                          protocol={"excitation": {"amplitude": 1.5}})
    assert err.value.status == 422
    assert "amplitude" in err.value.message and "(0, 1)" in err.value.message
    with pytest.raises(ClientError) as err:
        tw.get_session("no-such-session")
    assert err.value.status == 404 and "no-such-session" in err.value.message


def test_unreachable_server():
    with TweezersClient(f"http://127.0.0.1:{free_port()}", timeout=2.0) as client:
        with pytest.raises(ServerUnreachable) as err:
            client.health()
    assert err.value.status is None
    with pytest.raises(ValueError, match="http"):
        TweezersClient("127.0.0.1:8000")


def test_model_endpoints_match_the_reference_values(tw):
    ss = tw.model_steady_state(k=0.01, tau2=-2e-9)
    for name in ("theta2", "theta4", "theta3", "u"):
        assert getattr(ss, name) == pytest.approx(REFERENCE[name], rel=1e-5)
    (point,) = tw.model_frequency_response(k=0.01, c=0.001, tau2=-2e-9, omegas=[5.0])
    assert point.omega == 5.0
    assert point.theta4_over_tau2.magnitude == pytest.approx(REFERENCE["abs_t4_tau2"], rel=1e-5)
    assert point.theta4_over_tau2.phase == pytest.approx(REFERENCE["arg_t4_tau2"], abs=1e-5)
    assert point.theta4_over_theta2.magnitude == pytest.approx(REFERENCE["abs_t4_t2"], rel=1e-4)
    assert point.theta4_over_theta2.phase == pytest.approx(REFERENCE["arg_t4_t2"], abs=1e-5)
    health, device = tw.health(), tw.device()
    assert health.ok and health.backend == device.backend == "simulated"


def test_token_is_sent_on_requests_and_websockets(server_factory):
    guarded = server_factory(token="s3cret-token")
    with TweezersClient(guarded.url) as anonymous:
        assert anonymous.health().ok  # reading needs no token
        with pytest.raises(ClientError) as err:
            anonymous.create_session(sample={"k": 0.01, "c": 0.001})
        assert err.value.status == 401
    with TweezersClient(guarded.url, token="s3cret-token") as client:
        s = client.create_session(sample={"k": 0.01, "c": 0.001}, seed=1,
                                  protocol={"excitation": {"frequencies": [20.0], "periods": 5}})
        messages = list(client.stream(s.id, timeout=60))
        assert any(m["type"] == "frame" for m in messages)
        assert client.wait(s.id, timeout=30).status == "completed"


# -- the run command, as a user runs it ---------------------------------------------------


def run_cli(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "server.cli", "run", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def test_run_command_prints_k_and_c_and_saves(server, tmp_path):
    out, data = tmp_path / "result.json", tmp_path / "traces.csv"
    proc = run_cli("--url", server.url, "--k", "0.02", "--c", "0.002", "--seed", "8",
                   "--frequencies", "5,10", "--periods", "10", "--out", str(out),
                   "--data", str(data))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    k = re.search(r"^k = ([0-9.e+-]+) ± ([0-9.e+-]+) N/m", proc.stdout, re.M)
    c = re.search(r"^c = ([0-9.e+-]+) ± ([0-9.e+-]+) N·s/m", proc.stdout, re.M)
    assert k and c, proc.stdout
    assert float(k[1]) == pytest.approx(0.02, rel=0.01)
    assert float(c[1]) == pytest.approx(0.002, rel=0.01)
    assert "amplitude" in proc.stdout and "phase" in proc.stdout  # the paper's estimates
    saved = json.loads(out.read_text())
    assert saved["status"] == "completed" and saved["config"]["seed"] == 8
    assert saved["result"]["stiffness"]["value"] == pytest.approx(float(k[1]), rel=1e-5)
    traces = export.read_csv(data.read_bytes())
    assert len(traces) == saved["samples"] and traces.metadata["seed"] == 8


def test_run_command_prints_the_refusal_and_exits_2(server):
    proc = run_cli("--url", server.url, "--k", "0.01", "--c", "0.001", "--amplitude", "1.5")
    assert proc.returncode == 2
    assert "422" in proc.stderr and "amplitude must be in (0, 1)" in proc.stderr
    proc = run_cli("--url", server.url, "--k", "0.01")  # no --c: refused before any request
    assert proc.returncode == 2 and "--c" in proc.stderr


def test_run_command_without_a_server_exits_3():
    proc = run_cli("--url", f"http://127.0.0.1:{free_port()}", "--k", "0.01", "--c", "0.001",
                   timeout=60)
    assert proc.returncode == 3
    assert "cannot reach the server" in proc.stderr
