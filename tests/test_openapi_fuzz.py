"""Fuzz the API from its own OpenAPI schema (schemathesis) against a real uvicorn server.

For every operation of ``/openapi.json``, schemathesis generates requests, valid and
invalid, from the schema; every response must be no 5xx, have a status code the schema
documents for that operation, a documented content type and headers, and match the response
schema documented for its status code.

The sessions the fuzzer creates are real simulations: the server runs at most one at a
time (``max_simulated_sessions=1``) and every session a ``POST /api/sessions`` creates is
aborted right after the call, so a generated request for hours of excitation costs at most
a fraction of a second of simulation and the run stays bounded.
"""

import time

import httpx
import pytest
import schemathesis
from conftest import LiveServer
from hypothesis import HealthCheck, given, settings
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

MAX_EXAMPLES = 25  # per operation and mode: about a minute for the whole API
CHECKS = [not_a_server_error, status_code_conformance, response_schema_conformance,
          content_type_conformance, response_headers_conformance]
# Starting a campaign reaches the Dask scheduler, and the fuzzed server's has nobody at its
# address: a campaign that passes validation gets the documented 503 naming the scheduler.
# That 503 is these operations' one allowed 5xx (checked by hand below, not by
# not_a_server_error).
NEEDS_CLUSTER = {("POST", "/api/campaigns"), ("POST", "/api/campaigns/{campaign_id}/resume")}
UNREACHABLE_SCHEDULER = "tcp://127.0.0.1:9"  # the discard port: nobody listens there

# Every operation of the API (the last test checks that the schema has no other), in the
# order they are fuzzed: DELETE last, so that the known session is deleted last.
OPERATIONS = [
    ("GET", "/api/health"),
    ("GET", "/api/device"),
    ("GET", "/api/model/steady-state"),
    ("GET", "/api/model/frequency-response"),
    ("POST", "/api/sessions"),
    ("GET", "/api/sessions"),
    ("GET", "/api/sessions/{session_id}"),
    ("GET", "/api/sessions/{session_id}/history"),
    ("GET", "/api/sessions/{session_id}/data"),
    ("POST", "/api/sessions/{session_id}/abort"),
    ("POST", "/api/calibrations"),
    ("GET", "/api/calibrations"),
    ("GET", "/api/calibrations/{calibration_id}"),
    ("DELETE", "/api/sessions/{session_id}"),
    ("POST", "/api/campaigns"),
    ("GET", "/api/campaigns"),
    ("GET", "/api/campaigns/{campaign_id}"),
    ("POST", "/api/campaigns/{campaign_id}/abort"),
    ("POST", "/api/campaigns/{campaign_id}/resume"),
    ("GET", "/api/campaigns/{campaign_id}/results"),
    ("GET", "/api/campaigns/{campaign_id}/map"),
    ("DELETE", "/api/campaigns/{campaign_id}"),
    ("GET", "/api/viewer"),
]


