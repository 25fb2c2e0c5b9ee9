"""Campaigns in the session store: two tables beside the sessions, in the same SQLite file.

- ``campaigns``: one row per campaign (status as for sessions, the request and its plan as
  JSON, the counts of cells, the scheduler, timestamps, error);
- ``campaign_cells``: one row per cell (its axes' values, its session configuration, status
  ``pending`` / ``completed`` / ``failed``, the session result, its error, timings, the Cramér-Rao bounds of its design, how many
  times it was submitted (``submitted``) and how many times a worker started it (``runs``:
  a run lost with a killed server or worker counts), written as each cell finishes.

The tables are created when a :class:`CampaignStore` is opened on a :class:`~server.store.Store`
(``CREATE TABLE IF NOT EXISTS``: a database of an earlier version gains them, nothing else
changes). Every write is one committed transaction of the store (its disk-full handling
included): a cell acknowledged is a cell kept. A cell row is written once with its outcome
and never run again: resuming a campaign submits its ``pending`` cells only. A store of
the version before ``runs`` gains that column (0 for the cells it had).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from typing import Any

from ..store import Store, utcnow

__all__ = ["CampaignStore", "CampaignRow", "CELL_STATUSES", "UNFINISHED"]

CampaignRow = dict[str, Any]
CELL_STATUSES = ("pending", "completed", "failed")
UNFINISHED = ("queued", "running")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS campaigns (
    id TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    status TEXT NOT NULL,
    design TEXT NOT NULL,
    created_at TEXT NOT NULL,
    started_at TEXT,
    finished_at TEXT,
    request TEXT NOT NULL,
    plan TEXT NOT NULL,
    cells_total INTEGER NOT NULL,
    scheduler TEXT,
    error TEXT
);
CREATE INDEX IF NOT EXISTS campaigns_created ON campaigns (created_at);
CREATE TABLE IF NOT EXISTS campaign_cells (
    campaign_id TEXT NOT NULL REFERENCES campaigns (id) ON DELETE CASCADE,
    idx INTEGER NOT NULL,
    axes TEXT NOT NULL,
    config TEXT NOT NULL,
    status TEXT NOT NULL DEFAULT 'pending',
    error TEXT,
    result TEXT,
    wall_seconds REAL,
    device_seconds REAL,
    worker TEXT,
    crb TEXT,
    submitted INTEGER NOT NULL DEFAULT 0,
    runs INTEGER NOT NULL DEFAULT 0,
    finished_at TEXT,
    PRIMARY KEY (campaign_id, idx)
);
"""

_INSERT_BATCH = 500  # cell rows per INSERT transaction


