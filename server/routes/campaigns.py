"""``/api/campaigns``: campaigns of virtual sessions on a Dask cluster (docs/campaigns.md).

Create (every cell validated first; 422 naming the axis and value, 503 when the Dask
scheduler cannot be reached: nothing stored), list, read (status, progress, cells_total,
cells_done, cells_failed, the Dask dashboard link), abort, resume, delete, the results as
JSON (a page of cells) or NetCDF, and a map of one figure of merit over two axes.
Everything that may block (validation of many cells, the cluster, the dataset) runs in a
worker thread, never on the event loop.
"""

from __future__ import annotations

import math
import os
import tempfile
from contextlib import asynccontextmanager
from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Query, Request, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse
from pydantic import BaseModel
from starlette.background import BackgroundTask
from starlette.concurrency import run_in_threadpool

from instrument.campaigns.dataset import MAP_QUANTITIES, heatmap, to_netcdf
from instrument.config import ConfigError

from ..campaigns.manager import (
    CampaignBusy,
    CampaignManager,
    CampaignNotFound,
    ClusterUnavailable,
)
from ..campaigns.spec import CampaignCreate
from ..deps import WRITE_RESPONSES, TokenDep
from ..schemas import ErrorPublic, SessionStatus, finite_or_none

__all__ = ["router", "CampaignPublic", "CampaignList", "get_campaigns"]



@asynccontextmanager
async def campaigns_lifespan(app):
    """The campaign manager beside the store (the app's lifespan has opened it); unfinished
    campaigns resume; at the end running ones are left to resume on the next start."""
    manager = CampaignManager(app.state.store, app.state.settings)
    app.state.campaigns = manager
    manager.resume_unfinished()
    try:
        yield
    finally:
        await run_in_threadpool(manager.shutdown)
        app.state.campaigns = None


router = APIRouter(prefix="/api/campaigns", tags=["campaigns"], lifespan=campaigns_lifespan)

_NOT_FOUND = {404: {"model": ErrorPublic, "description": "No campaign with that id"}}
MAX_CELLS_PAGE = 2000


class AxisPublic(BaseModel):
    path: str
    values: list[Any]


class CampaignPublic(BaseModel):
    """A campaign: its status (the words of sessions), progress and cell counts."""

    id: str
    name: str
    status: SessionStatus
    design: Literal["grid", "latin-hypercube"]
    created_at: str
    started_at: str | None
    finished_at: str | None
    cells_total: int
    cells_done: int
    cells_failed: int
    progress: float
    error: str | None
    scheduler: str | None
    seed: int
    axes: list[AxisPublic]
    dashboard_link: str | None
    zarr: bool


class CampaignList(BaseModel):
    items: list[CampaignPublic]
    total: int
    limit: int
    offset: int


class CellPublic(BaseModel):
    index: int
    axes: dict[str, Any]
    status: Literal["pending", "completed", "failed"]
    error: str | None
    result: dict[str, Any] | None
    wall_seconds: float | None
    device_seconds: float | None
    submitted: int  # times the cell was handed to the cluster
    runs: int  # times a worker started it (a run lost with a killed server counts)


class CampaignResults(BaseModel):
    id: str
    status: SessionStatus
    total: int
    limit: int
    offset: int
    cells: list[CellPublic]


class CampaignMap(BaseModel):
    x: AxisPublic
    y: AxisPublic
    quantity: str
    parameter: Literal["k", "c"]
    values: list[list[float | None]]  # rows: y, columns: x


async def get_campaigns(request: Request) -> CampaignManager:
    """The app's campaign manager (created on first use, with the store)."""
    manager = getattr(request.app.state, "campaigns", None)
    if manager is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE,
                            detail="campaigns are not available on this server")
    return manager


def _not_found(campaign_id: str) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, detail=f"no campaign {campaign_id!r}")


async def _manager(request: Request) -> CampaignManager:
    return await get_campaigns(request)


@router.post("", response_model=CampaignPublic, status_code=status.HTTP_201_CREATED,
             responses={**WRITE_RESPONSES,
                        422: {"description": "An axis or value that makes an invalid session, "
                                             "or more cells than TWEEZERS_MAX_CAMPAIGN_CELLS"},
                        503: {"model": ErrorPublic,
                              "description": "The Dask scheduler cannot be reached"}})
async def create_campaign(body: CampaignCreate, request: Request, _: TokenDep):
    """Validate every cell, reach the cluster, store the campaign and start it."""
    manager = await _manager(request)
    try:
        row = await run_in_threadpool(manager.create, body)
    except ConfigError as exc:
        raise RequestValidationError(
            [{"loc": ("body", *exc.loc), "msg": exc.msg, "type": "value_error", "input": None}]
        ) from None
    except ClusterUnavailable as exc:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, detail=str(exc)) from None
    return manager.public(row)


@router.get("", response_model=CampaignList)
async def list_campaigns(request: Request, limit: Annotated[int, Query(ge=1, le=500)] = 50,
                         offset: Annotated[int, Query(ge=0, le=2**63 - 1)] = 0):
    """Campaigns, newest first."""
    manager = await _manager(request)
    rows, total = manager.campaigns.list(limit, offset)
    return {"items": [manager.public(r) for r in rows], "total": total, "limit": limit,
            "offset": offset}


