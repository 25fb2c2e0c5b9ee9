"""The session store: SQLite (stdlib ``sqlite3``) in WAL mode with incremental vacuum.

Tables:

- ``sessions``: one row per measurement (status, phase, progress, timestamps, the full
  configuration as JSON with the seed and the software version, error, result JSON);
- ``status_history``: every status or phase change, time-stamped;
- ``trace_blocks``: the raw samples, appended while the session runs, one row per block of at
  most :data:`MAX_BLOCK` consecutive samples of one phase, the six traces in one compressed
  blob (:mod:`server.trace_codec`: the time as first index and sample period when it is the
  device's clock; bit-exact).

Every write commits before it returns, so what the API acknowledged survives a crash; a
session found ``running`` or ``queued`` when the store opens was cut short by a stopped
server and is marked ``interrupted`` (its traces up to the last flush are kept).
Each thread gets its own connection (WAL lets readers run beside the writer).

Space: the database uses ``auto_vacuum=INCREMENTAL``; deleting a session removes its traces
in short transactions (running sessions keep writing meanwhile), then returns the freed pages
to the file system (``PRAGMA incremental_vacuum`` and a WAL checkpoint), so the file shrinks.
A database of schema 1 (one float64 blob per trace and chunk, no incremental vacuum) is
migrated when it opens: its traces re-encoded session by session, then one ``VACUUM`` when
the disk has room for it.

Disk full: a write that finds the disk (or the database's page limit) full raises
:class:`StoreFull` with a plain message, the transaction rolled back; :meth:`Store.disk_status`
tells the health probe.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import sqlite3
import tempfile
import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np

from instrument.device import TRACE_FIELDS
from instrument.results import TERMINAL_STATUSES

from . import trace_codec

__all__ = [
    "Store",
    "StoreFull",
    "SessionRow",
    "TraceSummary",
    "utcnow",
    "is_disk_full",
    "FINISHED",
    "ACTIVE",
    "SCHEMA_VERSION",
    "MAX_BLOCK",
    "CalibrationRow",
]

CalibrationRow = dict[str, Any]

log = logging.getLogger(__name__)

FINISHED = tuple(sorted(TERMINAL_STATUSES))  # the words of instrument.results
ACTIVE = ("queued", "running")
_DTYPE = np.dtype("<f8")
BUSY_TIMEOUT_MS = 10_000  # a writer waits this long for another one
SCHEMA_VERSION = 2  # PRAGMA user_version of the tables below (1: trace_chunks, float64 blobs)
MAX_BLOCK = 65_536  # samples per stored block at most (6.5 s at 10 kHz; ~1 MB decoded)
DELETE_BATCH = 64  # blocks removed per transaction when a session is deleted
VACUUM_STEP = 2048  # pages returned to the file system per incremental_vacuum (8 MB)
READ_BATCH = 8  # blocks fetched per query when traces are read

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
CREATE TABLE IF NOT EXISTS trace_blocks (
    session_id TEXT NOT NULL,
    seq INTEGER NOT NULL,
    phase TEXT NOT NULL,
    n INTEGER NOT NULL,
    t_index0 INTEGER,
    t_step REAL,
    data BLOB NOT NULL,
    PRIMARY KEY (session_id, seq)
);
CREATE TABLE IF NOT EXISTS calibrations (
    id TEXT PRIMARY KEY,
    device TEXT NOT NULL,
    version INTEGER NOT NULL,
    status TEXT NOT NULL,
    created_at TEXT NOT NULL,
    finished_at TEXT,
    config TEXT NOT NULL,
    error TEXT,
    result TEXT,
    flagged INTEGER NOT NULL DEFAULT 0,
    UNIQUE (device, version)
);
"""  # calibrations: the self-calibrations of each device, numbered per device (a store of an
# older version gains the table when it opens). trace_blocks has no foreign key: a deleted session's blocks go in batches (short write
# locks) before its row; any left without a session are removed when the store opens.

_SCHEMA_1_TRACES = "trace_chunks"  # schema 1's table: (session_id, seq, phase, n, t .. v4)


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


