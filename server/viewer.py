"""Live 3D view of the tweezers in viser: the GUI panel, the session events and the replay.

:class:`Viewer` runs a viser server beside the web server. It listens to the session
manager's events (:meth:`Viewer.on_event`), keeps only the newest sample, and redraws at a
bounded rate (``fps``) in its own thread, so a measurement never waits for the view. Real
rotations are around 1e-3 rad: the view draws them magnified by a factor chosen in its GUI
panel (the scene itself is :mod:`server.viewer_scene`, the panel's text
:mod:`server.viewer_text`). The panel also shows the phase, the live amplitude and phase at
the current frequency, the result, and replays the motion of a stored session.

The view is **shared**: viser sends the same scene to every browser, so a replay started by
one viewer is seen by all, and any viewer can stop it (the panel says so). Its controls are
bounded (speed in [:data:`MIN_SPEED`, :data:`MAX_SPEED`], a replay lasts at most
:data:`MAX_REPLAY_SECONDS`) so that nobody can hold the view.

viser has no authentication: a server bound beyond loopback serves the view on loopback only
(:func:`viewer_host`); it is reached from another machine through an SSH tunnel.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import viser

from instrument.events import (
    Frames,
    FrequencyEstimate,
    ResultReady,
    Status,
    StiffnessEstimate,
)
from instrument.params import DEFAULT_GRIPPER, GripperParams

from .sessions import SessionUpdate
from .settings import is_loopback
from .store import FINISHED
from .viewer_geometry import MAX_MAGNIFICATION, Pose, auto_magnification, pose
from .viewer_scene import Scene, ViewState
from .viewer_text import as_result, estimate_md, result_md, stiffness_md, stored_md

__all__ = ["Viewer", "DEFAULT_MAGNIFICATION", "MIN_SPEED", "MAX_SPEED", "MAX_REPLAY_SECONDS",
           "SHARED_NOTE", "start_viewer", "viewer_host"]

log = logging.getLogger(__name__)

DEFAULT_MAGNIFICATION = 10.0
NO_SESSION = "(none)"
MIN_SPEED, MAX_SPEED = 0.05, 20.0  # replay speed, times the session's own time
MAX_REPLAY_SECONDS = 600.0  # [s] of wall time a replay may last (faster if it would be longer)
SHARED_NOTE = ("The view is shared: every browser sees the same replay, and anyone can stop "
               "it.")


def viewer_host(host: str) -> str:
    """Where the view listens for a server bound to ``host``: there if it is loopback, else
    on loopback (viser has no authentication; reach it through an SSH tunnel)."""
    if is_loopback(host):
        return host
    return "::1" if ":" in host else "127.0.0.1"


class Viewer:
    """The viser server showing the tweezers, live and in replay.

    Parameters
    ----------
    host, port : str, int
        Where the viser server listens (port 0: any free port).
    gripper : GripperParams
        Geometry to draw (Table 1).
    fps : float
        Highest redraw rate [Hz]; each redraw shows the newest sample only.
    traces : callable, optional
        ``traces(session_id) -> {"t", "theta2", "theta4", "tau2", ...}`` arrays, for replay.
    sessions : callable, optional
        ``sessions() -> [session_id, ...]``: the stored sessions that can be replayed.
    results : callable, optional
        ``results(session_id) -> dict | None``: a stored session's result, shown in replay.
    clock : callable
        Monotonic wall clock [s], for the replay's timing.

    Attributes
    ----------
    nodes : dict
        The viser scene handles by name (``"jaw2"``, ``"jaw4"``, ``"sample"``, ...).
    magnification : float
        The current factor on the drawn rotations.
    """

    def __init__(
        self,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        gripper: GripperParams = DEFAULT_GRIPPER,
        fps: float = 30.0,
        traces: Callable[[str], Mapping[str, Sequence[float]]] | None = None,
        sessions: Callable[[], Sequence[str]] | None = None,
        results: Callable[[str], Mapping | None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        if not 1 <= fps <= 120:
            raise ValueError(f"fps must be between 1 and 120 Hz, got {fps!r}")
        self.gripper = gripper
        self.fps = float(fps)
        self._traces = traces
        self._sessions = sessions
        self._results = results
        self._clock = clock
        self._lock = threading.Lock()
        self._state = ViewState()
        self._dirty = True
        self._live: str | None = None  # the session the view follows
        self._live_done = False  # ... has finished: the next session to speak takes the view
        self._stop = threading.Event()
        self._replay_stop = threading.Event()
        self._replay_thread: threading.Thread | None = None
        # viser prints a banner of its own whatever ``verbose`` says; the server prints the
        # view's URL itself, once it is bound (``tweezers serve``)
        with contextlib.redirect_stdout(io.StringIO()):
            self.server = viser.ViserServer(host=host, port=port, label="MEMS tweezers",
                                            verbose=False)
        self.scene = Scene(self.server, gripper)
        self.nodes = self.scene.nodes
        self.tunnel_hint = ""  # how to reach the view from elsewhere, when it is loopback-only
        self._build_gui()
        self.redraw()
        self._thread = threading.Thread(target=self._render_loop, name="viewer", daemon=True)
        self._thread.start()

    # -- where it is ---------------------------------------------------------------------
    @property
    def host(self) -> str:
        """The address the viser server is bound to."""
        return self.server.get_host()

    @property
    def port(self) -> int:
        """The port it listens on (the one bound, if 0 or a busy port was asked for)."""
        return self.server.get_port()

    @property
    def url(self) -> str:
        """``http://host:port`` of the view (loopback for a wildcard bind)."""
        host = self.host
        if host in ("0.0.0.0", "::", ""):
            host = "127.0.0.1"
        if ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{self.port}"

    @property
    def magnification(self) -> float:
        """Factor on the drawn rotations (the GUI slider); setting it clips to [1, 200]."""
        return float(self._gui["magnification"].value)

    @magnification.setter
    def magnification(self, value: float) -> None:
        if not math.isfinite(value) or value <= 0:
            raise ValueError(f"magnification must be > 0, got {value!r}")
        self._gui["magnification"].value = float(np.clip(value, 1.0, MAX_MAGNIFICATION))
        self.mark_dirty()

    def _build_gui(self) -> None:
        gui = self.server.gui
        w: dict[str, object] = {}
        w["status"] = gui.add_markdown("**No session yet.** Start one from the dashboard.")
        w["progress"] = gui.add_progress_bar(0.0)
        with gui.add_folder("View"):
            w["magnification"] = gui.add_slider(
                "Magnification ×", min=1.0, max=MAX_MAGNIFICATION, step=0.5,
                initial_value=DEFAULT_MAGNIFICATION,
                hint="Rotations and the sample deformation are drawn this many times larger",
            )
            w["auto"] = gui.add_checkbox(
                "Auto at grip", True,
                hint="Fit the magnification to the strain when a session has gripped",
            )
            w["fit"] = gui.add_button("Fit to the current strain")
            w["scale"] = gui.add_markdown("")
        with gui.add_folder("Current frequency"):
            w["estimate"] = gui.add_markdown("—")
        with gui.add_folder("Result"):
            w["result"] = gui.add_markdown("—")
        with gui.add_folder("Replay"):
            w["session"] = gui.add_dropdown("Session", (NO_SESSION,), initial_value=NO_SESSION)
            w["speed"] = gui.add_number("Speed ×", 1.0, min=MIN_SPEED, max=MAX_SPEED, step=0.05,
                                        hint=f"Between {MIN_SPEED:g} and {MAX_SPEED:g}")
            w["refresh"] = gui.add_button("Refresh the list")
            w["play"] = gui.add_button("Play", icon="player-play")
            w["stop"] = gui.add_button("Stop", icon="player-stop")
            w["replay"] = gui.add_markdown("")
            w["shared"] = gui.add_markdown(f"*{SHARED_NOTE}*")
        self._gui = w

        @w["magnification"].on_update
        def _(_event) -> None:
            self.mark_dirty()

        @w["fit"].on_click
        def _(_event) -> None:
            with self._lock:
                s = self._state
            self.magnification = auto_magnification(pose(s.theta2, s.theta4, self.gripper).strain)

        @w["refresh"].on_click
        def _(_event) -> None:
            self.refresh_sessions()

        @w["play"].on_click
        def _(_event) -> None:
            self.play()

        @w["stop"].on_click
        def _(_event) -> None:
            self.stop_replay()

        self.refresh_sessions()

    def play(self) -> None:
        """The Play button: replay the chosen session at the panel's speed, or say why not."""
        w = self._gui
        sid = w["session"].value
        if sid == NO_SESSION:
            w["replay"].content = "Choose a stored session first."
            return
        try:
            self.replay(sid, float(w["speed"].value))
        except (ValueError, TypeError, KeyError, LookupError) as exc:
            w["replay"].content = f"Cannot replay {sid}: {exc}"

    def draw(self, state: ViewState) -> Pose:
        """Move the scene to ``state`` (now, in the caller's thread); return the drawn pose."""
        m = self.magnification
        p = self.scene.draw(state, m)
        g = self.gripper
        where = f"{state.source} · t = {state.t:.3f} s" if state.source else "rest configuration"
        self._gui["scale"].content = (
            f"Drawn ×{m:.3g}: sample drawn {p.length * 1e6:.1f} µm long "
            f"(true {(g.rest_length + p.u) * 1e6:.3f} µm).  \n{where}"
        )
        return p

    # -- input ---------------------------------------------------------------------------
    def show(self, theta2: float, theta4: float, tau2: float = 0.0, *, v2: float = 0.0,
             t: float = 0.0, source: str = "") -> None:
        """Ask for the jaws at rotations ``theta2``, ``theta4`` [rad], torque ``tau2`` [N m]
        and drive voltage ``v2`` [V] at the next redraw."""
        with self._lock:
            self._state = ViewState(float(theta2), float(theta4), float(tau2), float(v2), float(t),
                                 source)
            self._dirty = True

    def on_event(self, session_id: str, event: object) -> None:
        """Session manager listener: cheap, never blocks the measurement, never raises."""
        try:
            self._handle(str(session_id), event)
        except Exception:  # a broken view must not stop a measurement: log it, go on
            log.exception("viewer: could not show an event of session %s", session_id)

    def _follows(self, sid: str) -> bool:
        """Whether the view shows session ``sid``'s events: it follows one session at a time
        (the first to speak once the previous one has finished), and a running replay holds
        the view until it ends or is stopped."""
        thread = self._replay_thread
        if thread is not None and thread.is_alive() and not self._replay_stop.is_set():
            return False
        if sid == self._live:
            return True
        if self._live is None or self._live_done:
            self._live, self._live_done = sid, False
            return True
        return False

    def _handle(self, sid: str, event: object) -> None:
        w = self._gui
        if isinstance(event, SessionUpdate) and event.status in FINISHED:
            self.refresh_sessions()
        if not self._follows(sid):
            return
        if isinstance(event, Frames):
            block = event.block
            if len(block):
                self.show(block.theta2[-1], block.theta4[-1], block.tau2[-1], v2=block.v2[-1],
                          t=block.t[-1], source=f"session {sid} · {event.phase}")
        elif isinstance(event, SessionUpdate):
            text = f"**Session {sid}** · {event.status}"
            w["status"].content = text + (f"  \n{event.error}" if event.error else "")
            if event.status in FINISHED:
                self._live_done = True
        elif isinstance(event, Status):
            text = f"**Session {sid}** · {event.phase} · {event.progress * 100:.0f} %"
            w["status"].content = text + (f"  \n{event.message}" if event.message else "")
            w["progress"].value = float(np.clip(event.progress * 100, 0, 100))
        elif isinstance(event, FrequencyEstimate):
            w["estimate"].content = estimate_md(event.result, event.converged)
        elif isinstance(event, StiffnessEstimate):
            w["result"].content = stiffness_md(event.stiffness)
            op = event.operating_point
            if w["auto"].value:
                strain = pose(op.theta2, op.theta4, self.gripper).strain
                self.magnification = auto_magnification(strain)
        elif isinstance(event, ResultReady):
            w["result"].content = result_md(event.result, event.final)

    # -- replay --------------------------------------------------------------------------
    def refresh_sessions(self) -> list[str]:
        """Reload the replay list from the store; return the ids."""
        try:
            ids = [str(s) for s in self._sessions()] if self._sessions is not None else []
        except Exception:  # the store is the server's; the view reports and goes on
            log.exception("viewer: could not list the stored sessions")
            ids = []
        dropdown = self._gui["session"]
        current = dropdown.value
        dropdown.options = tuple(ids) or (NO_SESSION,)
        if current in ids:
            dropdown.value = current
        return ids

    def replay(self, session_id: str, speed: float = 1.0) -> threading.Thread:
        """Play the stored motion of ``session_id`` at ``speed`` times its own time.

        ``speed`` must lie in [:data:`MIN_SPEED`, :data:`MAX_SPEED`]; a session that would take
        longer than :data:`MAX_REPLAY_SECONDS` is played faster, to last that long.
        """
        if self._traces is None:
            raise ValueError("this viewer has no session store to replay from")
        if not (math.isfinite(speed) and MIN_SPEED <= speed <= MAX_SPEED):
            raise ValueError(f"speed must be between {MIN_SPEED:g} and {MAX_SPEED:g}, "
                             f"got {speed!r}")
        data = self._traces(session_id)
        t = np.asarray(data["t"], dtype=float)
        if t.size == 0:
            raise ValueError(f"session {session_id} has no recorded samples")
        th2, th4, tau2 = (np.asarray(data[k], dtype=float) for k in ("theta2", "theta4", "tau2"))
        v2 = np.asarray(data["v2"], dtype=float) if "v2" in data else np.zeros_like(t)
        phases = list(data["phase"]) if "phase" in data else None
        speed = max(speed, float(t[-1] - t[0]) / MAX_REPLAY_SECONDS)
        self.stop_replay()
        stop = self._replay_stop = threading.Event()
        self._gui["replay"].content = f"Playing {session_id} at ×{speed:g}…"
        self._gui["status"].content = f"**Replay** of session {session_id}"
        result = as_result(self._results(session_id) if self._results is not None else None)
        self._gui["result"].content = result_md(result, True) if result else "—"
        self._gui["estimate"].content = stored_md(result.per_frequency if result else [])

        def run() -> None:
            start = self._clock()
            i = 0
            while not stop.is_set() and not self._stop.is_set():
                i = min(int(np.searchsorted(t, t[0] + (self._clock() - start) * speed)),
                        t.size - 1)
                tag = f" · {phases[i]}" if phases else ""
                self.show(th2[i], th4[i], tau2[i], v2=v2[i], t=t[i],
                          source=f"replay {session_id}{tag}")
                if i == t.size - 1:
                    break
                stop.wait(1.0 / self.fps)
            done = "finished" if i == t.size - 1 else "stopped"
            self._gui["replay"].content = f"Replay of {session_id} {done} at t = {t[i]:.3f} s."

        thread = threading.Thread(target=run, name="viewer-replay", daemon=True)
        self._replay_thread = thread
        thread.start()
        return thread

    def stop_replay(self) -> None:
        """Stop a running replay (the view keeps its last frame)."""
        self._replay_stop.set()
        thread = self._replay_thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2.0)

    # -- drawing -------------------------------------------------------------------------
    def redraw(self) -> bool:
        """Draw the newest state now if anything changed; True if it drew."""
        with self._lock:
            if not self._dirty:
                return False
            state, self._dirty = self._state, False
        self.draw(state)
        return True

    def mark_dirty(self) -> None:
        """Redraw at the next tick even if no new sample came (e.g. a new magnification)."""
        with self._lock:
            self._dirty = True

    def _render_loop(self) -> None:
        period = 1.0 / self.fps
        while not self._stop.wait(period):
            try:
                self.redraw()
            except Exception:  # keep the view alive; the log says what went wrong
                log.exception("viewer: redraw failed")

    def close(self) -> None:
        """Stop the redraw and replay threads and the viser server."""
        self._stop.set()
        self.stop_replay()
        self._thread.join(timeout=2.0)
        self.server.stop()

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def start_viewer(settings, store, manager) -> Viewer | None:
    """Start the 3D view for a server (its lifespan hook): bound like the server, fed by
    ``manager``'s events, replaying from ``store``. Returns None, and logs why, if it fails.
    """

    def finished() -> list[str]:
        rows, _ = store.list_sessions(limit=100)
        return [r["id"] for r in rows if r["status"] in FINISHED and r.get("samples", 0) > 0]

    def result(session_id: str) -> Mapping | None:
        row = store.get_session(session_id)
        return None if row is None else row.get("result")

    host = viewer_host(settings.host)
    try:
        viewer = Viewer(host=host, port=settings.viewer_port, traces=store.read_traces,
                        sessions=finished, results=result)
    except (OSError, RuntimeError) as exc:
        log.error("the 3D view could not start on %s:%s: %s", host, settings.viewer_port, exc)
        return None
    manager.add_listener(viewer.on_event)
    log.info("3D view at %s", viewer.url)
    if host != settings.host:
        viewer.tunnel_hint = (
            f"the 3D view has no authentication: it listens on {viewer.url} only; from another "
            f"machine open a tunnel (ssh -L {viewer.port}:127.0.0.1:{viewer.port} USER@SERVER) "
            f"and browse http://127.0.0.1:{viewer.port}"
        )
        log.warning(viewer.tunnel_hint)
    return viewer
