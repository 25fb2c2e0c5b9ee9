"""Live 3D view of the tweezers in viser: frame, jaws, comb drives and the sample.

:class:`Viewer` runs a viser server beside the web server. It listens to the session
manager's events (:meth:`Viewer.on_event`), keeps only the newest sample, and redraws at a
bounded rate (``fps``) in its own thread, so a measurement never waits for the view. Real
rotations are around 1e-3 rad: the view draws them magnified by a factor chosen in its GUI
panel (see :mod:`server.viewer_geometry` for the convention). The panel also shows the phase,
the live amplitude and phase at the current frequency, the result, and replays the motion
of a stored session.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass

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
from .viewer_geometry import (
    JAW_WIDTH,
    MAX_MAGNIFICATION,
    SAMPLE_WIDTH,
    SCENE_SCALE,
    Pose,
    auto_magnification,
    comb_arcs,
    lift,
    pose,
    quat_z,
    strain_color,
)

__all__ = ["Viewer", "DEFAULT_MAGNIFICATION", "start_viewer"]

log = logging.getLogger(__name__)

DEFAULT_MAGNIFICATION = 10.0
NO_SESSION = "(none)"
JAW2_RGB = (37, 99, 235)  # the page's colour for theta2
JAW4_RGB = (234, 88, 12)  # the page's colour for theta4
FRAME_RGB = (71, 85, 105)
STATOR_RGB = (148, 163, 184)


@dataclass(frozen=True)
class _State:
    """The newest sample the view should show."""

    theta2: float = 0.0  # [rad]
    theta4: float = 0.0  # [rad]
    tau2: float = 0.0  # [N m]
    v2: float = 0.0  # [V], drive voltage of comb 2
    t: float = 0.0  # [s], device time
    source: str = ""


def _digits(value: float, std: float) -> int:
    """Significant digits that show two digits of the uncertainty."""
    if not (math.isfinite(value) and math.isfinite(std)) or std <= 0 or value == 0:
        return 4
    return int(np.clip(math.ceil(math.log10(abs(value) / std)) + 2, 2, 8))


def _fmt(e: Mapping | None, with_method: bool = True) -> str:
    """``value ± std unit (method)`` of an estimate (as a dict), digits set by the std."""
    if not e or e.get("value") is None:
        return "—"
    value, std = float(e["value"]), float(e.get("std") or 0.0)
    text = f"{value:#.{_digits(value, std)}g} ± {std:.2g} {str(e.get('unit', '')).replace(' ', '·')}"
    return f"{text} ({e.get('method', '')})" if with_method else text


def _estimate_md(r: Mapping, converged: bool) -> str:
    """Markdown of one frequency's result (a dict of :class:`FrequencyResult`)."""
    a, b = r.get("theta4_over_theta2") or {}, r.get("theta4_over_tau2") or {}
    state = "converged" if converged else "converging…"

    def num(x, spec):
        return "—" if x is None else format(x, spec)

    lines = [
        f"**ω = {r['omega']:g} rad/s** ({state})",
        "",
        f"|θ4/θ2| = {num(a.get('magnitude'), '.4g')}, ∠ = {num(a.get('phase'), '.4f')} rad",
        "",
        f"|θ4/τ2| = {num(b.get('magnitude'), '.4g')} rad/(N·m), "
        f"∠ = {num(b.get('phase'), '.4f')} rad",
    ]
    if r.get("amplitude_theta4"):
        lines += ["", f"θ4 amplitude = {r['amplitude_theta4'] * 1e6:.3g} µrad"]
    return "\n".join(lines)


def _stored_md(per_frequency: Sequence[Mapping]) -> str:
    """One line per frequency of a stored result: |θ4/θ2| and its phase."""
    lines = []
    for r in per_frequency:
        a = r.get("theta4_over_theta2") or {}
        if a.get("magnitude") is None or a.get("phase") is None:
            continue
        lines.append(f"ω = {r['omega']:g} rad/s: |θ4/θ2| = {a['magnitude']:.4g}, "
                     f"∠ = {a['phase']:.4f} rad")
    return ("**Stored result**  \n" + "  \n".join(lines)) if lines else "—"


