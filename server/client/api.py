"""The HTTP client of one instrument server: sessions, their data, the model, health."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import replace
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import httpx

from .. import export
from .errors import ClientError, ServerUnreachable
from .types import (
    Device,
    FrequencyPoint,
    Health,
    Session,
    SteadyState,
    _build,
    from_dict,
)

__all__ = ["TweezersClient"]


def _merge(base: dict, extra: Mapping) -> dict:
    """``base`` updated by ``extra``, nested dicts merged key by key."""
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merge(dict(out[key]), value)
        else:
            out[key] = value
    return out


class TweezersClient:
    """Synchronous client of one instrument server.

    Parameters
    ----------
    base_url : str
        The server's root URL, e.g. ``http://127.0.0.1:8000`` (the API is under ``/api``).
    token : str, optional
        The server's token, sent as ``Authorization: Bearer <token>`` on every request and
        WebSocket (required by a server that has one for anything that changes state).
    timeout : float
        Seconds to wait for each HTTP response.
    transport : httpx.BaseTransport, optional
        For tests or custom networking (passed to :class:`httpx.Client`).
    """

    def __init__(
        self,
        base_url: str = "http://127.0.0.1:8000",
        token: str | None = None,
        timeout: float = 10.0,
        *,
        transport: httpx.BaseTransport | None = None,
    ):
        parts = urlsplit(base_url)
        if parts.scheme not in ("http", "https") or not parts.netloc:
            raise ValueError(f"base_url must be an http(s) URL like http://127.0.0.1:8000, got {base_url!r}")
        self.base_url = base_url.rstrip("/")
        self.token = token or None
        headers = {"Accept": "application/json"}
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        self._http = httpx.Client(
            base_url=self.base_url, headers=headers, timeout=timeout, transport=transport
        )

    # -- plumbing ----------------------------------------------------------------------

    def close(self) -> None:
        """Close the connection pool."""
        self._http.close()

    def __enter__(self) -> TweezersClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _request(self, method: str, path: str, **kwargs) -> httpx.Response:
        url = f"{self.base_url}{path}"
        try:
            response = self._http.request(method, path, **kwargs)
        except httpx.TransportError as exc:
            raise ServerUnreachable(
                None, f"no server at {self.base_url} ({type(exc).__name__}: {exc})",
                method=method, url=url,
            ) from exc
        if response.status_code >= 400:
            try:
                body = response.json()
                detail = body.get("detail", body) if isinstance(body, Mapping) else body
            except ValueError:
                detail = response.text or response.reason_phrase
            raise ClientError(response.status_code, detail, method=method, url=url)
        return response

    def _json(self, method: str, path: str, **kwargs) -> Any:
        return self._request(method, path, **kwargs).json()

    # -- server ------------------------------------------------------------------------

    def health(self) -> Health:
        """``GET /api/health``; a server that is up but not ready answers 503 (ClientError)."""
        data = self._json("GET", "/api/health")
        return _build(Health, {**data, "ok": data.get("status") == "ok"})

    def device(self) -> Device:
        """``GET /api/device``: the backend in use and the gripper's parameters."""
        return _build(Device, self._json("GET", "/api/device"))

    # -- sessions ----------------------------------------------------------------------

    def create_session(self, config: Mapping[str, Any] | None = None, /, **fields: Any) -> Session:
        """``POST /api/sessions``: start a measurement.

        Parameters
        ----------
        config : mapping, optional
            The request body of API.md (``sample``, ``protocol``, ``controller``, ``noise``,
            ``seed``, ``pace``, ...).
        **fields
            Merged into ``config`` (nested dicts key by key), e.g.
            ``create_session(sample={"k": 0.01, "c": 0.001}, seed=1)``.

        Raises
        ------
        ClientError
            With status 422 and the server's message naming the field for a request out of
            range (negative k, amplitude reversing the torque, ...).
        """
        body = _merge(dict(config or {}), fields)
        return Session.from_json(self._json("POST", "/api/sessions", json=body))

    def get_session(self, session_id: str) -> Session:
        """``GET /api/sessions/{id}``."""
        return Session.from_json(self._json("GET", f"/api/sessions/{session_id}"))

    def list_sessions(self, limit: int | None = None, offset: int | None = None) -> list[Session]:
        """``GET /api/sessions``: one page of sessions, newest first."""
        params = {k: v for k, v in (("limit", limit), ("offset", offset)) if v is not None}
        data = self._json("GET", "/api/sessions", params=params)
        items = data["items"] if isinstance(data, Mapping) else data
        return [Session.from_json(d) for d in items]

    def abort(self, session_id: str) -> Session:
        """``POST /api/sessions/{id}/abort``: stop driving the device; the data is kept."""
        response = self._request("POST", f"/api/sessions/{session_id}/abort")
        try:
            data = response.json()
        except ValueError:
            data = None
        if isinstance(data, Mapping) and "id" in data and "status" in data:
            return Session.from_json(data)
        return self.get_session(session_id)

    def delete(self, session_id: str) -> None:
        """``DELETE /api/sessions/{id}``: remove a finished session and its data."""
        self._request("DELETE", f"/api/sessions/{session_id}")

    def wait(
        self,
        session_id: str,
        on_progress: Callable[[Session], None] | None = None,
        poll: float = 0.2,
        timeout: float | None = None,
        *,
        stream: bool = False,
    ) -> Session:
        """Follow a session until it finishes; return its final state.

        Parameters
        ----------
        session_id : str
        on_progress : callable, optional
            Called with a :class:`Session` whenever its status, phase or progress changes.
        poll : float
            Seconds between two ``GET`` of the session when polling [s].
        timeout : float, optional
            Give up after this many seconds (``TimeoutError``); None waits for ever.
        stream : bool
            Follow the WebSocket stream (status messages as they happen) instead of
            polling; falls back to polling if the stream cannot be opened.
        """
        if poll <= 0:
            raise ValueError("poll must be > 0 s")
        deadline = None if timeout is None else time.monotonic() + timeout
        session = self.get_session(session_id)
        last = None

        def report(s: Session) -> None:
            nonlocal last
            key = (s.status, s.phase, round(s.progress, 4))
            if on_progress is not None and key != last:
                on_progress(s)
            last = key

        report(session)
        if stream and not session.done:
            try:
                for message in self.stream(session_id, timeout=timeout):
                    kind = message.get("type")
                    if kind == "status":
                        changes = {k: message[k] for k in ("status", "phase", "progress",
                                                           "queue_position")
                                   if message.get(k) is not None}
                        session = replace(session, **changes)
                        report(session)
                    if deadline is not None and time.monotonic() > deadline:
                        break
            except (OSError, ClientError, TimeoutError):
                pass  # no stream (closed, refused): polling below finds the state
            session = self.get_session(session_id)
            report(session)
        while not session.done:
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(
                    f"session {session_id} still {session.status} after {timeout} s"
                )
            time.sleep(poll)
            session = self.get_session(session_id)
            report(session)
        return session

    def stream(self, session_id: str, timeout: float | None = None) -> Iterator[dict]:
        """The session's WebSocket messages (``status``, ``frame``, ``estimate``, ``result``).

        Yields each JSON message as a dict until the server closes the stream.
        """
        from websockets.exceptions import ConnectionClosed, InvalidStatus
        from websockets.sync.client import connect

        parts = urlsplit(self.base_url)
        scheme = "wss" if parts.scheme == "https" else "ws"
        url = urlunsplit((scheme, parts.netloc, f"{parts.path}/api/sessions/{session_id}/stream", "", ""))
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
        try:
            ws = connect(url, additional_headers=headers, open_timeout=10, max_size=None)
        except InvalidStatus as exc:
            raise ClientError(exc.response.status_code, "WebSocket refused", method="WS", url=url) from exc
        with ws:
            while True:
                try:
                    text = ws.recv(timeout=timeout)
                except ConnectionClosed:
                    return
                yield json.loads(text)

    def data(self, session_id: str, format: str = "csv", *, parse: bool = True):
        """``GET /api/sessions/{id}/data?format=...``: the raw traces.

        Parameters
        ----------
        format : {"csv", "json", "hdf5"}
        parse : bool
            True: return :class:`server.export.Traces` (metadata, columns, arrays); False:
            the file's bytes, ready to save.
        """
        if format not in export.FORMATS:
            raise ValueError(f"format must be one of {', '.join(export.FORMATS)}, got {format!r}")
        response = self._request(
            "GET", f"/api/sessions/{session_id}/data", params={"format": format},
            headers={"Accept": "*/*"},
        )
        return export.read(response.content, format) if parse else response.content

    # -- the model ---------------------------------------------------------------------

    def model_steady_state(self, k: float, tau2: float = -2e-9) -> SteadyState:
        """``GET /api/model/steady-state``: the grip point for stiffness ``k`` [N/m] at
        grip torque ``tau2`` [N m]."""
        data = self._json("GET", "/api/model/steady-state", params={"k": k, "tau2": tau2})
        return from_dict(SteadyState, {"tau2": tau2, **data})

    def model_frequency_response(
        self, k: float, c: float, tau2: float = -2e-9, omegas: Sequence[float] = (5.0,)
    ) -> list[FrequencyPoint]:
        """``GET /api/model/frequency-response``: the linearized model's theta4/tau2 and
        theta4/theta2 at each ``omegas`` [rad/s] for the sample (k, c) gripped at ``tau2``."""
        params = [("k", k), ("c", c), ("tau2", tau2)] + [("omega", w) for w in omegas]
        data = self._json("GET", "/api/model/frequency-response", params=params)
        return [from_dict(FrequencyPoint, d) for d in data]
