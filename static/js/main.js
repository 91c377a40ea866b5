// Dashboard bootstrap: load the lists, wire the pickers, tabs and overlay controls, keep every
// state field in the URL hash (#tab=...&recording=...&row=...&overlays=...) so views can be linked,
// follow hash changes, name what a bad link asked for, and own the viewer's keyboard shortcuts.

import { ApiError, getJSON } from "./api.js";
import { currentRow, describeKeys, emit, on, setStatus, shortcutHelp, state, typingIn } from "./state.js";
import "./viewer.js";
import { seek, setTimeline, stop, togglePlay } from "./timeline.js";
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
const overlayBoxes = [...document.querySelectorAll("#overlays input[data-overlay]")];
const notice = document.getElementById("notice");
const noticeText = document.getElementById("notice-text");
const keysPanel = document.getElementById("keys-panel");

const TABS = [...document.querySelectorAll(".tabs button")].map((b) => b.dataset.tab);
const OVERLAYS = overlayBoxes.map((box) => box.dataset.overlay);
const LINK_FIELDS = ["tab", "recording", "camera", "checkpoint", "row", "overlays", "opacity", "led"];

// --- the URL hash ---

function readHash() {
  return Object.fromEntries(new URLSearchParams(location.hash.slice(1)).entries());
}

function hashOfState() {
  const params = new URLSearchParams();
  params.set("tab", state.tab);
  if (state.recording) params.set("recording", state.recording);
  if (state.camera) params.set("camera", state.camera);
  params.set("checkpoint", state.checkpoint || ""); // empty: none, unlike a link without the field
  const row = currentRow();
  if (row !== null) params.set("row", String(row));
  params.set("overlays", OVERLAYS.filter((o) => state.overlays.has(o)).join(","));
  params.set("opacity", state.opacity.toFixed(2));
  if (state.led) params.set("led", state.led);
  for (const [name, value] of Object.entries(state.filters)) params.set(`f.${name}`, value);
  return `#${params}`;
}

let hashTimer = null;
function writeHash() {
  clearTimeout(hashTimer);
  // Debounced: playback and scrubbing move the row many times a second.
  hashTimer = setTimeout(() => {
    const hash = hashOfState();
    if (hash !== location.hash) history.replaceState(null, "", hash);
  }, 300);
}

// --- the banner that names what a link asked for and did not get ---

const shownProblems = [];
function showProblems(problems, { replace = true } = {}) {
  if (replace) shownProblems.length = 0;
  shownProblems.push(...problems);
  noticeText.textContent = shownProblems.join("; ");
  notice.hidden = shownProblems.length === 0;
}
document.getElementById("notice-close").addEventListener("click", () => showProblems([]));
on("link-problem", (text) => showProblems([text], { replace: false }));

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

// `problems` collects what a link asked for and did not get, for the banner.
async function loadTimeline(wantedRow = null, problems = []) {
  stop();
  const params = { recording: state.recording, camera: state.camera, peer: state.peer, checkpoint: state.checkpoint || undefined };
  let timeline;
  try {
    timeline = await getJSON("timeline", params);
  } catch (err) {
    if (!(err instanceof ApiError) || err.status !== 409) throw err;
    setStatus(err.message, true); // the checkpoint does not fit this recording
    problems.push(`checkpoint '${state.checkpoint}' does not fit '${state.recording}': ${err.message}`);
    timeline = await getJSON("timeline", { ...params, checkpoint: undefined });
  }
  state.peer = timeline.peer;
  // Without a row to show, open on the first frame with the peer in view.
  const pos = rowPosition(timeline, wantedRow, problems) ?? Math.max(0, timeline.visible.indexOf(true));
  setTimeline(timeline, pos);
  emit("timeline", timeline);
  seek(pos);
}

// The position of `wanted` (a row number, or the text a link gave) in `timeline`, or null for the
// default; a row that is not there is named in `problems` with the one shown instead.
function rowPosition(timeline, wanted, problems) {
  const rows = timeline.rows;
  if (wanted === null || wanted === undefined || !rows.length) return null;
  const text = String(wanted);
  if (!/^\d+$/.test(text)) {
    problems.push(`row '${text}' is not a row number; showing the first frame with the peer in view`);
    return null;
  }
  const row = Number(text);
  const found = rows.indexOf(row);
  if (found >= 0) return found;
  const pos = nearest(rows, row);
  const where = `camera ${timeline.camera} of '${timeline.recording}'`;
  problems.push(row < rows[0] || row > rows[rows.length - 1]
    ? `row ${row} not found: ${where} has rows ${rows[0]}–${rows[rows.length - 1]}; showing row ${rows[pos]}`
    : `row ${row} is not a frame of ${where}; showing the nearest, row ${rows[pos]}`);
  return pos;
}

