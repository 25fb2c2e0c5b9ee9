"""The campaigns page in headless Chromium against a real server with a local Dask cluster:
a refused campaign shows the axis and value, a campaign runs to its end with its progress,
and the heatmap over two axes is drawn."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from conftest import CHROMIUM_ARGS, chromium_or_skip

pytestmark = [pytest.mark.browser, pytest.mark.slow]

IMG = Path(__file__).resolve().parents[1] / "docs" / "img"
SPEC = {"name": "page", "seed": 3,
        "base": {"sample": {"k": 0.01, "c": 0.001},
                 "protocol": {"excitation": {"frequencies": [10, 20], "periods": 4}}},
        "axes": [{"path": "sample.c", "values": [0.0015, 0.003]},
                 {"path": "seed", "values": [2, 3]}]}


def test_campaigns_page_runs_a_campaign_and_draws_its_map(server_factory):
    executable = chromium_or_skip()
    from playwright.sync_api import sync_playwright

    server = server_factory(dask_workers=1)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.set_default_timeout(240_000)  # cells on a loaded 2-core machine
            page.goto(f"{server.url}/campaigns.html")
            # the header of every page (web/common.js): the device and the server's status
            page.wait_for_function(
                "document.getElementById('device-text').textContent.includes('ready')")
            assert page.get_attribute("#health-dot", "data-ok") == "yes"
            bad = {**SPEC, "axes": [{"path": "sample.c", "values": [0.001, -1]}]}
            page.fill("#spec", json.dumps(bad))
            page.click("#start")
            page.wait_for_selector("#form-error:not([hidden])")
            assert "axes.0.values.1" in page.inner_text("#form-error")
            assert "sample.c = -1" in page.inner_text("#form-error")

            page.fill("#spec", json.dumps(SPEC))
            page.click("#start")
            page.wait_for_function(
                "document.getElementById('counts').textContent.startsWith('4 of 4')")
            assert "0 failed" in page.inner_text("#counts")
            page.wait_for_selector("#map-card:not([hidden])")
            page.select_option("#map-quantity", "coverage")
            page.wait_for_timeout(1000)
            painted = page.evaluate("""() => {
                const c = document.getElementById('heatmap');
                const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
                let n = 0; for (let i = 3; i < d.length; i += 4) if (d[i] > 0) n++;
                return n / (c.width * c.height);
            }""")
            assert painted > 0.3  # the cells of the map are filled
            assert "completed" in page.inner_text("#detail-status")
            if os.environ.get("TWEEZERS_SCREENSHOTS") == "1":
                page.screenshot(path=str(IMG / "campaigns.png"), full_page=True)
        finally:
            browser.close()
