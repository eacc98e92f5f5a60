// Overview: readiness, the current model, what training does now and the buffer's totals, refreshed in place.
"use strict";

const REFRESH_MS = 5000;

async function readiness() {
  // /readyz answers 503 with its reasons when not ready: both are answers, not failures of this page.
  const response = await fetch("/readyz");
  const body = await response.json();
  return response.ok ? ["ready", `serving ${body.model_version}`] : ["not ready", (body.reasons || [body.detail]).join("; ")];
}

async function refresh() {
  const [ready, current, training, stats] = await Promise.allSettled([
    readiness(),
    pwm.json("/v1/models/current"),
    pwm.json("/v1/training"),
    pwm.json("/v1/replay/stats?per_log=false"),
  ]);
  const failed = [current, training, stats].find((r) => r.status === "rejected");
  pwm.notice(failed ? failed.reason : null);
  if (ready.status === "fulfilled") {
    pwm.describe(document.getElementById("health"), [["Status", ready.value[0]], ["Detail", ready.value[1]]]);
  }
  if (current.status === "fulfilled") {
    const { promoted, served } = current.value;
    pwm.describe(document.getElementById("model"), [
      ["Promoted", promoted ? promoted.version : "none yet"],
      ["Served", served.version || "none"],
      ["Preset", served.preset],
      ["Grid", served.grid_size ? `${served.grid_size} × ${served.grid_size}` : null],
      ["Gate", promoted ? pwm.gate(promoted.metrics) : null],
      ["Loaded", pwm.time(served.loaded_at)],
      ["Backend", served.backend_warning ? `${served.backend} (${served.backend_warning})` : served.backend],
      ["Last load error", served.last_error],
    ]);
  }
  if (training.status === "fulfilled") {
    const t = training.value;
    const a = t.active;
    const losses = a ? Object.entries(a.losses).map(([k, v]) => `${k} ${v.toFixed(3)}`).join(", ") : "";
    pwm.describe(document.getElementById("training"), [
      ["State", t.state],
      ["Round", a ? a.round : null],
      ["Stage", a ? a.stage || a.kind : null],
      ["Step", a && a.step !== null ? `${a.step} of ${a.steps ?? "?"}` : null],
      ["Loss", losses || null],
      ["Time left", a ? pwm.seconds(a.eta_s) : null],
      ["Next round", t.policy ? t.policy.reason : "policy off"],
      ["Worker heartbeat", t.heartbeat_age_s === null ? "no job running" : `${pwm.seconds(t.heartbeat_age_s)} ago`],
    ]);
  }
  if (stats.status === "fulfilled") {
    const s = stats.value;
    const statuses = Object.entries(s.logs_by_status).map(([k, v]) => `${v} ${k}`).join(", ");
    pwm.describe(document.getElementById("buffer"), [
      ["Samples", `${s.samples} (train ${s.per_split.train.samples}, val ${s.per_split.val.samples})`],
      ["Logs", `${s.logs}${statuses ? ` (${statuses})` : ""}`],
      ["Size", pwm.bytes(s.bytes)],
      ["Pseudo-GT coverage", `${(100 * s.pseudo_gt.coverage).toFixed(0)} %`],
      ["Newest sample", s.newest_age_s === null ? null : `${pwm.seconds(s.newest_age_s)} ago`],
    ]);
  }
  document.getElementById("updated").textContent = `Updated ${new Date().toLocaleTimeString()}.`;
}

async function loop() {
  try {
    await refresh();
  } finally {
    setTimeout(loop, REFRESH_MS);
  }
}

document.addEventListener("pwm:key", refresh);
loop();