@router.get("/{campaign_id}", response_model=CampaignPublic, responses=_NOT_FOUND)
async def get_campaign(campaign_id: str, request: Request):
    """One campaign, with its progress."""
    manager = await _manager(request)
    try:
        return manager.public(manager.get(campaign_id))
    except CampaignNotFound:
        raise _not_found(campaign_id) from None


@router.post("/{campaign_id}/abort", response_model=CampaignPublic,
             status_code=status.HTTP_202_ACCEPTED, responses={**_NOT_FOUND, **WRITE_RESPONSES})
async def abort_campaign(campaign_id: str, request: Request, _: TokenDep):
    """Cancel the cells not finished; the campaign ends ``aborted`` with the cells it has."""
    manager = await _manager(request)
    try:
        return manager.public(await run_in_threadpool(manager.abort, campaign_id))
    except CampaignNotFound:
        raise _not_found(campaign_id) from None


@router.post("/{campaign_id}/resume", response_model=CampaignPublic,
             status_code=status.HTTP_202_ACCEPTED,
             responses={**_NOT_FOUND, **WRITE_RESPONSES,
                        409: {"model": ErrorPublic, "description": "Not interrupted"},
                        503: {"model": ErrorPublic,
                              "description": "The Dask scheduler cannot be reached"}})
async def resume_campaign(campaign_id: str, request: Request, _: TokenDep):
    """Run an ``interrupted`` campaign's pending cells (finished cells are kept)."""
    manager = await _manager(request)
    try:
        return manager.public(await run_in_threadpool(manager.resume, campaign_id))
    except CampaignNotFound:
        raise _not_found(campaign_id) from None
    except CampaignBusy as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, detail=str(exc)) from None
    except ClusterUnavailable as exc:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, detail=str(exc)) from None


@router.delete("/{campaign_id}", status_code=status.HTTP_204_NO_CONTENT,
               responses={**_NOT_FOUND, **WRITE_RESPONSES,
                          409: {"model": ErrorPublic, "description": "Still running"}})
async def delete_campaign(campaign_id: str, request: Request, _: TokenDep):
    """Delete a finished campaign, its cells and its Zarr store."""
    manager = await _manager(request)
    try:
        await run_in_threadpool(manager.delete, campaign_id)
    except CampaignNotFound:
        raise _not_found(campaign_id) from None
    except CampaignBusy as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, detail=str(exc)) from None


def _cells_page(manager: CampaignManager, campaign_id: str, limit: int, offset: int):
    row = manager.get(campaign_id)
    cells = manager.campaigns.cells(campaign_id)
    page = cells[offset:offset + limit]
    return {"id": campaign_id, "status": row["status"], "total": len(cells), "limit": limit,
            "offset": offset,
            "cells": [{k: cell[k] for k in CellPublic.model_fields} for cell in page]}


@router.get("/{campaign_id}/results", response_model=CampaignResults,
            responses={**_NOT_FOUND, 200: {"content": {"application/x-netcdf": {}},
                                           "description": "JSON, or NetCDF-4 with format=netcdf"}})
async def campaign_results(
    campaign_id: str, request: Request,
    format: Literal["json", "netcdf"] = "json",
    limit: Annotated[int, Query(ge=1, le=MAX_CELLS_PAGE)] = 1000,
    offset: Annotated[int, Query(ge=0, le=2**63 - 1)] = 0,
):
    """The cells (``json``: a page of them, each with its session result) or the dataset
    (``netcdf``: every cell, as the campaign's xarray Dataset)."""
    manager = await _manager(request)
    try:
        if format == "json":
            return await run_in_threadpool(_cells_page, manager, campaign_id, limit, offset)
        ds = await run_in_threadpool(manager.dataset, campaign_id)
    except CampaignNotFound:
        raise _not_found(campaign_id) from None
    handle, name = tempfile.mkstemp(suffix=".nc")
    os.close(handle)
    await run_in_threadpool(to_netcdf, ds, name)
    return FileResponse(name, media_type="application/x-netcdf",
                        filename=f"campaign-{campaign_id}.nc",
                        background=BackgroundTask(os.unlink, name))


@router.get("/{campaign_id}/map", response_model=CampaignMap,
            responses={**_NOT_FOUND, 422: {"description": "Not a grid, or not its axes"}})
async def campaign_map(
    campaign_id: str, request: Request,
    x: Annotated[str, Query(max_length=100)],
    y: Annotated[str, Query(max_length=100)],
    quantity: Literal[MAP_QUANTITIES] = "rel_error",  # type: ignore[valid-type]
    parameter: Literal["k", "c"] = "c",
):
    """One figure of merit over two axes (the other axes reduced over), for a heatmap."""
    manager = await _manager(request)
    try:
        ds = await run_in_threadpool(manager.dataset, campaign_id)
    except CampaignNotFound:
        raise _not_found(campaign_id) from None
    try:
        grid = heatmap(ds, x, y, quantity, parameter)
    except ValueError as exc:
        loc = "x" if "x:" in str(exc) else "y" if "y:" in str(exc) else "x"
        raise RequestValidationError([{"loc": ("query", loc), "msg": str(exc),
                                       "type": "value_error", "input": None}]) from None
    values = [[None if not math.isfinite(v) else float(v) for v in row]
              for row in grid.values.tolist()]
    return finite_or_none({
        "x": {"path": x, "values": ds[x].values.tolist()},
        "y": {"path": y, "values": ds[y].values.tolist()},
        "quantity": quantity, "parameter": parameter, "values": values,
    })
