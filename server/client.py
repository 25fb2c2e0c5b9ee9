"""A small synchronous client of the instrument's REST API (API.md), with typed results.

>>> from server.client import TweezersClient
>>> with TweezersClient("http://127.0.0.1:8000") as tw:                  # doctest: +SKIP
...     s = tw.create_session(sample={"k": 0.01, "c": 0.001}, seed=1)
...     s = tw.wait(s.id, on_progress=lambda s: print(s.phase, s.progress))
...     print(s.result.stiffness.value, s.result.damping.value)
...     traces = tw.data(s.id, "hdf5")                # parsed: metadata, columns, arrays

Every error the server reports (4xx, 5xx) raises :class:`ClientError` with the HTTP status
and the server's ``detail`` message; a server that cannot be reached raises
:class:`ServerUnreachable` (a ``ClientError`` whose ``status`` is None). Results are frozen
dataclasses that keep only the fields they know, so a newer server's extra fields do not
break an older client (``Session.raw`` holds the whole JSON object).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import httpx

from . import export

__all__ = [
    "TweezersClient",
    "ClientError",
    "ServerUnreachable",
    "Estimate",
    "Ratio",
    "FrequencyPoint",
    "Result",
    "Session",
    "SteadyState",
    "Health",
    "Device",
    "TERMINAL_STATUSES",
]

# A session in one of these states will not change any more.
TERMINAL_STATUSES = frozenset({"completed", "failed", "aborted", "interrupted"})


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


def _build(cls, data: Mapping[str, Any] | None, **nested):
    """An instance of the dataclass ``cls`` from the known keys of ``data``."""
    if data is None:
        return None
    names = {f.name for f in fields(cls)}
    kwargs = {k: v for k, v in data.items() if k in names}
    for key, conv in nested.items():
        if key in kwargs:
            kwargs[key] = conv(kwargs[key])
    if "raw" in names:
        kwargs["raw"] = dict(data)
    return cls(**kwargs)


@dataclass(frozen=True)
class Estimate:
    """An estimated quantity with its one-sigma uncertainty (None: not resolvable)."""

    value: float | None
    std: float | None
    unit: str
    method: str
    note: str = ""

    @classmethod
    def from_json(cls, data: Mapping[str, Any] | None) -> Estimate | None:
        return _build(cls, data)


@dataclass(frozen=True)
class Ratio:
    """A complex ratio: magnitude and phase [rad] with one-sigma uncertainties."""

    magnitude: float | None
    phase: float | None
    magnitude_std: float | None = None
    phase_std: float | None = None

    @classmethod
    def from_json(cls, data: Mapping[str, Any] | None) -> Ratio | None:
        return _build(cls, data)


@dataclass(frozen=True)
class FrequencyPoint:
    """One excitation frequency ``omega`` [rad/s]: measured (a session) or modelled.

    ``theta4_over_tau2`` in rad/(N m), ``theta4_over_theta2`` dimensionless; the damping
    estimates [N s/m] exist only in a measurement's result.
    """

    omega: float
    theta4_over_tau2: Ratio
    theta4_over_theta2: Ratio
    damping_from_amplitude: float | None = None
    damping_from_phase: float | None = None
    phase_branch: str = ""
    amplitude_theta4: float | None = None
    settle_periods: int = 0

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> FrequencyPoint:
        return _build(
            cls, data, theta4_over_tau2=Ratio.from_json, theta4_over_theta2=Ratio.from_json
        )


@dataclass(frozen=True)
class Result:
    """A session's result: k and c with uncertainties, the grip point, every estimate."""

    stiffness: Estimate
    damping: Estimate | None = None
    operating_point: dict[str, float | None] = field(default_factory=dict)
    per_frequency: list[FrequencyPoint] = field(default_factory=list)
    estimates: list[Estimate] = field(default_factory=list)

    @classmethod
    def from_json(cls, data: Mapping[str, Any] | None) -> Result | None:
        return _build(
            cls,
            data,
            stiffness=Estimate.from_json,
            damping=Estimate.from_json,
            per_frequency=lambda items: [FrequencyPoint.from_json(d) for d in items],
            estimates=lambda items: [Estimate.from_json(d) for d in items],
        )


@dataclass(frozen=True)
class Session:
    """One measurement session as the server shows it (``GET /api/sessions/{id}``).

    ``status``: queued, running, completed, failed, aborted or interrupted; ``phase``: grip,
    stiffness, excitation, analysis or done; ``progress`` in [0, 1]; timestamps as the
    server's ISO 8601 strings; ``config`` the normalised request (with the seed and the
    software version); ``raw`` the whole JSON object.
    """

    id: str
    status: str
    name: str = ""
    backend: str = ""
    phase: str | None = None
    progress: float = 0.0
    created_at: str | None = None
    started_at: str | None = None
    finished_at: str | None = None
    config: dict[str, Any] = field(default_factory=dict)
    error: str | None = None
    result: Result | None = None
    queue_position: int | None = None
    samples: int = 0
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Session:
        return _build(cls, data, result=Result.from_json)

    @property
    def done(self) -> bool:
        """True once the session will not change any more."""
        return self.status in TERMINAL_STATUSES


@dataclass(frozen=True)
class SteadyState:
    """The static grip point of the model (paper, Eqs. 17-18).

    ``theta2``, ``theta4`` jaw rotations [rad], ``theta3`` inclination of the sample [rad],
    ``u`` deformation of the sample [m] (compression < 0), ``tau2`` the grip torque [N m].
    """

    theta2: float
    theta4: float
    theta3: float
    u: float
    tau2: float | None = None

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> SteadyState:
        return _build(cls, data)


@dataclass(frozen=True)
class Health:
    """``GET /api/health``: ``ok`` is True when the server, its store and backend are ready."""

    status: str
    ok: bool
    backend: str = ""
    version: str = ""
    running: int = 0
    queued: int = 0
    detail: str = ""
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)


@dataclass(frozen=True)
class Device:
    """``GET /api/device``: the backend in use and the gripper's parameters."""

    backend: str
    model: str = ""
    version: str = ""
    hardware_address: str | None = None
    max_simulated_sessions: int | None = None
    params: dict[str, Any] = field(default_factory=dict)
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)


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
        return SteadyState.from_json({"tau2": tau2, **data})

    def model_frequency_response(
        self, k: float, c: float, tau2: float = -2e-9, omegas: Sequence[float] = (5.0,)
    ) -> list[FrequencyPoint]:
        """``GET /api/model/frequency-response``: the linearized model's theta4/tau2 and
        theta4/theta2 at each ``omegas`` [rad/s] for the sample (k, c) gripped at ``tau2``."""
        params = [("k", k), ("c", c), ("tau2", tau2)] + [("omega", w) for w in omegas]
        data = self._json("GET", "/api/model/frequency-response", params=params)
        return [FrequencyPoint.from_json(d) for d in data]