function nearest(rows, row) {
  let best = 0;
  for (let i = 0; i < rows.length; i++) if (Math.abs(rows[i] - row) < Math.abs(rows[best] - row)) best = i;
  return best;
}

async function selectRecording(id, { camera = null, peer = null, row = null, checkpoint = undefined, problems = [] } = {}) {
  const info = state.recordings.find((r) => r.id === id);
  if (!info) {
    setStatus(`unknown recording ${id}`, true);
    problems.push(`recording '${id}' not found`);
    return;
  }
  state.recording = id;
  state.recordingInfo = info;
  recordingSelect.value = id;
  cameraSelect.replaceChildren();
  for (const cam of info.cameras) cameraSelect.append(option(cam.camera, `${cam.camera} (${cam.width}×${cam.height}, ${cam.fps.toFixed(1)} fps)`));
  const fallback = info.cameras[0]?.camera ?? null;
  if (camera && !info.cameras.some((c) => c.camera === camera)) problems.push(`camera '${camera}' not found in '${id}'; showing '${fallback}'`);
  state.camera = camera && info.cameras.some((c) => c.camera === camera) ? camera : fallback;
  state.peer = peer;
  cameraSelect.value = state.camera ?? "";
  ledSelect.replaceChildren();
  for (const name of info.led_names) ledSelect.append(option(name, name));
  if (!info.led_names.includes(state.led)) state.led = info.led_names[0] ?? null;
  ledSelect.value = state.led ?? "";
  state.checkpoint = checkpoint !== undefined ? checkpoint : state.checkpoint || defaultCheckpoint(info);
  checkpointSelect.value = state.checkpoint;
  await loadTimeline(row, problems);
}

