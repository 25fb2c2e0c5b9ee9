/* Plots of the dashboard (uPlot): raw traces against time, running estimates, Bode, K*(ω).
 *
 * Everything here only draws: data arrive through push/set methods, and nothing is drawn
 * until the page's requestAnimationFrame loop calls draw(). Units on screen: angles in mrad,
 * torque in nN·m, time in s, frequencies in rad/s, phases in rad.
 */
"use strict";

const COLORS = {
  theta2: "#2563eb",
  theta4: "#ea580c",
  tau2: "#059669",
  model: "#334155",
  mag: "#7c3aed",
  phase: "#db2777",
};

/* Engineering-style number formatting: n significant digits, ×10ⁿ for very small/large. */
const SUPERSCRIPT = { "-": "⁻", "+": "", 0: "⁰", 1: "¹", 2: "²", 3: "³", 4: "⁴", 5: "⁵", 6: "⁶", 7: "⁷", 8: "⁸", 9: "⁹" };
function fmt(v, n = 4) {
  if (v === null || v === undefined || !Number.isFinite(v)) return "—";
  const a = Math.abs(v);
  if (a === 0) return "0";
  if (a >= 1e-3 && a < 1e5) return v.toPrecision(n);
  return sci(v.toExponential(n - 1));
}
function sci(text) {
  const [m, e] = text.split("e");
  return `${m}×10${[...e].map((ch) => SUPERSCRIPT[ch] ?? ch).join("")}`;
}
/* A value with as many digits as its uncertainty resolves (two digits of the std). */
function fmtWithStd(v, std) {
  if (!Number.isFinite(v)) return "—";
  let n = 4;
  if (Number.isFinite(std) && std > 0 && v !== 0) n = Math.ceil(Math.log10(Math.abs(v) / std)) + 2;
  return fmt(v, Math.max(2, Math.min(8, n)));
}
/* Tick labels of a log axis: only at 1, 2 and 5 times a power of ten. */
function logTicks(u, values) {
  return values.map((v) => {
    if (!(v > 0)) return "";
    const e = Math.floor(Math.log10(v) + 1e-9);
    const m = Math.round(v / Math.pow(10, e));
    if (![1, 2, 5].includes(m) || Math.abs(v / Math.pow(10, e) - m) > 1e-6) return "";
    return e >= -2 && e <= 3 ? String(Number(v.toPrecision(1))) : (m === 1 ? sci(`1e${e}`).replace(/^1×/, "") : sci(`${m}e${e}`));
  });
}

/* [lo, hi] widened to the nearest 1, 2 or 5 × 10ⁿ; `fallback` without positive data. */
function logRange(lo, hi, fallback) {
  if (!(lo > 0 && hi > 0 && Number.isFinite(lo) && Number.isFinite(hi))) return fallback;
  const nice = (v, up) => {
    const e = Math.floor(Math.log10(v));
    const steps = [1, 2, 5, 10].map((m) => m * Math.pow(10, e));
    const pick = up ? steps.find((s) => s >= v * (1 - 1e-9)) : [...steps].reverse().find((s) => s <= v * (1 + 1e-9));
    return Number(pick.toPrecision(1));
  };
  const a = nice(lo / 1.05, false);
  const b = nice(hi * 1.05, true);
  return a < b ? [a, b] : [a / 2, b * 2];
}

/* A bounded, decimating store of the raw traces: at most `capacity` samples are kept over
 * the whole session; when full, every other sample is dropped and the stride doubles, so
 * memory and drawing cost stay bounded however long the session runs. */
