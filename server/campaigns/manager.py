"""The server's campaigns: validated, stored, run on Dask in a thread each, resumed on start.

:class:`CampaignManager` owns one Dask client (:func:`instrument.campaigns.run.connect`: the
scheduler of ``TWEEZERS_DASK_SCHEDULER``, else a local cluster of worker processes started
on the first campaign and warmed once per worker). :meth:`CampaignManager.create` validates
the whole campaign and reaches the cluster *before* storing anything, so a refused campaign
leaves no trace; then each campaign runs in a thread of its own (never on the event loop):
cells are recorded as they finish, and its Zarr store is written under the data directory
(``campaigns/<id>.zarr`` beside the database) when it ends.

On start, :meth:`CampaignManager.resume_unfinished` runs the campaigns left ``queued`` or
``running`` by a stopped (or killed) server: only their pending cells are submitted. A
graceful stop leaves running campaigns ``running`` in the store for that reason.
"""

from __future__ import annotations

import logging
import secrets
import threading
from pathlib import Path
from typing import Any

from instrument.campaigns.dataset import write_zarr
from instrument.campaigns.run import ClusterUnavailable, connect, dashboard_link, disconnect

from ..settings import Settings
from ..store import Store
from .cell import warm_worker
from .runner import RunControl, campaign_dataset, run_stored, store_plan
from .spec import CampaignCreate, plan_campaign
from .storage import CampaignRow, CampaignStore

__all__ = ["CampaignManager", "CampaignNotFound", "CampaignBusy", "ClusterUnavailable"]

log = logging.getLogger(__name__)


class CampaignNotFound(LookupError):
    """No campaign with that id."""


class CampaignBusy(RuntimeError):
    """The campaign is in a state that does not allow the request."""


class _ShuttingDown(Exception):
    pass


