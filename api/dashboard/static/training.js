// Training: what the loop does now, its recent rounds, and two learning curves (loss per step, gate IoU per round).
"use strict";

const PLOT = { responsive: true, displaylogo: false };
const LAYOUT = { margin: { t: 10, r: 10, b: 40, l: 55 }, height: 300 };

function gateText(gate) {
  return gate ? pwm.gate(gate) : "–";
}

function roundRow(job) {
  const result = job.result || {};
  const decision = result.outcome || (job.kind === "evaluate" ? "" : job.kind);
  return pwm.el(
    "tr",
    {},
    pwm.el("td", { text: `${job.job_id} ${job.kind}` }),
    pwm.el("td", { class: "num", text: job.round ?? "–" }),
    pwm.el("td", { class: "num", text: job.step !== null ? `${job.step}/${job.steps ?? "?"}` : "–" }),
    pwm.el("td", { class: `status-${job.status}`, text: job.status }),
    pwm.el("td", { text: decision }),
    pwm.el("td", { text: result.reason || job.error || job.reason || "" }),
    pwm.el("td", { text: gateText(result.gate) }),
    pwm.el("td", { text: gateText(result.current_gate) }),
  );
}

async function loadState() {
  const t = await pwm.json("/v1/training");
  const a = t.active;
  pwm.describe(document.getElementById("now"), [
    ["State", t.state],
    ["Current model", t.current_model],
    ["Active job", a ? `${a.job_id} ${a.kind} (${a.stage || a.status})` : null],
    ["Step", a && a.step !== null ? `${a.step} of ${a.steps ?? "?"}` : null],
    ["Time left", a ? pwm.seconds(a.eta_s) : null],
    ["Next round", t.policy ? t.policy.reason : "policy off"],
  ]);
  const rows = t.history.length ? t.history.map(roundRow) : [pwm.el("tr", {}, pwm.el("td", { colspan: 8, text: "No training rounds yet." }))];
  document.querySelector("#rounds tbody").replaceChildren(...rows);
}

async function loadCurves() {
  const models = (await pwm.json("/v1/models?kind=world-model")).items;
  const select = document.getElementById("loss-version");
  if (!select.options.length) {
    select.replaceChildren(...models.map((m) => pwm.el("option", { value: m.version, text: `${m.version} (${m.status})` })));
    const promoted = models.find((m) => m.status === "promoted");
    if (promoted) select.value = promoted.version;
  }
  const evaluated = models
    .filter((m) => m.metrics.eval && m.metrics.eval.round !== undefined && m.metrics.eval.round !== null)
    .sort((a, b) => a.metrics.eval.round - b.metrics.eval.round);
  const metric = evaluated.length ? Object.keys(evaluated[0].metrics.eval.gate || {})[0] : null;
  const rounds = evaluated.map((m) => m.metrics.eval.round);
  // The evaluate job scores the nearest-observed-cell fill on the same states: a model's score means something
  // only beside what copying the observed road gives.
  const nearest = (m) => ((m.metrics.eval.baseline || {}).nearest_observed || {})[metric] ?? null;
  Plotly.react(
    "iou",
    [
      {
        x: rounds,
        y: evaluated.map((m) => (metric ? m.metrics.eval.gate[metric] : null)),
        text: evaluated.map((m) => `${m.version}: ${m.metrics.eval.decision}`),
        mode: "lines+markers",
        name: "model",
      },
      {
        x: rounds,
        y: evaluated.map((m) => (metric ? nearest(m) : null)),
        mode: "lines+markers",
        name: "nearest observed cell",
        line: { dash: "dot" },
      },
    ],
    {
      ...LAYOUT,
      legend: { orientation: "h", y: 1.12 },
      xaxis: { title: { text: "round" } },
      yaxis: { title: { text: metric ? `${metric} IoU %` : "IoU %" } },
    },
    PLOT,
  );
  showLabelSources(evaluated.length ? evaluated[evaluated.length - 1].metrics.eval : null);
  await loadLoss();
}

// What labelled the road the latest round was scored against (labels, learned:<version>, geometric), and the
// evaluate job's warning when pwm's own pipeline made those labels.
function showLabelSources(evaluation) {
  const box = document.getElementById("iou-labels");
  const sources = (evaluation && evaluation.label_sources) || {};
  const names = Object.keys(sources).sort();
  const listed = names.length ? names.map((s) => `${s} (${sources[s]} states)`).join(", ") : "–";
  box.textContent = `Scored states' label source: ${listed}`;
  box.className = evaluation && evaluation.label_warning ? "bad" : "";
  if (evaluation && evaluation.label_warning) box.textContent += `. Warning: ${evaluation.label_warning}`;
}

async function loadLoss() {
  const version = document.getElementById("loss-version").value;
  const curve = version ? await pwm.json(`/v1/models/${encodeURIComponent(version)}/losses?points=500`) : { steps: [], losses: [] };
  Plotly.react(
    "loss",
    [{ x: curve.steps, y: curve.losses, mode: "lines", name: version }],
    { ...LAYOUT, xaxis: { title: { text: "step" } }, yaxis: { title: { text: "loss (nats per cell)" } } },
    PLOT,
  );
}

async function load() {
  try {
    await Promise.all([loadState(), loadCurves()]);
    pwm.notice(null);
  } catch (error) {
    pwm.notice(error);
  }
}

document.getElementById("loss-version").addEventListener("change", () => loadLoss().catch(pwm.notice));
document.addEventListener("pwm:key", load);
load();
setInterval(() => loadState().catch(pwm.notice), 5000);
