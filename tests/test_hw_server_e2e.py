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
