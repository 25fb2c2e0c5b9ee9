"""``/api/device``: the gripper of the backend in use and its parameters.

The parameters are those of the gripper actually driven: the simulated backend's, or those a
hardware controller reports about itself (``SYSTem:PARameters?``), asked at most every
:data:`DEVICE_TTL` seconds. :func:`device_description` is the dependency ``/api/model`` uses
for the same gripper.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Request, status
from starlette.concurrency import run_in_threadpool

from instrument import __version__
from instrument.params import GripperParams

from .. import backends
from ..deps import SettingsDep
from ..schemas import DevicePublic, finite_or_none

__all__ = ["router", "device_description", "device_params", "DEVICE_TTL"]

router = APIRouter(prefix="/api/device", tags=["device"])

DEVICE_TTL = 10.0  # [s] a hardware device's description is reused this long


async def device_description(request: Request, settings: SettingsDep) -> backends.DeviceDescription:
    """The gripper of the configured backend (a hardware device is asked, then cached)."""
    cache = getattr(request.app.state, "device_cache", None)
    if cache is None:
        cache = request.app.state.device_cache = backends.DeviceCache(DEVICE_TTL)
    return await run_in_threadpool(cache.get, settings)


async def device_params(
    description: Annotated[backends.DeviceDescription, Depends(device_description)],
) -> GripperParams:
    """The gripper's parameters, or 503 when the hardware device cannot tell them."""
    if description.params is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE,
                            detail=f"the gripper's parameters are unknown: {description.detail}")
    return description.params


@router.get("", response_model=DevicePublic)
async def device(
    settings: SettingsDep,
    description: Annotated[backends.DeviceDescription, Depends(device_description)],
):
    """Gripper parameters (Table 1 of the paper and derived values, or those the hardware
    controller reports) and the backend; ``detail`` says why a device's are unknown."""
    return {
        "backend": settings.backend,
        "model": description.model,
        "hardware_address": settings.hardware_address if settings.backend == "hardware" else None,
        "max_simulated_sessions": settings.max_simulated_sessions,
        "params": {} if description.params is None
        else finite_or_none(description.params.to_dict()),
        "detail": description.detail,
        "version": __version__,
    }
