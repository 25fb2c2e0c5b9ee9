"""Shared wiring of the routes: the app's resources and the token check, as ``Annotated`` aliases.

The resources live on ``app.state`` (created in the lifespan hook); routes get them through
these dependencies, so tests can override them instead of patching globals. They are
``async`` so that FastAPI calls them on the event loop, not through its thread pool.

The token rule holds whatever started the app: with a token, every write needs it; without
one, writes are accepted only over loopback (both the client's address and the server's own
address of the connection, ``scope["client"]`` and ``scope["server"]``), so an app bound to
another interface by mistake refuses other machines even before the start-up check of
:mod:`server.main` stops it.
"""

from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import Depends, HTTPException, Request, WebSocket, status
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from .schemas import ErrorPublic
from .sessions import SessionManager
from .settings import Settings, is_loopback
from .store import Store

__all__ = [
    "get_settings",
    "get_store",
    "get_manager",
    "require_token",
    "websocket_token_ok",
    "SettingsDep",
    "StoreDep",
    "ManagerDep",
    "TokenDep",
    "WRITE_RESPONSES",
    "RETRY_AFTER",
    "is_local_connection",
]

WRITE_RESPONSES = {
    401: {"model": ErrorPublic, "description": "Token missing or wrong"},
    403: {"model": ErrorPublic,
          "description": "No token is set and the request did not come over loopback"},
}
"""OpenAPI ``responses`` of a route that needs :data:`TokenDep`."""
RETRY_AFTER = {"Retry-After": {"description": "Seconds to wait before retrying",
                               "schema": {"type": "integer"}}}

# The client and server names of Starlette's in-process TestClient (no network involved).
_IN_PROCESS = ("testclient", "testserver")


def _local(address) -> bool:
    if address is None:  # a Unix socket: this machine only
        return True
    host = str(address[0])
    return is_loopback(host) or host in _IN_PROCESS


def is_local_connection(scope) -> bool:
    """True if both ends of the request's connection are on this machine (loopback)."""
    return _local(scope.get("client")) and _local(scope.get("server"))

_bearer = HTTPBearer(auto_error=False, description="The server's token (when one is set)")
_x_token = APIKeyHeader(name="X-Token", auto_error=False, description="The server's token")


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_store(request: Request) -> Store:
    return request.app.state.store


async def get_manager(request: Request) -> SessionManager:
    return request.app.state.manager


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[Store, Depends(get_store)]
ManagerDep = Annotated[SessionManager, Depends(get_manager)]


def _matches(expected: str, given: str | None) -> bool:
    return given is not None and secrets.compare_digest(expected.encode(), given.encode())


async def require_token(
    request: Request,
    settings: SettingsDep,
    bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    x_token: Annotated[str | None, Depends(_x_token)],
) -> None:
    """401 unless the request carries the token (``Authorization: Bearer`` or ``X-Token``).

    Without a token set: 403 unless the connection is loopback at both ends.
    """
    expected = settings.token_value()
    if expected is None:
        if not is_local_connection(request.scope):
            raise HTTPException(
                status.HTTP_403_FORBIDDEN,
                detail="this server has no token: it accepts writes over loopback only (set "
                       "TWEEZERS_TOKEN to accept them from other machines)",
            )
        return
    given = bearer.credentials if bearer is not None else None
    if _matches(expected, given) or _matches(expected, x_token):
        return
    raise HTTPException(
        status.HTTP_401_UNAUTHORIZED,
        detail="this server needs its token: Authorization: Bearer <token> or X-Token",
        headers={"WWW-Authenticate": "Bearer"},
    )


TokenDep = Annotated[None, Depends(require_token)]


def websocket_token_ok(websocket: WebSocket) -> bool:
    """True if the WebSocket may connect: no token set, or ``?token=``/header carries it."""
    settings: Settings = websocket.app.state.settings
    expected = settings.token_value()
    if expected is None:
        return True
    auth = websocket.headers.get("authorization", "")
    scheme, _, credentials = auth.partition(" ")
    candidates = [
        websocket.query_params.get("token"),
        websocket.headers.get("x-token"),
        credentials if scheme.lower() == "bearer" else None,
    ]
    return any(_matches(expected, c) for c in candidates)
