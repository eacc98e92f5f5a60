// Upload: stream an MCAP log to POST /v1/logs with a progress bar (XMLHttpRequest reports upload progress; fetch
// does not), then follow GET /v1/logs/{id} until ingestion ends in the buffer or with its refusal.
"use strict";

const FINAL = new Set(["ok", "partial", "too_short", "refused", "failed"]);
const say = (text, kind = "") => {
  const status = document.getElementById("upload-status");
  status.textContent = text;
  status.className = kind;
};

function send(file) {
  return new Promise((resolve, reject) => {
    const xhr = new XMLHttpRequest();
    xhr.open("POST", "/v1/logs");
    for (const [name, value] of Object.entries(pwm.headers({ "Content-Type": "application/octet-stream", "X-Filename": file.name }))) {
      xhr.setRequestHeader(name, value);
    }
    xhr.upload.addEventListener("progress", (event) => {
      if (event.lengthComputable) document.getElementById("upload-bar").value = event.loaded / event.total;
    });
    xhr.addEventListener("load", () => {
      let body = {};
      try { body = JSON.parse(xhr.responseText); } catch (_) { /* keep empty */ }
      if (xhr.status >= 200 && xhr.status < 300) resolve(body);
      else {
        const error = new Error(`${xhr.status} ${body.detail || body.title || xhr.statusText}`);
        error.status = xhr.status;
        reject(error);
      }
    });
    xhr.addEventListener("error", () => reject(new Error("the upload did not reach the server")));
    xhr.send(file);
  });
}

async function follow(logId) {
  for (;;) {
    const log = await pwm.json(`/v1/logs/${logId}`);
    document.getElementById("ingest-bar").value = log.progress;
    const p = log.job_progress || {};
    const frames = p.frames !== null && p.frames !== undefined ? `, ${p.frames}${p.frames_total ? ` of ${p.frames_total}` : ""} frames` : "";
    if (FINAL.has(log.status)) {
      const good = log.status === "ok" || log.status === "partial";
      say(
        good
          ? `Log ${logId} ingested (${log.status}): ${log.samples} samples${log.error ? ` (${log.error})` : ""}.`
          : `Log ${logId} not ingested (${log.status}): ${log.error || "no reason given"}`,
        good ? "good" : "bad",
      );
      const link = document.getElementById("log-link");
      link.hidden = false;
      return;
    }
    say(`Log ${logId}: ${log.status}${p.stage ? ` (${p.stage})` : ""}${frames}, ${(100 * log.progress).toFixed(0)} %`);
    await new Promise((r) => setTimeout(r, 500));
  }
}

async function upload(file) {
  if (!file) {
    say("Choose or drop an .mcap file first.", "bad");
    return;
  }
  document.getElementById("upload-bar").value = 0;
  document.getElementById("ingest-bar").value = 0;
  say(`Uploading ${file.name} (${pwm.bytes(file.size)})…`);
  try {
    const accepted = await send(file);
    document.getElementById("upload-bar").value = 1;
    say(`Uploaded as log ${accepted.log_id}${accepted.duplicate ? " (seen before)" : ""}; waiting for ingestion…`);
    await follow(accepted.log_id);
  } catch (error) {
    const hint = error.status === 401 ? " Enter the server's API key above." : "";
    say(`Refused: ${error.message}${hint}`, "bad");
  }
}

const input = document.getElementById("log-file");
const zone = document.getElementById("dropzone");
document.getElementById("upload-form").addEventListener("submit", (event) => {
  event.preventDefault();
  upload(input.files[0]);
});
zone.addEventListener("click", () => input.click());
zone.addEventListener("keydown", (event) => {
  if (event.key === "Enter" || event.key === " ") { event.preventDefault(); input.click(); }
});
zone.addEventListener("dragover", (event) => { event.preventDefault(); zone.classList.add("over"); });
zone.addEventListener("dragleave", () => zone.classList.remove("over"));
zone.addEventListener("drop", (event) => {
  event.preventDefault();
  zone.classList.remove("over");
  upload(event.dataTransfer.files[0]);
});
