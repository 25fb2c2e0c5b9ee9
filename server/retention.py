"""Retention of stored sessions: delete finished sessions past an age or a sample budget.

Both rules are off by default (every session is kept). ``TWEEZERS_RETENTION_DAYS`` deletes
finished sessions that ended longer ago; ``TWEEZERS_MAX_STORED_SAMPLES`` deletes the oldest
finished sessions while all sessions together hold more samples. The rules are applied when
the server starts and then every :data:`CHECK_INTERVAL` seconds, in a worker thread (the
deletions return their space to the disk, :meth:`server.store.Store.prune`).
"""

from __future__ import annotations

import asyncio
import logging
from datetime import timedelta

from .settings import Settings
from .store import Store

__all__ = ["CHECK_INTERVAL", "enabled", "apply_retention", "retention_loop"]

log = logging.getLogger(__name__)

CHECK_INTERVAL = 300.0  # [s] between two applications of the rules


def enabled(settings: Settings) -> bool:
    """True if a retention rule is set."""
    return settings.retention_days is not None or settings.max_stored_samples is not None


def apply_retention(store: Store, settings: Settings) -> list[str]:
    """Delete the sessions the rules designate now; return their ids."""
    older = None if settings.retention_days is None else timedelta(days=settings.retention_days)
    deleted = store.prune(older_than=older, max_samples=settings.max_stored_samples)
    if deleted:
        log.info("retention: deleted %d finished session(s): %s", len(deleted),
                 ", ".join(deleted))
    return deleted


async def retention_loop(store: Store, settings: Settings,
                         interval: float = CHECK_INTERVAL) -> None:
    """Apply the rules now and every ``interval`` seconds [s] until cancelled."""
    while True:
        try:
            await asyncio.to_thread(apply_retention, store, settings)
        except Exception:  # a failed pass (disk full, store busy) is retried at the next one
            log.exception("retention: deleting old sessions failed")
        await asyncio.sleep(interval)
