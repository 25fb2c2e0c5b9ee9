"""What the server says about a hardware device, over real HTTP and real TCP.

``/api/health`` identifies the device (``*IDN?``) instead of trusting any open port, and
``/api/device`` and ``/api/model`` describe the gripper the controller reports, here an
emulator started by ``tweezers emulate --params`` with a gripper that is not the paper's.
"""

from __future__ import annotations

import dataclasses
import json
import re
import socket
import subprocess
import sys
import threading

import httpx
import pytest

from instrument.equilibrium import equilibrium_for_torque
from instrument.params import DEFAULT_GRIPPER, KelvinVoigt

OTHER_GRIPPER = dataclasses.replace(DEFAULT_GRIPPER, jaw_length=1.6e-3, hinge_stiffness=0.45e-6)


class ForeignService:
    """A TCP service that is not a tweezers controller: ``answer`` to every line, or silence."""

    def __init__(self, answer: bytes | None):
        self.answer = answer
        self.server = socket.create_server(("127.0.0.1", 0))
        host, port = self.server.getsockname()[:2]
        self.address = f"{host}:{port}"
        self.conns: list[socket.socket] = []
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        while True:
            try:
                conn, _ = self.server.accept()
            except OSError:
                return
            self.conns.append(conn)
            threading.Thread(target=self._talk, args=(conn,), daemon=True).start()

    def _talk(self, conn):
        try:
            while conn.recv(4096):
                if self.answer is not None:
                    conn.sendall(self.answer)
        except OSError:
            pass

    def close(self):
        self.server.close()
        for conn in self.conns:
            conn.close()


@pytest.mark.parametrize("answer, words", [
    (b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n", "is not a tweezers controller"),
    (b"OK ACME,Multimeter 34401,7,2.1\n", "not a TWEEZERS CB-1 controller"),
    (None, "does not answer *IDN? like a tweezers controller"),
])
def test_health_says_plainly_that_the_service_on_the_port_is_not_the_device(
        server_factory, answer, words):
    foreign = ForeignService(answer)
    try:
        server = server_factory(backend="hardware", hardware_address=foreign.address)
        with httpx.Client(base_url=server.url, timeout=10) as client:
            health = client.get("/api/health")
            assert health.status_code == 503, health.text  # before: 200, any port looked "ok"
            body = health.json()
            assert not body["backend_ready"] and words in body["detail"], body
            device = client.get("/api/device").json()
            assert device["params"] == {} and words in device["detail"]
            model = client.get("/api/model/steady-state", params={"k": 0.01, "tau2": -2e-9})
            assert model.status_code == 503 and words in model.json()["detail"]
    finally:
        foreign.close()


@pytest.fixture
def other_emulator(tmp_path):
    params = tmp_path / "gripper.json"
    params.write_text(json.dumps(OTHER_GRIPPER.to_dict()))
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "emulate", "--port", "0", "--params", str(params),
         "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        match = re.search(r"listening on ([\d.]+:\d+)", line)
        assert match, line + proc.stderr.read()
        yield match.group(1)
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_device_and_model_describe_the_gripper_the_controller_reports(server_factory,
                                                                    other_emulator):
    server = server_factory(backend="hardware", hardware_address=other_emulator)
    with httpx.Client(base_url=server.url, timeout=10) as client:
        health = client.get("/api/health")
        assert health.status_code == 200 and "TWEEZERS CB-1" in health.json()["detail"]
        device = client.get("/api/device").json()
        assert device["backend"] == "hardware" and device["model"].startswith("TWEEZERS CB-1")
        params = device["params"]
        assert params["jaw_length"] == OTHER_GRIPPER.jaw_length  # before: Table 1's 1.496e-3
        assert params["hinge_stiffness"] == OTHER_GRIPPER.hinge_stiffness
        assert params["derived"]["rest_length"] == pytest.approx(OTHER_GRIPPER.rest_length)
        grip = client.get("/api/model/steady-state", params={"k": 0.01, "tau2": -2e-9}).json()
    sample = KelvinVoigt(0.01, 0.0)
    expected = equilibrium_for_torque(OTHER_GRIPPER, sample, -2e-9)
    default = equilibrium_for_torque(DEFAULT_GRIPPER, sample, -2e-9)
    assert grip["theta4"] == pytest.approx(expected.theta4, rel=1e-9)
    assert abs(expected.theta4 - default.theta4) > 0.05 * abs(default.theta4)  # tells them apart


def test_the_simulated_backend_describes_the_simulated_gripper(server_factory):
    from server.backends import SIMULATED_GRIPPER

    server = server_factory()
    with httpx.Client(base_url=server.url, timeout=10) as client:
        device = client.get("/api/device").json()
    assert device["params"]["jaw_length"] == SIMULATED_GRIPPER.jaw_length
    assert device["detail"] is None and device["model"] == "MEMS tweezers (simulated)"


def test_emulate_refuses_a_bad_params_file(tmp_path):
    bad = tmp_path / "bad.json"
    for text in ('{"jaw_length": -1}', '{"wings": 2}', "[1, 2]", "not json"):
        bad.write_text(text)
        run = subprocess.run([sys.executable, "-m", "server.cli", "emulate", "--port", "0",
                              "--params", str(bad)], capture_output=True, text=True, timeout=60)
        assert run.returncode != 0 and "--params" in run.stderr, (text, run.stderr)
