// Models: every world-model version with its metrics and parent; promote one, or roll back to the parent.
"use strict";

function action(label, version) {
  return pwm.el("button", { type: "button", "data-version": version, onclick: () => promote(version, label) }, label);
}

function modelRow(m) {
  const train = m.metrics.train || {};
  const cell = pwm.el("td");
  if (m.status === "promoted" && m.parent) cell.append(action("Roll back", m.parent));
  else if (m.status !== "promoted") cell.append(action("Promote", m.version));
  return pwm.el(
    "tr",
    { "data-version": m.version },
    pwm.el("th", { scope: "row", text: m.base ? `${m.version} (shipped base)` : m.version }),
    pwm.el("td", { class: m.status === "promoted" ? "good" : "", text: m.status }),
    pwm.el("td", { text: m.parent || "–" }),
    pwm.el("td", { text: m.preset }),
    pwm.el("td", { class: "num", text: pwm.number(train.final_loss) }),
    pwm.el("td", { text: pwm.gate(m.metrics) }),
    pwm.el("td", { text: pwm.time(m.created_at) }),
    cell,
  );
}

async function load() {
  try {
    const models = await pwm.json("/v1/models?kind=world-model");
    document.querySelector("#models tbody").replaceChildren(...models.items.map(modelRow));
    pwm.notice(null);
  } catch (error) {
    pwm.notice(error);
  }
}

async function promote(version, label) {
  const status = document.getElementById("action");
  status.textContent = `${label}: ${version}…`;
  try {
    await pwm.call(`/v1/models/${encodeURIComponent(version)}/promote`, { method: "POST" });
    status.textContent = `${label}: ${version} is now promoted; the servers swap to it within a poll period.`;
    status.className = "good";
    await load();
  } catch (error) {
    const why = error.status === 401 ? "refused: this server needs the API key (enter it above)" : error.message;
    status.textContent = `${label} ${version} ${why}`;
    status.className = "bad";
  }
}

document.addEventListener("pwm:key", load);
load();