class TraceBuffer {
  constructor(capacity = 24000) {
    this.capacity = capacity;
    this.fields = ["t", "theta2", "theta4", "tau2"];
    this.clear();
  }
  clear() {
    this.data = Object.fromEntries(this.fields.map((f) => [f, new Float64Array(this.capacity)]));
    this.length = 0;
    this.stride = 1;
    this.counter = 0;
    this.phaseStarts = []; // [t, phase] where the phase changed
  }
  push(frame) {
    const n = frame.t.length;
    const last = this.phaseStarts[this.phaseStarts.length - 1];
    if (n && (!last || last[1] !== frame.phase)) this.phaseStarts.push([frame.t[0], frame.phase]);
    const after = this.length ? this.data.t[this.length - 1] : -Infinity;
    for (let i = 0; i < n; i++) {
      if (frame.t[i] <= after) continue; // already loaded from the store
      if (this.counter++ % this.stride !== 0) continue;
      if (this.length === this.capacity) this.compact();
      const k = this.length++;
      this.data.t[k] = frame.t[i];
      this.data.theta2[k] = frame.theta2[i] ?? NaN;
      this.data.theta4[k] = frame.theta4[i] ?? NaN;
      this.data.tau2[k] = frame.tau2[i] ?? NaN;
    }
  }
  compact() {
    const half = Math.floor(this.length / 2);
    for (const f of this.fields) {
      const a = this.data[f];
      for (let i = 0; i < half; i++) a[i] = a[2 * i];
    }
    this.length = half;
    this.stride *= 2;
    this.counter = 0;
  }
  /* Load whole columns (a stored session): pick a stride that fits the capacity. */
  load(columns) {
    this.clear();
    const n = columns.t.length;
    this.stride = Math.max(1, Math.ceil(n / this.capacity));
    const phase = columns.phase || [];
    for (let i = 0; i < n; i += this.stride) {
      const k = this.length++;
      this.data.t[k] = columns.t[i];
      this.data.theta2[k] = columns.theta2[i] ?? NaN;
      this.data.theta4[k] = columns.theta4[i] ?? NaN;
      this.data.tau2[k] = columns.tau2[i] ?? NaN;
    }
    for (let i = 0; i < phase.length; i++) {
      if (i === 0 || phase[i] !== phase[i - 1]) this.phaseStarts.push([columns.t[i], phase[i]]);
    }
  }
  /* Views of the samples with t >= tStart, scaled for display (mrad, nN·m). */
  view(windowSeconds) {
    const n = this.length;
    const t = this.data.t.subarray(0, n);
    let start = 0;
    if (windowSeconds && n) {
      const from = t[n - 1] - windowSeconds;
      let lo = 0, hi = n;
      while (lo < hi) { const mid = (lo + hi) >> 1; if (t[mid] < from) lo = mid + 1; else hi = mid; }
      start = lo;
    }
    const scaled = (f, s) => { const src = this.data[f]; const out = new Float64Array(n - start); for (let i = start; i < n; i++) out[i - start] = src[i] * s; return out; };
    return { t: t.slice(start), theta2: scaled("theta2", 1e3), theta4: scaled("theta4", 1e3), tau2: scaled("tau2", 1e9) };
  }
}

function width(el) { return Math.max(200, Math.floor(el.getBoundingClientRect().width)); }