function selectTab(name) {
  state.tab = name;
  document.querySelectorAll(".tabs button").forEach((b) => b.classList.toggle("active", b.dataset.tab === name));
  document.querySelectorAll(".tab").forEach((t) => t.classList.toggle("active", t.id === `tab-${name}`));
  if (name === "viewer") emit("view");
  emit("tab", name);
  writeHash();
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

// --- following a link: the hash at load and every hash change ---

// Links are applied one after the other: each may load a timeline.
let linkQueue = Promise.resolve();
function queueLink(task) {
  linkQueue = linkQueue.then(task).catch((err) => setStatus(err.message, true));
  return linkQueue;
}

function linkRecording(id, problems) {
  const current = state.recordingInfo || state.recordings[0];
  if (id === undefined) return current;
  const info = state.recordings.find((r) => r.id === id);
  if (!info) problems.push(`recording '${id}' not found; showing '${current.id}'`);
  return info || current;
}

// The checkpoint a link names: undefined keeps the current one (or the default for a new recording).
function linkCheckpoint(id, info, problems) {
  if (id === undefined || id === "" || state.checkpoints.some((c) => c.id === id)) return id;
  const fallback = info.id === state.recording ? state.checkpoint : defaultCheckpoint(info);
  problems.push(`checkpoint '${id}' not found; showing ${fallback ? `'${fallback}'` : "none"}`);
  return fallback;
}

function linkOverlays(text, problems) {
  if (text === undefined) return null;
  const names = text.split(",").filter(Boolean);
  const unknown = names.filter((n) => !OVERLAYS.includes(n));
  if (unknown.length) problems.push(`overlay ${unknown.map((n) => `'${n}'`).join(", ")} not found (known: ${OVERLAYS.join(", ")})`);
  return names.filter((n) => OVERLAYS.includes(n));
}

function linkOpacity(text, problems) {
  if (text === undefined) return null;
  const value = text.trim() === "" ? NaN : Number(text);
  if (Number.isFinite(value) && value >= 0 && value <= 1) return value;
  problems.push(`opacity '${text}' is not a number from 0 to 1; showing ${state.opacity.toFixed(2)}`);
  return null;
}

function linkLed(name, info, problems) {
  if (name === undefined) return null;
  if (info.led_names.includes(name)) return name;
  const shown = info.led_names.includes(state.led) ? state.led : info.led_names[0];
  problems.push(`LED channel '${name}' not found in '${info.id}'; showing '${shown}'`);
  return null;
}

function linkTab(name, problems) {
  if (name === undefined) return state.tab;
  if (TABS.includes(name)) return name;
  problems.push(`tab '${name}' not found; showing '${state.tab}'`);
  return state.tab;
}

function linkFilters(hash) {
  return Object.fromEntries(Object.entries(hash).filter(([k]) => k.startsWith("f.")).map(([k, v]) => [k.slice(2), v]));
}

function setOverlays(overlays) {
  state.overlays = new Set(overlays);
  for (const box of overlayBoxes) box.checked = state.overlays.has(box.dataset.overlay);
}

function setOpacity(value) {
  state.opacity = value;
  opacity.value = String(value);
  opacityValue.textContent = value.toFixed(2);
}

async function applyLink(hash) {
  const problems = [];
  const unknown = Object.keys(hash).filter((k) => !LINK_FIELDS.includes(k) && !k.startsWith("f."));
  if (unknown.length) problems.push(`link field ${unknown.map((k) => `'${k}'`).join(", ")} not known (ignored)`);
  const tab = linkTab(hash.tab, problems);
  const info = linkRecording(hash.recording, problems);
  const checkpoint = linkCheckpoint(hash.checkpoint, info, problems);
  const overlays = linkOverlays(hash.overlays, problems);
  const alpha = linkOpacity(hash.opacity, problems);
  const led = linkLed(hash.led, info, problems);
  const viewBefore = JSON.stringify([[...state.overlays].sort(), state.opacity, state.led]);
  if (overlays) setOverlays(overlays);
  if (alpha !== null) setOpacity(alpha);
  if (led) state.led = led;
  const viewChanged = JSON.stringify([[...state.overlays].sort(), state.opacity, state.led]) !== viewBefore;
  const sameTimeline = state.timeline && info.id === state.recording
    && (hash.camera === undefined || hash.camera === state.camera)
    && (checkpoint === undefined || checkpoint === state.checkpoint);
  if (sameTimeline) {
    if (led) ledSelect.value = led;
    const pos = rowPosition(state.timeline, hash.row, problems);
    if (pos !== null && pos !== state.pos) {
      stop();
      seek(pos);
    } else if (viewChanged) emit("view");
  } else {
    await selectRecording(info.id, { camera: hash.camera || null, row: hash.row ?? null, checkpoint, problems });
  }
  const filters = linkFilters(hash);
  const named = Object.keys(filters).length > 0; // a link without filters keeps those shown
  if (named && JSON.stringify(filters) !== JSON.stringify(state.filters)) {
    state.filters = filters;
    emit("filters", filters);
  }
  if (tab !== state.tab || !document.querySelector(`#tab-${tab}.active`)) selectTab(tab);
  showProblems(problems);
  writeHash(); // the URL then says what is shown
}

// --- keyboard: the viewer's shortcuts whatever control has focus, except where text is typed ---

const VIEWER_KEYS = {
  ArrowRight: (shift) => seek(state.pos + (shift ? 10 : 1)),
  ArrowLeft: (shift) => seek(state.pos - (shift ? 10 : 1)),
  PageDown: () => seek(state.pos + 100),
  PageUp: () => seek(state.pos - 100),
  Home: () => seek(0),
  End: () => seek(1e9),
};

describeKeys("Viewer", ["←", "→"], "previous / next frame (Shift: ten frames)");
describeKeys("Viewer", ["Page Up", "Page Down"], "a hundred frames back / on");
describeKeys("Viewer", ["Home", "End"], "first / last frame");
describeKeys("Viewer", ["Space"], "play / pause");
// audit.js handles these keys itself on its tab; listed here so that the panel has them all.
describeKeys("Audit", ["j", "↓"], "next finding");
describeKeys("Audit", ["k", "↑"], "previous finding");
describeKeys("Audit", ["b", "f", "u"], "review the finding: bad label / fine / unsure");
describeKeys("Audit", ["o"], "open the finding in the viewer");
describeKeys("Anywhere", ["?"], "this list");
describeKeys("Anywhere", ["Esc"], "close this list");

let swallowSpaceUp = false;
function onKeyDown(event) {
  if (event.ctrlKey || event.metaKey || event.altKey || event.isComposing) return;
  if (keysPanel.open) {
    if (event.key === "?") {
      event.preventDefault();
      keysPanel.close();
    }
    return; // Esc closes the dialog by itself
  }
  if (typingIn(event.target)) return;
  const viewerKey = state.tab === "viewer" && (event.key === " " || VIEWER_KEYS[event.key]);
  if (event.key !== "?" && !viewerKey) return;
  // A focused checkbox or button would take Space (and arrows scroll): the shortcut wins, and no
  // listener further down acts on the key as well.
  event.preventDefault();
  event.stopPropagation();
  if (event.key === "?") openKeysPanel();
  else if (event.key === " ") {
    swallowSpaceUp = true; // a checkbox or button toggles on the key's release
    togglePlay();
  } else {
    stop();
    VIEWER_KEYS[event.key](event.shiftKey);
  }
}

window.addEventListener("keydown", onKeyDown, true);
window.addEventListener("keyup", (event) => {
  if (event.key !== " " || !swallowSpaceUp) return;
  swallowSpaceUp = false;
  event.preventDefault();
  event.stopPropagation();
}, true);

// A picker chosen with the mouse gives the focus back, so that the arrows step frames again
// rather than change the recording or checkpoint.
for (const select of document.querySelectorAll(".topbar select, #tab-viewer select")) {
  let byPointer = false;
  select.addEventListener("pointerdown", () => { byPointer = true; });
  select.addEventListener("change", () => {
    if (byPointer) select.blur();
    byPointer = false;
  });
}

function openKeysPanel() {
  const list = document.getElementById("keys-list");
  list.replaceChildren();
  const groups = [...new Set(shortcutHelp.map((s) => s.group))];
  for (const group of groups) {
    const head = document.createElement("h3");
    head.textContent = group;
    const dl = document.createElement("dl");
    dl.className = "keys";
    for (const { keys, what } of shortcutHelp.filter((s) => s.group === group)) {
      const dt = document.createElement("dt");
      for (const key of keys) {
        const kbd = document.createElement("kbd");
        kbd.textContent = key;
        dt.append(kbd);
      }
      const dd = document.createElement("dd");
      dd.textContent = what;
      dl.append(dt, dd);
    }
    list.append(head, dl);
  }
  keysPanel.showModal();
}

document.getElementById("keys-open").addEventListener("click", openKeysPanel);
document.getElementById("keys-close").addEventListener("click", () => keysPanel.close());

// --- start ---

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
  setOpacity(state.config.default_opacity);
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
  await queueLink(() => applyLink(readHash()));
  window.addEventListener("hashchange", () => {
    clearTimeout(hashTimer); // a pending write of the old state must not overwrite the new link
    queueLink(() => applyLink(readHash()));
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
for (const box of overlayBoxes) {
  box.addEventListener("change", () => {
    if (box.checked) state.overlays.add(box.dataset.overlay);
    else state.overlays.delete(box.dataset.overlay);
    emit("view");
  });
}
opacity.addEventListener("input", () => {
  setOpacity(Number(opacity.value));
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

on("moved", writeHash);
on("view", writeHash);
on("timeline", writeHash);
on("filters-changed", writeHash);

// Show exactly these overlays (and this LED channel), as a finding on the audit page asks.
function applyView({ overlays, led }, info, problems) {
  if (overlays) setOverlays(overlays);
  if (led) {
    if (info?.led_names.includes(led)) state.led = led;
    else problems.push(`LED channel '${led}' not found in '${info?.id}'`);
  }
}

on("select-tab", selectTab);
on("catalog-refresh", () => refreshCatalog().catch((err) => setStatus(err.message, true)));
on("open-checkpoint", (id) => queueLink(async () => {
  await refreshCatalog();
  selectTab("viewer");
  const problems = [];
  if (state.checkpoints.some((c) => c.id === id)) {
    state.checkpoint = id;
    checkpointSelect.value = id;
    if (state.recording) await loadTimeline(currentRow(), problems);
  } else problems.push(`checkpoint '${id}' not found`);
  showProblems(problems);
}));
on("open", ({ recording, row, camera, peer, checkpoint, overlays, led }) => queueLink(async () => {
  selectTab("viewer");
  const problems = [];
  applyView({ overlays, led }, state.recordings.find((r) => r.id === recording), problems);
  await selectRecording(recording, { camera, peer, row, checkpoint: checkpoint ?? state.checkpoint, problems });
  showProblems(problems);
}));

main();
