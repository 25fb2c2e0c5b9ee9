"""/api/calibrations end to end on a real server: a fabricated device, calibrated, then used.

The server runs the simulated backend on a fabricated gripper (``TWEEZERS_SIM_DEVICE_SEED``):
a calibration is started, completes with the device's true hinge stiffness, is stored with a
version, and the next session records it in its configuration and reports a k that matches
the truth; a sample left between the jaws and a busy device are refused.
"""

import time

import httpx
import pytest

from instrument.fabrication import fabricate

SEED = 6  # a device whose CSFH hinge widths came out 2.1 % wide: k2 = k4 6.2 % stiff
SESSION = {"sample": {"k": 0.01, "c": 0.001}, "noise": None, "seed": 1,
           "protocol": {"excitation": {"frequencies": [10, 20], "periods": 4,
                                       "settle_periods": 2}}}


def wait(client: httpx.Client, path: str, timeout: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        item = client.get(path).json()
        if item["status"] not in ("queued", "running"):
            return item
        if time.monotonic() > deadline:
            pytest.fail(f"{path} still {item['status']}")
        time.sleep(0.1)


@pytest.fixture
def fabricated_server(server_factory):
    return server_factory(sim_device_seed=SEED)


def test_a_calibration_is_stored_versioned_and_used_by_the_next_session(fabricated_server):
    truth = fabricate(SEED).true
    with httpx.Client(base_url=fabricated_server.url, timeout=30) as client:
        sid = client.post("/api/sessions", json=SESSION).json()["id"]
        before = wait(client, f"/api/sessions/{sid}")
        assert before["status"] == "completed", before["error"]
        assert before["config"]["device"]["key"] == f"simulated:seed-{SEED}"
        assert before["config"]["device"]["calibration_id"] is None
        k_before = before["result"]["stiffness"]
        # Uncalibrated, k carries the hinge's 6 % error, and its combined std says so.
        assert abs(k_before["value"] / 0.01 - 1) > 0.03
        assert k_before["calibration_std"] > 0.03 * k_before["value"]
        assert abs(k_before["value"] - 0.01) < 2 * k_before["combined_std"]
        assert k_before["budget"][0]["source"].startswith("hinge width")

        created = client.post("/api/calibrations", json={"seed": 3})
        assert created.status_code == 202, created.text
        cal = wait(client, f"/api/calibrations/{created.json()['id']}")
        assert cal["status"] == "completed", cal["error"]
        assert cal["version"] == 1 and cal["device"] == f"simulated:seed-{SEED}"
        res = cal["result"]
        assert abs(res["hinge_stiffness"] / truth.hinge_stiffness - 1) < 3e-3
        assert res["hinge_stiffness_std"] > 0 and res["inertia_std"] > 0
        assert abs(res["z"]["hinge_stiffness"]) < 3 and cal["flagged"] is False
        listed = client.get("/api/calibrations").json()
        assert listed["total"] == 1 and listed["items"][0]["id"] == cal["id"]

        sid = client.post("/api/sessions", json=SESSION).json()["id"]
        after = wait(client, f"/api/sessions/{sid}")
        assert after["status"] == "completed", after["error"]
        assert after["config"]["device"]["calibration_id"] == cal["id"]
        assert after["config"]["device"]["calibration_version"] == 1
        k_after = after["result"]["stiffness"]
        assert abs(k_after["value"] / 0.01 - 1) < 3e-3
        assert abs(k_after["value"] - 0.01) < 2 * k_after["combined_std"]
        assert k_after["combined_std"] < 0.2 * k_before["combined_std"]
        # the export carries the budget and the calibration the session used
        exported = client.get(f"/api/sessions/{sid}/data", params={"format": "json"}).json()
        k_export = exported["metadata"]["result"]["stiffness"]
        assert k_export["calibration_std"] == k_after["calibration_std"]
        assert any(e["source"].startswith("inertia (scale") for e in k_export["budget"])
        assert exported["metadata"]["config"]["device"]["calibration_id"] == cal["id"]

        again = client.post("/api/calibrations", json={}).json()["id"]
        assert wait(client, f"/api/calibrations/{again}")["version"] == 2


def test_a_calibration_with_a_sample_between_the_jaws_is_refused(live_server):
    with httpx.Client(base_url=live_server.url, timeout=30) as client:
        created = client.post("/api/calibrations", json={"sample": {"k": 0.01, "c": 0.001}})
        assert created.status_code == 202
        cal = wait(client, f"/api/calibrations/{created.json()['id']}")
        assert cal["status"] == "failed"
        assert "a sample is between the jaws" in cal["error"]
        assert cal["result"] is None
        # the server keeps serving, and a refused calibration is never used
        assert client.get("/api/health").status_code == 200
        sid = client.post("/api/sessions", json=SESSION).json()["id"]
        assert wait(client, f"/api/sessions/{sid}")["config"]["device"]["calibration_id"] is None


def test_a_calibration_on_a_busy_device_answers_409(live_server):
    long = {**SESSION, "protocol": {"excitation": {"frequencies": [1], "periods": 50,
                                                   "settle_periods": 5}}, "pace": "realtime"}
    with httpx.Client(base_url=live_server.url, timeout=30) as client:
        sid = client.post("/api/sessions", json=long).json()["id"]
        busy = client.post("/api/calibrations", json={})
        assert busy.status_code == 409
        assert "busy" in busy.json()["detail"]
        client.post(f"/api/sessions/{sid}/abort")
        wait(client, f"/api/sessions/{sid}")
        assert client.post("/api/calibrations", json={}).status_code == 202
        second = client.post("/api/calibrations", json={})
        assert second.status_code == 409  # one calibration at a time


def test_calibration_requests_are_validated(live_server):
    with httpx.Client(base_url=live_server.url, timeout=30) as client:
        bad = client.post("/api/calibrations", json={"seed": -1})
        assert bad.status_code == 422
        assert bad.json()["detail"][0]["loc"] == ["body", "seed"]
        assert client.post("/api/calibrations", json={"what": 1}).status_code == 422
        assert client.get("/api/calibrations/nope").status_code == 404


def test_tweezers_calibrate_prints_the_calibration(fabricated_server, capsys):
    from server.cli import main

    assert main(["calibrate", "--url", fabricated_server.url, "--seed", "2"]) == 0
    out = capsys.readouterr().out
    assert "k2 = k4" in out and "version 1" in out and "completed" in out
    assert main(["calibrate", "--url", fabricated_server.url, "--list"]) == 0
    assert f"simulated:seed-{SEED}" in capsys.readouterr().out