/* The three stacked trace plots (θ2, θ4, τ2 against t), cursor-synchronised. */
class TimePlots {
  constructor(container) {
    this.container = container;
    this.plots = [];
    const rows = [
      ["theta2", "θ₂", "mrad", COLORS.theta2],
      ["theta4", "θ₄", "mrad", COLORS.theta4],
      ["tau2", "τ₂", "nN·m", COLORS.tau2],
    ];
    for (const [key, label, unit, color] of rows) {
      const el = document.createElement("div");
      el.className = "plot";
      container.appendChild(el);
      const last = key === "tau2";
      const first = key === "theta2";
      const opts = {
        width: width(container),
        height: last ? 128 : 104,
        hooks: { draw: [(u) => this.drawPhases(u, first)] },
        cursor: { sync: { key: "traces" }, drag: { x: true, y: false } },
        legend: { show: true, live: true },
        scales: { x: { time: false } },
        series: [
          { label: "t [s]", value: (u, v) => (v == null ? "—" : v.toFixed(3)) },
          { label: `${label} [${unit}]`, stroke: color, width: 1.25, value: (u, v) => (v == null ? "—" : v.toFixed(4)) },
        ],
        axes: [
          { show: true, size: last ? 36 : 8, values: last ? undefined : () => [], stroke: "#64748b", grid: { stroke: "#e2e8f0" }, ticks: { stroke: "#cbd5e1" }, label: last ? "t [s]" : undefined, labelSize: 16 },
          { size: 64, stroke: "#64748b", grid: { stroke: "#e2e8f0" }, ticks: { stroke: "#cbd5e1" } },
        ],
      };
      this.plots.push({ key, plot: new uPlot(opts, [[], []], el) });
    }
  }
  draw(view, phaseStarts = []) {
    this.phaseStarts = phaseStarts;
    for (const { key, plot } of this.plots) plot.setData([view.t, view[key]]);
  }
  /* Dashed lines where a phase (grip, stiffness, excitation, ...) starts; named on top. */
  drawPhases(u, named) {
    const ctx = u.ctx;
    const { left, top, width: w, height: h } = u.bbox;
    ctx.save();
    ctx.strokeStyle = "#94a3b8";
    ctx.fillStyle = "#64748b";
    ctx.setLineDash([4, 4]);
    ctx.lineWidth = 1;
    ctx.font = `${Math.round(10 * devicePixelRatio)}px system-ui, sans-serif`;
    let lastLabel = -Infinity;
    for (const [t, phase] of this.phaseStarts || []) {
      const x = Math.round(u.valToPos(t, "x", true));
      if (x < left || x > left + w) continue;
      ctx.beginPath();
      ctx.moveTo(x, top);
      ctx.lineTo(x, top + h);
      ctx.stroke();
      if (named && x - lastLabel > 70 * devicePixelRatio) {
        ctx.fillText(phase, x + 3 * devicePixelRatio, top + 11 * devicePixelRatio);
        lastLabel = x;
      }
    }
    ctx.restore();
  }
  resize() {
    const w = width(this.container);
    for (const { plot } of this.plots) plot.setSize({ width: w, height: plot.height });
  }
}

/* Running estimates at the current frequency: |θ4/θ2| and its phase against session time. */
class ConvergencePlot {
  constructor(container) {
    this.container = container;
    this.clear();
    this.plot = new uPlot({
      width: width(container),
      height: 170,
      legend: { show: true },
      scales: { x: { time: false }, mag: {}, ph: {} },
      series: [
        { label: "t [s]", value: (u, v) => (v == null ? "—" : v.toFixed(2)) },
        { label: "|θ₄/θ₂|", stroke: COLORS.mag, width: 1.5, scale: "mag", spanGaps: false, points: { show: true, size: 4 }, value: (u, v) => fmt(v) },
        { label: "∠θ₄/θ₂ [rad]", stroke: COLORS.phase, width: 1.5, scale: "ph", spanGaps: false, points: { show: true, size: 4 }, value: (u, v) => fmt(v) },
      ],
      axes: [
        { stroke: "#64748b", grid: { stroke: "#e2e8f0" }, label: "t [s]", labelSize: 16, size: 36 },
        { scale: "mag", stroke: COLORS.mag, grid: { stroke: "#e2e8f0" }, size: 56 },
        { scale: "ph", side: 1, stroke: COLORS.phase, grid: { show: false }, size: 56 },
      ],
    }, [[], [], []], container);
  }
  clear() { this.t = []; this.mag = []; this.ph = []; this.lastIndex = null; }
  push(t, index, result) {
    if (this.lastIndex !== null && index !== this.lastIndex) { this.t.push(t); this.mag.push(null); this.ph.push(null); }
    this.lastIndex = index;
    const r = result.theta4_over_theta2 || {};
    this.t.push(t); this.mag.push(r.magnitude ?? null); this.ph.push(r.phase ?? null);
  }
  draw() { this.plot.setData([this.t, this.mag, this.ph]); }
  resize() { this.plot.setSize({ width: width(this.container), height: 170 }); }
}

