"""``/api/health``: 200 when the server, its store and its backend are ready, else 503.

Not ready: the store does not answer, its disk is full (a write of traces found no space, or
less than ``min_free_disk_mb`` is free), the backend cannot take a session (device link
down), or the server is still warming up (loading the pipeline, compiling the simulator).
"""

from __future__ import annotations

import time

from fastapi import APIRouter, Request, status
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from instrument import __version__

from .. import backends
from ..deps import ManagerDep, SettingsDep, StoreDep
from ..schemas import HealthPublic

__all__ = ["router", "PROBE_TTL"]

router = APIRouter(prefix="/api/health", tags=["health"])

PROBE_TTL = 2.0  # [s] a backend probe is reused this long (a device is not probed per request)


async def _backend_ready(request: Request, settings, busy: bool) -> tuple[bool, str]:
    cached = getattr(request.app.state, "backend_probe", None)
    now = time.monotonic()
    if cached is not None and now - cached[0] < PROBE_TTL and cached[1] == busy:
        return cached[2], cached[3]
    ready, detail = await run_in_threadpool(backends.backend_ready, settings, hardware_busy=busy)
    request.app.state.backend_probe = (now, busy, ready, detail)
    return ready, detail


@router.get("", response_model=HealthPublic,
            responses={503: {"model": HealthPublic, "description": "Store or backend not ready"}})
async def health(request: Request, settings: SettingsDep, store: StoreDep, manager: ManagerDep):
    """Readiness: the store answers, its disk has room, the backend can take a session."""
    store_ok = store.ping()
    disk_ok, disk_detail = store.disk_status(int(settings.min_free_disk_mb * 1e6))
    ready, detail = await _backend_ready(request, settings, manager.hardware_busy)
    warming = manager.warm_status()
    if warming is not None:
        ready, detail = False, warming
    running, queued = manager.counts()
    if not store_ok:
        detail = "the session store does not answer"
    elif not disk_ok:
        detail = disk_detail + (f"; {detail}" if detail else "")
    body = HealthPublic(
        status="ok" if store_ok and disk_ok and ready else "unavailable",
        store=store_ok, backend=settings.backend, backend_ready=ready, detail=detail,
        version=__version__, running=running, queued=queued,
    )
    if body.status == "ok":
        return body
    return JSONResponse(body.model_dump(), status_code=status.HTTP_503_SERVICE_UNAVAILABLE)
