"""Shared wiring of the routes: the app's resources and the token check, as ``Annotated`` aliases.

The resources live on ``app.state`` (created in the lifespan hook); routes get them through
these dependencies, so tests can override them instead of patching globals. They are
``async`` so that FastAPI calls them on the event loop, not through its thread pool.
"""

from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import Depends, HTTPException, Request, WebSocket, status
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from .sessions import SessionManager
from .settings import Settings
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
]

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
    settings: SettingsDep,
    bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    x_token: Annotated[str | None, Depends(_x_token)],
) -> None:
    """401 unless the request carries the token (``Authorization: Bearer`` or ``X-Token``)."""
    expected = settings.token_value()
    if expected is None:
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
