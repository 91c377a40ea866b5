// The page's state and a tiny event bus. Everything that changes what is shown goes through here.

const listeners = new Map();

export const state = {
  config: null,
  recordings: [],
  checkpoints: [],
  evals: [],
  recording: null, // id
  recordingInfo: null,
  camera: null,
  peer: null,
  checkpoint: "", // id or "" for none
  timeline: null,
  pos: 0, // position in timeline.rows
  overlays: new Set(["gt", "pred"]),
  opacity: 0.5,
  led: null,
  playing: false,
  speed: 1,
  maps: null, // raw maps of the shown row (for hover)
  tab: "viewer",
  filters: {}, // the error browser's filters, name -> text; kept in the URL hash as f.<name>
};

// Counters the browser tests and the benchmark read.
export const stats = {
  framesShown: 0, lastRow: null, playStarted: 0, playFrames: 0, errors: 0, requested: 0, shownRequest: 0,
};
window.__dash = { state, stats };

export function on(event, fn) {
  if (!listeners.has(event)) listeners.set(event, []);
  listeners.get(event).push(fn);
}

export function emit(event, payload) {
  for (const fn of listeners.get(event) || []) fn(payload);
}

// The error browser's filters in the URL hash. errors.js calls setFilters() when the user changes
// one (main.js writes the hash), and applies state.filters on "filters" (a link or a hash change
// set them; main.js emits it after the Errors tab's evaluations are listed).
export function setFilters(filters) {
  const kept = Object.entries(filters).filter(([, value]) => value !== "" && value !== null && value !== undefined);
  state.filters = Object.fromEntries(kept.map(([name, value]) => [name, String(value)]));
  emit("filters-changed", state.filters);
}

// A link asked for something that is not there: shown in the banner under the top bar, naming it.
export function linkProblem(text) {
  emit("link-problem", text);
}

const TEXT_INPUTS = new Set(["text", "number", "search", "email", "password", "url", "tel", "date", "time", "datetime-local", "month", "week"]);

// Whether a key pressed in `target` belongs to it (text typed, a list chosen from): shortcuts then
// stay away; on a checkbox, button or slider they do not.
export function typingIn(target) {
  if (!(target instanceof Element)) return false;
  if (target.isContentEditable || target.tagName === "TEXTAREA" || target.tagName === "SELECT") return true;
  return target.tagName === "INPUT" && TEXT_INPUTS.has(target.type);
}

// What the "?" panel lists: each module that handles keys describes them here.
export const shortcutHelp = [];
export function describeKeys(group, keys, what) {
  shortcutHelp.push({ group, keys, what });
}

export function currentRow() {
  const rows = state.timeline?.rows;
  return rows && rows.length ? rows[Math.min(state.pos, rows.length - 1)] : null;
}

export function setStatus(text, isError = false) {
  const el = document.getElementById("status");
  el.textContent = text;
  el.title = text;
  el.classList.toggle("error", isError);
  if (isError) stats.errors += 1;
}

export function frameParams(row) {
  const overlays = [...state.overlays].filter((o) => state.checkpoint || o === "gt");
  const info = state.recordingInfo;
  const cam = info?.cameras.find((c) => c.camera === state.camera);
  // Small recordings are upscaled so markers and text stay legible.
  const width = cam && cam.width < 640 ? 640 : undefined;
  return {
    recording: state.recording,
    row,
    checkpoint: state.checkpoint || undefined,
    overlays: overlays.join(","),
    opacity: state.opacity.toFixed(2),
    led: state.led || undefined,
    width,
  };
}

export function fmt(value, digits = 1, unit = "") {
  if (value === null || value === undefined || Number.isNaN(value)) return "—";
  return `${Number(value).toFixed(digits)}${unit}`;
}