class CampaignStore:
    """The campaigns of a :class:`~server.store.Store`.

    Parameters
    ----------
    store : server.store.Store
        The session store (its file, connections and transactions).
    """

    def __init__(self, store: Store):
        self.store = store
        conn = store._conn()
        with conn:
            conn.executescript(_SCHEMA)
            columns = {r[1] for r in conn.execute("PRAGMA table_info(campaign_cells)")}
            if "runs" not in columns:  # a store of the version before the count of runs
                conn.execute("ALTER TABLE campaign_cells ADD COLUMN runs INTEGER NOT NULL "
                             "DEFAULT 0")

    # -- writes --------------------------------------------------------------------------
    def create(self, campaign_id: str, *, name: str, design: str, request: Mapping[str, Any],
               plan: Mapping[str, Any], cells: Iterable[Mapping[str, Any]],
               scheduler: str | None) -> CampaignRow:
        """Insert a ``queued`` campaign and its ``pending`` cells (committed); its row."""
        cells = list(cells)
        with self.store._tx() as conn:
            conn.execute(
                "INSERT INTO campaigns (id, name, status, design, created_at, request, plan, "
                "cells_total, scheduler) VALUES (?, ?, 'queued', ?, ?, ?, ?, ?, ?)",
                (campaign_id, name, design, utcnow(), json.dumps(request, allow_nan=False),
                 json.dumps(plan, allow_nan=False), len(cells), scheduler),
            )
            for start in range(0, len(cells), _INSERT_BATCH):
                conn.executemany(
                    "INSERT INTO campaign_cells (campaign_id, idx, axes, config) "
                    "VALUES (?, ?, ?, ?)",
                    [(campaign_id, c["index"], json.dumps(c["axes"], allow_nan=False),
                      json.dumps(c["config"], allow_nan=False))
                     for c in cells[start:start + _INSERT_BATCH]],
                )
        row = self.get(campaign_id)
        assert row is not None
        return row

    def set_status(self, campaign_id: str, status: str, *, error: str | None = None) -> None:
        """Change the campaign's status (``running`` sets started_at, a final one finished_at)."""
        sets, args = ["status=?"], [status]
        if status == "running":
            sets += ["started_at=COALESCE(started_at, ?)", "finished_at=NULL", "error=NULL"]
            args.append(utcnow())
        elif status not in UNFINISHED:
            sets.append("finished_at=?")
            args.append(utcnow())
        if error is not None:
            sets.append("error=?")
            args.append(error)
        with self.store._tx() as conn:
            conn.execute(f"UPDATE campaigns SET {', '.join(sets)} WHERE id=?",
                         (*args, campaign_id))

    def mark_submitted(self, campaign_id: str, indices: Iterable[int]) -> None:
        """Count one more submission of each of ``indices``."""
        with self.store._tx() as conn:
            conn.executemany(
                "UPDATE campaign_cells SET submitted = submitted + 1 "
                "WHERE campaign_id=? AND idx=? AND status='pending'",
                [(campaign_id, int(i)) for i in indices])

    def mark_started(self, campaign_id: str, index: int) -> None:
        """Count one more run of cell ``index`` (a worker started it)."""
        with self.store._tx() as conn:
            conn.execute("UPDATE campaign_cells SET runs = runs + 1 "
                         "WHERE campaign_id=? AND idx=?", (campaign_id, int(index)))

    def finish_cell(self, campaign_id: str, index: int, outcome: Mapping[str, Any]) -> bool:
        """Record a cell's outcome (once: a cell already finished is left as it is).

        Returns True if the row was pending and is now finished.
        """
        with self.store._tx() as conn:
            cur = conn.execute(
                "UPDATE campaign_cells SET status=?, error=?, result=?, wall_seconds=?, "
                "device_seconds=?, worker=?, crb=?, finished_at=? "
                "WHERE campaign_id=? AND idx=? AND status='pending'",
                (outcome["status"], outcome.get("error"),
                 None if outcome.get("result") is None
                 else json.dumps(outcome["result"], allow_nan=False),
                 outcome.get("wall_seconds"), outcome.get("device_seconds"),
                 outcome.get("worker"),
                 None if outcome.get("crb") is None else json.dumps(outcome["crb"]), utcnow(), campaign_id, int(index)),
            )
            return cur.rowcount == 1

    def delete(self, campaign_id: str) -> bool:
        """Remove a campaign and its cells; False if there was none."""
        with self.store._tx() as conn:
            conn.execute("DELETE FROM campaign_cells WHERE campaign_id=?", (campaign_id,))
            return conn.execute("DELETE FROM campaigns WHERE id=?",
                                (campaign_id,)).rowcount == 1

    # -- reads ---------------------------------------------------------------------------
    def _counts(self, campaign_id: str) -> dict[str, int]:
        rows = self.store._conn().execute(
            "SELECT status, COUNT(*) FROM campaign_cells WHERE campaign_id=? GROUP BY status",
            (campaign_id,)).fetchall()
        counts = {s: 0 for s in CELL_STATUSES}
        counts.update({r[0]: r[1] for r in rows})
        return counts

    def _decode(self, row) -> CampaignRow:
        out = dict(row)
        out["request"] = json.loads(out["request"])
        out["plan"] = json.loads(out["plan"])
        counts = self._counts(out["id"])
        out["cells_completed"] = counts["completed"]
        out["cells_failed"] = counts["failed"]
        out["cells_done"] = counts["completed"] + counts["failed"]
        total = out["cells_total"]
        out["progress"] = out["cells_done"] / total if total else 1.0
        return out

    def get(self, campaign_id: str) -> CampaignRow | None:
        """The campaign's row with its counts (``cells_done``, ``cells_failed``, ``progress``)."""
        row = self.store._conn().execute("SELECT * FROM campaigns WHERE id=?",
                                         (campaign_id,)).fetchone()
        return None if row is None else self._decode(row)

    def list(self, limit: int = 50, offset: int = 0) -> tuple[list[CampaignRow], int]:
        """A page of campaigns, newest first, and the total count."""
        conn = self.store._conn()
        rows = conn.execute("SELECT * FROM campaigns ORDER BY created_at DESC, rowid DESC "
                            "LIMIT ? OFFSET ?", (limit, offset)).fetchall()
        total = conn.execute("SELECT COUNT(*) FROM campaigns").fetchone()[0]
        return [self._decode(r) for r in rows], total

    def unfinished(self) -> list[str]:
        """Ids of the campaigns left ``queued`` or ``running`` (oldest first)."""
        rows = self.store._conn().execute(
            "SELECT id FROM campaigns WHERE status IN ('queued', 'running') "
            "ORDER BY created_at").fetchall()
        return [r[0] for r in rows]

    def pending_cells(self, campaign_id: str) -> dict[int, dict[str, Any]]:
        """The configs of the cells not finished yet, by index."""
        rows = self.store._conn().execute(
            "SELECT idx, config FROM campaign_cells WHERE campaign_id=? AND status='pending' "
            "ORDER BY idx", (campaign_id,)).fetchall()
        return {r[0]: json.loads(r[1]) for r in rows}

    def cells(self, campaign_id: str) -> list[dict[str, Any]]:
        """Every cell of the campaign, in index order, decoded."""
        rows = self.store._conn().execute(
            "SELECT * FROM campaign_cells WHERE campaign_id=? ORDER BY idx",
            (campaign_id,)).fetchall()
        out = []
        for r in rows:
            cell = dict(r)
            cell["index"] = cell.pop("idx")
            cell["axes"] = json.loads(cell["axes"])
            cell["config"] = json.loads(cell["config"])
            cell["result"] = json.loads(cell["result"]) if cell["result"] else None
            cell["crb"] = json.loads(cell["crb"]) if cell["crb"] else None
            out.append(cell)
        return out
