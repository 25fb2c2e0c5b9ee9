/* The dashboard: sets up sessions through the REST API, follows them on the WebSocket
 * stream, shows their result, and reopens stored sessions. See docs/dashboard.md.
 *
 * Nothing here blocks: requests are async, stream messages only update in-memory state and
 * mark what changed, and one requestAnimationFrame loop redraws what was marked.
 */
"use strict";

(() => {
  const { fmt, fmtWithStd, TraceBuffer, TimePlots, ConvergencePlot, BodePlots, SpectrumPlot } = window.TweezersPlots;
  const { $, esc, withToken, detailText, ApiError, api, loadStatus } = window.TweezersCommon;
  const ACTIVE = new Set(["queued", "running"]);
  const TIME_REDRAW_MS = 80; // the trace plots redraw at most this often
  const MODEL_POINTS = 60; // ω samples of the model curve
  const HISTORY_POLL_MS = 10000; // the list of sessions reloads this often
  const WARMING_POLL_MS = 2000; // health is asked again this often while the server warms up
  // The fields of a session's result this page reads, by the API schema's model name.
  // tests/test_contract.py checks them against the schema derived from instrument/results.py.
  const RESULT_FIELDS = {
    ResultPublic: ["stiffness", "damping", "operating_point", "per_frequency", "estimates", "spectrum", "models", "model_summary", "target", "device_seconds"],
    TargetOutcomePublic: ["quantity", "relative_std", "reached", "met", "note"],
    SpectrumPointPublic: ["omega", "storage", "loss", "storage_std", "loss_std", "tan_delta", "tan_delta_std"],
    ModelFitPublic: ["model", "parameters", "chi2", "dof", "p_value", "bic", "selected", "rejected", "curve_omega", "curve_storage", "curve_loss"],
    ParameterPublic: ["value", "std", "unit"],
    EstimatePublic: ["quantity", "value", "std", "unit", "method", "note", "crb", "calibration_std", "combined_std", "budget"],
    BudgetEntryPublic: ["source", "contribution"],
    FrequencyPublic: ["omega", "theta4_over_tau2", "theta4_over_theta2", "damping_from_amplitude", "damping_from_phase"],
    RatioPublic: ["magnitude", "phase"],
    OperatingPointPublic: ["theta2", "theta4", "theta3", "u", "tau2"],
  };

  // ---------------------------------------------------------------- state
  const state = {
    device: null,
    restLength: null, // û [m], from /api/device
    id: null, // the session on screen
    session: null,
    result: null,
    ws: null,
    lastT: null, // time of the last sample shown [s]
    held: null, // live frames held while the stored traces load
    freq: new Map(), // index -> {result, converged}
    modelKey: "",
    dirty: { time: false, freq: false, bode: false, spectrum: false },
    lastTimeDraw: 0,
  };
  const traces = new TraceBuffer();
  let timePlots, convergence, bode, spectrum;

  // ---------------------------------------------------------------- the form
  const form = $("session-form");
  const field = (name) => form.elements.namedItem(name);

  function numberOrNull(name) {
    const raw = field(name).value.trim();
    return raw === "" ? null : Number(raw);
  }

  function parseFrequencies(text) {
    if (/^\s*(auto)?\s*$/i.test(text)) return null; // the protocol chooses from the measured k
    const parts = text.split(/[\s,;]+/).filter(Boolean);
    const values = parts.map(Number);
    const bad = parts.filter((p, i) => !Number.isFinite(values[i]));
    if (bad.length) throw new Error(`not a number: ${bad.join(", ")}`);
    return values;
  }

  function readForm() {
    const backend = field("backend").value;
    const grip = {};
    grip[field("grip.kind").value] = numberOrNull("grip.value");
    const body = {
      name: field("name").value.trim(),
      backend,
      protocol: {
        grip,
        excitation: {
          mode: field("excitation.mode").value,
          amplitude: numberOrNull("excitation.amplitude"),
          frequencies: parseFrequencies(field("excitation.frequencies").value),
          periods: numberOrNull("excitation.periods"),
          settle_periods: numberOrNull("excitation.settle_periods"),
        },
      },
      controller: {
        ki: numberOrNull("controller.ki"),
        kp: numberOrNull("controller.kp"),
        kd: numberOrNull("controller.kd"),
        rate_hz: numberOrNull("controller.rate_hz"),
      },
      noise: field("noise.off").checked ? null : { angle_std: numberOrNull("noise.angle_std") },
      seed: numberOrNull("seed"),
      pace: field("pace").value,
    };
    const quantity = field("target.quantity").value;
    if (quantity) {
      // The target-driven protocol plays an information-weighted multisine.
      body.protocol.excitation.waveform = "multisine";
      body.protocol.target = { quantity, relative_std: numberOrNull("target.relative_std"), time_limit: numberOrNull("target.time_limit") };
    }
    if (backend === "simulated") body.sample = readSample();
    const shape = field("geometry.kind").value;
    if (shape === "prism") body.geometry = { kind: "prism", length: numberOrNull("geometry.a"), area: numberOrNull("geometry.b") };
    else if (shape === "sphere") body.geometry = { kind: "sphere", radius: numberOrNull("geometry.a"), poisson: numberOrNull("geometry.b") };
    return body;
  }

  // ---------------------------------------------------------------- the sample model picker
  // The models, their parameters, units and bounds come from the API's schema (derived from
  // instrument/samples.py): the page restates none of them.
  const SAMPLE_DEFAULTS = { k: 0.01, c: 0.001, k_inf: 0.008, k1: 0.012, c1: 6e-4, c_alpha: 2e-3, alpha: 0.2, k0: 0.01, omega0: 1 };
  let sampleSchemas = {};

  async function loadSampleModels() {
    try {
      const schema = await api("/openapi.json");
      const all = schema.components.schemas;
      const refs = [];
      (function walk(node) {
        if (!node || typeof node !== "object") return;
        if (node.$ref) refs.push(node.$ref.split("/").pop());
        for (const v of Object.values(node)) walk(v);
      })(all.SessionCreate.properties.sample);
      sampleSchemas = {};
      for (const name of refs) {
        const s = all[name];
        const model = s && s.properties && s.properties.model && (s.properties.model.const || s.properties.model.default);
        if (model) sampleSchemas[model] = s;
      }
      const select = $("sample-model");
      const current = select.value;
      select.innerHTML = Object.keys(sampleSchemas).map((m) => `<option value="${esc(m)}">${MODEL_NAMES[m] || esc(m)}</option>`).join("");
      select.value = sampleSchemas[current] ? current : "kelvin-voigt";
      renderSampleParams();
    } catch (err) {
      $("sample-model-note").textContent = `sample models not available: ${err.message}`;
    }
  }

  function renderSampleParams() {
    const model = $("sample-model").value;
    const s = sampleSchemas[model];
    if (!s) return;
    $("sample-model-note").textContent = s.description || "";
    const required = new Set(s.required || []);
    const html = [];
    for (const [name, prop] of Object.entries(s.properties)) {
      if (name === "model") continue;
      if (name === "arms") {
        html.push(`<label class="field wide"><span class="lbl">arms <span class="unit">k/c; k/c … (N/m / N·s/m)</span></span>
          <input name="sample.arms" type="text" value="0.02/2e-4; 0.01/1e-2" required>
          <small class="err" data-for="sample.arms"></small></label>`);
        continue;
      }
      const unit = /\[([^\]]+)\]/.exec(prop.description || "");
      const value = prop.default ?? SAMPLE_DEFAULTS[name] ?? "";
      html.push(`<label class="field" title="${esc(prop.description || "")}"><span class="lbl">${esc(name)} <span class="unit">${unit ? unitText(unit[1]) : ""}</span></span>
        <input name="sample.${esc(name)}" type="number" step="any" value="${value}"${required.has(name) ? " required" : ""}>
        <small class="err" data-for="sample.${esc(name)}"></small></label>`);
    }
    $("sample-params").innerHTML = html.join("");
  }

  function readSample() {
    const model = $("sample-model").value;
    const out = { model };
    for (const input of $("sample-params").querySelectorAll("input")) {
      const name = input.name.slice("sample.".length);
      if (name === "arms") {
        out.arms = input.value.split(";").map((a) => a.trim()).filter(Boolean).map((a) => {
          const [k, c] = a.split("/").map((x) => Number(x.trim()));
          return { k, c };
        });
      } else out[name] = numberOrNull(input.name);
    }
    return out;
  }

  function describeSample(sample) {
    const name = MODEL_NAMES[sample.model || "kelvin-voigt"] || sample.model;
    const values = Object.entries(sample).filter(([k]) => k !== "model" && k !== "arms").map(([k, v]) => `${k} = ${v}`);
    if (sample.arms) values.push(`${sample.arms.length} arm${sample.arms.length === 1 ? "" : "s"}`);
    return `virtual sample: ${name}, ${values.join(", ")}`;
  }

  function clearErrors() {
    for (const el of form.querySelectorAll(".err")) el.textContent = "";
    for (const el of form.querySelectorAll(".invalid")) el.classList.remove("invalid");
    $("form-error").hidden = true;
    $("form-error").textContent = "";
  }

  /* Where a validation message belongs: the API's `loc` path, or the field its text names. */
  function errorKey(loc, msg) {
    let path = (loc || []).filter((p) => typeof p === "string" && p !== "body");
    if (path[0] === "protocol") path = path.slice(1);
    if (!path.length) {
      const m = /^(sample|grip|excitation|target|controller|noise|seed|pace|backend|name)(?:\.(\w+))?/.exec(msg);
      if (m) path = m[2] ? [m[1], m[2]] : [m[1]];
    }
    if (path[0] === "grip") return "grip";
    if (path[0] === "excitation" && path[1] === "frequencies") return "excitation.frequencies";
    return path.slice(0, 2).join(".");
  }

  function showError(key, msg) {
    const candidates = [key, key.split(".")[0]];
    for (const k of candidates) {
      const el = form.querySelector(`.err[data-for="${k}"]`);
      if (el) {
        el.textContent = el.textContent ? `${el.textContent}; ${msg}` : msg;
        const input = el.parentElement.querySelector("input, select");
        if (input) input.classList.add("invalid");
        return;
      }
    }
    const box = $("form-error");
    box.hidden = false;
    box.textContent = box.textContent ? `${box.textContent} ${msg}` : msg;
  }

  function showValidation(detail) {
    clearErrors();
    const items = Array.isArray(detail) ? detail : [{ loc: [], msg: String(detail) }];
    for (const item of items) {
      const msg = String(item.msg || "").replace(/^Value error, /, "");
      showError(errorKey(item.loc, msg), msg);
    }
  }

  function syncForm() {
    const simulated = field("backend").value === "simulated";
    $("sample-fields").disabled = !simulated;
    const kind = field("grip.kind").value;
    $("grip-unit").textContent = kind === "tau2" ? "N·m" : "rad";
    const ampUnit = form.querySelector('[name="excitation.amplitude"]').parentElement.querySelector(".unit");
    ampUnit.textContent = field("excitation.mode").value === "torque" ? "× |τ₂⁰|" : "× |θ₄⁰|";
    field("noise.angle_std").disabled = field("noise.off").checked;
    const shape = field("geometry.kind").value;
    field("geometry.a").disabled = field("geometry.b").disabled = !shape;
    $("geometry-a-label").innerHTML = shape === "sphere" ? 'radius <span class="unit">m</span>' : 'length <span class="unit">m</span>';
    $("geometry-b-label").innerHTML = shape === "sphere" ? 'Poisson ratio <span class="unit"></span>' : 'area <span class="unit">m²</span>';
  }

  field("grip.kind").addEventListener("change", () => {
    field("grip.value").value = field("grip.kind").value === "tau2" ? "-2e-9" : "-4e-4";
    syncForm();
  });
  for (const name of ["backend", "excitation.mode", "noise.off", "geometry.kind"]) field(name).addEventListener("change", syncForm);
  $("sample-model").addEventListener("change", renderSampleParams);

  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    clearErrors();
    let body;
    try {
      body = readForm();
    } catch (err) {
      showError("excitation.frequencies", err.message);
      return;
    }
    const button = $("start");
    button.disabled = true;
    try {
      const session = await api("/api/sessions", { method: "POST", json: body });
      await openSession(session.id, session);
      refreshHistory();
    } catch (err) {
      if (err instanceof ApiError && (err.status === 422 || err.status === 400)) showValidation(err.detail);
      else showError("", err instanceof ApiError ? `${err.status}: ${detailText(err.detail)}` : String(err));
    } finally {
      button.disabled = false;
    }
  });

  $("abort").addEventListener("click", async () => {
    if (!state.id) return;
    $("abort").disabled = true;
    try {
      await api(`/api/sessions/${state.id}/abort`, { method: "POST" });
      // the stream may have said "aborted" before this answer came: keep that message
      if (!state.session || ACTIVE.has(state.session.status)) {
        setMessage("Abort requested: the drive stops at once; the data taken are kept.");
      }
    } catch (err) {
      setMessage(`Abort failed: ${err.message}`);
      $("abort").disabled = false;
    }
  });

  // ---------------------------------------------------------------- the session on screen
  function setMessage(text, kind = "") {
    const el = $("session-message");
    el.textContent = text;
    el.dataset.kind = kind;
  }

  function renderStatus(s) {
    const chip = $("session-status");
    chip.textContent = s.status;
    chip.dataset.status = s.status;
    $("session-name").textContent = s.name ? `${s.name}` : `Session ${s.id}`;
    $("session-name").title = s.id;
    const progress = Math.max(0, Math.min(1, s.progress ?? 0));
    $("progress-bar").style.width = `${(progress * 100).toFixed(1)}%`;
    $("progress").setAttribute("aria-valuenow", (progress * 100).toFixed(0));
    $("progress").dataset.status = s.status;
    const order = ["grip", "stiffness", "excitation", "analysis", "done"];
    const at = order.indexOf(s.phase);
    for (const el of $("phases").children) {
      const i = order.indexOf(el.dataset.phase);
      el.className = i < at || s.phase === "done" ? "past" : i === at ? "current" : "";
    }
    $("abort").disabled = !ACTIVE.has(s.status);
    if (s.status === "queued") setMessage(`Queued${s.queue_position != null ? ` (place ${s.queue_position + 1})` : ""}…`);
    else if (s.status === "running") setMessage(s.message || `Running: ${s.phase || "starting"} · ${(progress * 100).toFixed(0)} %`);
    else if (s.status === "completed") setMessage("Completed.", "ok");
    else if (s.status === "aborted") setMessage("Aborted: the drive was stopped; the data taken are kept.", "warn");
    else if (s.status === "failed") setMessage(`Failed: ${s.error || "unknown error"}`, "error");
    else if (s.status === "interrupted") setMessage("Interrupted: the server stopped during this session.", "warn");
  }

  function truth() {  // the virtual sample's k and c, where it is a Kelvin-Voigt one
    const cfg = state.session && state.session.config;
    const s = cfg && cfg.sample;
    return s && (s.model || "kelvin-voigt") === "kelvin-voigt" ? s : null;
  }

  const METHOD_NAMES = {
    static: "static grip (paper, Eqs. 17–18)",
    direct: "direct fit of θ₄/θ₂",
    amplitude: "amplitude M(ω) (paper, Eqs. 47–49)",
    phase: "phase of θ₄/θ₂ (paper, Figs. 17–18)",
  };
  const methodName = (m) => METHOD_NAMES[m] || esc(m);
  const unitText = (u) => (u || "").replace(/[* ]/g, "·"); // "N s/m" reads "N·s/m"

  function estimateHtml(e, trueValue) {
    if (!e || e.value == null) return { value: "—", detail: e && e.note ? e.note : "" };
    const value = `${fmtWithStd(e.value, e.std)} <span class="unit">${unitText(e.unit)}</span>`;
    const efficiency = e.crb != null && e.crb > 0 && e.std != null ? ` · std/CRB ${(e.std / e.crb).toFixed(2)}` : "";
    const parts = [`± ${fmt(e.std, 2)} (1σ)${efficiency} · ${methodName(e.method)}`];
    if (e.combined_std != null && e.calibration_std) {
      // GUM: the statistical std and the gripper's parameters' part, combined in quadrature
      parts.push(`combined ± ${fmt(e.combined_std, 2)} (calibration ± ${fmt(e.calibration_std, 2)})`);
      const top = (e.budget || []).filter((b) => b.contribution > 0).slice(0, 3);
      if (top.length) parts.push(`<span class="note">budget: ${top.map((b) => `${esc(b.source)} ${fmt(b.contribution, 2)}`).join(" · ")}</span>`);
    }
    if (e.note) parts.push(`<span class="note">${esc(e.note)}</span>`);
    if (trueValue != null && trueValue !== 0) {
      const rel = (e.value - trueValue) / trueValue;
      const sig = e.std > 0 ? Math.abs(e.value - trueValue) / e.std : null;
      parts.push(`virtual sample ${fmt(trueValue, 3)}: ${rel >= 0 ? "+" : "−"}${Math.abs(rel * 100).toFixed(3)} %${sig != null ? ` (${sig.toFixed(1)} σ)` : ""}`);
    }
    return { value, detail: parts.join("<br>") };
  }

  function othersHtml(result, best, quantity) {
    const others = ((result && result.estimates) || []).filter((e) => e.quantity === quantity && e.value != null && !(best && e.method === best.method));
    if (!others.length) return "";
    return `<div class="others">${others.map((e) => `<span>${methodName(e.method)}: <b>${fmtWithStd(e.value, e.std)}</b> ± ${fmt(e.std, 2)}</span>`).join("")}</div>`;
  }

  function renderResult(result, final = true) {
    state.result = result;
    const t = truth();
    const best = { k: result && result.stiffness, c: result && result.damping };
    const k = estimateHtml(best.k, t && t.k);
    const c = estimateHtml(best.c, t && t.c);
    if (!final && result && result.per_frequency) {
      const n = result.per_frequency.length;
      const planned = (((state.session || {}).config || {}).protocol || {}).excitation;
      const of = planned && planned.frequencies ? ` of ${planned.frequencies.length}` : "";
      const count = `${n}${of} frequenc${n === 1 && !of ? "y" : "ies"}`;
      if (best.c && best.c.value != null) c.detail += `<br><i>partial: from ${count}</i>`;
      else c.detail = `<i>${count} measured so far</i>`;
    }
    $("k-value").innerHTML = k.value;
    $("k-detail").innerHTML = k.detail + othersHtml(result, best.k, "stiffness");
    $("c-value").innerHTML = c.value;
    $("c-detail").innerHTML = c.detail + othersHtml(result, best.c, "damping");
    if (result && result.operating_point) renderOperatingPoint(result.operating_point);
    renderSpectrum(result);
    if (result && result.per_frequency && result.per_frequency.length) {
      result.per_frequency.forEach((r, i) => { if (!state.freq.has(i) || state.freq.get(i).result.omega === r.omega) state.freq.set(i, { result: r, converged: true }); });
      state.dirty.freq = true;
      state.dirty.bode = true;
      fetchModel();
    }
  }

  function renderConfig(session) {
    const cfg = session && session.config;
    if (!cfg) { $("session-config").textContent = ""; return; }
    const parts = [];
    if (cfg.sample) parts.push(describeSample(cfg.sample));
    else parts.push(`${cfg.backend || "hardware"} backend`);
    const p = cfg.protocol || {};
    const g = p.grip || {};
    if (g.theta4_ref != null) parts.push(`grip θ₄ = ${g.theta4_ref} rad`);
    else if (g.tau2 != null) parts.push(`grip τ₂⁰ = ${g.tau2} N·m`);
    const x = p.excitation || {};
    if (x.mode) parts.push(`${x.mode} excitation ×${x.amplitude} at ω = ${(x.frequencies || ["auto"]).join(", ")} rad/s`);
    const plain = (v) => (Math.abs(v) > 0 && Math.abs(v) < 1e-3 ? v.toExponential() : String(v));
    parts.push(cfg.noise ? `noise ${plain(cfg.noise.angle_std)} rad` : "noise-free");
    if (cfg.seed != null) parts.push(`seed ${cfg.seed}`);
    if (cfg.pace) parts.push(cfg.pace === "realtime" ? "real time" : "fast");
    $("session-config").textContent = parts.join(" · ");
  }

  const MODEL_NAMES = {
    "kelvin-voigt": "Kelvin–Voigt", maxwell: "Maxwell", zener: "Zener (SLS)",
    "generalized-maxwell": "generalized Maxwell", "fractional-kelvin-voigt": "fractional Kelvin–Voigt", "power-law": "power law",
  };

  function renderSpectrum(result) {
    const points = (result && result.spectrum) || [];
    const models = (result && result.models) || [];
    spectrum.set(points, models);
    state.dirty.spectrum = true;
    const target = result && result.target;
    const reached = target ? (target.met ? "met" : "not met") + ` (${target.reached == null ? "—" : Number(target.reached).toPrecision(2)}) in ${Number(result.device_seconds).toFixed(1)} s; ${target.note}` : "";
    $("model-summary").textContent = [(result && result.model_summary) || "",
      target ? `target std(${target.quantity === "damping" ? "c" : "k"})/${target.quantity === "damping" ? "c" : "k"} ≤ ${target.relative_std}: ${reached}` : ""].filter(Boolean).join(" · ");
    const body = $("models-table").querySelector("tbody");
    if (!models.length) {
      body.innerHTML = `<tr><td colspan="6" class="muted">${points.length ? "The models are fitted when the measurement completes." : "No spectrum yet."}</td></tr>`;
      return;
    }
    const params = (m) => Object.entries(m.parameters).map(([name, p]) => `${esc(name)} = ${fmtWithStd(p.value, p.std)} ± ${fmt(p.std, 2)} <span class="unit">${unitText(p.unit)}</span>`).join("<br>");
    const sorted = [...models].sort((a, b) => (a.bic ?? Infinity) - (b.bic ?? Infinity));
    body.innerHTML = sorted.map((m) => {
      const verdict = m.selected ? "<b>selected</b>" : m.rejected ? "rejected" : "";
      const chi = m.dof > 0 ? fmt(m.chi2 / m.dof, 3) : "—";
      return `<tr class="${m.selected ? "selected" : ""}${m.rejected ? " rejected" : ""}"><td>${MODEL_NAMES[m.model] || esc(m.model)}</td><td>${params(m)}</td><td>${chi}</td><td>${fmt(m.p_value, 2)}</td><td>${fmt(m.bic, 5)}</td><td>${verdict}</td></tr>`;
    }).join("");
  }

  function renderOperatingPoint(op) {
    const strain = state.restLength && op.u != null ? ` (${((op.u / state.restLength) * 100).toFixed(2)} %)` : "";
    const rows = [
      ["θ₂⁰", op.theta2 != null ? `${fmt(op.theta2 * 1e3)} mrad` : "—"],
      ["θ₄⁰", op.theta4 != null ? `${fmt(op.theta4 * 1e3)} mrad` : "—"],
      ["θ₃⁰", op.theta3 != null ? `${fmt(op.theta3 * 1e3)} mrad` : "—"],
      ["u⁰", op.u != null ? `${fmt(op.u * 1e6)} µm${strain}` : "—"],
      ["τ₂⁰", op.tau2 != null ? `${fmt(op.tau2 * 1e9)} nN·m` : "—"],
    ];
    $("operating-point").innerHTML = rows.map(([k, v]) => `<dt>${k}</dt><dd>${v}</dd>`).join("");
  }

  function renderExports(id) {
    for (const format of ["csv", "json", "hdf5"]) {
      const a = $(`export-${format}`);
      a.href = withToken(`/api/sessions/${id}/data?format=${format}`);
      a.setAttribute("download", `${id}.${format === "hdf5" ? "h5" : format}`);
    }
    $("exports").hidden = false;
  }

  function resetView() {
    if (state.ws) { state.ws.onclose = null; state.ws.close(); state.ws = null; }
    traces.clear();
    convergence.clear();
    state.freq.clear();
    state.result = null;
    state.lastT = null;
    state.held = null;
    state.modelKey = "";
    bode.setMeasured([]);
    bode.setModel([]);
    renderSpectrum(null);
    for (const id of ["k-value", "c-value"]) $(id).textContent = "—";
    for (const id of ["k-detail", "c-detail"]) $(id).textContent = "";
    $("operating-point").innerHTML = "<dt>—</dt><dd></dd>";
    $("exports").hidden = true;
    Object.assign(state.dirty, { time: true, freq: true, bode: true });
  }

  async function openSession(id, known) {
    resetView();
    state.id = id;
    highlightHistory();
    const session = known || (await api(`/api/sessions/${id}`));
    if (state.id !== id) return;
    state.session = session;
    renderStatus(session);
    renderConfig(session);
    renderExports(id);
    if (session.result) renderResult(session.result);
    $("converge-note").hidden = ACTIVE.has(session.status);
    if (ACTIVE.has(session.status)) {
      // A live session: open the stream first and hold its frames, load what the store has
      // so far, then append the held frames that come after it: nothing is missed between
      // the two (the plot starts at t = 0 however late the page opened the session).
      state.held = [];
      connect(id);
      await loadStored(id);
      if (state.id !== id) return;
      const held = state.held || [];
      state.held = null;
      for (const msg of held) pushFrame(msg);
    } else await loadStored(id);
  }

  const TRACE_NAMES = ["t", "theta2", "theta4", "tau2", "v2", "v4"];

  /* Append a live frame, without the samples the stored traces already hold. */
  function pushFrame(msg) {
    const last = state.lastT == null ? -Infinity : state.lastT;
    const from = msg.t.findIndex((t) => t > last);
    if (from < 0) return;
    const part = from === 0 ? msg : Object.assign({}, msg, Object.fromEntries(
      TRACE_NAMES.filter((f) => msg[f]).map((f) => [f, msg[f].slice(from)])));
    traces.push(part);
    state.lastT = part.t[part.t.length - 1];
    state.dirty.time = true;
  }

  async function loadStored(id) {
    try {
      const data = await api(`/api/sessions/${id}/data?format=json&max_points=${traces.capacity}`);
      if (state.id !== id) return;
      const columns = data.data || data;
      if (columns && columns.t) {
        traces.load(columns);
        if (columns.t.length) state.lastT = columns.t[columns.t.length - 1];
      }
      state.dirty.time = true;
    } catch (err) {
      setMessage(`${$("session-message").textContent} (traces not available: ${err.message})`);
    }
  }

  // ---------------------------------------------------------------- the live stream
  function connect(id) {
    const scheme = location.protocol === "https:" ? "wss:" : "ws:";
    const ws = new WebSocket(withToken(`${scheme}//${location.host}/api/sessions/${id}/stream`));
    state.ws = ws;
    ws.onmessage = (event) => {
      if (state.id !== id) return;
      let msg;
      try { msg = JSON.parse(event.data); } catch { return; }
      onMessage(msg);
    };
    ws.onclose = async () => {
      if (state.ws !== ws) return;
      state.ws = null;
      if (state.id !== id) return;
      try {
        const s = await api(`/api/sessions/${id}`);
        state.session = s;
        renderStatus(s);
        if (s.result) renderResult(s.result);
        if (ACTIVE.has(s.status)) setTimeout(() => { if (state.id === id && !state.ws) connect(id); }, 1000);
        else if (traces.length === 0) await loadStored(id); // it ended before the stream opened
      } catch (err) {
        setMessage(`Lost the stream: ${err.message}`, "error");
      }
      refreshHistory();
    };
  }

  function onMessage(msg) {
    switch (msg.type) {
      case "status": {
        const s = Object.assign({}, state.session, {
          status: msg.status || (state.session && state.session.status),
          phase: msg.phase ?? (state.session && state.session.phase),
          progress: msg.progress ?? (state.session && state.session.progress),
          error: msg.error ?? null,
          queue_position: msg.queue_position,
          message: msg.message,
        });
        state.session = s;
        renderStatus(s);
        if (!ACTIVE.has(s.status)) refreshHistory();
        break;
      }
      case "frame":
        if (msg.trip) setMessage(`Interlock tripped: ${msg.trip}`, "error");
        if (state.held) state.held.push(msg); // the stored traces are still loading
        else pushFrame(msg);
        break;
      case "estimate":
        if (msg.kind === "stiffness") {
          const partial = Object.assign({}, state.result || {}, { stiffness: msg.stiffness, operating_point: msg.operating_point });
          renderResult(partial);
          if (!partial.damping) $("c-detail").innerHTML = "<i>from the excitation: it appears once the first frequency is measured</i>";
        } else if (msg.kind === "frequency") {
          state.freq.set(msg.index, { result: msg.result, converged: msg.converged });
          convergence.push(state.lastT ?? 0, msg.index, msg.result);
          state.dirty.freq = true;
          state.dirty.bode = true;
        }
        break;
      case "result":
        renderResult(msg.result, msg.final !== false);
        break;
      default:
        break;
    }
  }

  // ---------------------------------------------------------------- model curve
  async function fetchModel() {
    const r = state.result;
    if (!r || !r.stiffness || r.stiffness.value == null || !r.damping || r.damping.value == null) return;
    const tau2 = r.operating_point && r.operating_point.tau2;
    const omegas = [...state.freq.values()].map((f) => f.result.omega).filter((w) => w > 0);
    if (tau2 == null || !omegas.length) return;
    const lo = Math.min(...omegas) / 3, hi = Math.max(...omegas) * 3;
    const key = [r.stiffness.value, r.damping.value, tau2, lo, hi].map((v) => v.toPrecision(4)).join("|");
    if (key === state.modelKey) return;
    state.modelKey = key;
    const params = new URLSearchParams({ k: r.stiffness.value, c: r.damping.value, tau2 });
    for (let i = 0; i < MODEL_POINTS; i++) params.append("omega", (lo * Math.pow(hi / lo, i / (MODEL_POINTS - 1))).toPrecision(6));
    try {
      const points = await api(`/api/model/frequency-response?${params}`);
      if (state.modelKey !== key) return;
      bode.setModel(points);
      $("bode-note").textContent = `points: measured · line: model at k = ${fmt(r.stiffness.value)} N/m, c = ${fmt(r.damping.value)} N·s/m`;
      state.dirty.bode = true;
    } catch (err) {
      $("bode-note").textContent = `model not available: ${err.message}`;
    }
  }

  // ---------------------------------------------------------------- per-frequency table
  function renderFreqTable() {
    const body = $("freq-table").tBodies[0];
    const rows = [...state.freq.entries()].sort((a, b) => a[1].result.omega - b[1].result.omega || a[0] - b[0]);
    if (!rows.length) { body.innerHTML = '<tr><td colspan="8" class="muted">No frequency measured yet.</td></tr>'; return; }
    body.innerHTML = rows.map(([, { result: r, converged }]) => {
      const a = r.theta4_over_theta2 || {}, b = r.theta4_over_tau2 || {};
      const state_ = converged ? '<span class="ok" title="converged">✓</span>' : '<span class="spin" title="converging">…</span>';
      return `<tr><td>${Number(r.omega.toPrecision(6))}</td><td>${fmt(a.magnitude)}</td><td>${fmt(a.phase)}</td><td>${fmt(b.magnitude)}</td><td>${fmt(b.phase)}</td><td>${fmt(r.damping_from_amplitude)}</td><td>${fmt(r.damping_from_phase)}</td><td>${state_}</td></tr>`;
    }).join("");
  }

  // ---------------------------------------------------------------- history
  async function refreshHistory() {
    try {
      const page = await api("/api/sessions?limit=50");
      const items = Array.isArray(page) ? page : page.items || [];
      const list = $("history");
      if (!items.length) { list.innerHTML = '<li class="muted">No session yet.</li>'; return; }
      list.innerHTML = "";
      for (const s of items) {
        const li = document.createElement("li");
        li.dataset.id = s.id;
        const when = s.created_at ? new Date(s.created_at).toLocaleString([], { month: "short", day: "numeric", hour: "2-digit", minute: "2-digit", second: "2-digit" }) : "";
        const k = s.result && s.result.stiffness && s.result.stiffness.value != null ? `k ${fmt(s.result.stiffness.value, 3)}` : "";
        const c = s.result && s.result.damping && s.result.damping.value != null ? ` · c ${fmt(s.result.damping.value, 3)}` : "";
        li.innerHTML = `<button type="button"><span class="h-name"></span><span class="chip" data-status="${s.status}">${s.status}</span><span class="h-meta">${when}</span><span class="h-result">${k}${c}</span></button>`;
        li.querySelector(".h-name").textContent = s.name || s.id;
        li.querySelector("button").addEventListener("click", () => openSession(s.id));
        list.appendChild(li);
      }
      highlightHistory();
    } catch (err) {
      $("history").innerHTML = `<li class="muted">Cannot list sessions: ${esc(err.message)}</li>`;
    }
  }
  function highlightHistory() {
    for (const li of $("history").children) li.classList.toggle("selected", li.dataset.id === state.id);
  }
  $("refresh-history").addEventListener("click", refreshHistory);

  // ---------------------------------------------------------------- device, viewer
  async function loadDevice() {
    const status = await loadStatus(); // the header's device and health (common.js)
    if (!status) return;
    const { device, health } = status;
    state.device = device;
    state.restLength = device.params && device.params.derived ? device.params.derived.rest_length : null;
    showWarming(typeof health.detail === "string" && health.detail.startsWith("warming up"));
    if (device.backend) field("backend").value = device.backend;
    syncForm();
  }

  // The first start compiles the simulator (about 30 s): /api/health says "warming up" until
  // it is done. A banner says so, and health is asked again until the server is ready.
  function showWarming(on) {
    let banner = $("warming-banner");
    if (on && !banner) {
      banner = document.createElement("div");
      banner.id = "warming-banner";
      banner.setAttribute("role", "status");
      banner.style.cssText = "padding:6px 16px;background:#fef3c7;color:#78350f;border-bottom:1px solid #fcd34d;font-size:14px";
      banner.textContent = "Warming up: the server is compiling the simulator (first start only, about 30 s). " +
        "A session started now begins when it is ready.";
      document.querySelector(".topbar").after(banner);
    }
    if (banner) banner.hidden = !on;
    if (on) setTimeout(loadDevice, WARMING_POLL_MS);
  }

  async function loadViewer() {
    try {
      const v = await api("/api/viewer");
      if (!v.enabled || !v.url) return;
      $("viewer-card").hidden = false;
      $("viewer-top").hidden = false;
      $("viewer-frame").src = v.url;
      $("viewer-link").href = v.url;
    } catch {
      /* no 3D view on this server */
    }
  }

  // ---------------------------------------------------------------- drawing loop
  function tick(now) {
    const d = state.dirty;
    if (d.time && now - state.lastTimeDraw >= TIME_REDRAW_MS) {
      d.time = false;
      state.lastTimeDraw = now;
      const w = $("window").value;
      timePlots.draw(traces.view(w === "all" ? 0 : Number(w)), traces.phaseStarts);
    }
    if (d.freq) {
      d.freq = false;
      renderFreqTable();
      convergence.draw();
    }
    if (d.spectrum) {
      d.spectrum = false;
      spectrum.draw();
    }
    if (d.bode) {
      d.bode = false;
      bode.setMeasured([...state.freq.values()].map((f) => f.result));
      bode.draw();
    }
    requestAnimationFrame(tick);
  }

  function init() {
    timePlots = new TimePlots($("plot-time"));
    convergence = new ConvergencePlot($("plot-converge"));
    bode = new BodePlots($("plot-bode"));
    spectrum = new SpectrumPlot($("plot-spectrum"));
    $("window").addEventListener("change", () => { state.dirty.time = true; });
    let resizeTimer = null;
    new ResizeObserver(() => {
      clearTimeout(resizeTimer);
      resizeTimer = setTimeout(() => { timePlots.resize(); convergence.resize(); bode.resize(); spectrum.resize(); }, 100);
    }).observe(document.querySelector(".content"));
    syncForm();
    loadDevice();
    loadSampleModels();
    loadViewer();
    refreshHistory();
    // Sessions started elsewhere (another tab, a script) appear without a reload.
    setInterval(() => { if (document.visibilityState === "visible") refreshHistory(); }, HISTORY_POLL_MS);
    requestAnimationFrame(tick);
  }

  // For the browser test and for scripting from the console.
  window.tweezers = { state, traces, openSession, refreshHistory, get spectrum() { return spectrum; } };
  init();
})();
