"""``/api/health``: 200 when the server, its store and its backend are ready, else 503."""

from __future__ import annotations

from fastapi import APIRouter, status
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from instrument import __version__

from .. import backends
from ..deps import ManagerDep, SettingsDep, StoreDep
from ..schemas import HealthPublic

__all__ = ["router"]

router = APIRouter(prefix="/api/health", tags=["health"])


@router.get("", response_model=HealthPublic,
            responses={503: {"model": HealthPublic, "description": "Store or backend not ready"}})
async def health(settings: SettingsDep, store: StoreDep, manager: ManagerDep):
    """Readiness: the store answers and the configured backend can take a session."""
    store_ok = store.ping()
    ready, detail = await run_in_threadpool(
        backends.backend_ready, settings, hardware_busy=manager.hardware_busy
    )
    running, queued = manager.counts()
    body = HealthPublic(
        status="ok" if store_ok and ready else "unavailable",
        store=store_ok, backend=settings.backend, backend_ready=ready,
        detail=detail if store_ok else "the session store does not answer",
        version=__version__, running=running, queued=queued,
    )
    if body.status == "ok":
        return body
    return JSONResponse(body.model_dump(), status_code=status.HTTP_503_SERVICE_UNAVAILABLE)
