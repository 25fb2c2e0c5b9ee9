"""``/api/sessions``: create, list, read, abort, delete, export and stream measurement sessions."""

from __future__ import annotations

import asyncio
import logging
from typing import Annotated, Literal

from fastapi import (
    APIRouter,
    HTTPException,
    Query,
    Response,
    WebSocket,
    WebSocketDisconnect,
    status,
)
from fastapi.exceptions import RequestValidationError
from starlette.concurrency import run_in_threadpool

from instrument.config import ConfigError

from .. import export
from ..deps import RETRY_AFTER, WRITE_RESPONSES, ManagerDep, StoreDep, TokenDep, websocket_token_ok
from ..schemas import (
    ErrorPublic,
    SessionCreate,
    SessionList,
    SessionPublic,
    StatusChangePublic,
)
from ..sessions import QueueFull, SessionBusy, SessionNotFound
from ..stream import result_message, session_status_message

__all__ = ["router"]

log = logging.getLogger(__name__)
router = APIRouter(prefix="/api/sessions", tags=["sessions"])

_NOT_FOUND = {404: {"model": ErrorPublic, "description": "No session with that id"}}
WS_POLICY_VIOLATION = 1008


def _not_found(session_id: str) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, detail=f"no session {session_id!r}")


@router.post(
    "", response_model=SessionPublic, status_code=status.HTTP_201_CREATED,
    responses={
        **WRITE_RESPONSES,
        413: {"model": ErrorPublic, "description": "Body larger than TWEEZERS_MAX_BODY_BYTES"},
        422: {"description": "A field out of range or beyond the server's bounds (named in loc)"},
        503: {"model": ErrorPublic, "headers": RETRY_AFTER,
              "description": "The queue is full (TWEEZERS_MAX_QUEUED; retry after Retry-After "
                             "seconds) or the server is shutting down"},
    },
)
async def create_session(body: SessionCreate, manager: ManagerDep, _: TokenDep):
    """Start a measurement session (queued if its backend is busy); stored before 201."""
    try:
        return manager.create(body)
    except ConfigError as exc:
        raise RequestValidationError(
            [{"loc": ("body", *exc.loc), "msg": exc.msg, "type": "value_error", "input": None}]
        ) from None
    except QueueFull as exc:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, detail=str(exc),
                            headers={"Retry-After": str(exc.retry_after)}) from None
    except RuntimeError as exc:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, detail=str(exc)) from None


@router.get("", response_model=SessionList)
async def list_sessions(
    manager: ManagerDep,
    store: StoreDep,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=2**63 - 1)] = 0,  # SQLite INTEGER range
):
    """Sessions, newest first."""
    rows, total = store.list_sessions(limit, offset)
    return {"items": [manager.public(r) for r in rows], "total": total,
            "limit": limit, "offset": offset}


@router.get("/{session_id}", response_model=SessionPublic, responses=_NOT_FOUND)
async def get_session(session_id: str, manager: ManagerDep):
    """One session, with its live phase, progress and (partial) result."""
    try:
        return manager.get(session_id)
    except SessionNotFound:
        raise _not_found(session_id) from None


@router.get("/{session_id}/history", response_model=list[StatusChangePublic],
            responses=_NOT_FOUND)
async def get_history(session_id: str, store: StoreDep):
    """The session's status and phase changes, oldest first."""
    if store.get_session(session_id) is None:
        raise _not_found(session_id)
    return store.history(session_id)


@router.post("/{session_id}/abort", response_model=SessionPublic,
             status_code=status.HTTP_202_ACCEPTED, responses={**_NOT_FOUND, **WRITE_RESPONSES})
async def abort_session(session_id: str, manager: ManagerDep, _: TokenDep):
    """Stop driving the device now; the session ends ``aborted`` and keeps its data."""
    try:
        return manager.abort(session_id)
    except SessionNotFound:
        raise _not_found(session_id) from None


@router.delete("/{session_id}", status_code=status.HTTP_204_NO_CONTENT,
               responses={**_NOT_FOUND, **WRITE_RESPONSES,
                          409: {"description": "The session is queued or running"}})