/* Bode plots of θ4/θ2 and θ4/τ2: measured points against the model curve. */
class BodePlots {
  constructor(container) {
    this.container = container;
    this.measured = [];
    this.model = [];
    const cells = [
      ["theta4_over_theta2", "magnitude", "|θ₄/θ₂|", true],
      ["theta4_over_theta2", "phase", "∠θ₄/θ₂ [rad]", false],
      ["theta4_over_tau2", "magnitude", "|θ₄/τ₂| [rad/(N·m)]", true],
      ["theta4_over_tau2", "phase", "∠θ₄/τ₂ [rad]", false],
    ];
    this.plots = cells.map(([ratio, part, label, log]) => {
      const el = document.createElement("div");
      el.className = "plot";
      container.appendChild(el);
      const plot = new uPlot({
        width: this.cellWidth(),
        height: 150,
        legend: { show: false },
        cursor: { sync: { key: "bode" } },
        // Log scales end at 1, 2 or 5 times a power of ten around the data, not at whole
        // decades (uPlot's log ticks need such round ends).
        scales: {
          x: { time: false, distr: 3, range: (u, lo, hi) => logRange(lo, hi, [0.1, 100]) },
          y: log ? { distr: 3, range: (u, lo, hi) => logRange(lo, hi, [0.1, 10]) } : {},
        },
        series: [
          {},
          { label: "model", stroke: COLORS.model, width: 1.5, spanGaps: true, points: { show: false } },
          { label: "measured", stroke: COLORS.theta4, fill: COLORS.theta4, paths: () => null, points: { show: true, size: 8, space: 0, fill: COLORS.theta4 } },
        ],
        axes: [
          { stroke: "#64748b", grid: { stroke: "#e2e8f0" }, label: "ω [rad/s]", labelSize: 14, size: 34, values: logTicks },
          { stroke: "#64748b", grid: { stroke: "#e2e8f0" }, label, labelSize: 14, size: 58, values: log ? logTicks : (u, vals) => vals.map((v) => String(Number(v.toPrecision(3)))) },
        ],
      }, [[], [], []], el);
      return { ratio, part, plot };
    });
  }
  cellWidth() {
    const w = width(this.container);
    return w > 560 ? Math.floor((w - 16) / 2) : w;
  }
  setMeasured(perFrequency) { this.measured = perFrequency.filter((r) => r && Number.isFinite(r.omega)); }
  setModel(points) { this.model = points || []; }
  draw() {
    const xs = [...new Set([...this.model.map((p) => p.omega), ...this.measured.map((p) => p.omega)])].sort((a, b) => a - b);
    for (const { ratio, part, plot } of this.plots) {
      const pick = (list) => { const m = new Map(list.map((p) => [p.omega, p[ratio] ? p[ratio][part] : null])); return xs.map((x) => (m.has(x) ? m.get(x) : null)); };
      let model = pick(this.model);
      let meas = pick(this.measured);
      if (part === "magnitude") { model = model.map((v) => (v > 0 ? v : null)); meas = meas.map((v) => (v > 0 ? v : null)); }
      plot.setData([xs, model, meas]);
    }
  }
  resize() { const w = this.cellWidth(); for (const { plot } of this.plots) plot.setSize({ width: w, height: 150 }); }
}

/* The complex stiffness K*(ω): K′ and K″ measured (points with ±1σ bars) on log-log axes,
 * the fitted models' curves (the selected one bold), and tan δ below. */
