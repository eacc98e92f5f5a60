// Where next: the top places of the stored where-next map, each linked to its states on the Explore page, and
// every log's uncertainty map as a PNG rendered by the server (fetched with the key, shown as a blob).
"use strict";

const $ = (id) => document.getElementById(id);

async function load() {
  try {
    const ranked = await pwm.json("/v1/where-next?top=20");
    const stale = ranked.stale ? ` — stale: ${ranked.current_version || "no model"} is promoted now` : "";
    $("map-status").textContent =
      `Map of ${ranked.model_version}, ${ranked.logs} logs, ${ranked.states} states, ${ranked.tile_m} m tiles, ` +
      `computed ${pwm.time(ranked.computed_at)}${stale}`;
    $("places").querySelector("tbody").replaceChildren(
      ...ranked.places.map((p, i) =>
        pwm.el(
          "tr",
          {},
          pwm.el("td", { text: String(i + 1) }),
          pwm.el("td", { text: String(p.log_id) }),
          pwm.el("td", { text: pwm.number(p.score, 4) }),
          pwm.el("td", { text: `${p.tile_centre[0].toFixed(1)}, ${p.tile_centre[1].toFixed(1)}` }),
          pwm.el("td", { text: p.pose ? `${p.pose[0].toFixed(1)}, ${p.pose[1].toFixed(1)}` : "-" }),
          pwm.el("td", {}, ...p.state_ids.map((id) => pwm.el("a", { href: `/explore?state=${id}`, class: "state-link", text: `#${id} ` }))),
        ),
      ),
    );
    const logs = await pwm.json("/v1/where-next/logs");
    const figures = await Promise.all(
      logs.items.map(async (item) => {
        const blob = await (await pwm.call(item.image)).blob();
        const img = pwm.el("img", { src: URL.createObjectURL(blob), alt: `uncertainty map of log ${item.log_id}` });
        return pwm.el("figure", { class: "map" }, img, pwm.el("figcaption", { text: `log ${item.log_id} ${item.name}` }));
      }),
    );
    $("maps").replaceChildren(...figures);
    pwm.notice(null);
  } catch (error) {
    if (error.status === 404) $("map-status").textContent = "No where-next map yet: it is computed after a model is promoted.";
    else pwm.notice(error);
  }
}

document.addEventListener("pwm:key", load);
load();
