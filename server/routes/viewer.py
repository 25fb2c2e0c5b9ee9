"""``/api/viewer``: where the live 3D view (viser) of this server is, so the page can embed it."""

from __future__ import annotations

from fastapi import APIRouter, Request
from pydantic import BaseModel, Field

from ..settings import is_loopback

__all__ = ["router", "ViewerPublic", "viewer_url"]

router = APIRouter(prefix="/api/viewer", tags=["viewer"])

_WILDCARDS = ("0.0.0.0", "::", "")


class ViewerPublic(BaseModel):
    """The 3D view: on or off, and its address."""

    enabled: bool = Field(description="True when the 3D view is running")
    url: str | None = Field(None, description="http://host:port of the 3D view, to open or embed")


def viewer_url(bound_host: str, port: int, request_host: str | None) -> str:
    """The address a browser should use for a viewer bound to ``bound_host:port``.

    A viewer bound to every interface is reached under the name the browser used for this
    server (``request_host``); one bound to a single address is reached there.
    """
    host = bound_host
    if host in _WILDCARDS or (is_loopback(host) and request_host and is_loopback(request_host)):
        host = request_host or "127.0.0.1"
    if ":" in host and not host.startswith("["):
        host = f"[{host}]"
    return f"http://{host}:{port}"


@router.get("", response_model=ViewerPublic)
async def viewer(request: Request) -> ViewerPublic:
    """Is the 3D view running, and at which address."""
    v = getattr(request.app.state, "viewer", None)
    if v is None:
        return ViewerPublic(enabled=False)
    return ViewerPublic(enabled=True, url=viewer_url(v.host, v.port, request.url.hostname))
