"""``/api/sessions``: create, list, read, abort, delete, export and stream measurement sessions."""

from __future__ import annotations

import asyncio
import logging
import os
from collections.abc import Iterator
from typing import Annotated, BinaryIO, Literal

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
from fastapi.responses import StreamingResponse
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
from ..store import Store, StoreFull, is_disk_full
from ..stream import result_message, session_status_message

__all__ = ["router"]

log = logging.getLogger(__name__)
router = APIRouter(prefix="/api/sessions", tags=["sessions"])

_NOT_FOUND = {404: {"model": ErrorPublic, "description": "No session with that id"}}
_DISK_FULL = {507: {"model": ErrorPublic, "description": "The disk holding the session store is full"}}
WS_POLICY_VIOLATION = 1008
FILE_PIECE = 1 << 20  # [bytes] read and sent at a time from an HDF5 export's temporary file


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


def _disk_full(exc: BaseException) -> HTTPException:
    return HTTPException(status.HTTP_507_INSUFFICIENT_STORAGE, detail=str(exc) if isinstance(
        exc, StoreFull) else f"the disk is full: {exc}; free space or delete sessions")


@router.delete("/{session_id}", status_code=status.HTTP_204_NO_CONTENT,
               responses={**_NOT_FOUND, **_DISK_FULL, **WRITE_RESPONSES,
                          409: {"description": "The session is queued or running"}})
async def delete_session(session_id: str, manager: ManagerDep, _: TokenDep) -> Response:
    """Remove a finished session with its history and traces; its space goes back to the disk.

    The deletion runs in a worker thread (a long session's traces take a while to remove):
    the server keeps answering meanwhile.
    """
    try:
        await run_in_threadpool(manager.delete, session_id)
    except SessionNotFound:
        raise _not_found(session_id) from None
    except SessionBusy as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, detail=str(exc)) from None
    except StoreFull as exc:
        raise _disk_full(exc) from None
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get(
    "/{session_id}/data",
    response_class=Response,
    responses={
        **_NOT_FOUND,
        **_DISK_FULL,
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
    """The raw traces stored so far, with units, configuration and result.

    Streamed from the store a block at a time (CSV and JSON as they are written; HDF5 written
    to a temporary file beside the database in a worker thread, then sent): the server's
    memory does not grow with the session's length and it keeps answering meanwhile. A
    running session's export holds the samples stored when the request came.
    """
    try:
        session = manager.get(session_id)
    except SessionNotFound:
        raise _not_found(session_id) from None
    summary = await run_in_threadpool(store.trace_summary, session_id)
    source = export.TraceSource.from_blocks(
        summary.samples, summary.phases,
        lambda: store.iter_trace_chunks(session_id, summary.last_seq),
    ).at_most(max_points)
    headers = {"Content-Disposition": f'attachment; filename="session-{session_id}.{format}"'}
    media_type = export.MEDIA_TYPES[format]
    if format != "hdf5":
        return StreamingResponse(export.stream(format, session, source), media_type=media_type,
                                 headers=headers)
    try:
        file = await run_in_threadpool(_hdf5_file, store, session, source)
    except OSError as exc:
        if is_disk_full(exc):
            raise _disk_full(exc) from None
        raise
    headers["Content-Length"] = str(os.fstat(file.fileno()).st_size)
    return StreamingResponse(_pieces(file), media_type=media_type, headers=headers)


def _hdf5_file(store: Store, session: dict, source: export.TraceSource) -> BinaryIO:
    """Write the HDF5 export to a scratch file beside the database; return it open, unlinked.

    Unlinked at once (POSIX): its space returns to the disk when the response closes it,
    even if the client goes away or the server dies.
    """
    path = store.scratch_file(".h5")
    try:
        try:
            export.write_hdf5(session, source, path)
        except Exception as exc:
            if "No space left" in str(exc) and not is_disk_full(exc):  # h5py drops the errno
                raise OSError(28, f"no space left on the disk writing {path.name}") from exc
            raise
        file = open(path, "rb")  # noqa: SIM115 - closed by _pieces
    finally:
        try:
            path.unlink()
        except OSError:  # pragma: no cover - not on POSIX: removed at the next start
            log.warning("could not remove %s", path)
    return file


def _pieces(file: BinaryIO) -> Iterator[bytes]:
    """The file's bytes :data:`FILE_PIECE` at a time (read in a worker thread), then close it."""
    try:
        while piece := file.read(FILE_PIECE):
            yield piece
    finally:
        file.close()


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
