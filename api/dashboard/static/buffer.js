// Replay buffer: the per-log table (sorted and paged by GET /v1/logs itself) and two charts.
"use strict";

const view = { sort: "id", order: "desc", offset: 0, total: 0 };
const PLOT_CONFIG = { responsive: true, displaylogo: false };

function pageSize() {
  return Number(document.getElementById("page-size").value);
}

function statusCell(log) {
  const td = pwm.el("td", { class: `status-${log.status}` }, log.status);
  if (log.status === "ingesting" || log.status === "queued") td.append(` ${(100 * log.progress).toFixed(0)} %`);
  if (log.error) td.append(pwm.el("br"), pwm.el("span", { class: "reason", text: log.error }));
  return td;
}

function row(log) {
  return pwm.el(
    "tr",
    { "data-log-id": log.id },
    pwm.el("td", { class: "num", text: log.id }),
    pwm.el("td", { text: log.original_name }),
    pwm.el("td", { text: log.world ? `simulated (${log.world})` : "upload" }),
    pwm.el("td", { class: "num samples", text: log.samples }),
    pwm.el("td", { text: log.split }),
    pwm.el("td", { class: "num", text: pwm.bytes(log.size_bytes) }),
    pwm.el("td", { text: pwm.time(log.created_at) }),
    statusCell(log),
  );
}

async function loadLogs() {
  const params = new URLSearchParams({ limit: pageSize(), offset: view.offset, sort: view.sort, order: view.order });
  const status = document.getElementById("status-filter").value;
  if (status) params.set("status", status);
  try {
    const page = await pwm.json(`/v1/logs?${params}`);
    pwm.notice(null);
    view.total = page.total;
    document.querySelector("#logs tbody").replaceChildren(...page.items.map(row));
    const pages = Math.max(1, Math.ceil(page.total / pageSize()));
    const current = Math.floor(view.offset / pageSize()) + 1;
    document.getElementById("page-info").textContent = `Page ${current} of ${pages} (${page.total} logs)`;
    document.getElementById("prev").disabled = view.offset === 0;
    document.getElementById("next").disabled = view.offset + pageSize() >= page.total;
  } catch (error) {
    pwm.notice(error);
  }
}

function sortBy(key) {
  view.order = view.sort === key && view.order === "desc" ? "asc" : "desc";
  view.sort = key;
  view.offset = 0;
  for (const th of document.querySelectorAll("#logs th")) {
    const button = th.querySelector("button");
    if (button && button.dataset.sort === key) th.setAttribute("aria-sort", view.order === "asc" ? "ascending" : "descending");
    else th.removeAttribute("aria-sort");
  }
  loadLogs();
}

async function loadCharts() {
  try {
    const [timeline, stats] = await Promise.all([
      pwm.json("/v1/replay/timeline?points=200"),
      pwm.json("/v1/replay/stats?per_log=false"),
    ]);
    const layout = { margin: { t: 10, r: 10, b: 40, l: 50 }, height: 300 };
    Plotly.react(
      "growth",
      [{ x: timeline.points.map((p) => p.at), y: timeline.points.map((p) => p.samples), mode: "lines+markers", name: "samples" }],
      { ...layout, yaxis: { title: { text: "samples" } } },
      PLOT_CONFIG,
    );
    const sources = stats.label_sources;
    Plotly.react(
      "road",
      [{
        type: "bar",
        x: sources.map((s) => (s.labeller_version ? `${s.source} (${s.labeller_version})` : s.source)),
        y: sources.map((s) => (stats.samples ? (100 * s.samples) / stats.samples : 0)),
        text: sources.map((s) => `${s.samples} samples`),
      }],
      { ...layout, yaxis: { title: { text: "% of samples" }, range: [0, 100] } },
      PLOT_CONFIG,
    );
  } catch (error) {
    pwm.notice(error);
  }
}

for (const button of document.querySelectorAll("#logs th button")) {
  button.addEventListener("click", () => sortBy(button.dataset.sort));
}
document.getElementById("prev").addEventListener("click", () => { view.offset = Math.max(0, view.offset - pageSize()); loadLogs(); });
document.getElementById("next").addEventListener("click", () => { view.offset += pageSize(); loadLogs(); });
document.getElementById("status-filter").addEventListener("change", () => { view.offset = 0; loadLogs(); });
document.getElementById("page-size").addEventListener("change", () => { view.offset = 0; loadLogs(); });
document.getElementById("log-filter").addEventListener("submit", (event) => event.preventDefault());
document.addEventListener("pwm:key", () => { loadLogs(); loadCharts(); });
loadLogs();
loadCharts();
setInterval(loadLogs, 10000);
