"""The SQLite session store: WAL, commits, traces, history, recovery after a crash."""

import sqlite3
import threading

import numpy as np
import pytest

from instrument.device import TRACE_FIELDS
from server.store import Store

CONFIG = {"backend": "simulated", "seed": 7, "software_version": "0.1.0",
          "sample": {"k": 0.01, "c": 0.001}}


@pytest.fixture
def store(tmp_path):
    s = Store(tmp_path / "sub" / "db.sqlite3")
    yield s
    s.close()


def _chunk(rng, n, t0=0.0):
    arrays = {f: rng.standard_normal(n) for f in TRACE_FIELDS}
    arrays["t"] = t0 + np.arange(n) * 1e-4
    return arrays


def test_wal_mode_and_file_created(store, tmp_path):
    assert store.journal_mode() == "wal"
    assert (tmp_path / "sub" / "db.sqlite3").exists()
    assert store.ping()


def test_created_session_is_committed_for_other_connections(store):
    store.create_session("a1", "first", "simulated", CONFIG)
    other = sqlite3.connect(store.path)  # another process would see exactly this
    row = other.execute("SELECT status, config FROM sessions WHERE id='a1'").fetchone()
    other.close()
    assert row[0] == "queued" and '"seed": 7' in row[1]


def test_row_fields_and_status_changes(store):
    row = store.create_session("a1", "first", "simulated", CONFIG)
    assert row["config"] == CONFIG and row["result"] is None and row["finished_at"] is None
    store.set_status("a1", "running")
    store.update_progress("a1", phase="grip", progress=0.1, phase_changed=True)
    store.update_progress("a1", phase="grip", progress=0.2)
    result = {"stiffness": {"value": 0.01, "std": 1e-5, "unit": "N/m", "method": "static"}}
    store.set_status("a1", "completed", phase="done", progress=1.0, result=result)
    row = store.get_session("a1")
    assert row["status"] == "completed" and row["phase"] == "done" and row["progress"] == 1.0
    assert row["result"] == result
    assert row["started_at"] is not None and row["finished_at"] >= row["started_at"]
    history = store.history("a1")
    assert [h["status"] for h in history] == ["queued", "running", "running", "completed"]
    assert history[2]["phase"] == "grip"  # phase change recorded, plain progress is not


def test_list_is_newest_first_and_paginated(store):
    for i in range(5):
        store.create_session(f"s{i}", f"n{i}", "simulated", CONFIG)
    rows, total = store.list_sessions(limit=2, offset=0)
    assert total == 5 and [r["id"] for r in rows] == ["s4", "s3"]
    rows, _ = store.list_sessions(limit=10, offset=3)
    assert [r["id"] for r in rows] == ["s1", "s0"]


def test_traces_round_trip_exactly_in_order_with_phases(store):
    rng = np.random.default_rng(1)
    store.create_session("a1", "", "simulated", CONFIG)
    c1, c2, c3 = _chunk(rng, 100), _chunk(rng, 50, 0.01), _chunk(rng, 7, 0.015)
    assert store.append_traces("a1", [("grip", c1), ("grip", c2)]) == 150
    assert store.append_traces("a1", [("excitation", c3), ("excitation", _chunk(rng, 0))]) == 7
    traces = store.read_traces("a1")
    for f in TRACE_FIELDS:
        assert traces[f].dtype == np.float64
        np.testing.assert_array_equal(traces[f], np.concatenate([c1[f], c2[f], c3[f]]))
    assert list(traces["phase"]) == ["grip"] * 150 + ["excitation"] * 7
    assert store.get_session("a1")["samples"] == 157


def test_empty_traces(store):
    store.create_session("a1", "", "simulated", CONFIG)
    traces = store.read_traces("a1")
    assert all(len(traces[f]) == 0 for f in (*TRACE_FIELDS, "phase"))


def test_unfinished_sessions_are_interrupted_on_reopen_and_keep_their_data(tmp_path):
    path = tmp_path / "db.sqlite3"
    rng = np.random.default_rng(2)
    first = Store(path)
    for sid in ("done", "run", "wait"):
        first.create_session(sid, sid, "simulated", CONFIG)
    first.set_status("done", "completed", result={"x": 1.0})
    first.set_status("run", "running")
    chunk = _chunk(rng, 30)
    first.append_traces("run", [("grip", chunk)])
    # no close(): the process dies here, and the OS releases its lock on the database
    first._unlock()
    second = Store(path)
    try:
        assert sorted(second.recovered) == ["run", "wait"]
        assert second.get_session("done")["status"] == "completed"
        assert second.get_session("done")["result"] == {"x": 1.0}
        for sid in ("run", "wait"):
            row = second.get_session(sid)
            assert row["status"] == "interrupted" and row["finished_at"] is not None
            assert "server stopped" in row["error"]
            assert second.history(sid)[-1]["status"] == "interrupted"
        np.testing.assert_array_equal(second.read_traces("run")["theta4"], chunk["theta4"])
    finally:
        first.close()
        second.close()


def test_delete_removes_history_and_traces(store):
    store.create_session("a1", "", "simulated", CONFIG)
    store.append_traces("a1", [("grip", _chunk(np.random.default_rng(3), 10))])
    assert store.delete_session("a1") is True
    assert store.get_session("a1") is None and store.history("a1") == []
    assert len(store.read_traces("a1")["t"]) == 0
    assert store.delete_session("a1") is False


def test_writers_on_several_threads(store):
    store.create_session("a1", "", "simulated", CONFIG)
    store.create_session("b2", "", "simulated", CONFIG)
    rng = np.random.default_rng(4)
    chunks = [_chunk(rng, 20) for _ in range(20)]

    def write(sid):
        for c in chunks:
            store.append_traces(sid, [("excitation", c)])

    threads = [threading.Thread(target=write, args=(sid,)) for sid in ("a1", "b2")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for sid in ("a1", "b2"):
        np.testing.assert_array_equal(store.read_traces(sid)["v2"],
                                      np.concatenate([c["v2"] for c in chunks]))


def test_non_finite_result_is_refused_not_stored_as_invalid_json(store):
    store.create_session("a1", "", "simulated", CONFIG)
    with pytest.raises(ValueError):
        store.set_status("a1", "completed", result={"std": float("inf")})
    assert store.get_session("a1")["status"] == "queued"


def test_schema_version_recorded_and_newer_store_refused(tmp_path):
    from server.store import SCHEMA_VERSION

    path = tmp_path / "db.sqlite3"
    Store(path).close()
    conn = sqlite3.connect(path)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    conn.execute(f"PRAGMA user_version={SCHEMA_VERSION + 1}")
    conn.commit()
    conn.close()
    with pytest.raises(RuntimeError, match="newer version"):
        Store(path)


def test_a_second_store_on_the_same_database_is_refused(tmp_path):
    path = tmp_path / "db.sqlite3"
    first = Store(path)
    try:
        with pytest.raises(RuntimeError, match="in use by another server process"):
            Store(path)
        first.create_session("kept", "kept", "simulated", CONFIG)
    finally:
        first.close()
    again = Store(path)  # closed: free again, and nothing was lost
    try:
        assert again.get_session("kept")["name"] == "kept"
    finally:
        again.close()
