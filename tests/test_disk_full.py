"""A full disk, for real: the store on a small tmpfs, a server that says the disk is full.

Before: the session failed with "cannot rollback - no transaction is active" (SQLite had
already rolled back), DELETE answered 500 and /api/health stayed 200. Needs root to mount the
tmpfs (as CI runs); elsewhere the store-level test with SQLite's page limit covers the rest
(tests/test_store.py).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import httpx
import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="tmpfs: Linux")

DISK = "3m"  # the tmpfs's size
SAMPLE = {"sample": {"k": 0.01, "c": 0.001}, "seed": 4}


@pytest.fixture
def small_disk(tmp_path):
    """A 3 MB tmpfs mounted in tmp_path (unmounted at the end)."""
    folder = tmp_path / "disk"
    folder.mkdir()
    # CI runs as root and can mount: there (.ci/run sets TWEEZERS_REQUIRE_TMPFS=1 as root, and
    # under CI=true) the test must run, not skip.
    required = (os.environ.get("CI") == "true"
                or os.environ.get("TWEEZERS_REQUIRE_TMPFS") == "1")
    cannot = pytest.fail if required else pytest.skip
    if os.geteuid() != 0:
        cannot("mounting a small tmpfs needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={DISK}", "tmpfs", str(folder)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        cannot(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    yield folder
    subprocess.run(["umount", "-l", str(folder)], check=False)


def _fill_up(folder):
    """Write a file until the disk refuses; return its path."""
    filler = folder / "filler"
    with open(filler, "wb") as f:
        try:
            while True:
                f.write(b"\0" * 65536)
                f.flush()
        except OSError:
            pass
    return filler


def test_a_full_disk_fails_the_session_plainly_and_health_says_so(small_disk, server_factory):
    server = server_factory(database=small_disk / "tweezers.sqlite3", min_free_disk_mb=0.1)
    client = httpx.Client(base_url=server.url, timeout=30)
    assert client.get("/api/health").status_code == 200
    sid = client.post("/api/sessions", json=SAMPLE).json()["id"]
    deadline = time.monotonic() + 180
    while (row := client.get(f"/api/sessions/{sid}").json())["status"] in ("queued", "running"):
        assert time.monotonic() < deadline, "the session did not end"
        time.sleep(0.2)
    assert row["status"] == "failed"
    assert "disk is full" in row["error"] and "no transaction" not in row["error"]
    health = client.get("/api/health")
    assert health.status_code == 503
    assert "disk" in health.json()["detail"] and "full" in health.json()["detail"]
    assert client.get("/api/sessions").status_code == 200  # the server keeps serving
    _fill_up(small_disk)  # not a byte left: even the deletion cannot be written
    refused = client.delete(f"/api/sessions/{sid}")
    assert refused.status_code == 507
    assert "disk is full" in refused.json()["detail"]
    assert client.get(f"/api/sessions/{sid}").status_code == 200  # still there: try again
    subprocess.run(["mount", "-o", "remount,size=16m", str(small_disk)], check=True)  # more room
    assert client.delete(f"/api/sessions/{sid}").status_code == 204
    assert client.get(f"/api/sessions/{sid}").status_code == 404
    health = client.get("/api/health")
    assert health.status_code == 200, health.json()  # space came back: ready again
    client.close()
