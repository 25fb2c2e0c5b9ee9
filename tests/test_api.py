"""The REST API in process (TestClient): validation, auth, model, device, health, errors."""

import json
import math
import re

import pytest
from conftest import free_port
from fastapi.testclient import TestClient

from instrument.equilibrium import equilibrium_for_torque
from instrument.params import DEFAULT_GRIPPER, KelvinVoigt
from server.main import create_app
from server.settings import Settings

SAMPLE = {"k": 0.01, "c": 0.001}
TOKEN = "correct-horse"


def _client(tmp_path, **settings) -> TestClient:
    return TestClient(create_app(Settings(database=tmp_path / "db.sqlite3", viewer=False,
                                          **settings)))


@pytest.fixture
def client(tmp_path):
    with _client(tmp_path) as c:
        yield c


@pytest.fixture
def secured(tmp_path):
    with _client(tmp_path, token=TOKEN) as c:
        yield c


def _messages(response) -> str:
    detail = response.json()["detail"]
    return " | ".join(
        f"{'.'.join(map(str, d.get('loc', [])))}: {d.get('msg', '')}" for d in detail
    ) if isinstance(detail, list) else str(detail)


@pytest.mark.parametrize(
    ("body", "names"),
    [
        ({"sample": {"k": -0.01, "c": 0.001}}, "sample.k"),
        ({"sample": {"k": 0.01, "c": -1.0}}, "sample.c"),
        ({"sample": {"k": 0.01}}, "sample.c"),
        ({"sample": SAMPLE, "protocol": {"excitation": {"frequencies": [5, 5000]}}},
         "excitation.frequencies"),
        ({"sample": SAMPLE, "controller": {"rate_hz": 1000},
          "protocol": {"excitation": {"frequencies": [400]}}}, "excitation.frequencies"),
        ({"sample": SAMPLE, "protocol": {"excitation": {"amplitude": 1.0}}},
         "excitation.amplitude"),
        ({"sample": SAMPLE, "protocol": {"excitation": {"amplitude": 1.5}}}, "reverse"),
        ({"sample": SAMPLE, "protocol": {"excitation": {"mode": "voltage"}}},
         "excitation.mode"),
        ({"sample": SAMPLE, "protocol": {"excitation": {"frequencies": []}}},
         "excitation.frequencies"),
        ({"sample": SAMPLE, "protocol": {"grip": {"theta4_ref": 1e-4}}}, "grip.theta4_ref"),
        ({"sample": SAMPLE, "protocol": {"grip": {"theta4_ref": -4e-4, "tau2": -2e-9}}},
         "grip"),
        ({"sample": SAMPLE, "protocol": {"grip": {"tau2": 1e-9}}}, "grip.tau2"),
        ({"sample": SAMPLE, "controller": {"ki": -1.0}}, "controller.ki"),
        ({"sample": SAMPLE, "controller": {"rate_hz": 10}}, "controller.rate_hz"),
        ({"sample": SAMPLE, "noise": {"angle_std": -1e-6}}, "noise.angle_std"),
        ({"sample": SAMPLE, "backend": "quantum"}, "backend"),
        ({"sample": SAMPLE, "backend": "hardware"}, "sample"),
        ({"backend": "simulated"}, "sample"),
        ({}, "sample"),
        ({"sample": SAMPLE, "pace": "slow"}, "pace"),
        ({"sample": SAMPLE, "seed": -3}, "seed"),
        ({"sample": SAMPLE, "colour": "red"}, "colour"),
        ({"sample": {**SAMPLE, "model": "jelly"}}, "sample.model"),
    ],
)
def test_bad_session_requests_are_422_naming_the_field(client, body, names):
    r = client.post("/api/sessions", json=body)
    assert r.status_code == 422, r.text
    assert names in _messages(r), _messages(r)
    assert client.get("/api/sessions").json()["total"] == 0  # nothing was stored


