// Dashboard bootstrap: load the lists, wire the pickers, tabs and overlay controls, keep the URL
// hash in sync (#recording=...&camera=...&checkpoint=...&row=...) so views can be linked.

import { ApiError, getJSON } from "./api.js";
import { currentRow, emit, on, setStatus, state } from "./state.js";
import "./viewer.js";
import { seek, setTimeline, stop } from "./timeline.js";
import { initScene } from "./scene.js";
import "./export.js";
import { setEvals } from "./errors.js";
import { setPlotEvals } from "./plots.js";
import { initLaunch } from "./train.js";
import { initJobs } from "./jobs.js";
import "./compare.js";
import "./audit.js";

const recordingSelect = document.getElementById("recording");
const cameraSelect = document.getElementById("camera");
const checkpointSelect = document.getElementById("checkpoint");
const ledSelect = document.getElementById("led");
const opacity = document.getElementById("opacity");
const opacityValue = document.getElementById("opacity-value");

function readHash() {
  const params = new URLSearchParams(location.hash.slice(1));
  return Object.fromEntries(params.entries());
}

let hashTimer = null;
function writeHash() {
  clearTimeout(hashTimer);
  hashTimer = setTimeout(() => {
    const params = new URLSearchParams();
    if (state.recording) params.set("recording", state.recording);
    if (state.camera) params.set("camera", state.camera);
    if (state.checkpoint) params.set("checkpoint", state.checkpoint);
    const row = currentRow();
    if (row !== null) params.set("row", String(row));
    history.replaceState(null, "", `#${params}`);
  }, 300);
}

function option(value, text, selected = false) {
  const el = document.createElement("option");
  el.value = value;
  el.textContent = text;
  el.selected = selected;
  return el;
}

function fillCheckpoints() {
  checkpointSelect.replaceChildren();
  checkpointSelect.append(option("", "(none: frames and ground truth only)"));
  const runs = new Map();
  for (const c of state.checkpoints) {
    if (!runs.has(c.run)) runs.set(c.run, []);
    runs.get(c.run).push(c);
  }
  for (const [run, items] of runs) {
    const group = document.createElement("optgroup");
    group.label = `run ${run}`;
    for (const c of items) {
      const extra = c.evals.length ? " · evaluated" : "";
      // A checkpoint whose model.input_width resizes its builder's input says at what size.
      const size = `${c.input_size[0]}x${c.input_size[1]}`;
      const arch = c.input_width == null ? c.builder : `${c.builder} at ${size}`;
      group.append(option(c.id, `${c.name} · epoch ${c.epoch} · ${arch}${extra}`));
    }
    checkpointSelect.append(group);
  }
}

function defaultCheckpoint(recording) {
  const leds = JSON.stringify(recording?.led_names || []);
  const fits = state.checkpoints.filter((c) => JSON.stringify(c.led_names) === leds);
  const best = fits.find((c) => c.name === "best.safetensors" && c.evals.length) || fits.find((c) => c.name === "best.safetensors") || fits[0];
  return best ? best.id : "";
}

async function loadTimeline(targetRow = null) {
  stop();
  const params = { recording: state.recording, camera: state.camera, peer: state.peer, checkpoint: state.checkpoint || undefined };
  let timeline;
  try {
    timeline = await getJSON("timeline", params);
  } catch (err) {
    if (!(err instanceof ApiError) || err.status !== 409) throw err;
    setStatus(err.message, true); // the checkpoint does not fit this recording
    timeline = await getJSON("timeline", { ...params, checkpoint: undefined });
  }
  state.peer = timeline.peer;
  // Without a row to show, open on the first frame with the peer in view.
  let pos = Math.max(0, timeline.visible.indexOf(true));
  if (targetRow !== null) {
    const found = timeline.rows.indexOf(Number(targetRow));
    pos = found >= 0 ? found : nearest(timeline.rows, Number(targetRow));
  }
  setTimeline(timeline, pos);
  emit("timeline", timeline);
  seek(pos);
}

function nearest(rows, row) {
  let best = 0;
  for (let i = 0; i < rows.length; i++) if (Math.abs(rows[i] - row) < Math.abs(rows[best] - row)) best = i;
  return best;
}

async function selectRecording(id, { camera = null, peer = null, row = null, checkpoint = undefined } = {}) {
  const info = state.recordings.find((r) => r.id === id);
  if (!info) {
    setStatus(`unknown recording ${id}`, true);
    return;
  }
  state.recording = id;
  state.recordingInfo = info;
  recordingSelect.value = id;
  cameraSelect.replaceChildren();
  for (const cam of info.cameras) cameraSelect.append(option(cam.camera, `${cam.camera} (${cam.width}×${cam.height}, ${cam.fps.toFixed(1)} fps)`));
  state.camera = camera && info.cameras.some((c) => c.camera === camera) ? camera : info.cameras[0]?.camera ?? null;
  state.peer = peer;
  cameraSelect.value = state.camera ?? "";
  ledSelect.replaceChildren();
  for (const name of info.led_names) ledSelect.append(option(name, name));
  if (!info.led_names.includes(state.led)) state.led = info.led_names[0] ?? null;
  ledSelect.value = state.led ?? "";
  state.checkpoint = checkpoint !== undefined ? checkpoint : state.checkpoint || defaultCheckpoint(info);
  checkpointSelect.value = state.checkpoint;
  await loadTimeline(row);
}

