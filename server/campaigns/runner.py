"""Running a stored campaign on a Dask client, and gathering its cells into a dataset.

:func:`store_plan` stores a validated :class:`~server.campaigns.spec.CampaignPlan` (the
campaign row and one ``pending`` row per cell). :func:`run_stored` submits the campaign's
pending cells (:class:`instrument.campaigns.run.CellRun` with
:func:`server.campaigns.cell.run_cell`) and records each outcome as it arrives; it is what
both the server (in a thread per campaign) and ``tweezers campaign run`` call, and what
resumes an interrupted campaign: finished cells are never submitted again.

:func:`campaign_dataset` builds the campaign's :class:`xarray.Dataset` from its stored cells
(:func:`instrument.campaigns.dataset.build_dataset`), with the request, the software version
and the seeds as attributes.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from instrument import __version__
from instrument.campaigns.dataset import build_dataset
from instrument.campaigns.run import CellRun

from .cell import run_cell
from .spec import CampaignPlan
from .storage import CampaignRow, CampaignStore

__all__ = ["store_plan", "run_stored", "campaign_dataset", "cell_records", "RunControl"]

log = logging.getLogger(__name__)


def store_plan(campaigns: CampaignStore, campaign_id: str, plan: CampaignPlan, *,
               scheduler: str | None) -> CampaignRow:
    """Store a planned campaign, ``queued``, with its cells ``pending``; its row."""
    stored_plan = {
        "seed": plan.seed,
        "design": plan.design,
        "axis_values": [[path, list(values)] for path, values in plan.axis_values],
        "software_version": __version__,
    }
    return campaigns.create(campaign_id, name=plan.name, design=plan.design,
                            request=plan.spec, plan=stored_plan, cells=plan.cells,
                            scheduler=scheduler)


class RunControl:
    """What a caller may do to a campaign while it runs: abort it, see its Dask run."""

    def __init__(self) -> None:
        self.aborted = False
        self.stopping = False
        self.cell_run: CellRun | None = None

    def abort(self) -> None:
        """Cancel the cells not finished (those running finish and are kept)."""
        self.aborted = True
        if self.cell_run is not None:
            self.cell_run.cancel()

    def stop(self) -> None:
        """Cancel the cells not finished, leaving the campaign ``running`` (to resume)."""
        self.stopping = True
        if self.cell_run is not None:
            self.cell_run.cancel()


def run_stored(
    campaigns: CampaignStore,
    campaign_id: str,
    client,
    *,
    control: RunControl | None = None,
    on_cell: Callable[[int, dict[str, Any]], None] = lambda index, outcome: None,
) -> str:
    """Run the campaign's pending cells on ``client``; its final status.

    ``completed`` when every cell has finished (some may have ``failed``: each is recorded
    with its error), ``aborted`` if ``control.abort()`` was called, ``interrupted`` if the
    cluster lost cells (they stay pending: run again to resume).
    """
    control = control or RunControl()
    campaigns.set_status(campaign_id, "running")
    pending = campaigns.pending_cells(campaign_id)
    lost = 0
    status, error = "completed", None
    try:
        if pending and not (control.aborted or control.stopping):
            run = CellRun(client, run_cell, pending, name=f"campaign-{campaign_id}",
                          on_start=lambda index: campaigns.mark_started(campaign_id, index))
            control.cell_run = run
            campaigns.mark_submitted(campaign_id, pending)
            if control.aborted or control.stopping:  # asked while submitting
                run.cancel()
            for index, outcome in run.outcomes():
                if outcome.get("status") == "lost":
                    lost += 1
                    continue
                if campaigns.finish_cell(campaign_id, index, outcome):
                    on_cell(index, outcome)
    except Exception as exc:  # the client lost its scheduler: the campaign can resume
        log.exception("campaign %s: the Dask run failed", campaign_id)
        status, error = "interrupted", f"the Dask run failed ({type(exc).__name__}: {exc}); " \
                                       "resume it to run the cells left"
    if control.stopping:  # the server stops: left running, resumed on its next start
        return "running"
    if status == "completed":
        if control.aborted:
            status = "aborted"
        elif lost:
            status, error = "interrupted", (f"the Dask cluster lost {lost} cell(s); resume the "
                                            "campaign to run them")
    campaigns.set_status(campaign_id, status, error=error)
    return status


def cell_records(cells: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The stored cells as records of :func:`~instrument.campaigns.dataset.build_dataset`."""
    out = []
    for cell in cells:
        config = cell["config"]
        sample = config.get("sample") or {}
        out.append({**cell, "truth": {"k": sample.get("k"), "c": sample.get("c")},
                    "seed": config.get("seed")})
    return out


def campaign_dataset(row: CampaignRow, cells: list[dict[str, Any]]):
    """The campaign's cells as an :class:`xarray.Dataset` (see :mod:`instrument.campaigns.dataset`)."""
    import json

    plan = row["plan"]
    axes = [(path, values) for path, values in plan["axis_values"]]
    attrs = {
        "campaign_id": row["id"],
        "name": row["name"],
        "campaign_seed": plan["seed"],
        "software_version": plan.get("software_version", __version__),
        "spec": json.dumps(row["request"]),
        "status": row["status"],
    }
    return build_dataset(cell_records(cells), axes, design=row["design"], attrs=attrs)
