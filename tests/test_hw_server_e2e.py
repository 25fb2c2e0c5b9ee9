"""The server with ``backend=hardware`` against the controller emulator over TCP, end to end.

A real uvicorn process (the ``server_factory`` fixture) talks to the emulator the way it would
talk to the box; the emulator's virtual sample is set on the emulator, never through the API.
"""

from __future__ import annotations

import time

import httpx
import numpy as np
import pytest

from instrument.config import NoiseConfig
from instrument.hardware.emulator import ControllerEmulator, EmulatorThread
from instrument.params import KelvinVoigt
from instrument.simulator import SimulatedGripper

pytestmark = pytest.mark.slow

SAMPLE = KelvinVoigt(0.01, 0.001)
PROTOCOL = {
    "grip": {"ramp_time": 0.5, "settle_window": 0.3},
    "excitation": {"frequencies": [10.0], "periods": 6, "settle_periods": 2,
                   "max_settle_periods": 10},
}
FINISHED = {"completed", "failed", "aborted", "interrupted"}


@pytest.fixture
def emulator():
    sim = SimulatedGripper(SAMPLE, noise=NoiseConfig(1e-6), rng=np.random.default_rng(21))
    with EmulatorThread(ControllerEmulator(sim)) as running:
        yield running


@pytest.fixture
def hardware_server(server_factory, emulator):
    host, port = emulator.address
    return server_factory(backend="hardware", hardware_address=f"{host}:{port}")


def _run(client: httpx.Client, body: dict, timeout: float = 60.0) -> dict:
    created = client.post("/api/sessions", json=body)
    assert created.status_code == 201, created.text
    sid = created.json()["id"]
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        session = client.get(f"/api/sessions/{sid}").json()
        if session["status"] in FINISHED:
            return session
        time.sleep(0.2)
    raise AssertionError(f"session {sid} did not finish within {timeout} s: {session}")


def _volts(emulator) -> tuple[float, float]:
    return emulator.call(lambda: emulator.emulator.voltages)


def test_a_hardware_session_identifies_k_and_c_as_well_as_a_simulated_one(hardware_server,
                                                                        emulator):
    with httpx.Client(base_url=hardware_server.url, timeout=10) as client:
        assert client.get("/api/health").status_code == 200
        assert client.get("/api/device").json()["backend"] == "hardware"
        refused = client.post("/api/sessions", json={"backend": "hardware",
                                                     "sample": {"k": 1, "c": 1}})
        assert refused.status_code == 422  # the sample lives on the device, not in the API
        hardware = _run(client, {"backend": "hardware", "protocol": PROTOCOL})
        simulated = _run(client, {"backend": "simulated", "protocol": PROTOCOL, "seed": 4,
                                  "sample": {"k": SAMPLE.k, "c": SAMPLE.c}})
    assert hardware["status"] == "completed", hardware["error"]
    assert simulated["status"] == "completed", simulated["error"]
    for name, true in (("stiffness", SAMPLE.k), ("damping", SAMPLE.c)):
        hw, sim = hardware["result"][name], simulated["result"][name]
        assert abs(hw["value"] - true) < 4 * hw["std"], (name, hw)
        assert 0.5 < hw["std"] / sim["std"] < 2, (name, hw, sim)
    assert _volts(emulator) == (0.0, 0.0)


def test_each_fault_fails_the_session_readably_keeps_data_and_the_next_session_runs(
        hardware_server, emulator):
    reasons = {
        "trip": "over-voltage",
        "drop": "link to the host lost",
        "corrupt": "corrupt",
        "stall": "did not answer",
        "drift": "drift",
    }
    with httpx.Client(base_url=hardware_server.url, timeout=10) as client:
        for fault, words in reasons.items():
            emulator.call(emulator.emulator.arm_fault, fault, 0.6)
            session = _run(client, {"backend": "hardware", "protocol": PROTOCOL})
            assert session["status"] == "failed", (fault, session)
            assert words in session["error"], (fault, session["error"])
            assert session["error"].startswith(("interlock tripped", "device error")), fault
            assert _volts(emulator) == (0.0, 0.0), fault
            data = client.get(f"/api/sessions/{session['id']}/data", params={"format": "json"})
            assert data.status_code == 200
            t = np.asarray(data.json()["data"]["t"], dtype=float)
            assert t.size > 0.3 * 10_000, (fault, t.size)  # what was taken before the fault
            assert client.get("/api/health").status_code == 200  # still serving
        after = _run(client, {"backend": "hardware", "protocol": PROTOCOL})
    assert after["status"] == "completed", after["error"]
    assert abs(after["result"]["stiffness"]["value"] - SAMPLE.k) < 0.02 * SAMPLE.k


def _driving(client: httpx.Client, emulator, body: dict, after: float = 0.5) -> str:
    """Create a session and return its id once it has driven the device for ``after`` s."""
    created = client.post("/api/sessions", json=body)
    assert created.status_code == 201, created.text
    sid = created.json()["id"]
    deadline = time.monotonic() + 60
    while _volts(emulator)[0] < 1.0:  # the grip has begun
        assert time.monotonic() < deadline, client.get(f"/api/sessions/{sid}").json()
        time.sleep(0.02)
    time.sleep(after)
    return sid


def _wait(client: httpx.Client, sid: str, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while (session := client.get(f"/api/sessions/{sid}").json())["status"] not in FINISHED:
        assert time.monotonic() < deadline, session
        time.sleep(0.1)
    return session


def test_a_side_connection_cannot_take_the_device_from_a_running_session(hardware_server,
                                                                        emulator):
    from instrument.hardware.backend import LineLink
    from instrument.hardware.protocol import parse_reply

    with httpx.Client(base_url=hardware_server.url, timeout=10) as client:
        sid = _driving(client, emulator, {"backend": "hardware", "protocol": PROTOCOL})
        side = LineLink(*emulator.address, timeout=5.0)
        replies = []
        for line in ("DRIV:TORQ -4e-9,0,0,0", "*RST", "DRIV:OFF"):
            side.send(line)
            replies.append(parse_reply(side.read_line(5.0)))
        side.close()
        session = _wait(client, sid)
    assert all(not r.ok and r.code == 204 for r in replies), replies  # before: all accepted
    assert session["status"] == "completed", session["error"]
    assert abs(session["result"]["stiffness"]["value"] - SAMPLE.k) < 0.02 * SAMPLE.k


def test_a_session_whose_drive_is_stopped_from_elsewhere_fails_at_once_with_the_reason(
        hardware_server, emulator):
    from instrument.hardware.backend import LineLink
    from instrument.hardware.protocol import parse_reply

    with httpx.Client(base_url=hardware_server.url, timeout=10) as client:
        sid = _driving(client, emulator, {"backend": "hardware", "protocol": PROTOCOL})
        side = LineLink(*emulator.address, timeout=5.0)
        side.send("ABOR")  # an emergency stop is every connection's right
        assert parse_reply(side.read_line(5.0)).ok
        side.close()
        t = time.monotonic()
        session = _wait(client, sid)
        took = time.monotonic() - t
        data = client.get(f"/api/sessions/{sid}/data", params={"format": "json"})
    assert session["status"] == "failed", session
    assert "drive was lost" in session["error"] and "ABOR from connection" in session["error"]
    assert took < 5.0, took  # before: the session ran on undriven for the rest of its plan
    assert data.status_code == 200 and len(data.json()["data"]["t"]) > 3_000  # data kept
