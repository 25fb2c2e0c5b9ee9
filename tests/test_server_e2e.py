"""End to end against a real uvicorn server on a free port: REST, WebSocket, abort, crash."""

import json
import socket
import time

import httpx
import numpy as np
import pytest
from conftest import free_port
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

TRUE_K, TRUE_C = 0.01, 0.001
SHORT = {  # a quick noise-free protocol: two frequencies, few periods
    "sample": {"k": TRUE_K, "c": TRUE_C},
    "noise": None,
    "seed": 1,
    "protocol": {"excitation": {"frequencies": [10, 20], "periods": 4, "settle_periods": 2}},
}
LONG = {  # long enough to be caught running: many slow periods
    **SHORT,
    "protocol": {"excitation": {"frequencies": [1], "periods": 50, "settle_periods": 5}},
}
FINISHED = ("completed", "failed", "aborted", "interrupted")


def wait_for(client: httpx.Client, sid: str, done, timeout: float = 60.0, every: float = 0.02):
    """Poll the session until ``done(session)``; return it (fail after ``timeout`` s)."""
    deadline = time.monotonic() + timeout
    while True:
        session = client.get(f"/api/sessions/{sid}").json()
        if done(session):
            return session
        if time.monotonic() > deadline:
            pytest.fail(f"session {sid} still {session['status']}/{session['phase']}")
        time.sleep(every)


def finished(session) -> bool:
    return session["status"] in FINISHED


def test_simulated_session_measures_true_k_and_c(live_server):
    with httpx.Client(base_url=live_server.url, timeout=30) as client:
        r = client.post("/api/sessions", json={**SHORT, "name": "reference"})
        assert r.status_code == 201
        created = r.json()
        assert created["status"] in ("queued", "running") and created["name"] == "reference"
        assert created["config"]["seed"] == 1 and created["config"]["software_version"]
        session = wait_for(client, created["id"], finished)
        assert session["status"] == "completed", session["error"]
        assert session["phase"] == "done" and session["progress"] == 1.0
        result = session["result"]
        assert result["stiffness"]["value"] == pytest.approx(TRUE_K, rel=5e-3)
        assert result["damping"]["value"] == pytest.approx(TRUE_C, rel=2e-2)
        assert [f["omega"] for f in result["per_frequency"]] == [10, 20]
        assert result["stiffness"]["unit"] == "N/m" and result["damping"]["unit"] == "N s/m"
        assert result["stiffness"]["quantity"] == "stiffness" and result["damping"]["quantity"] == "damping"

        listed = client.get("/api/sessions").json()
        assert listed["total"] == 1 and listed["items"][0]["id"] == created["id"]

        csv = client.get(f"/api/sessions/{created['id']}/data", params={"format": "csv"})
        assert csv.status_code == 200 and csv.headers["content-type"].startswith("text/csv")
        lines = [ln for ln in csv.text.splitlines() if not ln.startswith("#")]
        assert lines[0] == "t,theta2,theta4,tau2,v2,v4,phase"
        assert len(lines) - 1 == session["samples"] > 0
        data = client.get(f"/api/sessions/{created['id']}/data", params={"format": "json"}).json()
        t = np.asarray(data["data"]["t"])
        assert len(t) == session["samples"] and np.all(np.diff(t) > 0)  # every sample, in order
        assert set(data["data"]["phase"]) >= {"grip", "stiffness", "excitation"}
        assert client.get(f"/api/sessions/{created['id']}/data",
                          params={"format": "xml"}).status_code == 422


