"""What the client raises: the server's refusals and failures, and an unreachable server."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["ClientError", "ServerUnreachable"]


class ClientError(Exception):
    """The server refused or failed a request.

    Attributes
    ----------
    status : int or None
        The HTTP status code (None: no response, see :class:`ServerUnreachable`).
    detail : Any
        The server's ``detail`` (a string, or FastAPI's list of validation errors).
    message : str
        ``detail`` as one readable line (validation errors as ``field: message``).
    """

    def __init__(self, status: int | None, detail: Any, *, method: str = "", url: str = ""):
        self.status = status
        self.detail = detail
        self.method = method
        self.url = url
        self.message = _detail_text(detail)
        where = f"{method} {url}: " if method else ""
        code = f"HTTP {status}: " if status is not None else ""
        super().__init__(f"{where}{code}{self.message}")


class ServerUnreachable(ClientError):
    """No server answered at the base URL (refused, timed out, name not resolved)."""


def _detail_text(detail: Any) -> str:
    """FastAPI's validation errors (a list of {loc, msg}) as ``a.b: msg; c: msg``."""
    if isinstance(detail, list):
        parts = []
        for err in detail:
            if isinstance(err, Mapping):
                loc = [str(p) for p in err.get("loc", ()) if p not in ("body", "query", "path")]
                msg = str(err.get("msg", err)).removeprefix("Value error, ")
                parts.append(f"{'.'.join(loc)}: {msg}" if loc else msg)
            else:
                parts.append(str(err))
        return "; ".join(parts)
    return str(detail)
