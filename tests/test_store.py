"""The SQLite session store: WAL, commits, traces, history, recovery after a crash."""

import sqlite3
import threading

import numpy as np
import pytest

from instrument.device import TRACE_FIELDS
from server.store import Store, StoreFull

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


# -- compact storage, space reclaimed, schema 1 migrated, disk full, retention ---------------


def _recorded(n, n0=0, rate=10_000.0, seed=5):
    """Traces as the device records them: t = (n0 + k) / rate, noisy angles, held drives."""
    rng = np.random.default_rng(seed)
    h = 1.0 / rate
    t = (n0 + np.arange(n)) * h
    return {
        "t": t,
        "theta2": -6.2e-3 + 1e-6 * rng.standard_normal(n),
        "theta4": -4.3e-4 + 1e-6 * rng.standard_normal(n),
        "tau2": -2e-9 * (1 + 0.2 * np.sin(30 * t)),
        "v2": np.full(n, 24.4),
        "v4": np.zeros(n),
    }


def _db_bytes(store):
    store.reclaim()
    return store.file_size()


def test_traces_are_stored_compactly(store):
    """A minute at 10 kHz takes well under half its 28.8 MB of float64 (schema 1: all of it)."""
    store.create_session("a1", "", "simulated", CONFIG)
    n = 600_000
    chunks = [_recorded(2_500, n0=i, seed=i) for i in range(0, n, 2_500)]
    for chunk in chunks:  # 0.25 s flushes, as a real-time session writes them
        store.append_traces("a1", [("excitation", chunk)])
    raw = n * 6 * 8
    assert _db_bytes(store) < 0.5 * raw
    traces = store.read_traces("a1")
    for f in TRACE_FIELDS:
        assert traces[f].tobytes() == np.concatenate([c[f] for c in chunks]).tobytes()


def test_round_trip_is_bit_exact_for_odd_values(store):
    store.create_session("a1", "", "simulated", CONFIG)
    odd = np.array([0.0, -0.0, np.nan, np.inf, -np.inf, 5e-324, 1.7976931348623157e308])
    weird_nan = np.frombuffer(np.uint64(0x7FF8_0000_DEAD_BEEF).tobytes(), "<f8")
    chunks = [
        ("grip", {f: odd.copy() for f in TRACE_FIELDS}),  # t not a clock: stored as is
        ("grip", {**_recorded(1, n0=9), "theta2": weird_nan}),  # a single sample
        ("stiffness", _recorded(70_000, n0=10)),  # more than one block
        ("stiffness", {**_recorded(3, n0=70_010), "t": np.array([7.001, 7.0011, 7.00125])}),
    ]
    store.append_traces("a1", chunks)
    traces = store.read_traces("a1")
    for f in TRACE_FIELDS:
        expected = np.concatenate([c[f] for _, c in chunks])
        assert traces[f].view("<u8").tolist() == expected.view("<u8").tolist(), f
    assert list(traces["phase"]) == ["grip"] * 8 + ["stiffness"] * 70_003
    assert store.trace_summary("a1").samples == 70_011


def test_deleting_a_session_returns_its_space_to_the_file_system(store):
    store.create_session("keep", "", "simulated", CONFIG)
    store.create_session("big", "", "simulated", CONFIG)
    store.append_traces("keep", [("grip", _recorded(10_000))])
    small = _db_bytes(store)
    for i in range(0, 400_000, 20_000):
        store.append_traces("big", [("grip", _chunk(np.random.default_rng(i), 20_000))])
    big = _db_bytes(store)
    assert big > small + 10e6  # 400k samples of noise: 19 MB of float64, ~15 stored
    assert store.delete_session("big")
    assert store.file_size() < small + 1e6  # shrunk back (schema 1: it never did)
    assert store.trace_summary("big").samples == 0
    np.testing.assert_array_equal(store.read_traces("keep")["t"], _recorded(10_000)["t"])


def test_blocks_left_by_an_interrupted_deletion_are_removed_on_open(tmp_path):
    path = tmp_path / "db.sqlite3"
    first = Store(path)
    first.create_session("a1", "", "simulated", CONFIG)
    first.append_traces("a1", [("grip", _recorded(1_000))])
    with first._tx() as conn:  # the row went, then the process died before the blocks did
        conn.execute("DELETE FROM sessions WHERE id='a1'")
    first.close()
    again = Store(path)
    try:
        left = again._conn().execute("SELECT COUNT(*) FROM trace_blocks").fetchone()[0]
        assert left == 0
    finally:
        again.close()


_SCHEMA_1 = """
CREATE TABLE sessions (id TEXT PRIMARY KEY, name TEXT NOT NULL, backend TEXT NOT NULL,
    status TEXT NOT NULL, phase TEXT, progress REAL NOT NULL DEFAULT 0, created_at TEXT NOT NULL,
    started_at TEXT, finished_at TEXT, config TEXT NOT NULL, error TEXT, result TEXT,
    samples INTEGER NOT NULL DEFAULT 0);
CREATE INDEX sessions_created ON sessions (created_at);
CREATE TABLE status_history (id INTEGER PRIMARY KEY AUTOINCREMENT,
    session_id TEXT NOT NULL REFERENCES sessions (id) ON DELETE CASCADE, at TEXT NOT NULL,
    status TEXT NOT NULL, phase TEXT, progress REAL, message TEXT);
CREATE TABLE trace_chunks (session_id TEXT NOT NULL REFERENCES sessions (id) ON DELETE CASCADE,
    seq INTEGER NOT NULL, phase TEXT NOT NULL, n INTEGER NOT NULL,
    t BLOB NOT NULL, theta2 BLOB NOT NULL, theta4 BLOB NOT NULL,
    tau2 BLOB NOT NULL, v2 BLOB NOT NULL, v4 BLOB NOT NULL, PRIMARY KEY (session_id, seq));
PRAGMA user_version=1;
"""