def test_websocket_follows_a_queued_session_to_its_result(server_factory):
    server = server_factory(max_simulated_sessions=1)
    with httpx.Client(base_url=server.url, timeout=30) as client:
        first = client.post("/api/sessions", json=SHORT).json()
        second = client.post("/api/sessions", json=SHORT).json()
        assert second["status"] == "queued" and second["queue_position"] == 0
        messages = []
        with connect(f"{server.ws_url}/api/sessions/{second['id']}/stream") as ws:
            try:
                while True:
                    messages.append(json.loads(ws.recv(timeout=60)))
            except ConnectionClosed:
                pass  # the server closes the stream when the session ends
        assert client.get(f"/api/sessions/{first['id']}").json()["status"] == "completed"
        stored = client.get(f"/api/sessions/{second['id']}").json()
    kinds = [m["type"] for m in messages]
    assert messages[0]["type"] == "status" and messages[0]["status"] == "queued"
    assert messages[0]["queue_position"] == 0
    statuses = [m["status"] for m in messages if m["type"] == "status"]
    assert "running" in statuses and statuses[-1] == "completed"
    frames = [m for m in messages if m["type"] == "frame"]
    assert len(frames) > 5
    for f in frames:
        assert len({len(f[k]) for k in ("t", "theta2", "theta4", "tau2", "v2", "v4")}) == 1
    t = np.concatenate([f["t"] for f in frames])
    assert np.all(np.diff(t) > 0)  # in order, across frames
    assert {f["phase"] for f in frames} >= {"grip", "excitation"}
    assert any(m["type"] == "estimate" and m["kind"] == "frequency" for m in messages)
    finals = [m for m in messages if m["type"] == "result" and m["final"]]
    assert len(finals) == 1 and kinds.index("result") < len(kinds) - 1
    assert finals[0]["result"]["stiffness"]["value"] == stored["result"]["stiffness"]["value"]


def test_websocket_on_a_finished_session_gives_status_and_result(live_server):
    with httpx.Client(base_url=live_server.url, timeout=30) as client:
        sid = client.post("/api/sessions", json=SHORT).json()["id"]
        wait_for(client, sid, finished)
    with connect(f"{live_server.ws_url}/api/sessions/{sid}/stream") as ws:
        status = json.loads(ws.recv(timeout=10))
        result = json.loads(ws.recv(timeout=10))
        with pytest.raises(ConnectionClosed):
            ws.recv(timeout=10)
    assert status["type"] == "status" and status["status"] == "completed"
    assert result["type"] == "result" and result["final"]
    assert result["result"]["stiffness"]["value"] == pytest.approx(TRUE_K, rel=5e-3)


def test_abort_stops_the_session_and_keeps_its_data(live_server):
    with httpx.Client(base_url=live_server.url, timeout=30) as client:
        # Real time: about 330 s of device time left when the abort comes.
        created = time.monotonic()
        sid = client.post("/api/sessions", json={**LONG, "pace": "realtime"}).json()["id"]
        wait_for(client, sid, lambda s: s["status"] == "running" and s["samples"] > 0)
        assert client.delete(f"/api/sessions/{sid}").status_code == 409  # still running
        t0 = time.monotonic()
        r = client.post(f"/api/sessions/{sid}/abort")
        assert r.status_code == 202
        session = wait_for(client, sid, finished, every=0.005)
        elapsed = time.monotonic() - t0
        assert session["status"] == "aborted" and session["error"] is None
        # Acts at once (milliseconds idle), not when the run would end (minutes away): 5 s
        # is a loaded machine's margin; the device time recorded matches the wall time.
        assert elapsed < 5.0, f"abort took {elapsed:.3f} s"
        assert session["samples"] / 10_000 < time.monotonic() - created + 1.0
        assert session["finished_at"] is not None and session["samples"] > 0
        data = client.get(f"/api/sessions/{sid}/data", params={"format": "json"}).json()
        assert len(data["data"]["t"]) == session["samples"]
        history = client.get(f"/api/sessions/{sid}/history").json()
        assert history[-1]["status"] == "aborted"
        assert client.post(f"/api/sessions/{sid}/abort").status_code == 202  # idempotent
        assert client.delete(f"/api/sessions/{sid}").status_code == 204
        assert client.get(f"/api/sessions/{sid}").status_code == 404


