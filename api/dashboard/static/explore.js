// Explore: a partial state (stored, or a .npy / PNG file) in, N sampled worlds from POST /v1/sample out, with
// their mean and the per-cell uncertainty the API computes (uncertainty=true: std, entropy of the mean, and the
// mean after the model's fitted temperature) and x_full when the state has one.
"use strict";

const ex = { file: null, download: null };
const $ = (id) => document.getElementById(id);

// One (H, W) plane as a canvas: grey levels for probabilities, a warm ramp for standard deviations.
function tile(caption, plane, size, ramp = "grey", scale = 1) {
  const canvas = pwm.el("canvas", { width: size, height: size, role: "img", "aria-label": caption });
  const context = canvas.getContext("2d");
  const image = context.createImageData(size, size);
  for (let i = 0; i < size * size; i += 1) {
    const v = Math.max(0, Math.min(1, (Number.isNaN(plane[i]) ? 0.5 : plane[i]) / scale));
    const rgb = ramp === "grey" ? [v, v, v] : [v, 0.85 * v * v, 0.25 * (1 - v)];
    image.data.set([...rgb.map((c) => Math.round(255 * c)), 255], 4 * i);
  }
  context.putImageData(image, 0, 0);
  return pwm.el("figure", { class: "tile" }, canvas, pwm.el("figcaption", { text: caption }));
}

async function gridSize() {
  const current = await pwm.json("/v1/models/current");
  return current.served.grid_size || 64;
}

// ``fallback``: on the first load, show training states when there are no validation states yet.
async function loadStates(fallback = false) {
  try {
    let page = await pwm.json(`/v1/replay/states?split=${$("split").value}&limit=500`);
    if (fallback && !page.items.length && $("split").value === "val") {
      $("split").value = "train";
      page = await pwm.json("/v1/replay/states?split=train&limit=500");
    }
    $("state-id").replaceChildren(
      ...page.items.map((s) =>
        pwm.el("option", { value: s.id, text: `#${s.id} ${s.log_name} frame ${s.frame_index} (${(100 * s.observed_past).toFixed(0)} % seen)` }),
      ),
    );
    if (!page.items.length) $("explore-status").textContent = `No ${$("split").value} states in the buffer yet: upload a log, or use a file.`;
    pwm.notice(null);
  } catch (error) {
    pwm.notice(error);
  }
}

// A PNG of a partial BEV as a (1, H, W) road state: white road, black off-road, mid grey (or transparent) unseen.
async function pngState(file) {
  const size = await gridSize();
  const bitmap = await createImageBitmap(file);
  const canvas = pwm.el("canvas", { width: size, height: size });
  const context = canvas.getContext("2d");
  context.drawImage(bitmap, 0, 0, size, size);
  const pixels = context.getImageData(0, 0, size, size).data;
  const road = new Float32Array(size * size);
  for (let i = 0; i < road.length; i += 1) {
    const grey = (pixels[4 * i] + pixels[4 * i + 1] + pixels[4 * i + 2]) / 765;
    road[i] = pixels[4 * i + 3] < 128 || Math.abs(grey - 0.5) < 0.06 ? 0.5 : grey;
  }
  return npy.write([1, size, size], road);
}

// The state to sample from as .npy bytes, and the planes to show as input.
async function currentState() {
  if (ex.file) {
    const bytes = ex.file.name.toLowerCase().endsWith(".npy") ? new Uint8Array(await ex.file.arrayBuffer()) : await pngState(ex.file);
    return { bytes, full: null, label: ex.file.name };
  }
  const id = $("state-id").value;
  if (!id) throw new Error("choose a stored state or a file");
  const [past, full] = await Promise.all([
    pwm.call(`/v1/replay/states/${id}?view=x_past`).then((r) => r.arrayBuffer()),
    pwm.call(`/v1/replay/states/${id}?view=x_full`).then((r) => r.arrayBuffer()),
  ]);
  return { bytes: new Uint8Array(past), full: npy.read(full), label: `state #${id}` };
}

function base64Bytes(text) {
  return Uint8Array.from(atob(text), (c) => c.charCodeAt(0));
}

function planes(array) {
  const [h, w] = array.shape.slice(-2);
  const per = h * w;
  const count = array.data.length / per;
  return { size: w, list: Array.from({ length: count }, (_, i) => array.data.subarray(i * per, (i + 1) * per)) };
}

