"""The session store: SQLite (stdlib ``sqlite3``) in WAL mode.

Tables:

- ``sessions``: one row per measurement (status, phase, progress, timestamps, the full
  configuration as JSON with the seed and the software version, error, result JSON);
- ``status_history``: every status or phase change, time-stamped;
- ``trace_chunks``: the raw samples, appended while the session runs, one row per chunk of
  consecutive samples of one phase, each trace a little-endian float64 blob.

Every write commits before it returns, so what the API acknowledged survives a crash; a
session found ``running`` or ``queued`` when the store opens was cut short by a stopped
server and is marked ``interrupted`` (its traces up to the last flush are kept).
Each thread gets its own connection (WAL lets readers run beside the writer).
"""

from __future__ import annotations

import json
import sqlite3
import threading
from collections.abc import Iterator, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from instrument.device import TRACE_FIELDS
from instrument.results import TERMINAL_STATUSES

__all__ = ["Store", "SessionRow", "utcnow", "FINISHED", "ACTIVE", "SCHEMA_VERSION"]

FINISHED = tuple(sorted(TERMINAL_STATUSES))  # the words of instrument.results
ACTIVE = ("queued", "running")
_DTYPE = np.dtype("<f8")
BUSY_TIMEOUT_MS = 10_000  # a writer waits this long for another one
SCHEMA_VERSION = 1  # PRAGMA user_version of the tables below

