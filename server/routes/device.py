"""``/api/device``: the gripper's parameters and the backend in use."""

from __future__ import annotations

from fastapi import APIRouter

from instrument import __version__
from instrument.params import DEFAULT_GRIPPER

from ..deps import SettingsDep
from ..schemas import DevicePublic, finite_or_none

__all__ = ["router"]

router = APIRouter(prefix="/api/device", tags=["device"])

MODELS = {"simulated": "MEMS tweezers (simulated)", "hardware": "MEMS tweezers"}


@router.get("", response_model=DevicePublic)
async def device(settings: SettingsDep):
    """Gripper parameters (Table 1 of the paper and derived values) and the backend."""
    return {
        "backend": settings.backend,
        "model": MODELS[settings.backend],
        "hardware_address": settings.hardware_address if settings.backend == "hardware" else None,
        "max_simulated_sessions": settings.max_simulated_sessions,
        "params": finite_or_none(DEFAULT_GRIPPER.to_dict()),
        "version": __version__,
    }