class CampaignManager:
    """Campaigns of one server: create, run, abort, resume.

    Parameters
    ----------
    store : server.store.Store
    settings : server.settings.Settings
    """

    def __init__(self, store: Store, settings: Settings):
        self.campaigns = CampaignStore(store)
        self.settings = settings
        self.folder = Path(settings.database).parent / "campaigns"
        self._client = None
        self._dashboard: str | None = None  # asked once per connection, not per request
        self._client_lock = threading.Lock()
        self._lock = threading.Lock()
        self._controls: dict[str, RunControl] = {}
        self._threads: dict[str, threading.Thread] = {}
        self._closing = False

    # -- the cluster ---------------------------------------------------------------------
    @property
    def scheduler(self) -> str:
        """The scheduler's address, or ``local``."""
        return self.settings.dask_scheduler or "local"

    def client(self):
        """The Dask client, connected on first use (blocking: call it from a thread).

        Raises
        ------
        ClusterUnavailable
        """
        with self._client_lock:
            if self._closing:
                raise ClusterUnavailable("the server is shutting down")
            if self._client is not None and self._client.status not in ("running",
                                                                         "connecting"):
                disconnect(self._client)
                self._client = None
            if self._client is None:
                self._client = connect(self.settings.dask_scheduler,
                                       n_workers=self.settings.dask_workers,
                                       timeout=self.settings.dask_connect_timeout,
                                       warm=warm_worker)
                self._dashboard = dashboard_link(self._client)
            return self._client

    def dashboard_link(self) -> str | None:
        """The Dask dashboard's URL, once a client is connected and the scheduler serves one."""
        return self._dashboard if self._client is not None else None

    # -- commands (blocking: call them from a worker thread) ------------------------------
    def create(self, request: CampaignCreate) -> CampaignRow:
        """Validate every cell, reach the cluster, store the campaign and start it.

        Raises
        ------
        instrument.config.ConfigError
            A cell is not a valid session, or too many cells (``loc`` in the campaign body).
        ClusterUnavailable
            The Dask scheduler cannot be reached: nothing is stored.
        """
        plan = plan_campaign(request, limits=self.settings.session_limits,
                             max_cells=self.settings.max_campaign_cells)
        self.client()
        campaign_id = secrets.token_hex(8)
        row = store_plan(self.campaigns, campaign_id, plan, scheduler=self.scheduler)
        self._start(campaign_id)
        return row

    def get(self, campaign_id: str) -> CampaignRow:
        row = self.campaigns.get(campaign_id)
        if row is None:
            raise CampaignNotFound(campaign_id)
        return row

    def abort(self, campaign_id: str) -> CampaignRow:
        """Cancel the cells not finished; the campaign ends ``aborted`` with what it has."""
        row = self.get(campaign_id)
        with self._lock:
            control = self._controls.get(campaign_id)
        if control is not None:
            control.abort()
        elif row["status"] in ("queued", "running", "interrupted"):
            self.campaigns.set_status(campaign_id, "aborted")
        return self.get(campaign_id)

    def resume(self, campaign_id: str) -> CampaignRow:
        """Run an ``interrupted`` campaign's pending cells again."""
        row = self.get(campaign_id)
        with self._lock:
            running = campaign_id in self._controls
        if running or row["status"] != "interrupted":
            raise CampaignBusy(f"campaign {campaign_id} is {row['status']}: only an "
                               "interrupted campaign can be resumed")
        self.client()
        self.campaigns.set_status(campaign_id, "queued")
        self._start(campaign_id)
        return self.get(campaign_id)

    def delete(self, campaign_id: str) -> None:
        row = self.get(campaign_id)
        with self._lock:
            running = campaign_id in self._controls
        if running or row["status"] in ("queued", "running"):
            raise CampaignBusy(f"campaign {campaign_id} is {row['status']}: abort it first")
        self.campaigns.delete(campaign_id)
        zarr = self.zarr_path(campaign_id)
        if zarr.exists():
            import shutil

            shutil.rmtree(zarr, ignore_errors=True)

    def resume_unfinished(self) -> list[str]:
        """Start the campaigns a stopped server left ``queued`` or ``running``."""
        ids = self.campaigns.unfinished()
        for campaign_id in ids:
            log.warning("resuming campaign %s (pending cells only)", campaign_id)
            self._start(campaign_id)
        return ids

    def zarr_path(self, campaign_id: str) -> Path:
        """Where the campaign's Zarr store is written."""
        return self.folder / f"{campaign_id}.zarr"

    def dataset(self, campaign_id: str):
        """The campaign's Dataset, from its stored cells (whatever its status)."""
        row = self.get(campaign_id)
        return campaign_dataset(row, self.campaigns.cells(campaign_id))

    # -- running -------------------------------------------------------------------------
    def _start(self, campaign_id: str) -> None:
        control = RunControl()
        thread = threading.Thread(target=self._run, args=(campaign_id, control),
                                  name=f"campaign-{campaign_id}", daemon=True)
        with self._lock:
            self._controls[campaign_id] = control
            self._threads[campaign_id] = thread
        thread.start()

    def _run(self, campaign_id: str, control: RunControl) -> None:
        try:
            try:
                client = self.client()
            except ClusterUnavailable as exc:
                if not self._closing:
                    self.campaigns.set_status(campaign_id, "interrupted", error=str(exc))
                return
            status = run_stored(self.campaigns, campaign_id, client, control=control)
            if not control.stopping:
                self._write_zarr(campaign_id)
            log.info("campaign %s %s", campaign_id, status)
        except Exception:  # a failing campaign fails alone; the server carries on
            log.exception("campaign %s failed", campaign_id)
            try:
                self.campaigns.set_status(campaign_id, "failed",
                                          error="the campaign's runner failed; see the log")
            except Exception:
                log.exception("campaign %s: recording its failure failed", campaign_id)
        finally:
            with self._lock:
                self._controls.pop(campaign_id, None)
                self._threads.pop(campaign_id, None)

    def _write_zarr(self, campaign_id: str) -> None:
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            write_zarr(self.dataset(campaign_id), self.zarr_path(campaign_id))
        except Exception:  # the cells are in the store; the Zarr copy can be rebuilt
            log.exception("campaign %s: writing its Zarr store failed", campaign_id)

    def public(self, row: CampaignRow) -> dict[str, Any]:
        """A stored row as the API shows it."""
        return {
            "id": row["id"], "name": row["name"], "status": row["status"],
            "design": row["design"], "created_at": row["created_at"],
            "started_at": row["started_at"], "finished_at": row["finished_at"],
            "cells_total": row["cells_total"], "cells_done": row["cells_done"],
            "cells_failed": row["cells_failed"], "progress": row["progress"],
            "error": row["error"], "scheduler": row["scheduler"],
            "seed": row["plan"]["seed"],
            "axes": [{"path": p, "values": v} for p, v in row["plan"]["axis_values"]],
            "dashboard_link": self.dashboard_link(),
            "zarr": self.zarr_path(row["id"]).exists(),
        }

    def shutdown(self, timeout: float = 10.0) -> None:
        """Stop: running campaigns stay ``running`` in the store (resumed on the next start)."""
        self._closing = True
        with self._lock:
            controls = list(self._controls.values())
            threads = list(self._threads.values())
        for control in controls:
            control.stop()
        for thread in threads:
            thread.join(timeout)
        with self._client_lock:
            if self._client is not None:
                try:
                    disconnect(self._client)
                except Exception:  # closing a lost cluster
                    log.exception("closing the Dask client failed")
                self._client = None
