"""The instrument server's ASGI app: ``create_app(settings)``, and ``app`` for uvicorn.

``uvicorn server.main:app`` serves the default configuration (``TWEEZERS_*`` environment
variables, see :mod:`server.settings`). The store and the session manager are created in the
lifespan hook and kept on ``app.state``; the API routers come first, then the web page
(``web/``) as static files at ``/``.

Whatever starts the app, the token rule holds: at start-up the lifespan hook looks at the
addresses the server listens on (or is about to: uvicorn binds after the hook) and refuses
to start on a non-loopback one without a token, as ``tweezers serve`` does; and every write
without a token must come over loopback (:func:`server.deps.require_token`). Requests whose
``Host`` header names another machine are refused with a 400 (DNS rebinding), bodies beyond
``settings.max_body_bytes`` with a 413, and input that cannot be read (a body that is not
UTF-8, a lone surrogate in a string) with a 422 naming the field.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import logging
import sys
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Receive, Scope, Send

from instrument import __version__
from instrument.threads import single_threaded_blas

from . import retention
from .routes import API_ROUTERS
from .schemas import ErrorPublic, finite_or_none, without_surrogates
from .schemas.samples import untagged
from .sessions import SessionManager
from .settings import Settings, is_loopback
from .store import Store

__all__ = [
    "create_app",
    "app",
    "web_directory",
    "HostAllowlist",
    "UnsafeBind",
    "listening_addresses",
    "check_bind",
]

log = logging.getLogger(__name__)

DESCRIPTION = (
    "Measure the stiffness k and damping c of soft samples with MEMS tweezers "
    "(Di Giamberardino et al., Micromachines 2018). SI units, angles in rad, "
    "frequencies in rad/s."
)


def web_directory() -> Path | None:
    """The page's folder (``web/`` beside this package, installed or not), or None if absent.

    Resolved from this file's own location, never by import: a ``web/`` folder in the
    working directory must not replace the instrument's page.
    """
    folder = Path(__file__).resolve().parents[1] / "web"
    return folder if (folder / "index.html").is_file() else None


class UnsafeBind(RuntimeError):
    """The server listens beyond loopback and no token is set."""


def listening_addresses() -> list[tuple[str, int]]:
    """(host, port) of the TCP sockets this process listens on, and uvicorn's bind to come.

    uvicorn binds its socket after the app's start-up hook (unless a parent process bound it:
    ``--workers``, ``--reload``, ``--fd``, gunicorn), so its configuration is read from the
    caller's frames, which run the hook.
    """
    found: list[tuple[str, int]] = []
    try:
        import psutil

        for conn in psutil.Process().net_connections(kind="tcp"):
            if conn.status == psutil.CONN_LISTEN and conn.laddr:
                found.append((conn.laddr.ip, conn.laddr.port))
    except Exception:  # no socket list on this platform: uvicorn's configuration remains
        log.debug("cannot list the listening sockets", exc_info=True)
    frame = sys._getframe(1)
    while frame is not None:
        config = getattr(frame.f_locals.get("self"), "config", None)
        if type(config).__module__ == "uvicorn.config":
            if config.uds is None and config.fd is None:
                found.append((str(config.host), int(config.port)))
            break
        frame = frame.f_back
    return found


def check_bind(settings: Settings, addresses: list[tuple[str, int]]) -> None:
    """Raise :class:`UnsafeBind` if any of ``addresses`` is non-loopback without a token."""
    if settings.token_value() is not None:
        return
    public = sorted({f"{h}:{p}" for h, p in addresses if not is_loopback(h)})
    if public:
        raise UnsafeBind(
            f"refusing to start: the server listens on {', '.join(public)}, reachable from "
            "other machines, and no token is set (set TWEEZERS_TOKEN, or bind 127.0.0.1)"
        )


@asynccontextmanager
async def lifespan(app: FastAPI):
    settings: Settings = app.state.settings
    single_threaded_blas()
    try:
        check_bind(settings, listening_addresses())
    except UnsafeBind as exc:
        log.error("%s", exc)
        raise
    store = Store(settings.database)
    if store.recovered:
        log.warning("marked %d unfinished session(s) interrupted", len(store.recovered))
    manager = SessionManager(store, settings)
    manager.warm_up()  # numba and the pipeline load in a worker thread; health waits for it
    app.state.store = store
    app.state.manager = manager
    app.state.calibrations = None  # created on the first /api/calibrations request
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
        calibrations = getattr(app.state, "calibrations", None)
        if calibrations is not None:
            await calibrations.shutdown()
        await manager.shutdown()
        store.close()


def public_errors(errors: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Validation errors fit for JSON: no exception objects, NaN or lone surrogates."""
    out = []
    for err in errors:
        err = dict(err)
        err.pop("ctx", None)  # holds the exception object; the message says it all
        err["loc"] = untagged(err.get("loc", ()), err.get("type", ""))  # no union tag between "sample" and its field
        out.append(finite_or_none(without_surrogates(err)))
    return out


