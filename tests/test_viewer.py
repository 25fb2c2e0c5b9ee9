"""The viser 3D view, without a browser: scene handles, events, throttled redraw, replay."""

import itertools
import threading

import httpx
import numpy as np
import pytest
from conftest import free_port

from instrument.device import SampleBlock
from instrument.events import (
    Frames,
    FrequencyEstimate,
    ResultReady,
    Status,
    StiffnessEstimate,
)
from instrument.params import DEFAULT_GRIPPER as G
from instrument.results import Estimate, FrequencyResult, MeasurementResult, OperatingPoint, Ratio
from server.routes.viewer import viewer_url
from server.sessions import SessionUpdate
from server.viewer import Viewer
from server.viewer_geometry import (
    AUTO_STRAIN,
    SCENE_SCALE,
    auto_magnification,
    lift,
    pose,
    quat_z,
    strain_color,
)

GRIP = (-6.241863e-03, -4.265119e-04)


@pytest.fixture(scope="module")
def viewer():
    v = Viewer(port=0, fps=30)
    yield v
    v.close()


def _block(theta2, theta4, tau2, t0=0.0):
    n = len(theta2)
    t = t0 + np.arange(n) / 1e4
    return SampleBlock(t, np.asarray(theta2, float), np.asarray(theta4, float),
                       np.asarray(tau2, float), np.zeros(n), np.zeros(n))