def is_disk_full(exc: BaseException) -> bool:
    """True if ``exc`` says the disk (or the database's page limit) is full.

    SQLite reports both as ``SQLITE_FULL`` ("database or disk is full"); the operating system
    as ``ENOSPC`` (no space left) or ``EDQUOT`` (quota exceeded).
    """
    if isinstance(exc, StoreFull):
        return True
    if isinstance(exc, sqlite3.Error):
        code = getattr(exc, "sqlite_errorcode", None)
        return code == sqlite3.SQLITE_FULL or "database or disk is full" in str(exc)
    if isinstance(exc, OSError):
        return exc.errno in (errno.ENOSPC, errno.EDQUOT)
    return False


class StoreFull(RuntimeError):
    """A write found the disk holding the store full; nothing of it was stored."""


@dataclass(frozen=True)
class TraceSummary:
    """What a session's stored traces hold, up to a fixed block (a snapshot for exports).

    ``samples``: samples in blocks ``0 .. last_seq``; ``last_seq``: the last block's number
    (-1 when none); ``phases``: the phase names in order of first appearance.
    """

    samples: int
    last_seq: int
    phases: tuple[str, ...]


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
        self._reclaiming = threading.Lock()
        self._closed = False
        self._full_error: str | None = None
        self._lock_file = _lock_exclusively(self.path)
        try:
            self._open()
        except BaseException:
            self.close()
            raise

    def _open(self) -> None:
        conn = self._conn()
        version = conn.execute("PRAGMA user_version").fetchone()[0]
        if version > SCHEMA_VERSION:
            raise RuntimeError(
                f"{self.path} was written by a newer version of the software "
                f"(store schema {version}, this one reads {SCHEMA_VERSION})"
            )
        tables = self._tables()
        if "sessions" not in tables:  # a new database: set before the first table exists
            conn.execute("PRAGMA auto_vacuum=INCREMENTAL")
        with conn:
            conn.executescript(_SCHEMA)
            conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
        if _SCHEMA_1_TRACES in tables:
            self._migrate_schema_1()
        if conn.execute("PRAGMA auto_vacuum").fetchone()[0] != 2:  # 2: incremental
            self._enable_incremental_vacuum()
        self._remove_orphan_blocks()
        self._remove_scratch_files()
        self.recovered = self._mark_interrupted()
        self.interrupt_calibrations()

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
        return _Transaction(self._conn(), self)

    def _tables(self) -> set[str]:
        rows = self._conn().execute("SELECT name FROM sqlite_master WHERE type='table'")
        return {r[0] for r in rows}

    def _full(self, exc: BaseException) -> StoreFull:
        """Remember that the disk is full; the plain error to raise."""
        self._full_error = str(exc)
        return StoreFull(
            f"the disk is full: the session store {self.path.name} could not write ({exc}); "
            "free space on its disk or delete sessions"
        )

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

    def disk_status(self, min_free_bytes: int = 0) -> tuple[bool, str]:
        """Whether the store can keep writing, and why not.

        Parameters
        ----------
        min_free_bytes : int
            Free space [bytes] the store's file system must keep; less counts as full.

        Returns
        -------
        (bool, str)
            ``(True, "")``, or ``(False, detail)`` when the last write of traces found the
            disk full (until one succeeds or a deletion frees space) or the free space is
            below ``min_free_bytes``.
        """
        try:
            free: int | None = shutil.disk_usage(self.path.parent).free
        except OSError:
            free = None
        room = "" if free is None else f" ({free / 1e6:.1f} MB free)"
        if self._full_error is not None:
            return False, (f"the disk holding the session store is full{room}: sessions cannot "
                           "record their traces; delete sessions or free space on that disk")
        if free is not None and free < min_free_bytes:
            return False, (f"the disk holding the session store is nearly full{room}, below the "
                           f"{min_free_bytes / 1e6:.1f} MB it keeps free; delete sessions or "
                           "free space on that disk")
        return True, ""

    def file_size(self) -> int:
        """Bytes on disk of the database with its WAL file."""
        total = 0
        for suffix in ("", "-wal"):
            try:
                total += os.path.getsize(f"{self.path}{suffix}")
            except OSError:
                pass
        return total

    def scratch_file(self, suffix: str = "") -> Path:
        """A new empty file beside the database for a temporary product (an export).

        The caller removes it; any left by a crash are removed when the store next opens.
        """
        fd, name = tempfile.mkstemp(prefix=f"{self.path.name}.tmp-", suffix=suffix,
                                    dir=self.path.parent)
        os.close(fd)
        return Path(name)

    def _remove_scratch_files(self) -> None:
        for stale in self.path.parent.glob(f"{self.path.name}.tmp-*"):
            try:
                stale.unlink()
            except OSError:
                log.warning("could not remove the stale temporary file %s", stale)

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

    # -- schema migration ----------------------------------------------------------------
    def _migrate_schema_1(self) -> None:
        """Re-encode schema 1's per-trace float64 blobs as compact blocks, then drop them."""
        conn = self._conn()
        started = time.monotonic()
        sessions = [r[0] for r in conn.execute(
            f"SELECT DISTINCT session_id FROM {_SCHEMA_1_TRACES}")]
        for sid in sessions:
            while True:
                with self._tx() as tx:
                    rows = tx.execute(
                        f"SELECT seq, phase, t, theta2, theta4, tau2, v2, v4 FROM "
                        f"{_SCHEMA_1_TRACES} WHERE session_id=? ORDER BY seq LIMIT ?",
                        (sid, DELETE_BATCH),
                    ).fetchall()
                    if not rows:
                        break
                    seq = self._last_seq(tx, sid)
                    for row in rows:
                        arrays = {f: np.frombuffer(row[2 + i], dtype=_DTYPE)
                                  for i, f in enumerate(TRACE_FIELDS)}
                        seq, _ = self._insert_blocks(tx, sid, seq, row[1], arrays)
                    tx.execute(f"DELETE FROM {_SCHEMA_1_TRACES} WHERE session_id=? AND seq<=?",
                               (sid, rows[-1][0]))
        with self._tx() as tx:
            tx.execute(f"DROP TABLE {_SCHEMA_1_TRACES}")
        log.info("store %s: traces of %d session(s) re-encoded in %.1f s", self.path,
                 len(sessions), time.monotonic() - started)

    def _enable_incremental_vacuum(self) -> None:
        """Switch an older database to incremental vacuum (one VACUUM) if the disk has room."""
        conn = self._conn()
        size = self.file_size()
        free = shutil.disk_usage(self.path.parent).free
        if free < 2 * size + 16 * 2**20:  # VACUUM writes a copy through the WAL
            log.warning("store %s: %.0f MB free, too little to compact %.0f MB; deleted "
                        "sessions' space is reused but not returned", self.path, free / 1e6,
                        size / 1e6)
            return
        started = time.monotonic()
        conn.execute("PRAGMA auto_vacuum=INCREMENTAL")
        conn.execute("VACUUM")
        conn.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchall()
        log.info("store %s compacted from %.1f MB to %.1f MB in %.1f s", self.path, size / 1e6,
                 self.file_size() / 1e6, time.monotonic() - started)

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

    # -- calibrations ----------------------------------------------------------------------
    def create_calibration(self, calibration_id: str, device: str,
                           config: Mapping[str, Any]) -> CalibrationRow:
        """Insert a ``running`` calibration of ``device`` with the next version; its row."""
        with self._tx() as conn:
            last = conn.execute("SELECT MAX(version) FROM calibrations WHERE device=?",
                                (device,)).fetchone()[0]
            conn.execute(
                "INSERT INTO calibrations (id, device, version, status, created_at, config) "
                "VALUES (?, ?, ?, 'running', ?, ?)",
                (calibration_id, device, (last or 0) + 1, utcnow(),
                 json.dumps(config, allow_nan=False)),
            )
        row = self.get_calibration(calibration_id)
        assert row is not None
        return row

    def finish_calibration(self, calibration_id: str, status: str, *, error: str | None = None,
                           result: Mapping[str, Any] | None = None, flagged: bool = False) -> None:
        """Record a calibration's end (``completed`` with its result, or ``failed``)."""
        with self._tx() as conn:
            conn.execute(
                "UPDATE calibrations SET status=?, finished_at=?, error=?, result=?, flagged=? "
                "WHERE id=?",
                (status, utcnow(), error,
                 None if result is None else json.dumps(result, allow_nan=False),
                 int(flagged), calibration_id),
            )

    def get_calibration(self, calibration_id: str) -> CalibrationRow | None:
        """The calibration's row (config and result decoded), or None."""
        row = self._conn().execute("SELECT * FROM calibrations WHERE id=?",
                                   (calibration_id,)).fetchone()
        return None if row is None else _decode_calibration(row)

    def list_calibrations(self, device: str | None = None, limit: int = 50, offset: int = 0
                          ) -> tuple[list[CalibrationRow], int]:
        """A page of calibrations (of ``device``, or all), newest first, and the total count."""
        where, args = ("WHERE device=?", (device,)) if device is not None else ("", ())
        conn = self._conn()
        rows = conn.execute(
            f"SELECT * FROM calibrations {where} ORDER BY created_at DESC, rowid DESC "
            "LIMIT ? OFFSET ?", (*args, limit, offset)).fetchall()
        total = conn.execute(f"SELECT COUNT(*) FROM calibrations {where}", args).fetchone()[0]
        return [_decode_calibration(r) for r in rows], total

    def latest_calibration(self, device: str) -> CalibrationRow | None:
        """The completed calibration of ``device`` with the highest version, or None."""
        row = self._conn().execute(
            "SELECT * FROM calibrations WHERE device=? AND status='completed' "
            "ORDER BY version DESC LIMIT 1", (device,)).fetchone()
        return None if row is None else _decode_calibration(row)

    def interrupt_calibrations(self) -> int:
        """Mark calibrations left ``running`` by a stopped server ``interrupted``; how many."""
        with self._tx() as conn:
            cur = conn.execute(
                "UPDATE calibrations SET status='interrupted', finished_at=?, "
                "error='the server stopped during the calibration' WHERE status='running'",
                (utcnow(),))
        return cur.rowcount

    def history(self, session_id: str) -> list[dict[str, Any]]:
        """The session's status changes, oldest first."""
        rows = self._conn().execute(
            "SELECT at, status, phase, progress, message FROM status_history "
            "WHERE session_id=? ORDER BY id",
            (session_id,),
        ).fetchall()
        return [dict(r) for r in rows]

    def delete_session(self, session_id: str) -> bool:
        """Remove a session, its history and its traces, and return the space; False if absent.

        Its traces go first, newest blocks first, in batches of :data:`DELETE_BATCH` blocks
        (other sessions' writes interleave); then its row and history in one transaction;
        then the freed pages are returned to the file system. Raises :class:`StoreFull` if
        the disk is too full for the deletion to be written: the session is then still
        there, possibly with only the first part of its traces, and deleting it again
        (after freeing some space) finishes the job. On a full disk the WAL file is
        checkpointed and truncated first, which often frees enough room for the deletion.
        """
        if self.get_session(session_id) is None:
            return False
        try:
            self._delete(session_id)
        except StoreFull:  # the WAL file's space may be all the disk has left: give it back
            self._truncate_wal()
            self._delete(session_id)
        self.reclaim()
        return True

    def _truncate_wal(self) -> None:
        try:
            self._conn().execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchall()
        except sqlite3.Error:
            log.exception("checkpointing the WAL of %s failed", self.path)

    def _delete(self, session_id: str) -> None:
        self._remove_blocks(session_id)
        with self._tx() as conn:
            conn.execute("DELETE FROM status_history WHERE session_id=?", (session_id,))
            conn.execute("DELETE FROM sessions WHERE id=?", (session_id,))

    def prune(
        self,
        *,
        older_than: timedelta | None = None,
        max_samples: int | None = None,
        now: datetime | None = None,
    ) -> list[str]:
        """Delete finished sessions by the retention rules; return their ids, oldest first.

        Parameters
        ----------
        older_than : timedelta, optional
            Finished sessions that ended (or, never started, were created) longer ago go.
        max_samples : int, optional
            Then the oldest finished sessions go until all sessions together hold at most
            this many samples (running and queued ones count but are never deleted).
        now : datetime, optional
            The present (UTC); the clock by default.
        """
        conn = self._conn()
        marks = ",".join("?" * len(FINISHED))
        rows = conn.execute(
            f"SELECT id, COALESCE(finished_at, created_at), samples FROM sessions "
            f"WHERE status IN ({marks})", FINISHED,
        ).fetchall()
        finished = sorted((datetime.fromisoformat(r[1]), r[0], r[2]) for r in rows)
        doomed: list[str] = []
        if older_than is not None:
            cutoff = (now or datetime.now(UTC)) - older_than
            doomed = [sid for at, sid, _ in finished if at < cutoff]
        if max_samples is not None:
            total = conn.execute("SELECT COALESCE(SUM(samples), 0) FROM sessions").fetchone()[0]
            total -= sum(n for _, sid, n in finished if sid in set(doomed))
            for _, sid, n in finished:
                if total <= max_samples:
                    break
                if sid not in doomed:
                    doomed.append(sid)
                    total -= n
        for sid in doomed:
            self._delete(sid)
        if doomed:
            self.reclaim()
        return doomed

    def _remove_blocks(self, session_id: str) -> None:
        while True:
            with self._tx() as conn:
                cur = conn.execute(  # newest first: what a cut-short deletion leaves is a prefix
                    "DELETE FROM trace_blocks WHERE rowid IN (SELECT rowid FROM trace_blocks "
                    "WHERE session_id=? ORDER BY seq DESC LIMIT ?)", (session_id, DELETE_BATCH),
                )
            if cur.rowcount == 0:
                return

    def _remove_orphan_blocks(self) -> None:
        """Blocks of sessions that no longer exist (a crash during a deletion)."""
        orphans = [r[0] for r in self._conn().execute(
            "SELECT DISTINCT session_id FROM trace_blocks "
            "WHERE session_id NOT IN (SELECT id FROM sessions)")]
        for sid in orphans:
            self._remove_blocks(sid)
        if orphans:
            self.reclaim()

    def reclaim(self) -> None:
        """Return the database's free pages to the file system and truncate the WAL file.

        ``PRAGMA incremental_vacuum`` in steps of :data:`VACUUM_STEP` pages (short write
        locks), then a ``TRUNCATE`` checkpoint (it gives up quietly while readers hold old
        pages; the next one finishes the job).
        """
        with self._reclaiming:
            conn = self._conn()
            try:
                if conn.execute("PRAGMA auto_vacuum").fetchone()[0] == 2:
                    free = conn.execute("PRAGMA freelist_count").fetchone()[0]
                    while free > 0:
                        # executescript steps the pragma to its end (execute frees one page)
                        conn.executescript(f"PRAGMA incremental_vacuum({VACUUM_STEP});")
                        left = conn.execute("PRAGMA freelist_count").fetchone()[0]
                        if left >= free:
                            break
                        free = left
                conn.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchall()
            except sqlite3.Error as exc:
                if is_disk_full(exc):
                    raise self._full(exc) from exc
                raise
            self._full_error = None  # space was freed: let the next write try again

    # -- traces --------------------------------------------------------------------------
    @staticmethod
    def _last_seq(conn: sqlite3.Connection, session_id: str) -> int:
        return conn.execute(
            "SELECT COALESCE(MAX(seq), -1) FROM trace_blocks WHERE session_id=?", (session_id,)
        ).fetchone()[0]

    @staticmethod
    def _insert_blocks(conn: sqlite3.Connection, session_id: str, seq: int, phase: str,
                       arrays: Mapping[str, np.ndarray]) -> tuple[int, int]:
        """Insert one chunk as blocks of at most MAX_BLOCK samples; (last seq, samples)."""
        n = len(arrays["t"])
        for start in range(0, n, MAX_BLOCK):
            part = {f: arrays[f][start:start + MAX_BLOCK] for f in TRACE_FIELDS}
            block = trace_codec.encode(part)
            seq += 1
            conn.execute(
                "INSERT INTO trace_blocks (session_id, seq, phase, n, t_index0, t_step, data) "
                "VALUES (?, ?, ?, ?, ?, ?, ?)",
                (session_id, seq, phase, block.n, block.t_index0, block.t_step, block.data),
            )
        return seq, n

    def append_traces(
        self, session_id: str, chunks: list[tuple[str, Mapping[str, np.ndarray]]]
    ) -> int:
        """Append chunks ``(phase, {field: array})`` in one transaction; return samples added.

        Raises :class:`StoreFull` (nothing of the chunks stored) when the disk is full.
        """
        for _, arrays in chunks:
            lengths = {len(arrays[f]) for f in TRACE_FIELDS}
            if len(lengths) != 1:
                raise ValueError(f"the traces of one chunk differ in length: {sorted(lengths)}")
        added = 0
        with self._tx() as conn:
            seq = self._last_seq(conn, session_id)
            for phase, arrays in chunks:
                if len(arrays["t"]) == 0:
                    continue
                seq, n = self._insert_blocks(conn, session_id, seq, phase, arrays)
                added += n
            if added:
                conn.execute(
                    "UPDATE sessions SET samples=samples+? WHERE id=?", (added, session_id)
                )
        self._full_error = None
        return added

    def trace_summary(self, session_id: str) -> TraceSummary:
        """The session's stored samples so far, as a snapshot for :meth:`iter_trace_chunks`."""
        conn = self._conn()
        last = self._last_seq(conn, session_id)
        samples = conn.execute(
            "SELECT COALESCE(SUM(n), 0) FROM trace_blocks WHERE session_id=? AND seq<=?",
            (session_id, last),
        ).fetchone()[0]
        phases = tuple(r[0] for r in conn.execute(
            "SELECT phase, MIN(seq) AS first FROM trace_blocks WHERE session_id=? AND seq<=? "
            "GROUP BY phase ORDER BY first", (session_id, last)))
        return TraceSummary(int(samples), int(last), phases)

    def iter_trace_chunks(
        self, session_id: str, last_seq: int | None = None
    ) -> Iterator[tuple[str, dict[str, np.ndarray]]]:
        """The session's blocks in order, as ``(phase, {field: float64 array})``.

        Parameters
        ----------
        session_id : str
        last_seq : int, optional
            Stop after this block (a :class:`TraceSummary`'s ``last_seq``); all by default.

        Blocks are fetched :data:`READ_BATCH` at a time by separate queries on the calling
        thread's connection, so the iterator may be advanced from any thread (as a streamed
        HTTP response does) and holds at most a few blocks in memory.
        """
        after = -1
        upto = 2**62 if last_seq is None else last_seq
        while True:
            rows = self._conn().execute(
                "SELECT seq, phase, n, t_index0, t_step, data FROM trace_blocks "
                "WHERE session_id=? AND seq>? AND seq<=? ORDER BY seq LIMIT ?",
                (session_id, after, upto, READ_BATCH),
            ).fetchall()
            if not rows:
                return
            for row in rows:
                after = row[0]
                yield row[1], trace_codec.decode(
                    trace_codec.EncodedBlock(row[2], row[3], row[4], row[5]))

    def read_traces(self, session_id: str) -> dict[str, np.ndarray]:
        """Every stored sample: float64 arrays ``t, theta2, theta4, tau2, v2, v4`` and ``phase``.

        All in memory: for plots and small sessions; exports stream with
        :meth:`iter_trace_chunks` instead.
        """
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
    """``with`` block running BEGIN IMMEDIATE ... COMMIT (ROLLBACK on error).

    SQLite rolls a transaction back by itself when a write finds the disk full; the ROLLBACK
    is then skipped (it would fail with "no transaction is active" and hide the real error),
    and the error becomes :class:`StoreFull`.
    """

    def __init__(self, conn: sqlite3.Connection, store: Store):
        self.conn, self.store = conn, store

    def __enter__(self) -> sqlite3.Connection:
        self.conn.execute("BEGIN IMMEDIATE")
        return self.conn

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            try:
                self.conn.execute("COMMIT")
            except sqlite3.Error as err:
                self._rollback()
                if is_disk_full(err):
                    raise self.store._full(err) from err
                raise
            return
        self._rollback()
        if is_disk_full(exc) and not isinstance(exc, StoreFull):
            raise self.store._full(exc) from exc

    def _rollback(self) -> None:
        if self.conn.in_transaction:
            try:
                self.conn.execute("ROLLBACK")
            except sqlite3.Error:  # the original error is the one to report
                log.exception("rolling back a failed transaction failed")


def _decode_calibration(row: sqlite3.Row) -> CalibrationRow:
    out = _decode(row)
    out["flagged"] = bool(out["flagged"])
    return out


def _decode(row: sqlite3.Row) -> SessionRow:
    out = dict(row)
    out["config"] = json.loads(out["config"]) if out["config"] else {}
    out["result"] = json.loads(out["result"]) if out["result"] else None
    return out