SessionRow = dict[str, Any]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS sessions (
    id TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    backend TEXT NOT NULL,
    status TEXT NOT NULL,
    phase TEXT,
    progress REAL NOT NULL DEFAULT 0,
    created_at TEXT NOT NULL,
    started_at TEXT,
    finished_at TEXT,
    config TEXT NOT NULL,
    error TEXT,
    result TEXT,
    samples INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS sessions_created ON sessions (created_at);
CREATE TABLE IF NOT EXISTS status_history (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    session_id TEXT NOT NULL REFERENCES sessions (id) ON DELETE CASCADE,
    at TEXT NOT NULL,
    status TEXT NOT NULL,
    phase TEXT,
    progress REAL,
    message TEXT
);
CREATE INDEX IF NOT EXISTS history_session ON status_history (session_id);
CREATE TABLE IF NOT EXISTS trace_chunks (
    session_id TEXT NOT NULL REFERENCES sessions (id) ON DELETE CASCADE,
    seq INTEGER NOT NULL,
    phase TEXT NOT NULL,
    n INTEGER NOT NULL,
    t BLOB NOT NULL, theta2 BLOB NOT NULL, theta4 BLOB NOT NULL,
    tau2 BLOB NOT NULL, v2 BLOB NOT NULL, v4 BLOB NOT NULL,
    PRIMARY KEY (session_id, seq)
);
"""


def _lock_exclusively(path: Path):
    """Hold an exclusive lock on ``<database>.lock`` for the life of the store.

    Two server processes on one database would each mark the other's running sessions
    interrupted at start-up; the second one is refused instead. Without ``fcntl`` (Windows) no
    lock is taken.
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not on POSIX
        return None
    lock = open(path.with_name(path.name + ".lock"), "a")  # noqa: SIM115 - held until close()
    try:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        lock.close()
        raise RuntimeError(
            f"the session store {path} is in use by another server process: stop it, or "
            "give this one another database (--db)"
        ) from None
    return lock


def utcnow() -> str:
    """The current time, ISO 8601 in UTC with microseconds."""
    return datetime.now(UTC).isoformat()


class Store:
    """Sessions, their history and raw traces in one SQLite file.

    Parameters
    ----------
    path : str or Path
        The database file (created with its parent folder if missing).
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()
        self._connections: list[sqlite3.Connection] = []
        self._lock = threading.Lock()
        self._closed = False
        self._lock_file = _lock_exclusively(self.path)
        conn = self._conn()
        version = conn.execute("PRAGMA user_version").fetchone()[0]
        if version > SCHEMA_VERSION:
            raise RuntimeError(
                f"{self.path} was written by a newer version of the software "
                f"(store schema {version}, this one reads {SCHEMA_VERSION})"
            )
        with conn:
            conn.executescript(_SCHEMA)
            conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
        self.recovered = self._mark_interrupted()

    # -- connections ---------------------------------------------------------------------
    def _conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            if self._closed:
                raise RuntimeError("the store is closed")
            conn = sqlite3.connect(
                self.path, timeout=BUSY_TIMEOUT_MS / 1000, check_same_thread=False,
                isolation_level=None,
            )
            conn.row_factory = sqlite3.Row
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=FULL")
            conn.execute("PRAGMA foreign_keys=ON")
            conn.execute(f"PRAGMA busy_timeout={BUSY_TIMEOUT_MS}")
            self._local.conn = conn
            with self._lock:
                self._connections.append(conn)
        return conn

    def _tx(self):
        """A transaction on this thread's connection (BEGIN IMMEDIATE ... COMMIT)."""
        return _Transaction(self._conn())

    def journal_mode(self) -> str:
        """SQLite's journal mode of this store (``wal``)."""
        return self._conn().execute("PRAGMA journal_mode").fetchone()[0]

    def ping(self) -> bool:
        """True if the database answers."""
        try:
            self._conn().execute("SELECT 1 FROM sessions LIMIT 1").fetchall()
            return True
        except sqlite3.Error:
            return False

    def close(self) -> None:
        """Close every connection opened by this store."""
        with self._lock:
            self._closed = True
            for conn in self._connections:
                try:
                    conn.close()
                except sqlite3.Error:
                    pass
            self._connections.clear()
            self._unlock()
        self._local = threading.local()

    def _unlock(self) -> None:
        """Release the database's lock file (the OS does it when the process dies)."""
        if self._lock_file is not None:
            self._lock_file.close()
            self._lock_file = None

    # -- sessions ------------------------------------------------------------------------
    def _mark_interrupted(self) -> list[str]:
        now = utcnow()
        with self._tx() as conn:
            ids = [r[0] for r in conn.execute(
                "SELECT id FROM sessions WHERE status IN ('queued', 'running')"
            )]
            for sid in ids:
                conn.execute(
                    "UPDATE sessions SET status='interrupted', finished_at=?, "
                    "error=COALESCE(error, 'the server stopped during the session') WHERE id=?",
                    (now, sid),
                )
                conn.execute(
                    "INSERT INTO status_history (session_id, at, status, message) "
                    "VALUES (?, ?, 'interrupted', 'found unfinished when the server started')",
                    (sid, now),
                )
        return ids

    def create_session(
        self, session_id: str, name: str, backend: str, config: Mapping[str, Any]
    ) -> SessionRow:
        """Insert a ``queued`` session and commit; return its row."""
        now = utcnow()
        with self._tx() as conn:
            conn.execute(
                "INSERT INTO sessions (id, name, backend, status, progress, created_at, config) "
                "VALUES (?, ?, ?, 'queued', 0, ?, ?)",
                (session_id, name, backend, now, json.dumps(config, allow_nan=False)),
            )
            conn.execute(
                "INSERT INTO status_history (session_id, at, status) VALUES (?, ?, 'queued')",
                (session_id, now),
            )
        row = self.get_session(session_id)
        assert row is not None
        return row

    def set_status(
        self,
        session_id: str,
        status: str,
        *,
        phase: str | None = None,
        progress: float | None = None,
        error: str | None = None,
        result: Mapping[str, Any] | None = None,
        message: str = "",
    ) -> None:
        """Change a session's status (history row added); finished statuses set finished_at."""
        now = utcnow()
        sets, args = ["status=?"], [status]
        if status == "running":
            sets.append("started_at=COALESCE(started_at, ?)")
            args.append(now)
        if status in FINISHED:
            sets.append("finished_at=?")
            args.append(now)
        for column, value in (("phase", phase), ("progress", progress), ("error", error)):
            if value is not None:
                sets.append(f"{column}=?")
                args.append(value)
        if result is not None:
            sets.append("result=?")
            args.append(json.dumps(result, allow_nan=False))
        with self._tx() as conn:
            conn.execute(f"UPDATE sessions SET {', '.join(sets)} WHERE id=?", (*args, session_id))
            conn.execute(
                "INSERT INTO status_history (session_id, at, status, phase, progress, message) "
                "VALUES (?, ?, ?, ?, ?, ?)",
                (session_id, now, status, phase, progress, message or error),
            )

    def update_progress(
        self,
        session_id: str,
        *,
        phase: str | None,
        progress: float,
        result: Mapping[str, Any] | None = None,
        phase_changed: bool = False,
        message: str = "",
    ) -> None:
        """Record the live phase and progress (and a partial result); history on phase change."""
        now = utcnow()
        with self._tx() as conn:
            if result is None:
                conn.execute(
                    "UPDATE sessions SET phase=?, progress=? WHERE id=?",
                    (phase, progress, session_id),
                )
            else:
                conn.execute(
                    "UPDATE sessions SET phase=?, progress=?, result=? WHERE id=?",
                    (phase, progress, json.dumps(result, allow_nan=False), session_id),
                )
            if phase_changed:
                conn.execute(
                    "INSERT INTO status_history (session_id, at, status, phase, progress, message)"
                    " VALUES (?, ?, 'running', ?, ?, ?)",
                    (session_id, now, phase, progress, message),
                )

    def get_session(self, session_id: str) -> SessionRow | None:
        """The session's row as a dict (config and result decoded), or None."""
        row = self._conn().execute("SELECT * FROM sessions WHERE id=?", (session_id,)).fetchone()
        return None if row is None else _decode(row)

    def list_sessions(self, limit: int = 50, offset: int = 0) -> tuple[list[SessionRow], int]:
        """A page of sessions, newest first, and the total count."""
        conn = self._conn()
        rows = conn.execute(
            "SELECT * FROM sessions ORDER BY created_at DESC, rowid DESC LIMIT ? OFFSET ?",
            (limit, offset),
        ).fetchall()
        total = conn.execute("SELECT COUNT(*) FROM sessions").fetchone()[0]
        return [_decode(r) for r in rows], total

    def history(self, session_id: str) -> list[dict[str, Any]]:
        """The session's status changes, oldest first."""
        rows = self._conn().execute(
            "SELECT at, status, phase, progress, message FROM status_history "
            "WHERE session_id=? ORDER BY id",
            (session_id,),
        ).fetchall()
        return [dict(r) for r in rows]

    def delete_session(self, session_id: str) -> bool:
        """Remove a session, its history and its traces; False if it did not exist."""
        with self._tx() as conn:
            conn.execute("DELETE FROM trace_chunks WHERE session_id=?", (session_id,))
            conn.execute("DELETE FROM status_history WHERE session_id=?", (session_id,))
            cur = conn.execute("DELETE FROM sessions WHERE id=?", (session_id,))
        return cur.rowcount > 0

    # -- traces --------------------------------------------------------------------------
    def append_traces(
        self, session_id: str, chunks: list[tuple[str, Mapping[str, np.ndarray]]]
    ) -> int:
        """Append chunks ``(phase, {field: array})`` in one transaction; return samples added."""
        added = 0
        with self._tx() as conn:
            seq = conn.execute(
                "SELECT COALESCE(MAX(seq), -1) FROM trace_chunks WHERE session_id=?",
                (session_id,),
            ).fetchone()[0]
            for phase, arrays in chunks:
                n = len(arrays["t"])
                if n == 0:
                    continue
                seq += 1
                blobs = [np.ascontiguousarray(arrays[f], dtype=_DTYPE).tobytes() for f in TRACE_FIELDS]
                conn.execute(
                    "INSERT INTO trace_chunks (session_id, seq, phase, n, t, theta2, theta4, "
                    "tau2, v2, v4) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (session_id, seq, phase, n, *blobs),
                )
                added += n
            if added:
                conn.execute(
                    "UPDATE sessions SET samples=samples+? WHERE id=?", (added, session_id)
                )
        return added

    def iter_trace_chunks(self, session_id: str) -> Iterator[tuple[str, dict[str, np.ndarray]]]:
        """The session's chunks in order, as ``(phase, {field: float64 array})``."""
        cur = self._conn().execute(
            "SELECT phase, t, theta2, theta4, tau2, v2, v4 FROM trace_chunks "
            "WHERE session_id=? ORDER BY seq",
            (session_id,),
        )
        for row in cur:
            yield row[0], {f: np.frombuffer(row[i + 1], dtype=_DTYPE) for i, f in enumerate(TRACE_FIELDS)}

    def read_traces(self, session_id: str) -> dict[str, np.ndarray]:
        """Every stored sample: float64 arrays ``t, theta2, theta4, tau2, v2, v4`` and ``phase``."""
        phases: list[np.ndarray] = []
        parts: dict[str, list[np.ndarray]] = {f: [] for f in TRACE_FIELDS}
        for phase, arrays in self.iter_trace_chunks(session_id):
            for f in TRACE_FIELDS:
                parts[f].append(arrays[f])
            phases.append(np.full(len(arrays["t"]), phase, dtype=object))
        out = {f: (np.concatenate(p) if p else np.empty(0, _DTYPE)) for f, p in parts.items()}
        out["phase"] = np.concatenate(phases) if phases else np.empty(0, dtype=object)
        return out


class _Transaction:
    """``with`` block running BEGIN IMMEDIATE ... COMMIT (ROLLBACK on error)."""

    def __init__(self, conn: sqlite3.Connection):
        self.conn = conn

    def __enter__(self) -> sqlite3.Connection:
        self.conn.execute("BEGIN IMMEDIATE")
        return self.conn

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.conn.execute("COMMIT")
        else:
            self.conn.execute("ROLLBACK")


def _decode(row: sqlite3.Row) -> SessionRow:
    out = dict(row)
    out["config"] = json.loads(out["config"]) if out["config"] else {}
    out["result"] = json.loads(out["result"]) if out["result"] else None
    return out