async def delete_session(session_id: str, manager: ManagerDep, _: TokenDep) -> Response:
    """Remove a finished session with its history and traces."""
    try:
        manager.delete(session_id)
    except SessionNotFound:
        raise _not_found(session_id) from None
    except SessionBusy as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, detail=str(exc)) from None
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get(
    "/{session_id}/data",
    response_class=Response,
    responses={
        **_NOT_FOUND,
        200: {"description": "Raw traces t, theta2, theta4, tau2, v2, v4, phase with metadata",
              "content": {media: {} for media in export.MEDIA_TYPES.values()}},
    },
)
async def get_data(
    session_id: str,
    manager: ManagerDep,
    store: StoreDep,
    format: Annotated[Literal["csv", "json", "hdf5"], Query(description="File format")] = "csv",
    max_points: Annotated[int | None, Query(
        ge=2, le=10_000_000, description="Keep every n-th sample so that at most this many remain "
        "(for plotting); all samples when absent")] = None,
):
    """The raw traces stored so far, with units, configuration and result."""
    try:
        session = manager.get(session_id)
    except SessionNotFound:
        raise _not_found(session_id) from None

    def build() -> tuple[bytes, str]:
        traces = store.read_traces(session_id)
        n = len(traces["t"])
        if max_points is not None and n > max_points:
            step = -(-n // max_points)
            traces = {name: column[::step] for name, column in traces.items()}
        return export.export(session, traces, format)

    content, media_type = await run_in_threadpool(build)
    filename = f"session-{session_id}.{format}"
    return Response(content, media_type=media_type,
                    headers={"Content-Disposition": f'attachment; filename="{filename}"'})


@router.websocket("/{session_id}/stream")
async def stream_session(websocket: WebSocket, session_id: str):
    """JSON messages ``status``, ``frame``, ``estimate``, ``result`` while the session runs."""
    if not websocket_token_ok(websocket):
        await _deny(websocket, status.HTTP_401_UNAUTHORIZED, "token missing or wrong")
        return
    manager = websocket.app.state.manager
    try:
        session = manager.get(session_id)
    except SessionNotFound:
        await _deny(websocket, status.HTTP_404_NOT_FOUND, f"no session {session_id!r}")
        return
    queue = manager.subscribe(session_id)  # same loop turn as get(): no missed transition
    await websocket.accept()
    try:
        if queue is None:  # finished: its final status and result, then close
            await websocket.send_text(session_status_message(session, final=True).text)
            if session.get("result") is not None:
                await websocket.send_text(
                    result_message(session_id, session["result"], final=True).text
                )
            await websocket.close()
            return
        await websocket.send_text(session_status_message(session).text)
        await _pump(websocket, queue)
    except WebSocketDisconnect:
        pass
    finally:
        if queue is not None:
            manager.unsubscribe(session_id, queue)


async def _pump(websocket: WebSocket, queue) -> None:
    """Send queued messages until the session ends or the client goes away."""
    closed = asyncio.ensure_future(_wait_disconnect(websocket))
    try:
        while True:
            getter = asyncio.ensure_future(queue.get())
            done, _ = await asyncio.wait({getter, closed}, return_when=asyncio.FIRST_COMPLETED)
            if closed in done:
                getter.cancel()
                return
            message = getter.result()
            if message is None:
                break
            await websocket.send_text(message.text)
        await websocket.close()
    finally:
        closed.cancel()


async def _wait_disconnect(websocket: WebSocket) -> None:
    """Read (and ignore) client messages until it disconnects."""
    while True:
        message = await websocket.receive()
        if message["type"] == "websocket.disconnect":
            return


async def _deny(websocket: WebSocket, code: int, reason: str) -> None:
    """Refuse the handshake with an HTTP status (close 1008 if the server cannot)."""
    try:
        await websocket.send_denial_response(Response(reason, status_code=code))
    except RuntimeError:
        await websocket.close(code=WS_POLICY_VIOLATION, reason=reason)
