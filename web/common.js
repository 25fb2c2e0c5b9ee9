/* What every page shares: the API helper (token, JSON, errors) and the header (the server's
 * status, links that keep the token). Loaded before the page's own script, as
 * window.TweezersCommon.
 */
"use strict";

window.TweezersCommon = (() => {
  const $ = (id) => document.getElementById(id);
  const esc = (text) => String(text).replace(/[&<>"']/g, (ch) => `&#${ch.charCodeAt(0)};`);
  const TOKEN = new URLSearchParams(location.search).get("token");

  function withToken(url) {
    return TOKEN ? `${url}${url.includes("?") ? "&" : "?"}token=${encodeURIComponent(TOKEN)}` : url;
  }

  // An error's detail as one line: validation errors as "field.path: message; ...".
  function detailText(detail) {
    if (typeof detail === "string") return detail;
    if (Array.isArray(detail)) {
      return detail.map((e) => {
        const loc = (e.loc || []).filter((p) => p !== "body").join(".");
        return loc ? `${loc}: ${e.msg}` : e.msg;
      }).join("; ");
    }
    return JSON.stringify(detail);
  }

  class ApiError extends Error {
    constructor(status, detail) {
      super(detailText(detail) || `HTTP ${status}`);
      this.status = status;
      this.detail = detail;
    }
  }

  async function api(path, { method = "GET", json } = {}) {
    const headers = { Accept: "application/json" };
    if (TOKEN) headers.Authorization = `Bearer ${TOKEN}`;
    const init = { method, headers };
    if (json !== undefined) { headers["Content-Type"] = "application/json"; init.body = JSON.stringify(json); }
    const response = await fetch(path, init);
    const type = response.headers.get("content-type") || "";
    const body = type.includes("json") ? await response.json() : await response.text();
    if (!response.ok) throw new ApiError(response.status, body && body.detail !== undefined ? body.detail : body);
    return body;
  }

  // The header's status: the device and whether the server is ready (#device-text, #health-dot).
  // Returns {device, health}, or null when the server cannot be reached.
  async function loadStatus() {
    try {
      const [device, health] = await Promise.all([
        api("/api/device"),
        api("/api/health").catch((e) => ({ status: "unavailable", detail: e.message })),
      ]);
      $("device-text").textContent = `${device.model || device.backend} · ${health.status === "ok" ? "ready" : health.detail || "not ready"}`;
      $("health-dot").dataset.ok = health.status === "ok" ? "yes" : "no";
      return { device, health };
    } catch (err) {
      $("device-text").textContent = `server not reachable: ${err.message}`;
      $("health-dot").dataset.ok = "no";
      return null;
    }
  }

  // The header's links to the other pages keep the token of this one.
  function keepTokenInLinks() {
    if (!TOKEN) return;
    for (const a of document.querySelectorAll(".top-links a[href]")) {
      const href = a.getAttribute("href");
      if (!/^[a-z]+:|^#/i.test(href)) a.setAttribute("href", withToken(href));
    }
  }

  keepTokenInLinks();
  return { $, esc, TOKEN, withToken, detailText, ApiError, api, loadStatus };
})();