def test_a_schema_1_database_is_migrated_exactly_and_compacted(tmp_path):
    path = tmp_path / "old.sqlite3"
    conn = sqlite3.connect(path)
    conn.executescript(_SCHEMA_1)
    rng = np.random.default_rng(8)
    chunks = {"s1": [("grip", _recorded(3_000)), ("excitation", _chunk(rng, 500, 0.3))],
              "s2": [("grip", _recorded(100_000, n0=7))]}
    for sid, parts in chunks.items():
        conn.execute("INSERT INTO sessions (id, name, backend, status, created_at, config, "
                     "samples) VALUES (?, '', 'simulated', 'completed', '2026-01-01T00:00:00+00:00',"
                     " '{}', ?)", (sid, sum(len(c["t"]) for _, c in parts)))
        for seq, (phase, c) in enumerate(parts):
            conn.execute("INSERT INTO trace_chunks VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                         (sid, seq, phase, len(c["t"]), *(c[f].tobytes() for f in TRACE_FIELDS)))
    conn.commit()
    conn.close()
    store = Store(path)
    try:
        conn = store._conn()
        assert conn.execute("PRAGMA user_version").fetchone()[0] == 2
        assert conn.execute("PRAGMA auto_vacuum").fetchone()[0] == 2  # incremental
        assert "trace_chunks" not in store._tables()
        for sid, parts in chunks.items():
            traces = store.read_traces(sid)
            for f in TRACE_FIELDS:
                assert traces[f].tobytes() == np.concatenate([c[f] for _, c in parts]).tobytes()
            assert list(traces["phase"]) == [p for p, c in parts for _ in range(len(c["t"]))]
        store.append_traces("s1", [("done", _recorded(5, n0=3_500))])  # numbering goes on
        assert store.read_traces("s1")["phase"][-1] == "done"
    finally:
        store.close()


def test_a_full_database_raises_store_full_and_keeps_what_it_had(store):
    """SQLite's own rollback on SQLITE_FULL once hid the error ("no transaction is active")."""
    store.create_session("a1", "", "simulated", CONFIG)
    store.append_traces("a1", [("grip", _recorded(1_000))])
    conn = store._conn()
    pages = conn.execute("PRAGMA page_count").fetchone()[0]
    conn.execute(f"PRAGMA max_page_count={pages + 8}")  # this connection's writes hit the limit
    assert store.disk_status() == (True, "")
    noise = _chunk(np.random.default_rng(9), 100_000)
    with pytest.raises(StoreFull, match="the disk is full") as caught:
        store.append_traces("a1", [("grip", noise)])
    assert "no transaction is active" not in str(caught.value)
    assert not conn.in_transaction
    ok, detail = store.disk_status()
    assert not ok and "full" in detail
    assert store.get_session("a1")["samples"] == 1_000  # the failed write left nothing behind
    np.testing.assert_array_equal(store.read_traces("a1")["t"], _recorded(1_000)["t"])
    store.set_status("a1", "failed", error="the disk is full")  # a small write still fits
    conn.execute("PRAGMA max_page_count=1073741823")
    store.append_traces("a1", [("grip", _recorded(10, n0=1_000))])
    assert store.disk_status() == (True, "")


def test_disk_status_reports_low_free_space(store):
    ok, detail = store.disk_status(min_free_bytes=2**62)
    assert not ok and "nearly full" in detail and "MB free" in detail
    assert store.disk_status(min_free_bytes=0) == (True, "")


def test_prune_by_age_and_by_samples_keeps_running_sessions(store):
    from datetime import UTC, datetime, timedelta

    now = datetime(2026, 6, 1, tzinfo=UTC)
    for i, sid in enumerate(["old", "mid", "new", "live"]):
        store.create_session(sid, sid, "simulated", CONFIG)
        store.append_traces(sid, [("grip", _recorded(1_000))])
        when = (now - timedelta(days=30 - 10 * i)).isoformat()
        store._conn().execute("UPDATE sessions SET created_at=?, finished_at=?, status=? "
                              "WHERE id=?", (when, when, "running" if sid == "live"
                                             else "completed", sid))
    store._conn().execute("UPDATE sessions SET created_at=? WHERE id='live'",
                          ((now - timedelta(days=300)).isoformat(),))
    assert store.prune(older_than=timedelta(days=25), now=now) == ["old"]
    assert store.prune(max_samples=10_000, now=now) == []
    assert store.prune(max_samples=1_500, now=now) == ["mid", "new"]  # oldest first
    assert [r["id"] for r in store.list_sessions()[0]] == ["live"]  # running: never pruned
    assert store.prune(older_than=timedelta(0), max_samples=0, now=now) == []


def test_traces_can_be_read_block_by_block_from_several_threads(store):
    """A streamed response advances its iterator from whichever worker thread is free."""
    store.create_session("a1", "", "simulated", CONFIG)
    store.append_traces("a1", [("grip", _recorded(200_000))])
    summary = store.trace_summary("a1")
    store.append_traces("a1", [("grip", _recorded(10, n0=200_000))])  # after the snapshot
    blocks = store.iter_trace_chunks("a1", summary.last_seq)
    got = []
    while True:
        box = []
        worker = threading.Thread(target=lambda out: out.append(next(blocks, None)), args=(box,))
        worker.start()
        worker.join()
        if box[0] is None:
            break
        got.append(box[0][1]["t"])
    assert summary.samples == 200_000 and summary.phases == ("grip",)
    assert np.concatenate(got).tobytes() == _recorded(200_000)["t"].tobytes()