@pytest.fixture(scope="module")
def fuzzed_server(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fuzz-server")
    live = LiveServer(folder / "tweezers.sqlite3", folder / "server.log",
                      {"max_simulated_sessions": 1,
                       # campaigns: validated in full, then refused with a 503 (no cluster
                       # answers there), so that fuzzing starts no Dask cluster
                       "max_campaign_cells": 50, "dask_connect_timeout": 0.5,
                       "dask_scheduler": UNREACHABLE_SCHEDULER}).start()
    yield live
    live.stop()


@pytest.fixture(scope="module")
def api_schema(fuzzed_server):
    """The schema the running server publishes."""
    return schemathesis.openapi.from_url(f"{fuzzed_server.url}/openapi.json")


@pytest.fixture(scope="module")
def http(fuzzed_server):
    with httpx.Client(base_url=fuzzed_server.url, timeout=10.0) as client:
        yield client


@pytest.fixture(scope="module")
def known_session(http):
    """A finished session, so that fuzzed requests on {session_id} also reach a real one."""
    body = {"sample": {"k": 0.01, "c": 0.001}, "seed": 1,
            "protocol": {"excitation": {"frequencies": [20.0], "periods": 3}}}
    created = http.post("/api/sessions", json=body)
    assert created.status_code == 201, created.text
    session_id = created.json()["id"]
    for _ in range(600):
        if http.get(f"/api/sessions/{session_id}").json()["status"] != "running":
            break
        time.sleep(0.1)
    return session_id


def _fuzz(operation, http, mode, path_parameters=None):
    strategy = operation.as_strategy(generation_mode=mode, path_parameters=path_parameters)
    needs_cluster = (operation.method.upper(), operation.path) in NEEDS_CLUSTER
    checks = [c for c in CHECKS if c is not not_a_server_error] if needs_cluster else CHECKS

    @settings(max_examples=MAX_EXAMPLES, deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
    @given(case=strategy)
    def check(case):
        response = case.call_and_validate(checks=checks)
        if needs_cluster and response.status_code >= 500:
            assert response.status_code == 503, response.text
            assert response.json()["detail"].startswith(
                f"cannot reach the Dask scheduler at {UNREACHABLE_SCHEDULER}"), response.text
        if operation.method.upper() == "POST" and operation.path == "/api/sessions" \
                and response.status_code == 201:
            # a real simulation started: stop it now (see the module docstring)
            aborted = http.post(f"/api/sessions/{response.json()['id']}/abort")
            assert aborted.status_code == 202, aborted.text

    check()


def _negatable(operation) -> bool:
    """True if the operation has an input that a wrong value can be sent for.

    A string path parameter alone is not: every string is a valid session id (404).
    """
    definition = operation.definition.raw
    if "requestBody" in definition:
        return True
    return any(p.get("in") == "query" for p in definition.get("parameters", []))


@pytest.mark.parametrize("method, path", OPERATIONS, ids=[f"{m} {p}" for m, p in OPERATIONS])
def test_api_conforms_to_its_schema(api_schema, http, known_session, method, path):
    """No 5xx, documented content types, responses that match their schema.

    Valid requests (random ids, then the known session's id), then invalid ones where the
    operation has inputs to get wrong.
    """
    operation = api_schema[path][method]
    _fuzz(operation, http, GenerationMode.POSITIVE)
    if "{session_id}" in path:
        _fuzz(operation, http, GenerationMode.POSITIVE,
              path_parameters={"session_id": known_session})
    if _negatable(operation):
        _fuzz(operation, http, GenerationMode.NEGATIVE)


def test_the_fuzzed_operations_are_the_whole_api(api_schema):
    """The schema has exactly the operations fuzzed above (a new one must be added here)."""
    operations = {(op.method.upper(), op.path)
                  for op in (r.ok() for r in api_schema.get_all_operations())}
    assert operations == set(OPERATIONS)
    negatable = {(op.method.upper(), op.path)
                 for op in (r.ok() for r in api_schema.get_all_operations()) if _negatable(op)}
    assert negatable == {("POST", "/api/sessions"), ("GET", "/api/sessions"),
                         ("POST", "/api/calibrations"), ("GET", "/api/calibrations"),
                         ("GET", "/api/sessions/{session_id}/data"),
                         ("GET", "/api/model/steady-state"),
                         ("GET", "/api/model/frequency-response"),
                         ("POST", "/api/campaigns"), ("GET", "/api/campaigns"),
                         ("GET", "/api/campaigns/{campaign_id}/results"),
                         ("GET", "/api/campaigns/{campaign_id}/map")}


def test_refusals_outside_the_generated_inputs_are_documented(api_schema, http, fuzzed_server):
    """A foreign Host (400), a body that is not UTF-8 (422), a full body limit (413), a write
    from elsewhere (401/403): each code answered is one the operation documents."""
    raw = api_schema.raw_schema["paths"]
    foreign = http.get("/api/sessions", headers={"Host": "rebound.example"})
    assert foreign.status_code == 400 and "400" in raw["/api/sessions"]["get"]["responses"]
    binary = http.post("/api/sessions", content=b'{"name": "\xff"}',
                       headers={"Content-Type": "application/json"})
    assert binary.status_code == 422, binary.text
    big = http.post("/api/sessions", content=b" " * 2_000_000,
                    headers={"Content-Type": "application/json"})
    assert big.status_code == 413
    documented = raw["/api/sessions"]["post"]["responses"]
    assert {"400", "401", "403", "413", "422", "503"} <= set(documented)
    for path, method in [("/api/sessions/{session_id}/abort", "post"),
                         ("/api/sessions/{session_id}", "delete")]:
        assert {"401", "403", "404"} <= set(raw[path][method]["responses"])
