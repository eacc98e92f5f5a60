// Shared by every page: the API key (kept for the tab's life in sessionStorage and sent as X-API-Key), a fetch
// wrapper that turns RFC 9457 problems into errors, and small formatting and DOM helpers.
"use strict";

const KEY_NAME = "pwm-api-key";

const pwm = {
  key() {
    return sessionStorage.getItem(KEY_NAME) || "";
  },

  headers(extra = {}) {
    const headers = { ...extra };
    if (pwm.key()) headers["X-API-Key"] = pwm.key();
    return headers;
  },

  // fetch with the key; a non-2xx answer throws an Error carrying the status and the problem's detail.
  async call(path, options = {}) {
    const response = await fetch(path, { ...options, headers: pwm.headers(options.headers || {}) });
    if (!response.ok) throw await pwm.problem(response);
    return response;
  },

  async json(path, options) {
    return (await pwm.call(path, options)).json();
  },

  async problem(response) {
    let detail = response.statusText;
    try {
      const body = await response.json();
      detail = body.detail || body.title || detail;
    } catch (_) {
      // not a problem document: keep the status text
    }
    const error = new Error(`${response.status} ${detail}`);
    error.status = response.status;
    return error;
  },

  // Show an error in the page's alert region; 401s say how to fix them.
  notice(error) {
    const box = document.getElementById("notice");
    if (!error) {
      box.hidden = true;
      return;
    }
    const hint = error.status === 401 ? " Enter the server's API key above." : "";
    box.textContent = `${error.message}${hint}`;
    box.hidden = false;
  },

  el(tag, attrs = {}, ...children) {
    const node = document.createElement(tag);
    for (const [name, value] of Object.entries(attrs)) {
      if (value === undefined || value === null || value === false) continue;
      if (name === "text") node.textContent = value;
      else if (name.startsWith("on")) node.addEventListener(name.slice(2), value);
      else node.setAttribute(name, value === true ? "" : value);
    }
    for (const child of children) node.append(child);
    return node;
  },

  // Replace a <dl>'s content with [term, value] pairs.
  describe(dl, pairs) {
    dl.replaceChildren(...pairs.flatMap(([term, value]) => [pwm.el("dt", { text: term }), pwm.el("dd", { text: value ?? "–" })]));
  },

  bytes(n) {
    if (n === null || n === undefined) return "–";
    const units = ["B", "KiB", "MiB", "GiB", "TiB"];
    let i = 0;
    while (n >= 1024 && i < units.length - 1) { n /= 1024; i += 1; }
    return `${n.toFixed(i ? 1 : 0)} ${units[i]}`;
  },

  seconds(s) {
    if (s === null || s === undefined) return "–";
    if (s < 90) return `${s.toFixed(0)} s`;
    if (s < 5400) return `${(s / 60).toFixed(0)} min`;
    return `${(s / 3600).toFixed(1)} h`;
  },

  time(iso) {
    return iso ? new Date(iso).toLocaleString() : "–";
  },

  number(x, digits = 3) {
    return x === null || x === undefined ? "–" : Number(x).toFixed(digits);
  },

  // The first gate metric a model's evaluation recorded (road IoU in percent), with its name.
  gate(metrics) {
    const gate = (metrics && metrics.eval && metrics.eval.gate) || metrics || {};
    const name = Object.keys(gate).find((k) => typeof gate[k] === "number");
    return name ? `${name} ${gate[name].toFixed(1)}` : "–";
  },
};

function setUpKeyForm() {
  const form = document.getElementById("key-form");
  const input = document.getElementById("api-key");
  const state = document.getElementById("key-state");
  const show = () => { state.textContent = pwm.key() ? "key in use" : "no key"; };
  form.addEventListener("submit", (event) => {
    event.preventDefault();
    if (input.value) sessionStorage.setItem(KEY_NAME, input.value);
    input.value = "";
    show();
    document.dispatchEvent(new Event("pwm:key"));
  });
  document.getElementById("key-forget").addEventListener("click", () => {
    sessionStorage.removeItem(KEY_NAME);
    show();
    document.dispatchEvent(new Event("pwm:key"));
  });
  show();
}

document.addEventListener("DOMContentLoaded", setUpKeyForm);