def test_kill_and_restart_keeps_finished_and_marks_running_interrupted(server_factory):
    server = server_factory()
    with httpx.Client(base_url=server.url, timeout=30) as client:
        done = wait_for(client, client.post("/api/sessions", json=SHORT).json()["id"], finished)
        assert done["status"] == "completed"
        sid = client.post("/api/sessions", json=LONG).json()["id"]
        running = wait_for(client, sid, lambda s: s["samples"] > 20_000)
    server.kill()  # SIGKILL mid-session: no shutdown hook runs
    server.start()  # the same database, a new process
    with httpx.Client(base_url=server.url, timeout=30) as client:
        again = client.get(f"/api/sessions/{done['id']}").json()
        assert again["status"] == "completed" and again["result"] == done["result"]
        assert again["samples"] == done["samples"]
        cut = client.get(f"/api/sessions/{sid}").json()
        assert cut["status"] == "interrupted" and "server stopped" in cut["error"]
        assert cut["samples"] >= running["samples"]  # what was flushed is still there
        data = client.get(f"/api/sessions/{sid}/data", params={"format": "json"}).json()
        assert len(data["data"]["t"]) == cut["samples"]
        assert client.get("/api/sessions").json()["total"] == 2
        assert client.get("/api/health").status_code == 200


def test_failing_session_ends_failed_and_the_server_carries_on(server_factory):
    server = server_factory(hardware_address=f"127.0.0.1:{free_port()}")  # nothing listens
    with httpx.Client(base_url=server.url, timeout=30) as client:
        r = client.post("/api/sessions", json={"backend": "hardware"})
        assert r.status_code == 201
        session = wait_for(client, r.json()["id"], finished)
        assert session["status"] == "failed" and "device" in session["error"].lower()
        assert client.get("/api/health").status_code == 200  # the simulated backend is fine
        ok = wait_for(client, client.post("/api/sessions", json=SHORT).json()["id"], finished)
        assert ok["status"] == "completed"


def test_token_guards_a_real_server(server_factory):
    server = server_factory(token="s3cret")
    with httpx.Client(base_url=server.url, timeout=30) as client:
        assert client.post("/api/sessions", json=SHORT).status_code == 401
        assert client.get("/api/sessions").status_code == 200
        r = client.post("/api/sessions", json=SHORT, headers={"Authorization": "Bearer s3cret"})
        assert r.status_code == 201
        sid = r.json()["id"]
        # The REST API takes the token as X-Token too.
        assert client.post("/api/sessions", json=SHORT, headers={"X-Token": "s3cret"}).status_code == 201
        assert client.post("/api/sessions", json=SHORT, headers={"X-Token": "s3cre"}).status_code == 401
    stream = f"{server.ws_url}/api/sessions/{sid}/stream"
    refused = [
        (stream, {}),  # no token
        (stream + "?token=wrong", {}),
        (stream + "?token=s3cre", {}),  # a prefix of the token
        (stream + "?token=s3cretx", {}),
        (stream, {"X-Token": "wrong"}),
        (stream, {"Authorization": "Bearer wrong"}),
        (stream, {"Authorization": "Basic s3cret"}),  # the right word, the wrong scheme
    ]
    for url, headers in refused:
        with pytest.raises(InvalidStatus) as info:
            connect(url, additional_headers=headers)
        assert info.value.response.status_code == 401, (url, headers)
    accepted = [
        (stream + "?token=s3cret", {}),
        (stream, {"X-Token": "s3cret"}),  # as the REST API accepts it
        (stream, {"Authorization": "Bearer s3cret"}),
    ]
    for url, headers in accepted:
        with connect(url, additional_headers=headers) as ws:
            assert json.loads(ws.recv(timeout=10))["type"] == "status", (url, headers)


@pytest.fixture
def emulated_device():
    """The controller box's emulator (real TCP, real time) holding a k=0.01, c=0.001 sample."""
    from instrument.hardware.emulator import ControllerEmulator, EmulatorThread
    from instrument.params import KelvinVoigt
    from instrument.simulator import SimulatedGripper

    device = SimulatedGripper(KelvinVoigt(TRUE_K, TRUE_C), noise=None)
    with EmulatorThread(ControllerEmulator(device)) as emulator:
        host, port = emulator.address
        yield f"{host}:{port}"


