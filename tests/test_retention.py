"""Retention settings on a real server: old or surplus finished sessions go, the rest stay."""

from __future__ import annotations

import time
from datetime import UTC, datetime, timedelta

import httpx
import numpy as np
import pytest

from server.schemas import SessionCreate
from server.settings import Settings
from server.store import Store

# the configuration as the server stores it for a session created with a sample and a seed
CONFIG = {**SessionCreate(sample={"k": 0.01, "c": 0.001}, seed=1).model_dump(mode="json"),
          "backend": "simulated", "software_version": "0.1.0"}


def _stored(path, ages_days):
    """Completed sessions s0, s1, ... finished ``ages_days`` ago, 1000 samples each."""
    store = Store(path)
    now = datetime.now(UTC)
    try:
        for i, age in enumerate(ages_days):
            sid = f"s{i}"
            store.create_session(sid, sid, "simulated", CONFIG)
            n = 1_000
            store.append_traces(sid, [("grip", {f: np.arange(n) * 1e-4 for f in
                                                ("t", "theta2", "theta4", "tau2", "v2", "v4")})])
            store.set_status(sid, "completed")
            when = (now - timedelta(days=age)).isoformat()
            store._conn().execute("UPDATE sessions SET created_at=?, finished_at=? WHERE id=?",
                                  (when, when, sid))
    finally:
        store.close()


def _ids(server):
    return sorted(r["id"] for r in httpx.get(f"{server.url}/api/sessions").json()["items"])


def _until(predicate, timeout=20.0):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline
        time.sleep(0.1)


def test_retention_days_deletes_old_finished_sessions_at_start(tmp_path, server_factory):
    path = tmp_path / "tweezers.sqlite3"
    _stored(path, [40, 10, 0.5])
    server = server_factory(database=path, retention_days=7)
    _until(lambda: _ids(server) == ["s2"])


def test_max_stored_samples_keeps_the_newest_sessions(tmp_path, server_factory):
    path = tmp_path / "tweezers.sqlite3"
    _stored(path, [3, 2, 1, 0])
    server = server_factory(database=path, max_stored_samples=2_500)
    _until(lambda: _ids(server) == ["s2", "s3"])


def test_without_retention_everything_is_kept(tmp_path, server_factory):
    path = tmp_path / "tweezers.sqlite3"
    _stored(path, [4000, 1])
    server = server_factory(database=path)
    time.sleep(1.0)  # a pass would have run by now
    assert _ids(server) == ["s0", "s1"]


@pytest.mark.parametrize("field, value", [("retention_days", "0"), ("max_stored_samples", "-1"),
                                          ("min_free_disk_mb", "-5")])
def test_bad_retention_settings_are_refused_naming_the_field(monkeypatch, field, value):
    monkeypatch.setenv(f"TWEEZERS_{field.upper()}", value)
    with pytest.raises(ValueError, match=field):
        Settings()