function selectTab(name) {
  document.querySelectorAll(".tabs button").forEach((b) => b.classList.toggle("active", b.dataset.tab === name));
  document.querySelectorAll(".tab").forEach((t) => t.classList.toggle("active", t.id === `tab-${name}`));
  if (name === "viewer") emit("view");
  emit("tab", name);
}

// Jobs write checkpoints and evaluations: fetch the lists again, keeping what is chosen.
let refreshing = null;
async function refreshCatalog() {
  if (refreshing) return refreshing;
  refreshing = (async () => {
    const [checkpoints, evals] = await Promise.all([getJSON("checkpoints"), getJSON("evals")]);
    Object.assign(state, { checkpoints, evals });
    const chosen = checkpointSelect.value;
    fillCheckpoints();
    checkpointSelect.value = state.checkpoints.some((c) => c.id === chosen) ? chosen : "";
    setEvals(state.evals);
    setPlotEvals(state.evals);
    emit("catalog");
  })().finally(() => {
    refreshing = null;
  });
  return refreshing;
}

async function main() {
  try {
    const [config, recordings, checkpoints, evals] = await Promise.all([
      getJSON("config"), getJSON("recordings"), getJSON("checkpoints"), getJSON("evals"),
    ]);
    Object.assign(state, { config, recordings, checkpoints, evals });
  } catch (err) {
    setStatus(err.status === 401 ? "this dashboard needs its token: open the URL printed at start" : err.message, true);
    return;
  }
  opacity.value = String(state.config.default_opacity);
  state.opacity = state.config.default_opacity;
  opacityValue.textContent = state.opacity.toFixed(2);
  for (const r of state.recordings) recordingSelect.append(option(r.id, `${r.name} · ${(r.duration_s / 60).toFixed(1)} min`));
  fillCheckpoints();
  initScene(state.config);
  setEvals(state.evals);
  setPlotEvals(state.evals);
  await initLaunch().catch((err) => setStatus(`launch forms: ${err.message}`, true));
  initJobs();
  if (!state.recordings.length) {
    setStatus("no recordings (*.mcap) under the data folder", true);
    return;
  }
  const hash = readHash();
  const first = state.recordings.some((r) => r.id === hash.recording) ? hash.recording : state.recordings[0].id;
  await selectRecording(first, {
    camera: hash.camera || null,
    row: hash.row ?? null,
    checkpoint: hash.checkpoint !== undefined && state.checkpoints.some((c) => c.id === hash.checkpoint) ? hash.checkpoint : undefined,
  });
  document.body.dataset.ready = "1";
}

recordingSelect.addEventListener("change", () => selectRecording(recordingSelect.value, { checkpoint: state.checkpoint }));
cameraSelect.addEventListener("change", () => {
  state.camera = cameraSelect.value;
  state.peer = null;
  loadTimeline(currentRow());
});
checkpointSelect.addEventListener("change", () => {
  state.checkpoint = checkpointSelect.value;
  loadTimeline(currentRow());
});
document.querySelectorAll("#overlays input[data-overlay]").forEach((box) => {
  box.addEventListener("change", () => {
    if (box.checked) state.overlays.add(box.dataset.overlay);
    else state.overlays.delete(box.dataset.overlay);
    emit("view");
  });
});
opacity.addEventListener("input", () => {
  state.opacity = Number(opacity.value);
  opacityValue.textContent = state.opacity.toFixed(2);
  emit("view");
});
ledSelect.addEventListener("change", () => {
  state.led = ledSelect.value;
  if (!state.overlays.has("led")) {
    state.overlays.add("led");
    document.querySelector('#overlays input[data-overlay="led"]').checked = true;
  }
  emit("view");
});
document.querySelectorAll(".tabs button").forEach((b) => b.addEventListener("click", () => selectTab(b.dataset.tab)));

on("row", writeHash);
// Show exactly these overlays (and this LED channel), as a finding on the audit page asks.
function applyView({ overlays, led }) {
  if (overlays) {
    state.overlays = new Set(overlays);
    document.querySelectorAll("#overlays input[data-overlay]").forEach((box) => {
      box.checked = state.overlays.has(box.dataset.overlay);
    });
  }
  if (led && state.recordingInfo?.led_names.includes(led)) {
    state.led = led;
    ledSelect.value = led;
  }
}

on("select-tab", selectTab);
on("catalog-refresh", () => refreshCatalog().catch((err) => setStatus(err.message, true)));
on("open-checkpoint", async (id) => {
  await refreshCatalog();
  selectTab("viewer");
  state.checkpoint = id;
  checkpointSelect.value = id;
  if (state.recording) await loadTimeline(currentRow());
});
on("open", async ({ recording, row, camera, peer, checkpoint, overlays, led }) => {
  selectTab("viewer");
  await selectRecording(recording, { camera, peer, row, checkpoint: checkpoint ?? state.checkpoint });
  if (overlays || led) {
    applyView({ overlays, led });
    emit("view");
  }
});

main();