def test_hardware_sessions_run_one_at_a_time(server_factory, emulated_device):
    server = server_factory(backend="hardware", hardware_address=emulated_device)
    body = {"protocol": SHORT["protocol"]}  # no sample: the device holds it
    with httpx.Client(base_url=server.url, timeout=30) as client:
        assert client.get("/api/health").json()["backend_ready"] is True
        ids = [client.post("/api/sessions", json=body).json()["id"] for _ in range(3)]
        states = [client.get(f"/api/sessions/{i}").json() for i in ids]
        assert [s["status"] for s in states] == ["running", "queued", "queued"]
        assert [s["queue_position"] for s in states] == [None, 0, 1]
        assert all(s["backend"] == "hardware" and s["config"]["sample"] is None for s in states)
        wait_for(client, ids[0], lambda s: s["samples"] > 0)
        client.post(f"/api/sessions/{ids[0]}/abort")
        assert wait_for(client, ids[0], finished)["status"] == "aborted"
        second = wait_for(client, ids[1], lambda s: s["status"] != "queued")
        assert second["status"] == "running"
        assert client.get(f"/api/sessions/{ids[2]}").json()["queue_position"] == 0
        for sid in ids[1:]:
            client.post(f"/api/sessions/{sid}/abort")
            assert wait_for(client, sid, finished)["status"] == "aborted"
        assert client.get(f"/api/sessions/{ids[0]}").json()["samples"] > 0


def test_graceful_stop_interrupts_the_running_session_and_keeps_its_data(server_factory):
    server = server_factory()
    with httpx.Client(base_url=server.url, timeout=30) as client:
        sid = client.post("/api/sessions", json=LONG).json()["id"]
        wait_for(client, sid, lambda s: s["samples"] > 0)
    t0 = time.monotonic()
    server.stop()  # SIGTERM: the lifespan hook stops the sessions
    assert time.monotonic() - t0 < 10  # (uvicorn re-raises SIGTERM after its shutdown)
    server.start()
    with httpx.Client(base_url=server.url, timeout=30) as client:
        session = client.get(f"/api/sessions/{sid}").json()
        assert session["status"] == "interrupted" and session["samples"] > 0
        assert "server stopped" in session["error"]
        history = client.get(f"/api/sessions/{sid}/history").json()
        assert [h["status"] for h in history].count("interrupted") == 1
        assert "found unfinished" not in (history[-1]["message"] or "")  # marked while stopping


def test_serve_command_prints_the_url_and_serves(tmp_path):
    import subprocess
    import sys

    from conftest import ROOT

    port = free_port()
    env = {k: v for k, v in __import__("os").environ.items() if not k.startswith("TWEEZERS_")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "serve", "--port", str(port), "--db",
         str(tmp_path / "s.sqlite3"), "--no-viewer", "--log-level", "warning"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        line = proc.stdout.readline()
        assert f"http://127.0.0.1:{port}/" in line
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/api/health").status_code == 200:
                    break  # up and warmed up
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.1)
        assert (tmp_path / "s.sqlite3").exists()
    finally:
        proc.terminate()
        proc.wait(timeout=15)
    refused = subprocess.run(
        [sys.executable, "-m", "server.cli", "serve", "--host", "0.0.0.0", "--db",
         str(tmp_path / "t.sqlite3")], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=60,
    )
    assert refused.returncode == 2 and "set a token" in refused.stderr
    assert not (tmp_path / "t.sqlite3").exists()