class SpectrumPlot {
  constructor(container) {
    this.container = container;
    this.points = [];
    this.models = [];
    this.mk = (label, log) => {
      const el = document.createElement("div");
      el.className = "plot";
      container.appendChild(el);
      return { el, label, log };
    };
    this.cells = [this.mk("K′, K″ [N/m]", true), this.mk("tan δ", true)];
    this.plots = [];
    this.build();
  }
  build() {
    for (const p of this.plots) p.destroy();
    this.plots = [];
    const bars = (key, stdKey) => (u) => {
      // ±1σ error bars of the measured points (drawn in the series' colour).
      const ctx = u.ctx;
      ctx.save();
      ctx.lineWidth = 1.2 * devicePixelRatio;
      for (const [name, color] of key) {
        ctx.strokeStyle = color;
        for (const pt of this.points) {
          const v = pt[name], s = pt[stdKey[name]];
          if (!(v > 0) || !(s >= 0)) continue;
          const x = u.valToPos(pt.omega, "x", true);
          const y1 = u.valToPos(Math.max(v - s, v / 1e3), "y", true);
          const y2 = u.valToPos(v + s, "y", true);
          ctx.beginPath(); ctx.moveTo(x, y1); ctx.lineTo(x, y2); ctx.stroke();
        }
      }
      ctx.restore();
    };
    const stiffSeries = [{}, { label: "K′ measured", stroke: COLORS.theta2, fill: COLORS.theta2, paths: () => null, points: { show: true, size: 7, space: 0, fill: COLORS.theta2 } },
      { label: "K″ measured", stroke: COLORS.theta4, fill: COLORS.theta4, paths: () => null, points: { show: true, size: 7, space: 0, fill: COLORS.theta4 } }];
    const tanSeries = [{}, { label: "tan δ measured", stroke: COLORS.phase, fill: COLORS.phase, paths: () => null, points: { show: true, size: 7, space: 0, fill: COLORS.phase } }];
    for (const m of this.models) {
      const w = m.selected ? 2.2 : 1;
      const dash = m.selected ? [] : [4, 4];
      stiffSeries.push({ label: `K′ ${m.model}`, stroke: m.selected ? COLORS.theta2 : "#94a3b8", width: w, dash, spanGaps: true, points: { show: false } });
      stiffSeries.push({ label: `K″ ${m.model}`, stroke: m.selected ? COLORS.theta4 : "#cbd5e1", width: w, dash, spanGaps: true, points: { show: false } });
      if (m.selected) tanSeries.push({ label: `tan δ ${m.model}`, stroke: COLORS.phase, width: 1.5, spanGaps: true, points: { show: false } });
    }
    const axes = (label) => [
      { stroke: "#64748b", grid: { stroke: "#e2e8f0" }, label: "ω [rad/s]", labelSize: 14, size: 34, values: logTicks },
      { stroke: "#64748b", grid: { stroke: "#e2e8f0" }, label, labelSize: 14, size: 62, values: logTicks },
    ];
    const scales = { x: { time: false, distr: 3, range: (u, lo, hi) => logRange(lo, hi, [0.1, 100]) }, y: { distr: 3, range: (u, lo, hi) => logRange(lo, hi, [1e-4, 1]) } };
    const series = [stiffSeries, tanSeries];
    const hooks = [bars([["storage", COLORS.theta2], ["loss", COLORS.theta4]], { storage: "storage_std", loss: "loss_std" }), bars([["tan_delta", COLORS.phase]], { tan_delta: "tan_delta_std" })];
    this.cells.forEach((cell, i) => {
      cell.el.innerHTML = "";
      this.plots.push(new uPlot({
        width: this.cellWidth(), height: i === 0 ? 220 : 150, legend: { show: false },
        cursor: { sync: { key: "spectrum" } }, scales, series: series[i], axes: axes(cell.label),
        hooks: { draw: [hooks[i]] },
      }, series[i].map(() => []), cell.el));
    });
  }
  cellWidth() { return width(this.container); }
  set(points, models) {
    const names = (list) => list.map((m) => `${m.model}:${m.selected}`).join("|");
    const rebuild = names(models || []) !== names(this.models);
    this.points = (points || []).filter((p) => Number.isFinite(p.omega));
    this.models = (models || []).filter((m) => m.curve_omega && m.curve_omega.length);
    if (rebuild) this.build();
  }
  draw() {
    const xs = [...new Set([...this.points.map((p) => p.omega), ...this.models.flatMap((m) => m.curve_omega)])].sort((a, b) => a - b);
    const at = (omegas, values) => { const m = new Map(omegas.map((w, i) => [w, values[i]])); return xs.map((x) => { const v = m.get(x); return v > 0 ? v : null; }); };
    const measured = (key) => at(this.points.map((p) => p.omega), this.points.map((p) => p[key]));
    const stiff = [xs, measured("storage"), measured("loss")];
    const tan = [xs, measured("tan_delta")];
    for (const m of this.models) {
      stiff.push(at(m.curve_omega, m.curve_storage), at(m.curve_omega, m.curve_loss));
      if (m.selected) tan.push(at(m.curve_omega, m.curve_omega.map((w, i) => m.curve_loss[i] / m.curve_storage[i])));
    }
    this.plots[0].setData(stiff);
    this.plots[1].setData(tan);
  }
  resize() { const w = this.cellWidth(); this.plots.forEach((p, i) => p.setSize({ width: w, height: i === 0 ? 220 : 150 })); }
}

window.TweezersPlots = { COLORS, fmt, fmtWithStd, TraceBuffer, TimePlots, ConvergencePlot, BodePlots, SpectrumPlot };
