"""``/api/calibrations``: self-calibrations of the server's device (start, list, read).

``POST`` starts one on the empty gripper (202, ``status`` ``running`` then ``completed`` or
``failed``; 409 while a session or another calibration holds the device); ``GET /{id}``
gives the estimated parameters with their stds (``result``) and whether they disagree with
the nominal device beyond its tolerances (``flagged``); the sessions use the device's latest
completed calibration. See ``docs/API.md`` and ``docs/uncertainty.md``.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Query, Request, status
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ConfigDict, Field

from ..calibrations import CalibrationManager, CalibrationNotFound, DeviceBusy
from ..deps import WRITE_RESPONSES, ManagerDep, StoreDep, TokenDep
from ..schemas import ErrorPublic

__all__ = ["router", "CalibrationCreate", "CalibrationPublic", "CalibrationList"]

router = APIRouter(prefix="/api/calibrations", tags=["calibrations"])

_NOT_FOUND = {404: {"model": ErrorPublic, "description": "No calibration with that id"}}


class _SampleIn(BaseModel):
    """A virtual sample left between the jaws (simulated backend: the run must refuse it)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    k: float = Field(ge=0, le=1e3, description="Stiffness [N/m]")
    c: float = Field(ge=0, le=1e3, description="Damping [N s/m]")


class CalibrationCreate(BaseModel):
    """A calibration of the server's device (empty gripper)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    name: str = Field("", max_length=200, description="Free label")
    seed: int | None = Field(None, ge=0, le=2**63 - 1,
                             description="Seed of the simulated readout noise (simulated only)")
    sample: _SampleIn | None = Field(
        None, description="Simulated backend only: a virtual sample left between the jaws, "
        "which the calibration detects and refuses (for testing the refusal)")


class CalibrationPublic(BaseModel):
    """A stored calibration; ``result`` holds the estimates once ``completed``.

    ``result``: ``hinge_stiffness`` k2 = k4 [N m/rad], ``damping`` c2 = c4 [N m s/rad],
    ``torque_constant`` K_T [N m/V^2], each with ``*_std`` (statistical, at fixed inertia),
    ``inertia`` [kg m^2] with ``inertia_std`` (the absolute scale), ``resonance`` [rad/s],
    ``quality``, ``z`` (distance from the nominal in combined stds), ``notes``, ``sweep``.
    """

    id: str
    device: str
    version: int
    status: Literal["running", "completed", "failed", "interrupted"]
    progress: float
    message: str = ""
    created_at: str
    finished_at: str | None = None
    error: str | None = None
    flagged: bool = False
    config: dict[str, Any]
    result: dict[str, Any] | None = None


class CalibrationList(BaseModel):
    """A page of calibrations, newest first."""

    items: list[CalibrationPublic]
    total: int
    limit: int
    offset: int


def _manager(request: Request, sessions) -> CalibrationManager:
    state = request.app.state
    manager = getattr(state, "calibrations", None)
    if manager is None:
        manager = state.calibrations = CalibrationManager(state.store, state.settings, sessions)
    return manager


@router.post(
    "", response_model=CalibrationPublic, status_code=status.HTTP_202_ACCEPTED,
    responses={**WRITE_RESPONSES,
               409: {"model": ErrorPublic, "description": "The device is busy (a session or "
                     "another calibration)"},
               422: {"description": "A field out of range (named in loc)"}},
)
async def create_calibration(body: CalibrationCreate, request: Request, sessions: ManagerDep,
                             _: TokenDep):
    """Start a self-calibration of the server's device; follow it with GET."""
    manager = _manager(request, sessions)
    sample = None
    if body.sample is not None:
        from instrument.params import KelvinVoigt

        sample = KelvinVoigt(body.sample.k, body.sample.c)
    try:
        return manager.create(sample=sample, seed=body.seed, name=body.name)
    except DeviceBusy as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, detail=str(exc)) from None
    except ValueError as exc:
        raise RequestValidationError(
            [{"loc": ("body", "sample"), "msg": str(exc), "type": "value_error", "input": None}]
        ) from None


@router.get("", response_model=CalibrationList)
async def list_calibrations(
    request: Request, sessions: ManagerDep, _store: StoreDep,
    device: Annotated[str | None, Query(max_length=300, description="Only this device")] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=10**9)] = 0,
):
    """The calibrations, newest first (of one device with ``device``)."""
    items, total = _manager(request, sessions).list(device=device, limit=limit, offset=offset)
    return {"items": items, "total": total, "limit": limit, "offset": offset}


@router.get("/{calibration_id}", response_model=CalibrationPublic, responses=_NOT_FOUND)
async def get_calibration(calibration_id: str, request: Request, sessions: ManagerDep):
    """One calibration: status, progress, and its estimates once completed."""
    try:
        return _manager(request, sessions).get(calibration_id)
    except CalibrationNotFound:
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            detail=f"no calibration {calibration_id!r}") from None