async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    """422 with the field in ``loc`` and in the message; never a 500 for odd input."""
    errors = public_errors(jsonable_encoder(exc.errors()))
    return JSONResponse({"detail": errors}, status_code=422)


async def http_error(request: Request, exc: StarletteHTTPException):
    """HTTP errors as usual, except that a body which is not UTF-8 is a 422 on the body."""
    if exc.status_code == 400 and isinstance(exc.__cause__, UnicodeDecodeError):
        cause = exc.__cause__
        return JSONResponse({"detail": [{
            "loc": ["body", cause.start], "type": "json_invalid",
            "msg": f"the body is not UTF-8 text: byte {cause.start} cannot be decoded",
        }]}, status_code=422)
    return await http_exception_handler(request, exc)


class HostAllowlist:
    """ASGI middleware: a 400 unless the ``Host`` header names this server (DNS rebinding).

    Parameters
    ----------
    app : ASGI app
    names : list of str or None
        Accepted host names or addresses, lower case, without port or brackets; None: any.
    """

    def __init__(self, app: ASGIApp, names: list[str] | None):
        self.app = app
        self.names = None if names is None else frozenset(names)

    @staticmethod
    def host_of(header: str) -> str:
        """The host part of a ``Host`` header (``[v6]:port``, ``name:port`` or ``name``)."""
        header = header.strip().lower()
        if header.startswith("["):
            return header[1:].split("]", 1)[0]
        return header.rsplit(":", 1)[0] if header.count(":") == 1 else header

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if self.names is None or scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        header = next((v.decode("latin-1") for k, v in scope["headers"] if k == b"host"), "")
        if self.host_of(header).rstrip(".") in self.names:
            await self.app(scope, receive, send)
            return
        if scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1008, "reason": "invalid host"})
            return
        response = JSONResponse({"detail": f"invalid Host header {header[:100]!r}: this server "
                                 "answers to its own names only (TWEEZERS_ALLOWED_HOSTS)"},
                                status_code=400)
        await response(scope, receive, send)


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app for ``settings`` (from the environment when None)."""
    settings = settings if settings is not None else Settings()
    # The API docs (/docs, /redoc) serve their scripts from the package, not from a CDN: the
    # instrument must work offline in a lab.
    app = FastAPIOffline(
        title="MEMS tweezers", version=__version__, description=DESCRIPTION, lifespan=lifespan,
        max_body_size=settings.max_body_bytes,
        responses={400: {"model": ErrorPublic, "description": "The Host header names another "
                         "machine (TWEEZERS_ALLOWED_HOSTS)"}},
    )
    app.state.settings = settings
    app.add_exception_handler(RequestValidationError, validation_error)
    app.add_exception_handler(StarletteHTTPException, http_error)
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
    app.add_middleware(HostAllowlist, names=settings.host_names())  # outermost: first check
    return app


app = create_app()