async function sample(event) {
  event.preventDefault();
  const status = $("explore-status");
  status.textContent = "Sampling…";
  try {
    const state = await currentState();
    const params = new URLSearchParams({
      n: $("n").value, seed: $("seed").value, temperature: $("temperature").value, uncertainty: "true",
    });
    const response = await pwm.call(`/v1/sample?${params}`, {
      method: "POST",
      headers: { "Content-Type": "application/x-npy", Accept: "application/json" },
      body: state.bytes,
    });
    const answer = await response.json();
    const raw = base64Bytes(answer.samples).buffer; // the same .npy bytes an Accept: application/x-npy answer holds
    const samples = npy.read(raw); // (n, 2, H, W) float16: road probability, intensity
    const [n, channels, h, w] = samples.shape;
    const per = h * w;
    const road = Array.from({ length: n }, (_, i) => samples.data.subarray(i * channels * per, i * channels * per + per));
    const past = planes(npy.read(state.bytes.buffer.slice(state.bytes.byteOffset, state.bytes.byteOffset + state.bytes.byteLength)));
    const inputs = [tile(`x_past road (${state.label})`, past.list[0], past.size)];
    if (state.full) inputs.push(tile("x_full road", planes(state.full).list[0], w));
    $("inputs").replaceChildren(...inputs);
    $("samples").replaceChildren(...road.map((plane, i) => tile(`sample ${i + 1} road`, plane, w)));
    const mean = new Float32Array(per);
    for (let c = 0; c < per; c += 1) {
      let sum = 0;
      for (const plane of road) sum += plane[c];
      mean[c] = sum / n;
    }
    const grid = (field) => npy.read(base64Bytes(answer[field]).buffer).data;
    const temperature = Number(answer.road_temperature);
    $("summary").replaceChildren(
      tile("mean road", mean, w),
      tile("per-cell std (0 to 0.5)", grid("std"), w, "heat", 0.5),
      tile("entropy of the mean (0 to 1 bit)", grid("entropy"), w, "heat"),
      tile(`calibrated road probability (T = ${temperature === 1 ? "1, none fitted" : temperature.toFixed(2)})`, grid("road_probability"), w),
    );
    if (ex.download) URL.revokeObjectURL(ex.download);
    ex.download = URL.createObjectURL(new Blob([raw], { type: "application/x-npy" }));
    const link = $("download");
    link.href = ex.download;
    link.download = `samples-seed${response.headers.get("X-Seed")}.npy`;
    link.hidden = false;
    status.textContent = `${n} samples from ${response.headers.get("X-Model-Version")} (seed ${response.headers.get("X-Seed")}, ${response.headers.get("X-Elapsed-Ms")} ms).`;
    pwm.notice(null);
  } catch (error) {
    status.textContent = "";
    pwm.notice(error);
  }
}

function useFile(file) {
  ex.file = file || null;
  $("explore-status").textContent = file ? `Using ${file.name}; clear the file to use a stored state.` : "";
}

$("explore").addEventListener("submit", sample);
$("split").addEventListener("change", () => loadStates());
$("state-file").addEventListener("change", () => useFile($("state-file").files[0]));
$("state-id").addEventListener("change", () => { $("state-file").value = ""; useFile(null); });
const drop = $("drop");
drop.addEventListener("click", () => $("state-file").click());
drop.addEventListener("keydown", (event) => {
  if (event.key === "Enter" || event.key === " ") { event.preventDefault(); $("state-file").click(); }
});
drop.addEventListener("dragover", (event) => { event.preventDefault(); drop.classList.add("over"); });
drop.addEventListener("dragleave", () => drop.classList.remove("over"));
drop.addEventListener("drop", (event) => { event.preventDefault(); drop.classList.remove("over"); useFile(event.dataTransfer.files[0]); });
// ``?state=ID`` (the Where next page's links): that stored state, chosen whatever its split. Its split's list is
// loaded so the state shows with its log and frame; and again once a key is entered (protected reads), so the
// wanted state survives the reload the key triggers.
async function openWanted() {
  const wanted = new URLSearchParams(location.search).get("state");
  await loadStates(!wanted);
  if (!wanted) return;
  const listed = () => [...$("state-id").options].some((o) => o.value === wanted);
  if (!listed() && $("split").value === "val") {
    $("split").value = "train";
    await loadStates();
  }
  if (!listed()) $("state-id").append(pwm.el("option", { value: wanted, text: `#${wanted}` }));
  $("state-id").value = wanted;
}

document.addEventListener("pwm:key", openWanted);
openWanted();
