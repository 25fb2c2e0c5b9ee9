"""The API half of the Docker smoke test: stdlib-only HTTP checks against a running server.

Used by ``.ci/docker-smoke`` against the container; each subcommand prints what it saw and
exits non-zero (with the reason) when the server does not behave as documented::

    python3 .ci/smoke_api.py session BASE_URL TOKEN     # prints the id of a completed session
    python3 .ci/smoke_api.py refused BASE_URL           # a POST without the token gets 401/403
    python3 .ci/smoke_api.py listed BASE_URL SESSION_ID # the session is listed, with its result
    python3 .ci/smoke_api.py page URL                   # the URL answers 200 with HTML
"""

from __future__ import annotations

import json
import sys
import time
import urllib.error
import urllib.request

__all__ = ["request", "session", "refused", "listed", "page", "main"]

SESSION_TIMEOUT = 600.0  # [s] a short fast-paced session takes well under a minute
# A short simulated session: two frequencies, few periods, as fast as the machine allows.
SESSION = {
    "name": "docker-smoke",
    "sample": {"k": 0.01, "c": 0.001},
    "protocol": {"excitation": {"frequencies": [10, 20], "periods": 5, "settle_periods": 2}},
    "seed": 1,
    "pace": "fast",
}


def request(method: str, url: str, body: dict | None = None, token: str | None = None):
    """``(status, parsed JSON or text)`` of one HTTP request; 4xx/5xx are returned, not raised."""
    data = None if body is None else json.dumps(body).encode()
    headers = {"Content-Type": "application/json"} if body is not None else {}
    if token is not None:
        headers["Authorization"] = f"Bearer {token}"
    req = urllib.request.Request(url, data=data, method=method, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=30) as resp:
            status, raw = resp.status, resp.read()
    except urllib.error.HTTPError as exc:
        status, raw = exc.code, exc.read()
    try:
        return status, json.loads(raw)
    except ValueError:
        return status, raw.decode(errors="replace")


def fail(message: str) -> None:
    print(f"FAIL: {message}", file=sys.stderr)
    sys.exit(1)


def session(base: str, token: str) -> None:
    """Create the short session with the token and follow it until it completes."""
    status, body = request("POST", f"{base}/api/sessions", SESSION, token)
    if status != 201:
        fail(f"POST /api/sessions with the token: {status} {body}")
    sid = body["id"]
    print(f"  created session {sid} (frequencies [10, 20] rad/s, 5 periods, pace fast)",
          file=sys.stderr)
    deadline = time.monotonic() + SESSION_TIMEOUT
    while time.monotonic() < deadline:
        status, body = request("GET", f"{base}/api/sessions/{sid}")
        if status != 200:
            fail(f"GET /api/sessions/{sid}: {status} {body}")
        if body["status"] not in ("queued", "running"):
            break
        time.sleep(1.0)
    else:
        fail(f"session {sid} still {body['status']} after {SESSION_TIMEOUT:.0f} s")
    if body["status"] != "completed":
        fail(f"session {sid} ended {body['status']}: {body.get('error')}")
    k, c = body["result"]["stiffness"], body["result"]["damping"]
    print(f"  completed: k = {k['value']:.5g} +- {k['std']:.2g} N/m (true 0.01), "
          f"c = {c['value']:.5g} +- {c['std']:.2g} N s/m (true 0.001)", file=sys.stderr)
    if not (abs(k["value"] - 0.01) < 0.1 * 0.01 and abs(c["value"] - 0.001) < 0.2 * 0.001):
        fail("the measured k or c is far from the simulated sample's")
    print(sid)


def refused(base: str) -> None:
    """A write without the token is refused with 401 or 403 and creates nothing."""
    before = request("GET", f"{base}/api/sessions")[1]["total"]
    status, body = request("POST", f"{base}/api/sessions", SESSION)
    if status not in (401, 403):
        fail(f"POST /api/sessions without the token answered {status}, not 401/403: {body}")
    after = request("GET", f"{base}/api/sessions")[1]["total"]
    if after != before:
        fail(f"the refused POST changed the number of sessions ({before} -> {after})")
    print(f"  POST /api/sessions without the token: {status} ({body['detail']}); "
          f"sessions still {after}", file=sys.stderr)


def listed(base: str, sid: str) -> None:
    """The session is in the list, completed, and its result is still there."""
    status, body = request("GET", f"{base}/api/sessions")
    if status != 200:
        fail(f"GET /api/sessions: {status} {body}")
    rows = [row for row in body["items"] if row["id"] == sid]
    if not rows:
        fail(f"session {sid} is not listed (listed: {[r['id'] for r in body['items']]})")
    status, one = request("GET", f"{base}/api/sessions/{sid}")
    if status != 200 or one["status"] != "completed" or not one.get("result"):
        fail(f"session {sid} after the restart: {status} {one}")
    status, data = request("GET", f"{base}/api/sessions/{sid}/data?format=json")
    if status != 200:
        fail(f"GET /api/sessions/{sid}/data: {status}")
    print(f"  session {sid} listed ({body['total']} in the store), completed, "
          f"k = {one['result']['stiffness']['value']:.5g} N/m, raw traces served",
          file=sys.stderr)


def page(url: str) -> None:
    """The URL answers 200 with an HTML page."""
    status, body = request("GET", url)
    if status != 200 or "<html" not in str(body).lower():
        fail(f"GET {url}: {status}, not an HTML page")
    print(f"  GET {url}: 200, HTML", file=sys.stderr)


def main(argv: list[str]) -> None:
    commands = {"session": session, "refused": refused, "listed": listed, "page": page}
    if not argv or argv[0] not in commands:
        fail(f"usage: smoke_api.py {{{'|'.join(commands)}}} ARGS")
    commands[argv[0]](*argv[1:])


if __name__ == "__main__":
    main(sys.argv[1:])