def _result_md(r: Mapping, final: bool) -> str:
    """Markdown of a result (a dict of :class:`MeasurementResult`): best k and c, then the rest."""
    best = [e for e in (r.get("stiffness"), r.get("damping")) if e]
    lines = [("**Final**" if final else "*Partial*"), "", f"k = {_fmt(r.get('stiffness'))}", "",
             f"c = {_fmt(r.get('damping'))}"]
    for e in r.get("estimates") or []:
        if not any(e.get("method") == b.get("method") and e.get("unit") == b.get("unit")
                   for b in best):
            lines += ["", f"{e.get('method')}: {_fmt(e, with_method=False)}"]
    return "\n".join(lines)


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
        self._state = _State()
        self._dirty = True
        self._live: str | None = None  # the session the view follows
        self._live_done = False  # ... has finished: the next session to speak takes the view
        self._stop = threading.Event()
        self._replay_stop = threading.Event()
        self._replay_thread: threading.Thread | None = None
        self.server = viser.ViserServer(host=host, port=port, label="MEMS tweezers", verbose=False)
        self.nodes: dict[str, object] = {}
        self._build_scene()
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

    # -- the scene -----------------------------------------------------------------------
    def _build_scene(self) -> None:
        g, sc = self.gripper, self.server.scene
        h = g.comb.thickness
        sc.set_up_direction("+y")
        cam = self.server.initial_camera
        cam.position = (0.62, 0.3, 2.3)  # the mechanism left of the GUI panel
        cam.look_at = (0.62, 0.3, 0.0)
        cam.up = (0.0, 1.0, 0.0)
        n = self.nodes
        d = g.frame_length * SCENE_SCALE
        n["frame"] = sc.add_box(
            "/frame", color=FRAME_RGB, dimensions=(d, 0.08, h * SCENE_SCALE),
            position=(d / 2, -0.05, -h * SCENE_SCALE),
        )
        for name, x in (("A", 0.0), ("D", g.frame_length)):
            n[f"pivot_{name}"] = sc.add_icosphere(
                f"/pivot_{name}", radius=0.045, color=(30, 41, 59), position=lift([x, 0.0]),
            )
            n[f"label_{name}"] = sc.add_label(
                f"/label_{name}", name, position=lift([x, -0.07e-3]), anchor="top-center",
            )
        for j, rgb in ((2, JAW2_RGB), (4, JAW4_RGB)):
            n[f"jaw{j}"] = sc.add_box(
                f"/jaw{j}", color=rgb,
                dimensions=(g.jaw_length * SCENE_SCALE, JAW_WIDTH * SCENE_SCALE, h * SCENE_SCALE),
            )
            rotor, stator = comb_arcs(g, j)
            pivot = [0.0, 0.0] if j == 2 else [g.frame_length, 0.0]
            n[f"comb{j}_stator"] = sc.add_line_segments(
                f"/comb{j}_stator", lift(stator), STATOR_RGB, thickness=1.2,
                thickness_units="screen", position=lift(pivot),
            )
            # The rotor turns about its pivot with its jaw: a frame carries its fingers.
            n[f"comb{j}_rotor"] = sc.add_frame(
                f"/comb{j}_rotor", show_axes=False, position=lift(pivot),
            )
            sc.add_line_segments(
                f"/comb{j}_rotor/fingers", lift(rotor), rgb, thickness=1.2,
                thickness_units="screen",
            )
        n["sample"] = sc.add_box(
            "/sample", color=strain_color(0.0),
            dimensions=(g.rest_length * SCENE_SCALE, SAMPLE_WIDTH * SCENE_SCALE,
                        h * SCENE_SCALE),
        )
        for key, anchor in (("theta2", "center-right"), ("theta4", "center-left"),
                            ("u", "bottom-center"), ("tau2", "top-center"),
                            ("B", "center-right"), ("C", "center-left")):
            n[f"label_{key}"] = sc.add_label(f"/label_{key}", "", anchor=anchor)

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
            w["speed"] = gui.add_number("Speed ×", 1.0, min=0.01, max=1000.0, step=0.01)
            w["refresh"] = gui.add_button("Refresh the list")
            w["play"] = gui.add_button("Play", icon="player-play")
            w["stop"] = gui.add_button("Stop", icon="player-stop")
            w["replay"] = gui.add_markdown("")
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
            sid = w["session"].value
            if sid == NO_SESSION:
                w["replay"].content = "Choose a stored session first."
                return
            try:
                self.replay(sid, float(w["speed"].value))
            except (ValueError, KeyError, LookupError) as exc:
                w["replay"].content = f"Cannot replay {sid}: {exc}"

        @w["stop"].on_click
        def _(_event) -> None:
            self.stop_replay()

        self.refresh_sessions()

    def draw(self, state: _State) -> Pose:
        """Move the scene to ``state`` (now, in the caller's thread); return the drawn pose."""
        g, n = self.gripper, self.nodes
        m = self.magnification
        p = pose(state.theta2, state.theta4, g, m)
        mid_b = (p.a + p.b) / 2
        mid_c = (p.d + p.c) / 2
        mid_s = (p.b + p.c) / 2
        with self.server.atomic():
            n["jaw2"].position = lift(mid_b)
            n["jaw2"].wxyz = quat_z(p.th2t)
            n["jaw4"].position = lift(mid_c)
            n["jaw4"].wxyz = quat_z(p.th4t)
            n["comb2_rotor"].wxyz = quat_z(p.th2t - g.theta2_hat)
            n["comb4_rotor"].wxyz = quat_z(p.th4t - g.theta4_hat)
            sample = n["sample"]
            sample.position = lift(mid_s)
            sample.wxyz = quat_z(p.theta3)
            sample.dimensions = (max(p.length, 1e-9) * SCENE_SCALE, SAMPLE_WIDTH * SCENE_SCALE,
                                 g.comb.thickness * SCENE_SCALE)
            sample.color = strain_color(p.strain)
            n["label_theta2"].position = lift(mid_b + [-0.07e-3, 0.0])
            n["label_theta2"].text = f"θ2 = {state.theta2 * 1e3:+.3f} mrad"
            n["label_theta4"].position = lift(mid_c + [0.07e-3, 0.0])
            n["label_theta4"].text = f"θ4 = {state.theta4 * 1e3:+.3f} mrad"
            n["label_u"].position = lift(mid_s + [0.0, 0.11e-3])
            n["label_u"].text = f"u = {p.u * 1e6:+.3f} µm ({p.strain * 100:+.2f} %)"
            n["label_tau2"].position = lift([-0.55e-3, -1.0e-3])
            n["label_tau2"].text = f"τ2 = {state.tau2 * 1e9:+.3f} nN·m  (v2 = {state.v2:.2f} V)"
            n["label_B"].position = lift(p.b + [-0.045e-3, -0.01e-3])
            n["label_B"].text = "B"
            n["label_C"].position = lift(p.c + [0.045e-3, -0.01e-3])
            n["label_C"].text = "C"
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
            self._state = _State(float(theta2), float(theta4), float(tau2), float(v2), float(t),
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
            w["estimate"].content = _estimate_md(asdict(event.result), event.converged)
        elif isinstance(event, StiffnessEstimate):
            w["result"].content = f"k = {_fmt(asdict(event.stiffness))}"
            op = event.operating_point
            if w["auto"].value:
                strain = pose(op.theta2, op.theta4, self.gripper).strain
                self.magnification = auto_magnification(strain)
        elif isinstance(event, ResultReady):
            w["result"].content = _result_md(event.result.to_dict(), event.final)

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
        """Play the stored motion of ``session_id`` at ``speed`` times its own time."""
        if self._traces is None:
            raise ValueError("this viewer has no session store to replay from")
        if not math.isfinite(speed) or speed <= 0:
            raise ValueError(f"speed must be > 0, got {speed!r}")
        data = self._traces(session_id)
        t = np.asarray(data["t"], dtype=float)
        if t.size == 0:
            raise ValueError(f"session {session_id} has no recorded samples")
        th2, th4, tau2 = (np.asarray(data[k], dtype=float) for k in ("theta2", "theta4", "tau2"))
        v2 = np.asarray(data["v2"], dtype=float) if "v2" in data else np.zeros_like(t)
        phases = list(data["phase"]) if "phase" in data else None
        self.stop_replay()
        stop = self._replay_stop = threading.Event()
        self._gui["replay"].content = f"Playing {session_id} at ×{speed:g}…"
        self._gui["status"].content = f"**Replay** of session {session_id}"
        result = self._results(session_id) if self._results is not None else None
        self._gui["result"].content = _result_md(result, True) if result else "—"
        per_frequency = (result or {}).get("per_frequency") or []
        self._gui["estimate"].content = _stored_md(per_frequency)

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

    try:
        viewer = Viewer(host=settings.host, port=settings.viewer_port, traces=store.read_traces,
                        sessions=finished, results=result)
    except (OSError, RuntimeError) as exc:
        log.error("the 3D view could not start on %s:%s: %s", settings.host,
                  settings.viewer_port, exc)
        return None
    manager.add_listener(viewer.on_event)
    log.info("3D view at %s", viewer.url)
    if not is_loopback(settings.host):
        log.warning("the 3D view at %s has no token: it shows the sessions (read-only) to "
                    "anyone who can reach it", viewer.url)
    return viewer
