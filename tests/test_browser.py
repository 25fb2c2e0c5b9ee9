"""The dashboard and the 3D view in a real browser (headless Chromium driven by Playwright).

A real uvicorn server runs in this process (so the test can read the 3D view's scene handles)
with a temporary SQLite store and the 3D view on its own port. The page is used as a
researcher would: fill in a virtual sample, start, watch the progress, read k and c, reopen
the session, abort another one.

Needs Debian's ``chromium`` (``apt-get install chromium``); never ``playwright install``.
Without it the test is skipped, unless ``TWEEZERS_REQUIRE_BROWSER=1`` (CI) makes it fail.
``TWEEZERS_SCREENSHOTS=1`` saves the screenshots of the documentation into ``docs/img/``.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import CHROMIUM_ARGS, chromium_or_skip

pytestmark = pytest.mark.browser

ROOT = Path(__file__).resolve().parents[1]
IMG = ROOT / "docs" / "img"
SCREENSHOTS = os.environ.get("TWEEZERS_SCREENSHOTS") == "1"
TRUE_K, TRUE_C = 0.02, 0.002  # the virtual sample typed into the form


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class InProcessServer:
    """uvicorn serving ``create_app(settings)`` from a thread of this process."""

    def __init__(self, tmp: Path, **settings):
        import uvicorn

        from server.main import create_app
        from server.settings import Settings

        self.port = _free_port()
        self.settings = Settings(host="127.0.0.1", port=self.port, database=tmp / "db.sqlite3",
                                 **settings)
        self.app = create_app(self.settings)
        config = uvicorn.Config(self.app, host="127.0.0.1", port=self.port, log_level="warning",
                                lifespan="on")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, name="uvicorn", daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> InProcessServer:
        self.thread.start()
        deadline = time.monotonic() + 60
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("the server did not start")
            time.sleep(0.05)
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=30)


@pytest.fixture(scope="module")
def browser():
    executable = chromium_or_skip()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with InProcessServer(tmp_path_factory.mktemp("browser"), viewer=True,
                         viewer_port=_free_port()) as s:
        yield s


def _page(browser, width: int = 1280, height: int = 800):
    page = browser.new_page(viewport={"width": width, "height": height})
    page.set_default_timeout(60_000)  # a loaded 2-core machine is slow, not broken
    return page


def _shot(page, name: str, **kw) -> None:
    if SCREENSHOTS:
        IMG.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(IMG / name), **kw)


def _errors(page, origin: str) -> list[str]:
    """Uncaught errors of the page's own scripts (not of the embedded 3D view's frame)."""
    errors: list[str] = []

    def seen(error) -> None:
        stack = getattr(error, "stack", "") or ""
        if origin in stack or "://" not in stack:
            errors.append(f"{error}\n{stack}")

    page.on("pageerror", seen)
    return errors


def _frames_per_second(page) -> int:
    """requestAnimationFrame callbacks the page runs in one second (a blocked page runs none)."""
    return page.evaluate("""() => new Promise((done) => {
        let n = 0; const t0 = performance.now();
        const f = () => { n++; if (performance.now() - t0 < 1000) requestAnimationFrame(f); else done(n); };
        requestAnimationFrame(f);
    })""")


def test_measure_a_virtual_sample_reopen_it_and_abort_another(browser, server):
    page = _page(browser)
    errors = _errors(page, server.url)
    page.goto(server.url + "/")
    # The first start compiles the simulator (about 30 s idle, longer on a loaded machine).
    page.wait_for_function("document.getElementById('device-text').textContent.includes('ready')",
                           timeout=240_000)

    # A refused field: the API's 422 message appears beside it, and nothing starts.
    page.fill('[name="excitation.amplitude"]', "1.5")
    page.click("#start")
    err = page.locator('.err[data-for="excitation.amplitude"]')
    err.wait_for(state="visible")
    assert "amplitude" in err.text_content() and "(0, 1)" in err.text_content()
    assert page.locator('[name="excitation.amplitude"].invalid').count() == 1
    page.fill('[name="excitation.frequencies"]', "2, five")
    page.click("#start")
    bad = page.locator('.err[data-for="excitation.frequencies"]')
    bad.wait_for(state="visible")
    assert "not a number: five" in bad.text_content()
    assert httpx.get(server.url + "/api/sessions").json()["total"] == 0
    page.fill('[name="excitation.frequencies"]', "2, 5, 10, 20")

    # The measurement.
    page.fill('[name="excitation.amplitude"]', "0.2")
    page.fill('[name="name"]', "gel-A")
    page.fill('[name="sample.k"]', str(TRUE_K))
    page.fill('[name="sample.c"]', str(TRUE_C))
    page.fill('[name="seed"]', "3")
    page.click("#start")
    assert err.text_content() == ""
    page.wait_for_function("document.getElementById('session-status').textContent === 'running'")
    page.wait_for_function(
        "parseFloat(document.getElementById('progress-bar').style.width) > 62 "
        "|| document.getElementById('session-status').textContent === 'completed'",
        timeout=120_000,
    )
    progress = float(page.locator("#progress-bar").evaluate("e => parseFloat(e.style.width)"))
    assert progress > 0
    if page.text_content("#session-status") == "running":  # the documentation's screenshot
        page.wait_for_function("window.tweezers.traces.length > 100")
        _shot(page, "dashboard-running.png")
    page.wait_for_function(
        "document.getElementById('session-status').textContent === 'completed'", timeout=180_000)
    page.wait_for_function("document.getElementById('c-value').textContent.includes('N·s/m')")
    page.wait_for_function("document.querySelectorAll('#freq-table tbody tr').length === 4")

    result = page.evaluate("window.tweezers.state.result")
    k, c = result["stiffness"], result["damping"]
    assert abs(k["value"] - TRUE_K) / TRUE_K < 0.01 and abs(k["value"] - TRUE_K) < 5 * k["std"]
    assert abs(c["value"] - TRUE_C) / TRUE_C < 0.02 and abs(c["value"] - TRUE_C) < 5 * c["std"]
    assert "N/m" in page.text_content("#k-value") and "N·s/m" in page.text_content("#c-value")
    shown_k = float(page.text_content("#k-value").split()[0])
    assert shown_k == pytest.approx(k["value"], rel=1e-3)
    assert "virtual sample" in page.text_content("#k-detail")
    assert "amplitude" in page.text_content("#c-detail")  # the paper's estimates beside
    assert "mrad" in page.text_content("#operating-point")
    # The spectrum: K', K'' per frequency, the sample models fitted, one selected.
    assert len(result["spectrum"]) == 4 and len(result["models"]) >= 2
    page.wait_for_function("document.querySelectorAll('#models-table tbody tr').length >= 2")
    assert page.locator("#models-table tr.selected").count() == 1
    assert result["selected_model"] == "kelvin-voigt"
    assert "Kelvin–Voigt" in page.text_content("#models-table tr.selected")
    assert "Kelvin" in page.text_content("#model-summary")
    drawn = page.evaluate("window.tweezers.spectrum.plots[0].data[1].filter((v) => v > 0).length")
    assert drawn == 4  # the four measured K' points are on the plot
    page.wait_for_function("window.tweezers.state.modelKey !== ''")  # model curve requested
    assert page.get_attribute("#export-csv", "href").endswith("/data?format=csv")
    hdf5 = httpx.get(server.url + page.get_attribute("#export-hdf5", "href"), timeout=120)
    assert hdf5.status_code == 200 and hdf5.content[:4] == b"\x89HDF"
    page.wait_for_timeout(500)
    _shot(page, "dashboard-result.png")
    box = page.evaluate("""() => {
        const a = document.getElementById('freq-card').getBoundingClientRect();
        const b = document.getElementById('bode-card').getBoundingClientRect();
        return {x: a.left - 14, y: a.top + window.scrollY - 14, width: a.width + 28,
                height: b.bottom - a.top + 28};
    }""")
    _shot(page, "dashboard-bode.png", clip=box, full_page=True)
    box = page.evaluate("""() => {
        const a = document.getElementById('spectrum-card').getBoundingClientRect();
        return {x: a.left - 14, y: a.top + window.scrollY - 14, width: a.width + 28,
                height: a.height + 28};
    }""")
    _shot(page, "dashboard-spectrum.png", clip=box, full_page=True)

    # The narrow window: one column, nothing wider than the screen.
    page.set_viewport_size({"width": 420, "height": 860})
    page.wait_for_timeout(400)
    assert page.evaluate("document.documentElement.scrollWidth") <= 420
    page.evaluate("document.getElementById('session-head').scrollIntoView({block: 'start'})")
    _shot(page, "dashboard-narrow.png")
    page.set_viewport_size({"width": 1280, "height": 800})

    # The 3D view followed the session: the jaws were moved from rest by the live frames.
    viewer = server.app.state.viewer
    assert viewer is not None
    from server.viewer_geometry import quat_z

    jaw2 = np.asarray(viewer.nodes["jaw2"].wxyz)
    rest = quat_z(viewer.gripper.theta2_hat)
    assert not np.allclose(jaw2, rest, atol=1e-6)

    # A second session, slow (real time), aborted from the page; then the first reopened.
    page.fill('[name="name"]', "to-abort")
    page.select_option('[name="pace"]', "realtime")
    page.click("#start")
    page.wait_for_function("document.getElementById('session-status').textContent === 'running'")
    page.wait_for_function("!document.getElementById('abort').disabled")
    # Reopened while it runs, it shows what was stored from its start, then goes on live.
    page.wait_for_function("window.tweezers.traces.length > 0 && window.tweezers.state.lastT > 1.0",
                           timeout=30_000)
    # A real-time session is still running here (it is aborted below): drawing never blocks
    # while frames stream (about 60 callbacks a second idle).
    assert page.text_content("#session-status") == "running"
    assert _frames_per_second(page) >= 5
    page.evaluate("window.tweezers.openSession(window.tweezers.state.id)")
    page.wait_for_function("window.tweezers.traces.length > 0 && window.tweezers.state.ws")
    assert page.evaluate("window.tweezers.traces.data.t[0]") < 0.05
    page.wait_for_function("!document.getElementById('abort').disabled")
    page.click("#abort")
    page.wait_for_function(
        "document.getElementById('session-status').textContent === 'aborted'", timeout=30_000)
    assert "Aborted" in page.text_content("#session-message")
    page.wait_for_function("document.querySelectorAll('#history li').length === 2")
    page.locator("#history li", has_text="gel-A").locator("button").click()
    page.wait_for_function("document.getElementById('session-name').textContent === 'gel-A'")
    page.wait_for_function("window.tweezers.traces.length > 1000")
    assert page.evaluate("window.tweezers.traces.stride") == 1  # the server decimated them
    sid = page.evaluate("window.tweezers.state.id")
    small = httpx.get(f"{server.url}/api/sessions/{sid}/data?format=json&max_points=500",
                      timeout=60).json()
    assert 250 <= len(small["data"]["t"]) <= 500
    assert abs(page.evaluate("window.tweezers.state.result.stiffness.value") - TRUE_K) < 1e-3
    page.wait_for_function("document.querySelectorAll('#freq-table tbody tr').length === 4")
    assert errors == []
    page.close()


def test_the_3d_view_loads_and_holds_the_mechanism(browser, server):
    info = httpx.get(server.url + "/api/viewer").json()
    assert info["enabled"] is True
    viewer = server.app.state.viewer
    assert info["url"].endswith(f":{viewer.port}")
    assert httpx.get(info["url"], timeout=10).status_code == 200
    for name in ("jaw2", "jaw4", "sample", "comb2_rotor", "comb4_rotor", "pivot_A", "pivot_D"):
        assert name in viewer.nodes
    assert viewer.nodes["sample"].dimensions[0] > 0
    connected = len(viewer.server.get_clients())
    page = _page(browser)
    page.goto(info["url"])
    page.wait_for_selector("canvas", timeout=60_000)
    deadline = time.monotonic() + 90  # software WebGL on a loaded machine can be slow
    while len(viewer.server.get_clients()) <= connected and time.monotonic() < deadline:
        time.sleep(0.1)
    clients = len(viewer.server.get_clients())
    assert clients > connected, f"no viser client connected ({clients} before and after)"
    # Replay the measured session from the store: the jaws move in the view.
    sessions = httpx.get(server.url + "/api/sessions").json()["items"]
    gel = next(s for s in sessions if s["name"] == "gel-A")
    assert gel["id"] in viewer.refresh_sessions()
    viewer.replay(gel["id"], speed=3.0)
    seen = set()
    deadline = time.monotonic() + 20
    while len(seen) <= 3 and time.monotonic() < deadline:
        time.sleep(0.1)
        seen.add(tuple(np.round(viewer.nodes["jaw4"].wxyz, 12)))
    assert len(seen) > 3, f"jaw 4 took {len(seen)} poses during the replay"  # it moves
    page.wait_for_timeout(2500)
    close = page.locator(".mantine-Notification-closeButton")  # "software WebGL" notice
    if close.count():
        close.first.click()
        page.wait_for_timeout(400)
    _shot(page, "viewer-live.png")
    viewer.stop_replay()
    page.close()

    # The page embeds it.
    page = _page(browser)
    page.goto(server.url + "/")
    page.wait_for_function("!document.getElementById('viewer-card').hidden")
    assert page.get_attribute("#viewer-frame", "src") == info["url"]
    page.close()


def test_the_page_sends_the_token_from_its_url(browser, tmp_path):
    with InProcessServer(tmp_path, viewer=False, token="s3cret") as s:
        page = _page(browser)
        page.goto(s.url + "/")
        page.click("#start")
        page.locator("#form-error").wait_for(state="visible")
        assert "401" in page.text_content("#form-error")
        page.goto(s.url + "/?token=s3cret")
        page.select_option('[name="pace"]', "realtime")
        page.click("#start")
        page.wait_for_function(
            "['queued', 'running'].includes(document.getElementById('session-status').textContent)")
        page.wait_for_function("!document.getElementById('abort').disabled")
        page.click("#abort")
        page.wait_for_function(
            "document.getElementById('session-status').textContent === 'aborted'", timeout=30_000)
        # the header's links carry the token to the campaigns page, whose header (common.js,
        # as here) shows the server's status
        assert page.get_attribute(".top-links a[href^='campaigns.html']", "href") == \
            "campaigns.html?token=s3cret"
        page.click(".top-links a[href^='campaigns.html']")
        page.wait_for_function("document.getElementById('device-text').textContent.includes('ready')")
        assert page.get_attribute(".top-links a[href^='./']", "href") == "./?token=s3cret"
        page.close()


def test_bode_plots_take_any_positive_data(browser, server):
    """Log axes on arbitrary measured and model points: no error, no hang (a seeded fuzz)."""
    page = _page(browser)
    errors = _errors(page, server.url)
    page.goto(server.url + "/")
    done = page.evaluate("""() => new Promise((resolve) => {
        let seed = 12345;
        const rand = () => (seed = (seed * 16807) % 2147483647) / 2147483647;
        const span = (a, b) => a * Math.pow(b / a, rand());
        const ratio = (w, m1, m2) => ({ omega: w, theta4_over_theta2: { magnitude: m1, phase: rand() },
                                        theta4_over_tau2: { magnitude: m2, phase: rand() } });
        const el = document.createElement("div");
        el.style.width = "600px";
        document.body.appendChild(el);
        const bode = new window.TweezersPlots.BodePlots(el);
        let i = 0;
        const step = () => {
            const points = [];
            for (let k = 0; k < 1 + Math.floor(rand() * 5); k++) points.push(ratio(span(0.3, 300), span(1e-3, 3), span(1e3, 1e7)));
            bode.setMeasured(points);
            const lo = span(0.1, 5), hi = lo * span(1.5, 300), model = [];
            for (let j = 0; j < 40 && rand() < 0.98; j++) model.push(ratio(lo * Math.pow(hi / lo, j / 39), span(1e-2, 1), span(1e4, 1e6)));
            bode.setModel(model);
            bode.draw();
            if (++i < 200) requestAnimationFrame(step); else resolve(i);
        };
        requestAnimationFrame(step);
    })""")
    assert done == 200
    assert errors == []
    page.close()


def test_the_sample_model_picker_builds_its_fields_from_the_schema(browser, server):
    """Every sample model of the API's schema is offered, with its own parameters and units."""
    page = _page(browser)
    errors = _errors(page, server.url)
    page.goto(server.url + "/")
    page.wait_for_function("document.querySelectorAll('#sample-model option').length === 6",
                           timeout=240_000)
    page.select_option("#sample-model", "zener")
    for name in ("k_inf", "k1", "c1"):
        assert page.locator(f'[name="sample.{name}"]').count() == 1
    assert page.locator('[name="sample.k"]').count() == 0
    assert "N/m" in page.text_content("#sample-params")
    page.fill('[name="sample.k_inf"]', "0.008")
    page.fill('[name="sample.k1"]', "-1")  # refused by the API, shown beside the field
    page.click("#start")
    err = page.locator('.err[data-for="sample.k1"]')
    err.wait_for(state="visible")
    assert "greater than 0" in err.text_content()
    page.fill('[name="sample.k1"]', "0.012")
    page.select_option('[name="geometry.kind"]', "prism")
    page.fill('[name="name"]', "zener-picker")
    before = httpx.get(server.url + "/api/sessions").json()["total"]
    page.click("#start")
    page.wait_for_function(
        f"fetch('/api/sessions').then(r => r.json()).then(j => j.total > {before})")
    sessions = httpx.get(server.url + "/api/sessions").json()["items"]
    made = next(s for s in sessions if s["name"] == "zener-picker")
    assert made["config"]["sample"] == {"model": "zener", "k_inf": 0.008, "k1": 0.012,
                                        "c1": 6e-4}
    assert made["config"]["geometry"]["kind"] == "prism"
    httpx.post(f"{server.url}/api/sessions/{made['id']}/abort")
    page.select_option("#sample-model", "generalized-maxwell")
    assert page.locator('[name="sample.arms"]').count() == 1
    page.select_option("#sample-model", "kelvin-voigt")
    assert page.locator('[name="sample.k"]').count() == 1
    assert errors == []
    page.close()