def test_non_finite_numbers_are_refused(client):
    r = client.post("/api/sessions", content='{"sample": {"k": NaN, "c": 0.001}}',
                    headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and "sample.k" in _messages(r)


def test_unknown_session_is_404(client):
    for method, path in [("GET", "/api/sessions/nope"), ("POST", "/api/sessions/nope/abort"),
                         ("DELETE", "/api/sessions/nope"), ("GET", "/api/sessions/nope/data"),
                         ("GET", "/api/sessions/nope/history")]:
        r = client.request(method, path)
        assert r.status_code == 404, (method, path, r.status_code)
        assert "nope" in r.json()["detail"]


def test_empty_list_and_pagination_bounds(client):
    r = client.get("/api/sessions", params={"limit": 5, "offset": 0})
    assert r.status_code == 200
    assert r.json() == {"items": [], "total": 0, "limit": 5, "offset": 0}
    assert client.get("/api/sessions", params={"limit": 0}).status_code == 422
    assert client.get("/api/sessions", params={"offset": -1}).status_code == 422


def test_mutations_need_the_token(secured):
    bad = {"sample": {"k": -1, "c": 0}}
    assert secured.post("/api/sessions", json=bad).status_code == 401
    assert secured.post("/api/sessions", json=bad,
                        headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert secured.post("/api/sessions", json=bad,
                        headers={"X-Token": TOKEN[:-1]}).status_code == 401
    # with the token the request gets through to validation
    assert secured.post("/api/sessions", json=bad,
                        headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 422
    assert secured.post("/api/sessions", json=bad, headers={"X-Token": TOKEN}).status_code == 422
    assert secured.post("/api/sessions/x/abort").status_code == 401
    assert secured.post("/api/sessions/x/abort", headers={"X-Token": TOKEN}).status_code == 404
    assert secured.delete("/api/sessions/x").status_code == 401
    assert secured.delete("/api/sessions/x", headers={"X-Token": TOKEN}).status_code == 404
    assert secured.get("/api/sessions").status_code == 200  # reads stay open
    assert secured.post("/api/sessions", json=bad).headers["WWW-Authenticate"] == "Bearer"


def test_websocket_needs_the_token(secured):
    from starlette.testclient import WebSocketDenialResponse

    with pytest.raises(WebSocketDenialResponse) as info:
        with secured.websocket_connect("/api/sessions/x/stream"):
            pass
    assert info.value.status_code == 401
    with pytest.raises(WebSocketDenialResponse) as info:  # token right, session unknown
        with secured.websocket_connect(f"/api/sessions/x/stream?token={TOKEN}"):
            pass
    assert info.value.status_code == 404


def test_steady_state_matches_the_equilibrium_and_model_reference(client):
    r = client.get("/api/model/steady-state", params={"k": 0.01, "tau2": -2e-9})
    assert r.status_code == 200
    body = r.json()
    op = equilibrium_for_torque(DEFAULT_GRIPPER, KelvinVoigt(0.01, 0.0), -2e-9)
    assert body["theta2"] == op.theta2 and body["theta4"] == op.theta4
    # MODEL.md reference table, k = 0.01
    assert body["theta2"] == pytest.approx(-6.241863e-03, rel=1e-6)
    assert body["theta4"] == pytest.approx(-4.265119e-04, rel=1e-6)
    assert body["u"] == pytest.approx(-8.612835e-06, rel=1e-6)
    assert body["theta3"] == pytest.approx(1.088036e-02, rel=1e-6)
    back = client.get("/api/model/steady-state", params={"k": 0.01, "theta4": op.theta4}).json()
    assert back["tau2"] == pytest.approx(-2e-9, rel=1e-9)


@pytest.mark.parametrize(
    ("k", "c", "omega", "mag", "phase", "hmag", "hphase"),
    [  # MODEL.md reference values (linearized model, grip torque -2e-9 N m)
        (0.01, 0.001, 5, 2.379400e05, 0.399380, 0.076333, 0.428971),
        (0.1, 0.01, 1, 9.954823e05, 0.040232, 0.424326, 0.057243),
        (0.001, 0.0001, 50, 1.224438e05, 1.300678, 0.037067, 1.336472),
    ],
)
def test_frequency_response_matches_model_reference(client, k, c, omega, mag, phase, hmag, hphase):
    r = client.get("/api/model/frequency-response",
                   params={"k": k, "c": c, "tau2": -2e-9, "omega": [omega, 2 * omega]})
    assert r.status_code == 200
    first, second = r.json()
    assert first["omega"] == omega and second["omega"] == 2 * omega
    assert first["theta4_over_tau2"]["magnitude"] == pytest.approx(mag, rel=1e-5)
    assert first["theta4_over_tau2"]["phase"] == pytest.approx(phase, abs=1e-5)
    assert first["theta4_over_theta2"]["magnitude"] == pytest.approx(hmag, rel=1e-4)
    assert first["theta4_over_theta2"]["phase"] == pytest.approx(hphase, abs=1e-5)


@pytest.mark.parametrize(
    "params",
    [
        {"k": -0.01, "tau2": -2e-9},
        {"k": 0, "tau2": -2e-9},
        {"k": "inf", "tau2": -2e-9},
        {"k": "nan", "tau2": -2e-9},
        {"k": 0.01, "tau2": 2e-9},
        {"k": 0.01},
        {"k": 0.01, "tau2": -2e-9, "theta4": -1e-4},
        {"k": 0.01, "tau2": "abc"},
    ],
)
def test_steady_state_refuses_non_physical_input(client, params):
    r = client.get("/api/model/steady-state", params=params)
    assert r.status_code == 422, r.text


@pytest.mark.parametrize(
    "params",
    [
        {"k": 0.01, "c": 0.001, "tau2": -2e-9},
        {"k": 0.01, "c": 0.001, "tau2": -2e-9, "omega": [-5]},
        {"k": 0.01, "c": 0.001, "tau2": -2e-9, "omega": [0]},
        {"k": 0.01, "c": 0.001, "tau2": -2e-9, "omega": ["inf"]},
        {"k": 0.01, "c": -0.001, "tau2": -2e-9, "omega": [5]},
        {"k": 0.01, "c": 0.001, "tau2": 0, "omega": [5]},
    ],
)
def test_frequency_response_refuses_non_physical_input(client, params):
    assert client.get("/api/model/frequency-response", params=params).status_code == 422


def test_device_shows_parameters_and_backend(client):
    body = client.get("/api/device").json()
    assert body["backend"] == "simulated" and body["max_simulated_sessions"] == 4
    assert body["params"]["jaw_length"] == DEFAULT_GRIPPER.jaw_length
    assert body["params"]["derived"]["rest_length"] == pytest.approx(159.135e-6, rel=1e-5)


def _when_warm(client):
    import time

    deadline = time.monotonic() + 120
    while (r := client.get("/api/health")).json()["detail"].startswith("warming up"):
        assert time.monotonic() < deadline
        time.sleep(0.05)
    return r


def test_health_ok_with_simulated_backend(client):
    r = _when_warm(client)
    assert r.status_code == 200
    body = r.json()
    assert body["status"] == "ok" and body["store"] and body["backend_ready"]
    assert body["running"] == 0 and body["queued"] == 0


def test_health_503_while_warming_up(client):
    import threading

    _when_warm(client)
    release = threading.Event()
    client.portal.call(client.app.state.manager.warm_up, lambda settings: release.wait(30))
    r = client.get("/api/health")
    assert r.status_code == 503 and r.json()["detail"].startswith("warming up")
    release.set()
    assert _when_warm(client).status_code == 200


def test_health_503_when_the_hardware_does_not_answer(tmp_path):
    with _client(tmp_path, backend="hardware", hardware_address=f"127.0.0.1:{free_port()}") as c:
        r = _when_warm(c)
        assert r.status_code == 503
        body = r.json()
        assert body["status"] == "unavailable" and body["store"] and not body["backend_ready"]
        assert "does not answer" in body["detail"]
        assert c.get("/api/device").json()["backend"] == "hardware"


def test_openapi_publishes_every_route_with_models(client):
    schema = client.get("/openapi.json").json()
    paths = schema["paths"]
    for path in ["/api/sessions", "/api/sessions/{session_id}", "/api/sessions/{session_id}/abort",
                 "/api/sessions/{session_id}/data", "/api/model/steady-state",
                 "/api/model/frequency-response", "/api/device", "/api/health"]:
        assert path in paths, path
    created = paths["/api/sessions"]["post"]["responses"]["201"]["content"]["application/json"]
    assert created["schema"]["$ref"].endswith("/SessionPublic")
    assert "SessionCreate" in schema["components"]["schemas"]
    assert client.get("/docs").status_code == 200


def test_no_cors_headers_by_default_and_listed_origins_only(tmp_path, client):
    r = client.get("/api/health", headers={"Origin": "http://evil.example"})
    assert "access-control-allow-origin" not in r.headers
    with _client(tmp_path / "b", cors_origins="http://lab.example") as c:
        ok = c.get("/api/health", headers={"Origin": "http://lab.example"})
        assert ok.headers["access-control-allow-origin"] == "http://lab.example"
        other = c.get("/api/health", headers={"Origin": "http://evil.example"})
        assert "access-control-allow-origin" not in other.headers


def test_web_page_served_at_root_after_the_api(client):
    r = client.get("/")
    assert r.status_code == 200 and "<html" in r.text.lower()
    missing = client.get("/api/not-a-route")
    assert missing.status_code == 404 and "detail" in missing.json()
    assert not math.isnan(client.get("/api/health").json()["running"])


def test_range_errors_of_the_whole_body_point_at_the_field(client):
    r = client.post("/api/sessions",
                    json={"sample": SAMPLE, "protocol": {"excitation": {"amplitude": 1.5}}})
    (error,) = r.json()["detail"]
    assert error["loc"] == ["body", "protocol", "excitation", "amplitude"]
    r = client.post("/api/sessions", json={"sample": SAMPLE, "backend": "hardware"})
    assert r.json()["detail"][0]["loc"] == ["body", "sample"]


LONG = {"sample": SAMPLE, "noise": None, "seed": 3,
        "protocol": {"excitation": {"frequencies": [1], "periods": 50}}}
SHORT = {"sample": SAMPLE, "noise": None, "seed": 3,
         "protocol": {"excitation": {"frequencies": [10, 20], "periods": 4, "settle_periods": 2}}}


def _wait(client, sid, done, timeout=60.0):
    import time

    deadline = time.monotonic() + timeout
    while not done(session := client.get(f"/api/sessions/{sid}").json()):
        assert time.monotonic() < deadline, session
        time.sleep(0.02)
    return session


def test_queue_positions_and_aborting_a_queued_session(tmp_path):
    with _client(tmp_path, max_simulated_sessions=1) as c:
        ids = [c.post("/api/sessions", json=LONG).json()["id"] for _ in range(3)]
        states = [c.get(f"/api/sessions/{i}").json() for i in ids]
        assert [s["status"] for s in states] == ["running", "queued", "queued"]
        assert [s["queue_position"] for s in states] == [None, 0, 1]
        assert c.get("/api/health").json()["queued"] == 2
        r = c.post(f"/api/sessions/{ids[1]}/abort")
        assert r.status_code == 202 and r.json()["status"] == "aborted"  # at once
        assert c.get(f"/api/sessions/{ids[2]}").json()["queue_position"] == 0
        assert c.delete(f"/api/sessions/{ids[2]}").status_code == 409  # queued
        _wait(c, ids[0], lambda s: s["samples"] > 0)
        c.post(f"/api/sessions/{ids[0]}/abort")
        assert _wait(c, ids[0], lambda s: s["status"] == "aborted")["samples"] > 0
        assert _wait(c, ids[2], lambda s: s["status"] == "running")["queue_position"] is None
        c.post(f"/api/sessions/{ids[2]}/abort")
        _wait(c, ids[2], lambda s: s["status"] == "aborted")
        history = [h["status"] for h in c.get(f"/api/sessions/{ids[1]}/history").json()]
        assert history == ["queued", "aborted"]


def test_listeners_follow_every_session_and_a_broken_one_does_no_harm(tmp_path):
    from instrument.events import Frames, ResultReady, Status
    from server.sessions import SessionUpdate

    seen = []

    def broken(session_id, event):
        raise RuntimeError("a follower's bug")

    with _client(tmp_path) as c:
        manager = c.app.state.manager
        manager.add_listener(broken)
        manager.add_listener(lambda sid, event: seen.append((sid, event)))
        sid = c.post("/api/sessions", json=SHORT).json()["id"]
        session = _wait(c, sid, lambda s: s["status"] not in ("queued", "running"))
    assert session["status"] == "completed"
    assert {s for s, _ in seen} == {sid}
    events = [e for _, e in seen]
    updates = [e.status for e in events if isinstance(e, SessionUpdate)]
    assert updates[0] == "running" and updates[-1] == "completed"
    assert any(isinstance(e, Frames) and len(e.block) > 0 for e in events)
    assert {e.phase for e in events if isinstance(e, Status)} >= {"grip", "excitation", "done"}
    assert any(isinstance(e, ResultReady) and e.final for e in events)


def test_data_export_thinned_for_plots_and_typed_history(tmp_path):
    with _client(tmp_path) as c:
        sid = c.post("/api/sessions", json=SHORT).json()["id"]
        session = _wait(c, sid, lambda s: s["status"] not in ("queued", "running"))
        full = c.get(f"/api/sessions/{sid}/data", params={"format": "json"}).json()
        thin = c.get(f"/api/sessions/{sid}/data",
                     params={"format": "json", "max_points": 1000}).json()
        assert len(full["data"]["t"]) == session["samples"]
        assert 500 < len(thin["data"]["t"]) <= 1000
        assert thin["data"]["t"][:2] == full["data"]["t"][:: -(-session["samples"] // 1000)][:2]
        history = c.get(f"/api/sessions/{sid}/history").json()
        assert history[0]["status"] == "queued" and history[-1]["status"] == "completed"
        assert all(h["at"].endswith("Z") or "+00:00" in h["at"] for h in history)
        spec = c.get("/openapi.json").json()["paths"]["/api/sessions/{session_id}/history"]
        assert "StatusChangePublic" in json.dumps(spec)


def test_viewer_route_says_the_view_is_off(client):
    r = client.get("/api/viewer")
    assert r.status_code == 200 and r.json()["enabled"] is False


def test_an_interlock_trip_fails_the_session_with_its_reason(tmp_path):
    # Within the drive's torque limit, but it compresses the sample beyond the strain limit.
    crushing = {**SHORT, "protocol": {**SHORT["protocol"], "grip": {"tau2": -4e-8}}}
    with _client(tmp_path) as c:
        sid = c.post("/api/sessions", json=crushing).json()["id"]
        session = _wait(c, sid, lambda s: s["status"] not in ("queued", "running"))
        assert session["status"] == "failed", session
        assert session["error"].startswith("interlock tripped")
        assert "compression-strain limit" in session["error"], session["error"]  # not another
        assert session["samples"] > 0  # the data up to the trip is kept
        assert c.get("/api/health").status_code == 200
        ok = c.post("/api/sessions", json=SHORT).json()["id"]
        assert _wait(c, ok, lambda s: s["status"] not in ("queued", "running"))["status"] == "completed"


def test_partial_result_visible_while_running(tmp_path):
    two = {**SHORT, "protocol": {"excitation": {"frequencies": [20, 0.5], "periods": 20}}}
    with _client(tmp_path) as c:
        sid = c.post("/api/sessions", json=two).json()["id"]
        running = _wait(c, sid, lambda s: s["status"] != "running" or (
            s["result"] is not None and len(s["result"]["per_frequency"]) >= 1))
        assert running["status"] == "running" and running["phase"] == "excitation"
        assert [f["omega"] for f in running["result"]["per_frequency"]] == [20]
        assert running["result"]["stiffness"]["value"] == pytest.approx(0.01, rel=5e-3)
        c.post(f"/api/sessions/{sid}/abort")
        aborted = _wait(c, sid, lambda s: s["status"] == "aborted")
        assert aborted["result"]["per_frequency"][0]["omega"] == 20  # kept with the data


def test_a_grip_torque_beyond_the_drive_limit_is_a_422_naming_the_field(client):
    r = client.post("/api/sessions", json={"sample": {"k": 0.01, "c": 0.001},
                                           "protocol": {"grip": {"tau2": -1e-3}}})
    assert r.status_code == 422
    assert "grip.tau2" in str(r.json()["detail"])


def test_hardware_sessions_are_refused_by_a_server_without_a_device(client):
    r = client.post("/api/sessions", json={"backend": "hardware"})
    assert r.status_code == 422
    assert "no hardware gripper configured" in str(r.json()["detail"])
    assert client.get("/api/sessions").json()["total"] == 0  # nothing stored


def test_api_docs_work_offline(client):
    page = client.get("/docs")
    assert page.status_code == 200 and "cdn." not in page.text
    scripts = re.findall(r'src="([^"]+\.js)"', page.text)
    assert scripts and all(client.get(src).status_code == 200 for src in scripts)


# -- typed seams: one validation, locations as data ------------------------------------------

def test_configuration_errors_carry_their_location_as_data():
    from instrument.config import ConfigError, ExcitationConfig, GripConfig, ProtocolConfig

    with pytest.raises(ConfigError) as caught:
        ProtocolConfig(excitation=ExcitationConfig(frequencies=(5.0, 5000.0))).validate()
    assert caught.value.loc == ("excitation", "frequencies", 1)
    assert "excitation.frequencies" in str(caught.value)
    with pytest.raises(ConfigError) as caught:
        ProtocolConfig(grip=GripConfig(tau2=1e-9)).validate()
    assert caught.value.loc == ("grip", "tau2") and isinstance(caught.value, ValueError)


@pytest.mark.parametrize(
    ("body", "loc"),
    [
        ({"protocol": {"excitation": {"frequencies": [5, 5000]}}},
         ["body", "protocol", "excitation", "frequencies", 1]),
        ({"controller": {"kd": -1.0}}, ["body", "controller", "kd"]),
        ({"noise": {"resolution": -1.0}}, ["body", "noise", "resolution"]),
        ({"protocol": {"block_seconds": 2.0}}, ["body", "protocol", "block_seconds"]),
        ({"protocol": {"grip": {"theta4_ref": -4e-4, "tau2": -2e-9}}},
         ["body", "protocol", "grip"]),
    ],
)
def test_range_errors_are_located_without_reading_the_message(client, body, loc):
    r = client.post("/api/sessions", json={"sample": SAMPLE, **body})
    assert r.status_code == 422, r.text
    assert [e["loc"] for e in r.json()["detail"]] == [loc]


def test_stored_config_is_the_spec_and_replays(client):
    from server.schemas import SessionConfigPublic, SessionCreate
    from server.spec import SessionLimits, SessionSpec

    body = {"name": "replay", "sample": SAMPLE, "seed": 7, "noise": None,
            "protocol": {"excitation": {"frequencies": [20.0, 40.0], "periods": 3}},
            "controller": {"rate_hz": 5000.0}}
    created = client.post("/api/sessions", json=body).json()
    client.post(f"/api/sessions/{created['id']}/abort")
    stored = created["config"]
    SessionConfigPublic.model_validate(stored)
    spec = SessionSpec.from_config(stored)
    assert spec.protocol.excitation.frequencies == (20.0, 40.0) and spec.rate_hz == 5000.0
    assert spec.seed == 7 and spec.noise is None and spec.sample.k == 0.01
    assert spec.to_config() == stored
    # what the server recorded (its version, the device and its calibration) is not a request
    assert stored["device"]["key"] == "simulated:nominal"
    replay = {k: v for k, v in stored.items() if k not in ("software_version", "device")}
    again = SessionSpec.from_request(SessionCreate.model_validate(replay),
                                     default_backend="simulated", hardware_configured=False,
                                     limits=SessionLimits())
    assert again.to_config() == {**stored, "device": None}


def test_a_row_stored_by_an_older_version_still_loads(tmp_path):
    """No bound applies to what is stored: a row of 1e9 periods without pace still reads."""
    from server.spec import SessionSpec
    from server.store import Store

    old = {"name": "old", "backend": "simulated", "sample": {"k": 0.01, "c": 0.001},
           "protocol": {"grip": {}, "excitation": {"periods": 10**9}}, "controller": {},
           "noise": {"angle_std": 1e-6, "resolution": 0.0}, "seed": 3,
           "software_version": "0.1.0"}
    store = Store(tmp_path / "db.sqlite3")
    store.create_session("00ff00ff00ff00ff", "old", "simulated", old)
    store.set_status("00ff00ff00ff00ff", "completed")
    store.close()
    assert SessionSpec.from_config(old).protocol.excitation.periods == 10**9
    with _client(tmp_path) as c:
        r = c.get("/api/sessions/00ff00ff00ff00ff")
        assert r.status_code == 200, r.text
        assert r.json()["config"]["protocol"]["excitation"]["periods"] == 10**9


# -- bounds ----------------------------------------------------------------------------------

@pytest.mark.parametrize(
    ("body", "loc"),
    [
        ({"protocol": {"excitation": {"periods": 10**9}}},
         ["body", "protocol", "excitation", "periods"]),
        ({"protocol": {"excitation": {"periods": 2000}}},
         ["body", "protocol", "excitation", "periods"]),
        ({"protocol": {"excitation": {"frequencies": [1e-9]}}},
         ["body", "protocol", "excitation", "frequencies"]),
        ({"protocol": {"grip": {"timeout": 1e300}}}, ["body", "protocol", "grip", "timeout"]),
        ({"protocol": {"grip": {"ramp_time": 1e4}}}, ["body", "protocol", "grip", "ramp_time"]),
        ({"controller": {"rate_hz": 1e6}}, ["body", "controller", "rate_hz"]),
        ({"protocol": {"excitation": {"max_settle_periods": 10**7}}},
         ["body", "protocol", "excitation", "max_settle_periods"]),
    ],
)
def test_sessions_beyond_the_servers_bounds_are_422_naming_the_field(client, body, loc):
    r = client.post("/api/sessions", json={"sample": SAMPLE, **body})
    assert r.status_code == 422, r.text
    assert [e["loc"] for e in r.json()["detail"]] == [loc]
    assert client.get("/api/sessions").json()["total"] == 0


def test_sample_bound_and_settings_move_the_limits(tmp_path):
    body = {"sample": SAMPLE, "protocol": {"excitation": {"frequencies": [1.0], "periods": 40}},
            "controller": {"rate_hz": 20_000}}  # about 290 s at 20 kHz: 5.8 M samples
    with _client(tmp_path, max_samples=4_000_000) as c:  # 2.9 M at the default 10 kHz
        r = c.post("/api/sessions", json=body)
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "controller",
                                                                         "rate_hz"]
        assert "TWEEZERS_MAX_SAMPLES" in r.json()["detail"][0]["msg"]
    with _client(tmp_path, max_device_seconds=100) as c:
        r = c.post("/api/sessions", json=body)
        assert r.status_code == 422 and "TWEEZERS_MAX_DEVICE_SECONDS" in _messages(r)


def test_a_running_session_stops_at_the_device_time_limit(tmp_path):
    # Planned about 10 s (the relaxation wait after the grip is not in the plan): accepted,
    # then stopped when its device time reaches 12 s, failed, with its data.
    body = {**SHORT, "protocol": {**SHORT["protocol"], "grip": {"timeout": 10}}}
    with _client(tmp_path, max_device_seconds=12) as c:
        r = c.post("/api/sessions", json=body)
        assert r.status_code == 201, r.text
        session = _wait(c, r.json()["id"], lambda s: s["status"] not in ("queued", "running"))
    assert session["status"] == "failed", session
    assert "TWEEZERS_MAX_DEVICE_SECONDS" in session["error"]
    rate = session["config"]["controller"]["rate_hz"]
    assert 12 * rate <= session["samples"] <= 13 * rate


def test_a_full_queue_answers_503_with_retry_after(tmp_path):
    with _client(tmp_path, max_simulated_sessions=1, max_queued=1) as c:
        first, second = (c.post("/api/sessions", json=LONG) for _ in range(2))
        assert first.status_code == 201 and second.status_code == 201
        full = c.post("/api/sessions", json=LONG)
        assert full.status_code == 503, full.text
        assert int(full.headers["retry-after"]) > 0
        assert "queue is full" in full.json()["detail"]
        assert c.get("/api/sessions").json()["total"] == 2  # the refused one was not stored
        for r in (second, first):
            c.post(f"/api/sessions/{r.json()['id']}/abort")
        _wait(c, first.json()["id"], lambda s: s["status"] == "aborted")


# -- input that cannot be read --------------------------------------------------------------

@pytest.mark.parametrize(
    ("raw", "loc"),
    [
        ('{"name": "\\ud800", "sample": {"k": 0.01, "c": 0.001}}', ["body", "name"]),
        ('{"pace": "\\udfff", "sample": {"k": 0.01, "c": 0.001}}', ["body", "pace"]),
        ('{"\\ud800": 1, "sample": {"k": 0.01, "c": 0.001}}', ["body"]),  # a key
    ],
)
def test_a_lone_surrogate_is_a_422_naming_the_field(client, raw, loc):
    r = client.post("/api/sessions", content=raw.encode(),
                    headers={"Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == loc
    assert client.get("/api/sessions").json()["total"] == 0


def test_a_body_that_is_not_utf8_is_a_422_on_the_body(client):
    r = client.post("/api/sessions", content=b'{"name": "\xff\xfe", "sample": {}}',
                    headers={"Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    (error,) = r.json()["detail"]
    assert error["loc"] == ["body", 10] and "UTF-8" in error["msg"]


def test_a_body_beyond_the_size_limit_is_413(tmp_path):
    with _client(tmp_path, max_body_bytes=10_000) as c:
        r = c.post("/api/sessions", json={"sample": SAMPLE, "name": "x" * 20_000})
        assert r.status_code == 413, r.text
        assert c.post("/api/sessions", json={"sample": SAMPLE, "name": "x" * 200,
                                             "protocol": {"excitation": {"frequencies": [20],
                                                                         "periods": 2}}},
                      ).status_code == 201


def test_too_many_omegas_is_a_422_naming_omega(client):
    from server.routes.model import MAX_OMEGAS

    params = {"k": 0.01, "c": 0.001, "tau2": -2e-9}
    r = client.get("/api/model/frequency-response",
                   params={**params, "omega": [1.0] * (MAX_OMEGAS + 1)})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "omega"]
    r = client.get("/api/model/frequency-response", params={**params, "omega": [5, -1]})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "omega", 1]
    r = client.get("/api/model/steady-state", params={"k": 0.01})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "tau2"]


def test_the_longest_omega_list_fits_the_http_layer(live_server):
    """MAX_OMEGAS values of the longest float text still reach the app over real HTTP."""
    import httpx

    from server.routes.model import MAX_OMEGAS

    omegas = [float(f"1.{'1' * 15}e+0{i % 4}") for i in range(MAX_OMEGAS)]
    r = httpx.get(f"{live_server.url}/api/model/frequency-response", timeout=30,
                  params={"k": 0.01, "c": 0.001, "tau2": -2.0000000000000001e-09,
                          "omega": [repr(w) + "0" * (32 - len(repr(w))) for w in omegas]})
    assert r.status_code == 200, r.text[:300]
    assert len(r.json()) == MAX_OMEGAS


# -- who may reach the API -------------------------------------------------------------------

@pytest.mark.parametrize(("host", "status"), [
    ("evil.example", 400), ("evil.example:8000", 400), ("127.0.0.1.evil.example", 400),
    ("localhost:8000", 200), ("127.0.0.1", 200), ("[::1]:8000", 200), ("testserver", 200),
])
def test_a_foreign_host_header_is_400(client, host, status):
    r = client.get("/api/sessions", headers={"Host": host})
    assert r.status_code == status, r.text
    if status == 400:
        assert "TWEEZERS_ALLOWED_HOSTS" in r.json()["detail"]


def test_allowed_hosts_setting(tmp_path):
    with _client(tmp_path, allowed_hosts="lab-pc.example") as c:
        assert c.get("/api/health", headers={"Host": "lab-pc.example:8000"}).status_code in (
            200, 503)
        assert c.get("/api/health", headers={"Host": "localhost"}).status_code == 400
    with _client(tmp_path, allowed_hosts="*") as c:
        assert c.get("/api/sessions", headers={"Host": "anything.example"}).status_code == 200


def test_without_a_token_writes_come_over_loopback_only(tmp_path):
    app = create_app(Settings(database=tmp_path / "db.sqlite3", viewer=False, allowed_hosts="*"))
    body = {"sample": SAMPLE, "protocol": {"excitation": {"frequencies": [20], "periods": 2}}}
    with TestClient(app, client=("192.0.2.7", 40000)) as remote:
        r = remote.post("/api/sessions", json=body)
        assert r.status_code == 403 and "TWEEZERS_TOKEN" in r.json()["detail"]
        assert remote.get("/api/sessions").status_code == 200  # reads stay open
    with TestClient(app, base_url="http://192.0.2.1:8000", client=("127.0.0.1", 40000)) as c:
        assert c.post("/api/sessions", json=body).status_code == 403  # a public server address
    with TestClient(app, client=("127.0.0.1", 40000)) as local:
        assert local.post("/api/sessions", json=body).status_code == 201


def test_uvicorn_on_a_public_address_without_a_token_refuses_to_start(tmp_path):
    """``python -m uvicorn server.main:app --host 0.0.0.0``: exits before serving."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    import httpx

    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("TWEEZERS_")}
    env.update(TWEEZERS_DATABASE=str(tmp_path / "db.sqlite3"), TWEEZERS_VIEWER="false")
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "server.main:app", "--host",
                             "0.0.0.0", "--port", str(port)], cwd=root, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode != 0
    assert "refusing to start" in out.decode() and "TWEEZERS_TOKEN" in out.decode()
    with pytest.raises(httpx.TransportError):
        httpx.post(f"http://127.0.0.1:{port}/api/sessions", json={"sample": SAMPLE}, timeout=2)
    # With a token it starts, and a write without the token is refused.
    env["TWEEZERS_TOKEN"] = TOKEN
    proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "server.main:app", "--host",
                             "0.0.0.0", "--port", str(port)], cwd=root, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        import time

        deadline = time.monotonic() + 120
        while True:
            try:
                r = httpx.post(f"http://127.0.0.1:{port}/api/sessions",
                               json={"sample": SAMPLE}, timeout=2)
                break
            except httpx.TransportError:
                assert time.monotonic() < deadline and proc.poll() is None
                time.sleep(0.2)
        assert r.status_code == 401
    finally:
        proc.terminate()
        proc.wait(timeout=30)
