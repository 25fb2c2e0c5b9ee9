// The campaigns page: start a campaign, follow its progress, map a figure of merit over two axes.
"use strict";
(() => {
  const { $, esc, api, loadStatus } = window.TweezersCommon;
  const ACTIVE = new Set(["queued", "running"]);
  const POLL_MS = 2000; // the list and the campaign on screen reload this often
  const STATUS_POLL_MS = 10000; // the header's server status reloads this often
  const EXAMPLE = {
    name: "damping map",
    base: { sample: { k: 0.01, c: 0.001 }, protocol: { excitation: { frequencies: [10, 20], periods: 4 } } },
    axes: [
      { path: "sample.k", log: { start: 0.003, stop: 0.03, num: 3 } },
      { path: "sample.c", log: { start: 0.0005, stop: 0.005, num: 3 } },
      { path: "seed", range: { start: 0, stop: 2 } },
    ],
    design: "grid",
  };
  const state = { id: null, campaign: null, mapKey: "" };

  function showError(el, message) {
    el.textContent = message || "";
    el.hidden = !message;
  }

  // ------------------------------------------------------------ the list
  async function refreshList() {
    let page;
    try { page = await api("/api/campaigns?limit=50"); } catch (err) { return; }
    const list = $("campaigns");
    if (!page.items.length) { list.innerHTML = '<li class="muted">none yet</li>'; return; }
    list.innerHTML = page.items.map((c) => `
      <li class="${c.id === state.id ? "selected" : ""}"><button type="button" data-id="${esc(c.id)}">
        <b>${esc(c.name || c.id)}</b> <span class="muted">${esc(c.status)} · ${c.cells_done}/${c.cells_total}</span>
      </button></li>`).join("");
  }

  // ------------------------------------------------------------ one campaign
  async function show(id) {
    state.id = id;
    let c;
    try { c = await api(`/api/campaigns/${encodeURIComponent(id)}`); } catch (err) { return; }
    state.campaign = c;
    $("detail").hidden = false;
    $("detail-title").textContent = c.name || c.id;
    $("detail-status").textContent = `${c.status} · ${c.design} · ${c.scheduler || "local"}`;
    $("progress").style.width = `${(100 * c.progress).toFixed(1)}%`;
    $("counts").textContent = `${c.cells_done} of ${c.cells_total} cells done, ${c.cells_failed} failed`;
    $("dashboard").innerHTML = c.dashboard_link
      ? `Dask dashboard: <a href="${esc(c.dashboard_link)}" target="_blank" rel="noopener">${esc(c.dashboard_link)}</a>` : "";
    showError($("detail-error"), c.error);
    $("abort").hidden = !ACTIVE.has(c.status);
    $("netcdf").href = `/api/campaigns/${encodeURIComponent(c.id)}/results?format=netcdf`;
    setupMap(c);
    await drawMap();
  }

  function setupMap(c) {
    const card = $("map-card");
    const axes = c.axes.filter((a) => a.values.length > 1).map((a) => a.path);
    card.hidden = c.design !== "grid" || axes.length < 2;
    if (card.hidden) return;
    const key = `${c.id}|${axes.join(",")}`;
    if (key === state.mapKey) return;
    state.mapKey = key;
    for (const [select, pick] of [[$("map-x"), 0], [$("map-y"), 1]]) {
      select.innerHTML = axes.map((p) => `<option>${esc(p)}</option>`).join("");
      select.value = axes[pick];
    }
  }

  function color(t) { // viridis-like ramp, t in [0, 1]
    const stops = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
    const x = Math.min(Math.max(t, 0), 1) * (stops.length - 1);
    const i = Math.min(Math.floor(x), stops.length - 2);
    const f = x - i;
    const c = stops[i].map((v, j) => Math.round(v + f * (stops[i + 1][j] - v)));
    return `rgb(${c.join(",")})`;
  }

  async function drawMap() {
    const c = state.campaign;
    if (!c || $("map-card").hidden) return;
    const params = new URLSearchParams({ x: $("map-x").value, y: $("map-y").value,
      quantity: $("map-quantity").value, parameter: $("map-parameter").value });
    let map;
    try {
      map = await api(`/api/campaigns/${encodeURIComponent(c.id)}/map?${params}`);
      showError($("map-error"), "");
    } catch (err) { showError($("map-error"), err.message); return; }
    const canvas = $("heatmap");
    const ctx = canvas.getContext("2d");
    const pad = { l: 70, b: 50, t: 10, r: 10 };
    const w = canvas.width - pad.l - pad.r, h = canvas.height - pad.t - pad.b;
    const nx = map.x.values.length, ny = map.y.values.length;
    const flat = map.values.flat().filter((v) => v !== null);
    const lo = flat.length ? Math.min(...flat) : 0, hi = flat.length ? Math.max(...flat) : 1;
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    ctx.font = "11px system-ui, sans-serif";
    for (let j = 0; j < ny; j++) {
      for (let i = 0; i < nx; i++) {
        const v = map.values[j][i];
        ctx.fillStyle = v === null ? "#e2e8f0" : color(hi > lo ? (v - lo) / (hi - lo) : 0.5);
        ctx.fillRect(pad.l + (i * w) / nx, pad.t + ((ny - 1 - j) * h) / ny, w / nx + 0.5, h / ny + 0.5);
      }
    }
    ctx.fillStyle = "#0f172a";
    ctx.textAlign = "center";
    map.x.values.forEach((v, i) => ctx.fillText(Number(v).toPrecision(3), pad.l + ((i + 0.5) * w) / nx, pad.t + h + 16));
    ctx.fillText(map.x.path, pad.l + w / 2, pad.t + h + 38);
    ctx.textAlign = "right";
    map.y.values.forEach((v, j) => ctx.fillText(Number(v).toPrecision(3), pad.l - 6, pad.t + ((ny - 1 - j + 0.5) * h) / ny + 4));
    ctx.save();
    ctx.translate(14, pad.t + h / 2);
    ctx.rotate(-Math.PI / 2);
    ctx.textAlign = "center";
    ctx.fillText(map.y.path, 0, 0);
    ctx.restore();
    const legend = $("legend").getContext("2d");
    for (let x = 0; x < 200; x++) { legend.fillStyle = color(x / 199); legend.fillRect(x, 0, 1, 12); }
    $("legend-lo").textContent = flat.length ? lo.toPrecision(3) : "–";
    $("legend-hi").textContent = flat.length ? hi.toPrecision(3) : "–";
  }

  // ------------------------------------------------------------ wiring
  $("spec").value = JSON.stringify(EXAMPLE, null, 2);
  $("campaign-form").addEventListener("submit", async (event) => {
    event.preventDefault();
    let body;
    try { body = JSON.parse($("spec").value); } catch (err) {
      showError($("form-error"), `the specification is not JSON: ${err.message}`); return;
    }
    $("start").disabled = true;
    try {
      const created = await api("/api/campaigns", { method: "POST", json: body });
      showError($("form-error"), "");
      await show(created.id);
      await refreshList();
    } catch (err) {
      showError($("form-error"), err.message);
    } finally {
      $("start").disabled = false;
    }
  });
  $("campaigns").addEventListener("click", (event) => {
    const button = event.target.closest("button[data-id]");
    if (button) { state.mapKey = ""; show(button.dataset.id).then(refreshList); }
  });
  $("abort").addEventListener("click", async () => {
    if (!state.id) return;
    try { await api(`/api/campaigns/${encodeURIComponent(state.id)}/abort`, { method: "POST" }); } catch (err) {
      showError($("detail-error"), err.message);
    }
    await show(state.id);
  });
  for (const id of ["map-x", "map-y", "map-quantity", "map-parameter"]) $(id).addEventListener("change", drawMap);
  setInterval(() => {
    refreshList();
    if (state.id && state.campaign && ACTIVE.has(state.campaign.status)) show(state.id);
  }, POLL_MS);
  setInterval(loadStatus, STATUS_POLL_MS);
  loadStatus();
  refreshList();
})();