def test_realtime_stream_is_a_steady_decimated_view(live_server):
    with httpx.Client(base_url=live_server.url, timeout=30) as client:
        sid = client.post("/api/sessions", json={**LONG, "pace": "realtime"}).json()["id"]
        frames = []
        with connect(f"{live_server.ws_url}/api/sessions/{sid}/stream") as ws:
            while len(frames) < 20:
                message = json.loads(ws.recv(timeout=30))
                if message["type"] == "frame":
                    frames.append(message)
        client.post(f"/api/sessions/{sid}/abort")
        assert wait_for(client, sid, finished)["status"] == "aborted"
    assert all("dropped" not in f for f in frames)  # this client keeps up: nothing dropped
    steady = [f for f in frames if f["decimation"] == 10]  # 10 kHz shown at 1000 samples/s
    assert len(steady) >= 0.8 * len(frames)  # merged catch-up blocks may be thinned more
    for f in steady:
        np.testing.assert_allclose(np.diff(f["t"]), 1e-3, rtol=1e-6)
    for before, after in zip(frames[:-1], frames[1:], strict=True):  # no gap between frames
        assert after["t"][0] == pytest.approx(before["t"][-1] + 1e-4 * before["decimation"],
                                              abs=1e-4 * before["decimation"])


class RawWebSocket:
    """A WebSocket client on a bare socket that reads only when asked (a truly slow client)."""

    def __init__(self, host: str, port: int, path: str):
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # a small window
        self.sock.connect((host, port))
        self.sock.sendall(
            f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
            "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
            "Sec-WebSocket-Version: 13\r\n\r\n".encode()
        )
        self.buffer = b""
        while b"\r\n\r\n" not in self.buffer:
            self.buffer += self.sock.recv(4096)
        head, self.buffer = self.buffer.split(b"\r\n\r\n", 1)
        assert head.startswith(b"HTTP/1.1 101"), head

    def _read(self, n: int) -> bytes:
        while len(self.buffer) < n:
            chunk = self.sock.recv(1 << 16)
            if not chunk:
                raise ConnectionError("closed")
            self.buffer += chunk
        out, self.buffer = self.buffer[:n], self.buffer[n:]
        return out

    def messages(self):
        """Every text message until the server's close frame (server frames are unmasked)."""
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            if n == 126:
                n = int.from_bytes(self._read(2), "big")
            elif n == 127:
                n = int.from_bytes(self._read(8), "big")
            payload = self._read(n)
            if b0 & 0x0F == 0x8:  # close
                return
            if b0 & 0x0F == 0x1:
                yield json.loads(payload)

    def close(self) -> None:
        self.sock.close()


def test_a_client_that_does_not_read_stalls_nothing(server_factory):
    live_server = server_factory(stream_rate=1e6)  # every sample: about 3 MB/s of stream
    with httpx.Client(base_url=live_server.url, timeout=30) as client:
        sid = client.post("/api/sessions", json={**LONG, "pace": "realtime"}).json()["id"]
        ws = RawWebSocket(live_server.host, live_server.port, f"/api/sessions/{sid}/stream")
        try:
            # the client reads nothing while the stream outgrows every buffer (about 3 MB/s)
            start = wait_for(client, sid, lambda s: s["samples"] > 10_000)
            t_start = time.monotonic()
            end = wait_for(client, sid, lambda s: s["samples"] > 75_000)
            rate = (end["samples"] - start["samples"]) / (time.monotonic() - t_start)
            assert rate > 0.8 * 10_000  # the session kept its real-time pace
            t0 = time.monotonic()
            assert client.get("/api/health").status_code == 200
            assert time.monotonic() - t0 < 3.0  # a stalled server would not answer at all
            client.post(f"/api/sessions/{sid}/abort")
            session = wait_for(client, sid, finished)
            assert session["status"] == "aborted"
            messages = list(ws.messages())  # now read everything that is left
        finally:
            ws.close()
    frames = [m for m in messages if m["type"] == "frame"]
    represented = sum(len(f["t"]) * f["decimation"] for f in frames)
    assert represented < session["samples"]  # the slow client got a thinned stream ...
    assert sum(f.get("dropped", 0) for f in frames) > 0  # ... and was told so
    statuses = [m for m in messages if m["type"] == "status"]
    assert statuses[0]["status"] == "running"
    assert statuses[-1]["status"] == "aborted"  # control messages are never dropped