def _quat_close(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return np.allclose(a, b, atol=1e-9) or np.allclose(a, -b, atol=1e-9)


def test_the_viewer_url_answers(viewer):
    assert viewer.url.startswith("http://127.0.0.1:")
    assert viewer.port > 0
    r = httpx.get(viewer.url, timeout=10)
    assert r.status_code == 200 and "<html" in r.text.lower()


def test_scene_holds_the_mechanism(viewer):
    for name in ("frame", "pivot_A", "pivot_D", "jaw2", "jaw4", "sample", "comb2_rotor",
                 "comb4_rotor", "comb2_stator", "comb4_stator", "label_theta2", "label_theta4",
                 "label_u", "label_tau2"):
        assert name in viewer.nodes, name
    assert np.allclose(viewer.nodes["pivot_A"].position, [0, 0, 0])
    assert np.allclose(viewer.nodes["pivot_D"].position, [G.frame_length * SCENE_SCALE, 0, 0])


def test_draw_puts_the_jaws_and_sample_where_the_kinematics_say(viewer):
    viewer.magnification = 8.0
    viewer.show(*GRIP, -2e-9, v2=24.43, t=1.5, source="test")
    assert viewer.redraw()
    assert not viewer.redraw()  # nothing new: no redraw
    p = pose(*GRIP, G, 8.0)
    n = viewer.nodes
    assert np.allclose(n["jaw2"].position, lift((p.a + p.b) / 2))
    assert np.allclose(n["jaw4"].position, lift((p.d + p.c) / 2))
    assert _quat_close(n["jaw2"].wxyz, quat_z(p.th2t))
    assert _quat_close(n["jaw4"].wxyz, quat_z(p.th4t))
    # the jaw box spans pivot to tip: its far end is the tip B
    half = n["jaw2"].dimensions[0] / 2
    tip = np.asarray(n["jaw2"].position)[:2] + half * np.array([np.cos(p.th2t), np.sin(p.th2t)])
    assert np.allclose(tip, p.b * SCENE_SCALE)
    assert np.allclose(n["sample"].position, lift((p.b + p.c) / 2))
    assert n["sample"].dimensions[0] == pytest.approx(p.length * SCENE_SCALE)
    assert _quat_close(n["sample"].wxyz, quat_z(p.theta3))
    assert tuple(n["sample"].color) == strain_color(p.strain)
    assert _quat_close(n["comb2_rotor"].wxyz, quat_z(8.0 * GRIP[0]))
    assert "-6.242 mrad" in n["label_theta2"].text
    assert "-0.427 mrad" in n["label_theta4"].text
    assert "-8.613 µm" in n["label_u"].text and "-5.41 %" in n["label_u"].text
    assert "-2.000 nN·m" in n["label_tau2"].text and "24.43 V" in n["label_tau2"].text


def test_magnification_changes_the_drawing_not_the_strain(viewer):
    viewer.show(*GRIP, -2e-9)
    lengths, colours = [], []
    for m in (2.0, 6.0):
        viewer.magnification = m
        viewer.redraw()
        lengths.append(viewer.nodes["sample"].dimensions[0])
        colours.append(tuple(viewer.nodes["sample"].color))
    assert lengths[1] < lengths[0] < G.rest_length * SCENE_SCALE
    assert colours[0] == colours[1]
    with pytest.raises(ValueError):
        viewer.magnification = 0.0


def test_frames_events_show_the_newest_sample_only(viewer):
    viewer.magnification = 4.0
    block = _block([0.0, -1e-3, -2e-3], [0.0, -1e-4, -2e-4], [0.0, -1e-9, -2e-9])
    viewer.on_event("s1", Frames("grip", block))  # the first session to speak is followed
    viewer.redraw()
    p = pose(-2e-3, -2e-4, G, 4.0)
    assert np.allclose(viewer.nodes["jaw2"].position, lift((p.a + p.b) / 2))
    assert "session s1" in viewer._gui["scale"].content


def test_the_view_follows_one_session_at_a_time(viewer):
    viewer.magnification = 4.0
    viewer.on_event("s1", SessionUpdate("completed"))  # whatever came before has finished
    viewer.on_event("a", Frames("grip", _block([-1e-3], [-1e-4], [-1e-9])))
    viewer.on_event("b", Frames("grip", _block([-3e-3], [-3e-4], [-1e-9])))  # a runs: ignored
    viewer.on_event("b", Status("grip", 0.1))
    viewer.redraw()
    p = pose(-1e-3, -1e-4, G, 4.0)
    assert np.allclose(viewer.nodes["jaw2"].position, lift((p.a + p.b) / 2))
    assert "session a" in viewer._gui["scale"].content
    assert "Session b" not in viewer._gui["status"].content
    viewer.on_event("a", SessionUpdate("completed"))
    assert "completed" in viewer._gui["status"].content
    viewer.on_event("b", Frames("grip", _block([-3e-3], [-3e-4], [-1e-9])))  # b takes over
    viewer.redraw()
    p = pose(-3e-3, -3e-4, G, 4.0)
    assert np.allclose(viewer.nodes["jaw2"].position, lift((p.a + p.b) / 2))
    viewer.on_event("b", SessionUpdate("aborted"))


def test_status_estimates_and_results_reach_the_panel(viewer):
    viewer.on_event("s2", Status("excitation", 0.5, "ω = 5 rad/s"))
    assert "excitation" in viewer._gui["status"].content
    assert viewer._gui["progress"].value == pytest.approx(50.0)
    fr = FrequencyResult(5.0, Ratio(2.38e5, 0.399), Ratio(0.0763, 0.429))
    viewer.on_event("s2", FrequencyEstimate(0, fr, converged=False))
    text = viewer._gui["estimate"].content
    assert "ω = 5 rad/s" in text and "0.0763" in text and "0.429" in text and "converging" in text
    k = Estimate("stiffness", 0.01, 2e-7, "static")
    op = OperatingPoint(theta2=GRIP[0], theta4=GRIP[1], theta3=0.0109, u=-8.6e-6, tau2=-2e-9)
    viewer._gui["auto"].value = True
    viewer.on_event("s2", StiffnessEstimate(k, op))
    strain = pose(*GRIP, G).strain
    assert viewer.magnification == pytest.approx(auto_magnification(strain), abs=0.5)
    assert viewer.magnification == pytest.approx(AUTO_STRAIN / abs(strain), rel=0.1)
    result = MeasurementResult(k, Estimate("damping", 1e-3, 3e-8, "direct"), op, [fr],
                               [k, Estimate("damping", 1.0001e-3, 4e-8, "amplitude")])
    viewer.on_event("s2", ResultReady(result, final=True))
    text = viewer._gui["result"].content
    assert "Final" in text and "0.01" in text and "0.001" in text and "amplitude" in text
    viewer.on_event("s2", SessionUpdate("completed"))


def test_a_broken_event_does_not_raise(viewer, caplog):
    bad = Frames("grip", SampleBlock(np.array([0.0]), np.array([0.0]), np.array([]),
                                     np.array([0.0]), np.array([0.0]), np.array([0.0])))
    viewer.on_event("s3", bad)  # logged, not raised into the measurement
    assert any("could not show" in r.message for r in caplog.records)
    viewer.on_event("s3", object())  # an unknown event is ignored


def test_replay_plays_the_stored_motion_to_its_end():
    t = np.arange(0, 2.0, 1e-3)
    traces = {"t": t, "theta2": -1e-3 * (1 + np.sin(5 * t)), "theta4": -1e-4 * (1 + np.sin(5 * t)),
              "tau2": -1e-9 * np.ones_like(t), "phase": np.array(["excitation"] * t.size)}
    ticks = itertools.count()
    lock = threading.Lock()

    def clock():  # each reading advances 0.25 s: the replay ends after a few frames
        with lock:
            return 0.25 * next(ticks)

    stored = MeasurementResult(
        Estimate("stiffness", 0.0123, 1e-6, "static"), Estimate("damping", 4.5e-4, 1e-7, "direct"),
        OperatingPoint(0.0, 0.0, 0.0, 0.0),
        [FrequencyResult(7.0, Ratio(1e5, 0.3), Ratio(0.0812, 0.25))]).to_dict()
    v = Viewer(port=0, traces=lambda sid: traces, sessions=lambda: ["abc"],
               results=lambda sid: stored if sid == "abc" else None, clock=clock)
    try:
        assert v.refresh_sessions() == ["abc"]
        assert v._gui["session"].options == ("abc",)
        replay = v.replay("abc", speed=1.0)
        replay.join(timeout=120)  # a few frames; on a loaded machine they can take a while
        assert not replay.is_alive()
        v.redraw()
        p = pose(traces["theta2"][-1], traces["theta4"][-1], G, v.magnification)
        assert np.allclose(v.nodes["jaw2"].position, lift((p.a + p.b) / 2))
        assert "finished" in v._gui["replay"].content
        assert "Replay" in v._gui["status"].content
        assert "0.012300" in v._gui["result"].content and "N·s/m" in v._gui["result"].content
        assert "ω = 7 rad/s" in v._gui["estimate"].content and "0.0812" in v._gui["estimate"].content
        assert "0.2500 rad" in v._gui["estimate"].content
        with pytest.raises(ValueError):
            v.replay("abc", speed=0.0)
    finally:
        v.close()


def test_replay_without_a_store_is_refused(viewer):
    with pytest.raises(ValueError, match="store"):
        viewer.replay("x")


def test_viewer_url_for_the_page():
    assert viewer_url("127.0.0.1", 8080, "localhost") == "http://localhost:8080"
    assert viewer_url("0.0.0.0", 8080, "lab-pc.local") == "http://lab-pc.local:8080"
    assert viewer_url("192.0.2.5", 8080, "lab-pc.local") == "http://192.0.2.5:8080"
    assert viewer_url("::1", 8080, None) == "http://[::1]:8080"


def test_bad_fps_is_refused():
    with pytest.raises(ValueError, match="fps"):
        Viewer(fps=0)


def _stored_viewer(duration: float = 2.0, clock=None):
    t = np.linspace(0.0, duration, 2001)
    traces = {"t": t, "theta2": -1e-3 * np.ones_like(t), "theta4": -1e-4 * np.ones_like(t),
              "tau2": -1e-9 * np.ones_like(t)}
    kwargs = {"clock": clock} if clock is not None else {}
    return Viewer(port=0, traces=lambda sid: traces, sessions=lambda: ["abc"], **kwargs)


def test_replay_speed_is_bounded_in_the_api_and_the_panel():
    v = _stored_viewer()
    try:
        for speed in (1e-300, 0.01, 21.0, float("nan")):
            with pytest.raises(ValueError, match="between 0.05 and 20"):
                v.replay("abc", speed=speed)
        v._gui["session"].value = "abc"
        v._gui["speed"].value = 1e-300  # what a browser may send: the panel's bounds are hints
        v.play()
        assert "Cannot replay abc" in v._gui["replay"].content
        assert v._replay_thread is None  # nothing holds the view
        v.replay("abc", speed=20.0).join(timeout=10)  # the bounds themselves are allowed
        assert "finished" in v._gui["replay"].content
    finally:
        v.close()


def test_a_long_replay_is_played_faster_to_last_at_most_the_limit():
    from server.viewer import MAX_REPLAY_SECONDS

    v = _stored_viewer(duration=1e5)  # a 28 h session at x0.05 would hold the view 23 days
    try:
        v.replay("abc", speed=0.05)
        assert f"×{1e5 / MAX_REPLAY_SECONDS:g}" in v._gui["replay"].content
        v.stop_replay()
    finally:
        v.close()


def test_the_panel_says_the_view_is_shared(viewer):
    from server.viewer import SHARED_NOTE

    assert "shared" in SHARED_NOTE and SHARED_NOTE in viewer._gui["shared"].content


def test_beyond_loopback_the_view_listens_on_loopback_only(tmp_path):
    from server.sessions import SessionManager
    from server.settings import Settings
    from server.store import Store
    from server.viewer import start_viewer, viewer_host

    assert viewer_host("127.0.0.1") == "127.0.0.1" and viewer_host("::1") == "::1"
    assert viewer_host("0.0.0.0") == "127.0.0.1" and viewer_host("192.0.2.5") == "127.0.0.1"
    assert viewer_host("::") == "::1"
    settings = Settings(host="0.0.0.0", token="s3cret", database=tmp_path / "v.sqlite3",
                        viewer_port=free_port())
    store = Store(settings.database)
    viewer = start_viewer(settings, store, SessionManager(store, settings))
    try:
        assert viewer is not None
        assert viewer.host == "127.0.0.1"  # viser has no authentication: not on the LAN
        assert "ssh -L" in viewer.tunnel_hint
    finally:
        viewer.close()
        store.close()
