"""The instrument server's ASGI app: ``create_app(settings)``, and ``app`` for uvicorn.

``uvicorn server.main:app`` serves the default configuration (``TWEEZERS_*`` environment
variables, see :mod:`server.settings`). The store and the session manager are created in the
lifespan hook and kept on ``app.state``; the API routers come first, then the web page
(``web/``) as static files at ``/``.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import logging
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline

from instrument import __version__

from . import retention
from .routes import API_ROUTERS
from .schemas import public_errors
from .sessions import SessionManager
from .settings import Settings
from .store import Store

__all__ = ["create_app", "app", "web_directory"]

log = logging.getLogger(__name__)

DESCRIPTION = (
    "Measure the stiffness k and damping c of soft samples with MEMS tweezers "
    "(Di Giamberardino et al., Micromachines 2018). SI units, angles in rad, "
    "frequencies in rad/s."
)


def web_directory() -> Path | None:
    """The ``web`` package's folder (the page), or None if it is not there."""
    spec = importlib.util.find_spec("web")
    if spec is not None and spec.submodule_search_locations:
        folder = Path(next(iter(spec.submodule_search_locations)))
    else:
        folder = Path(__file__).resolve().parents[1] / "web"
    return folder if (folder / "index.html").is_file() else None


@asynccontextmanager
async def lifespan(app: FastAPI):
    settings: Settings = app.state.settings
    store = Store(settings.database)
    if store.recovered:
        log.warning("marked %d unfinished session(s) interrupted", len(store.recovered))
    manager = SessionManager(store, settings)
    manager.warm_up()  # numba and the pipeline load in a worker thread; health waits for it
    app.state.store = store
    app.state.manager = manager
    pruning = None
    if retention.enabled(settings):
        pruning = asyncio.create_task(retention.retention_loop(store, settings), name="retention")
    app.state.viewer = None
    if settings.viewer:
        from .viewer import start_viewer

        app.state.viewer = start_viewer(settings, store, manager)
    try:
        yield
    finally:
        if pruning is not None:
            pruning.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await pruning
        if app.state.viewer is not None:
            app.state.viewer.close()
        await manager.shutdown()
        store.close()


async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    """422 with the field in ``loc`` and in the message; never a 500 for odd input."""
    errors = public_errors(jsonable_encoder(exc.errors()))
    return JSONResponse({"detail": errors}, status_code=422)


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app for ``settings`` (from the environment when None)."""
    settings = settings if settings is not None else Settings()
    # The API docs (/docs, /redoc) serve their scripts from the package, not from a CDN: the
    # instrument must work offline in a lab.
    app = FastAPIOffline(title="MEMS tweezers", version=__version__, description=DESCRIPTION,
                         lifespan=lifespan)
    app.state.settings = settings
    app.add_exception_handler(RequestValidationError, validation_error)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware, allow_origins=settings.cors_origins, allow_credentials=False,
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["Authorization", "X-Token", "Content-Type"],
        )
    for router in API_ROUTERS:
        app.include_router(router)
    if importlib.util.find_spec("server.routes.viewer") is not None:  # says if the view is on
        from .routes import viewer

        app.include_router(viewer.router)
    web = web_directory()
    if web is not None:
        app.mount("/", StaticFiles(directory=web, html=True), name="web")
    return app


app = create_app()
