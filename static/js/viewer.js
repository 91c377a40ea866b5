// The frame view: the server-rendered frame + overlays on a canvas (zoom and pan), hover
// inspection of the raw maps (P, P_n, Psi, LED values of the cell under the cursor), the frame's
// facts, and optionally the other camera's frame at the same time beside it.

import { getBitmap, getJSON } from "./api.js";
import { html, setHTML } from "./html.js";
import { currentRow, emit, fmt, frameParams, on, setStatus, state, stats } from "./state.js";

// Counters the tests and the benchmark read: aborted requests (all, and frames alone), frames the
// player fetched ahead, dropped at a pause, and the most it held at once, the other camera's draws.
Object.assign(stats, { aborted: 0, abortedFrames: 0, prefetched: 0, prefetchDropped: 0, prefetchMax: 0, secondShown: 0 });

const hoverCanvas = document.getElementById("hover-canvas");
const hctx = hoverCanvas.getContext("2d");
const errorBox = document.getElementById("frame-error");
const hoverList = document.getElementById("hover");
const infoList = document.getElementById("frameinfo");
const bothToggle = document.getElementById("both-cameras");
const bothLabel = document.getElementById("both-cameras-label");

const MAX_ZOOM = 8;

// One kind of request of one pane: a new one aborts the one in flight, and a response is drawn
// only while no newer request or drawn frame has superseded it.
class Latest {
  constructor(counter = null) {
    this.seq = 0;
    this.controller = null;
    this.counter = counter; // the stats key that also counts this kind's aborts
  }

  begin() {
    this.abort();
    this.controller = new AbortController();
    this.seq += 1;
    return { seq: this.seq, signal: this.controller.signal };
  }

  // Supersede whatever is in flight without starting a request (a frame from the player).
  claim() {
    this.abort();
    this.seq += 1;
    return this.seq;
  }

  abort() {
    if (!this.controller) return;
    this.controller.abort();
    this.controller = null;
    stats.aborted += 1;
    if (this.counter) stats[this.counter] += 1;
  }

  current(seq) {
    return seq === this.seq;
  }

  finish(seq) {
    if (seq === this.seq) this.controller = null;
  }
}

export function isAbort(err) {
  return err?.name === "AbortError";
}

// Zoom and pan of a pane's canvases by a CSS transform: the hover's bounding-rectangle maths
// then reads the zoomed cell without a change.
class Zoom {
  constructor(wrap, layers) {
    this.wrap = wrap;
    this.layers = layers;
    this.scale = 1;
    this.x = 0; // translation [CSS px of the wrap]
    this.y = 0;
    this.drag = null;
    this.addControls();
    wrap.addEventListener("wheel", (e) => this.onWheel(e), { passive: false });
    wrap.addEventListener("mousedown", (e) => this.onDown(e));
    window.addEventListener("mousemove", (e) => this.onMove(e));
    window.addEventListener("mouseup", () => this.onUp());
    wrap.addEventListener("dblclick", (e) => {
      if (!e.target.closest(".zoom-bar")) this.reset();
    });
    this.apply();
  }

  addControls() {
    const bar = document.createElement("div");
    bar.className = "zoom-bar";
    for (const [action, text, title] of [["in", "+", "zoom in (or the wheel)"], ["out", "−", "zoom out"], ["reset", "1:1", "whole frame (or double-click)"]]) {
      const button = document.createElement("button");
      button.type = "button";
      button.className = "btn small";
      button.dataset.zoom = action;
      button.textContent = text;
      button.title = title;
      button.addEventListener("click", () => this.command(action));
      button.addEventListener("mousedown", (e) => e.stopPropagation()); // not a pan
      bar.append(button);
    }
    this.wrap.append(bar);
  }

  command(action) {
    const { width, height } = this.wrap.getBoundingClientRect();
    if (action === "reset") this.reset();
    else this.zoomAt(action === "in" ? 1.5 : 1 / 1.5, width / 2, height / 2);
  }

  // Zoom by `factor` keeping the point (cx, cy) of the wrap (CSS px) where it is.
  zoomAt(factor, cx, cy) {
    const scale = Math.min(MAX_ZOOM, Math.max(1, this.scale * factor));
    const k = scale / this.scale;
    this.x = cx - (cx - this.x) * k;
    this.y = cy - (cy - this.y) * k;
    this.scale = scale;
    this.apply();
  }

  reset() {
    this.scale = 1;
    this.x = 0;
    this.y = 0;
    this.apply();
  }

  // Keep the frame covering the pane: no empty border shows however far one pans.
  clamp() {
    const { width, height } = this.wrap.getBoundingClientRect();
    this.x = Math.min(0, Math.max(width * (1 - this.scale), this.x));
    this.y = Math.min(0, Math.max(height * (1 - this.scale), this.y));
  }

  apply() {
    this.clamp();
    const transform = this.scale === 1 ? "" : `translate(${this.x}px, ${this.y}px) scale(${this.scale})`;
    for (const layer of this.layers) layer.style.transform = transform;
    this.wrap.dataset.zoom = this.scale.toFixed(3);
    this.wrap.classList.toggle("zoomed", this.scale > 1);
  }

  onWheel(event) {
    event.preventDefault();
    const rect = this.wrap.getBoundingClientRect();
    this.zoomAt(Math.exp(-event.deltaY * 0.0015), event.clientX - rect.left, event.clientY - rect.top);
  }

  onDown(event) {
    if (event.button !== 0 || this.scale === 1 || event.target.closest(".zoom-bar")) return;
    event.preventDefault(); // no text selection while panning
    this.drag = { x: event.clientX, y: event.clientY, x0: this.x, y0: this.y };
    this.wrap.classList.add("panning");
  }

  onMove(event) {
    if (!this.drag) return;
    this.x = this.drag.x0 + event.clientX - this.drag.x;
    this.y = this.drag.y0 + event.clientY - this.drag.y;
    this.apply();
  }

  onUp() {
    this.drag = null;
    this.wrap.classList.remove("panning");
  }
}

// A frame pane: its canvas, its own frame requests and its zoom.
class Pane {
  constructor(wrapId, canvasId, extraLayers = []) {
    this.wrap = document.getElementById(wrapId);
    this.canvas = document.getElementById(canvasId);
    this.ctx = this.canvas.getContext("2d");
    this.layers = [this.canvas, ...extraLayers];
    this.frames = new Latest("abortedFrames");
    this.zoom = new Zoom(this.wrap, this.layers);
  }

  draw(bitmap, row) {
    const c = this.canvas;
    if (c.width !== bitmap.width || c.height !== bitmap.height) {
      for (const layer of this.layers) {
        layer.width = bitmap.width;
        layer.height = bitmap.height;
      }
      this.wrap.style.aspectRatio = `${bitmap.width} / ${bitmap.height}`;
    }
    this.ctx.drawImage(bitmap, 0, 0);
    bitmap.close?.();
    c.dataset.row = String(row);
  }
}

const primary = new Pane("frame-wrap", "frame", [hoverCanvas]);
const second = new Pane("frame-wrap-2", "frame-2");
const infoRequests = new Latest();
const mapsRequests = new Latest();
let mapsTimer = null;
let lastHover = null;

export function fetchFrame(row, signal) {
  return getBitmap("frame", frameParams(row), signal);
}

// Draw a decoded frame of the chosen camera (the player's) and mark which row it is; a request
// of showRow still in flight is superseded, so its late answer cannot replace this frame.
export function drawFrame(bitmap, row) {
  const seq = primary.frames.claim();
  stats.requested = seq;
  paint(bitmap, row, seq);
}

function paint(bitmap, row, seq) {
  primary.draw(bitmap, row);
  stats.framesShown += 1;
  stats.lastRow = row;
  stats.shownRequest = seq; // tests wait for the latest request's frame
  errorBox.hidden = true;
}

export function showError(message) {
  errorBox.textContent = message;
  errorBox.hidden = false;
  setStatus(message, true);
}

// Load and show one row: the newest request wins, a superseded one is aborted.
export async function showRow(row) {
  if (row === null || row === undefined) return;
  const { seq, signal } = primary.frames.begin();
  stats.requested = seq;
  if (!state.playing) cancelSideRequests();
  try {
    const { bitmap, cache } = await fetchFrame(row, signal);
    if (!primary.frames.current(seq)) return bitmap.close?.();
    paint(bitmap, row, seq);
    primary.canvas.dataset.cache = cache || "";
    setStatus(`row ${row}${cache && cache !== "none" ? ` · maps ${cache === "hit" ? "cached" : "computed"}` : ""}`);
  } catch (err) {
    if (isAbort(err) || !primary.frames.current(seq)) return;
    showError(err.message);
  } finally {
    primary.frames.finish(seq);
  }
  if (!state.playing) settleRow(row);
}

// The facts and (shortly after) the raw maps of the row on show, once it stands still.
export function settleRow(row) {
  loadInfo(row);
  scheduleMaps(row);
  showSecond(); // playback may have left the other camera a frame behind
}

function cancelSideRequests() {
  clearTimeout(mapsTimer);
  infoRequests.abort();
  mapsRequests.abort();
}

async function loadInfo(row) {
  const { seq, signal } = infoRequests.begin();
  try {
    const info = await getJSON("frame_info", { recording: state.recording, row }, { signal });
    if (!infoRequests.current(seq) || currentRow() !== row) return;
    renderInfo(info);
  } catch (err) {
    if (isAbort(err) || !infoRequests.current(seq)) return;
    setHTML(infoList, html`<dt>error</dt><dd title="${err.message}">${err.message}</dd>`);
  } finally {
    infoRequests.finish(seq);
  }
}

function renderInfo(info) {
  const t = info.truth;
  const leds = Object.entries(t.leds)
    .map(([k, v]) => `${k}${v === 1 ? "●" : v === 0 ? "○" : "?"}${t.facing[k] ? "ᶠ" : ""}`)
    .join(" ");
  const rows = [
    ["row", info.row],
    ["time", `${info.t_s.toFixed(2)} s`],
    ["camera → peer", `${info.camera} → ${info.peer}`],
    ["peer in view", t.visible ? "yes" : "no"],
    ["true u, v", t.u === null ? "—" : `${fmt(t.u)}, ${fmt(t.v)} px`],
    ["true psi", fmt(t.psi_deg, 1, "°")],
    ["distance", fmt(t.depth, 2, " m")],
    ["true LEDs", leds],
  ];
  const m = state.maps && state.maps.frame.row === info.row ? state.maps : null;
  if (m) {
    rows.push(["pred u, v", `${fmt(m.readout.u)}, ${fmt(m.readout.v)} px`]);
    rows.push(["pred psi", fmt(m.readout.psi_deg, 1, "°")]);
    rows.push(["pred LEDs", Object.entries(m.readout.led_prob).map(([k, p]) => `${k} ${p.toFixed(2)}`).join(" ")]);
    if (t.visible && t.u !== null) {
      const e = Math.hypot(m.readout.u - t.u, m.readout.v - t.v);
      let d = Math.abs(((m.readout.psi_deg - t.psi_deg + 540) % 360) - 180);
      rows.push(["E_uv / E_psi", `${e.toFixed(1)} px / ${d.toFixed(1)}°`]);
    }
  }
  setHTML(infoList, html`${rows.map(([k, v]) => html`<dt>${k}</dt><dd title="${v}">${v}</dd>`)}`);
}

// Raw maps for hover, fetched shortly after the frame changes while paused.
function scheduleMaps(row) {
  clearTimeout(mapsTimer);
  mapsRequests.abort();
  state.maps = null;
  if (!state.checkpoint) {
    renderHover(null);
    return;
  }
  mapsTimer = setTimeout(() => loadMaps(row), 120);
}

async function loadMaps(row) {
  const { seq, signal } = mapsRequests.begin();
  try {
    const maps = await getJSON("maps", { recording: state.recording, row, checkpoint: state.checkpoint }, { signal });
    if (!mapsRequests.current(seq) || currentRow() !== row) return;
    state.maps = maps;
    hoverCanvas.dataset.mapsRow = String(row);
    loadInfo(row);
    if (lastHover) renderHover(lastHover);
    emit("maps", maps);
  } catch (err) {
    if (isAbort(err) || !mapsRequests.current(seq)) return;
    setHTML(hoverList, html`<dt>maps</dt><dd title="${err.message}">${err.message}</dd>`);
  } finally {
    mapsRequests.finish(seq);
  }
}

// The cursor as a share of the frame; the canvas' rectangle includes the zoom transform.
function cellAt(event) {
  const rect = hoverCanvas.getBoundingClientRect();
  const fx = (event.clientX - rect.left) / rect.width;
  const fy = (event.clientY - rect.top) / rect.height;
  return { fx, fy };
}

function renderHover(pos) {
  hctx.clearRect(0, 0, hoverCanvas.width, hoverCanvas.height);
  const m = state.maps;
  if (!pos) {
    setHTML(hoverList, html`<dt>cell</dt><dd>${state.checkpoint ? "hover the frame" : "pick a checkpoint"}</dd>`);
    return;
  }
  if (!m) {
    setHTML(hoverList, html`<dt>cell</dt><dd>${state.playing ? "pause to inspect" : "loading maps…"}</dd>`);
    return;
  }
  const { width, height } = m.frame;
  const [ch, cw] = m.cell_px;
  const x = pos.fx * width;
  const y = pos.fy * height;
  const i = Math.floor(y / ch);
  const j = Math.floor(x / cw);
  const [gh, gw] = m.grid;
  if (i < 0 || j < 0 || i >= gh || j >= gw) {
    setHTML(hoverList, html`<dt>cell</dt><dd>outside the map</dd>`);
    return;
  }
  // Outline the cell on the hover canvas (canvas px = output px of the rendered frame).
  const sx = hoverCanvas.width / width;
  const sy = hoverCanvas.height / height;
  hctx.strokeStyle = "rgba(255,255,255,0.9)";
  hctx.lineWidth = Math.max(1, sx);
  hctx.strokeRect(j * cw * sx, i * ch * sy, cw * sx, ch * sy);
  const leds = Object.entries(m.led).map(([k, grid]) => html`<dt>LED ${k}</dt><dd>${grid[i][j].toFixed(3)}</dd>`);
  setHTML(hoverList, html`${[
    html`<dt>cell (i, j)</dt><dd>${i}, ${j}</dd>`,
    html`<dt>pixel</dt><dd>${x.toFixed(0)}, ${y.toFixed(0)}</dd>`,
    html`<dt>P</dt><dd>${m.p[i][j].toFixed(3)}</dd>`,
    html`<dt>P_n</dt><dd>${m.p_n[i][j].toExponential(2)}</dd>`,
    html`<dt>Psi</dt><dd>${m.psi_deg[i][j].toFixed(1)}°</dd>`,
    leds,
  ]}`);
}

hoverCanvas.addEventListener("mousemove", (event) => {
  lastHover = cellAt(event);
  renderHover(lastHover);
});
hoverCanvas.addEventListener("mouseleave", () => {
  lastHover = null;
  renderHover(null);
});

// --- the other camera beside the chosen one ---

const other = { camera: null, timeline: null, loading: null };

function otherCamera() {
  const cams = state.recordingInfo?.cameras || [];
  return cams.find((c) => c.camera !== state.camera) || null;
}

// The other camera's toggle is offered only where the recording has two cameras.
function updateBothToggle() {
  const cam = otherCamera();
  bothLabel.hidden = !cam;
  if (!cam) bothToggle.checked = false;
  const on = bothToggle.checked && Boolean(cam);
  second.wrap.hidden = !on;
  document.getElementById("frames").classList.toggle("dual", on);
  primary.wrap.dataset.camera = state.camera ?? "";
  return on ? cam : null;
}

async function loadOtherTimeline(cam) {
  if (other.timeline && other.camera === cam.camera && other.recording === state.recording) return other.timeline;
  const recording = state.recording;
  const timeline = await getJSON("timeline", { recording, camera: cam.camera });
  Object.assign(other, { camera: cam.camera, recording, timeline });
  return timeline;
}

// The first position in sorted times whose time is >= t (the last one if none is).
export function firstAtOrAfter(times, t) {
  let lo = 0;
  let hi = times.length - 1;
  while (lo < hi) {
    const mid = (lo + hi) >> 1;
    if (times[mid] < t) lo = mid + 1;
    else hi = mid;
  }
  return lo;
}

// The position whose time is nearest to `t` in sorted times.
export function nearestIndex(times, t) {
  const lo = firstAtOrAfter(times, t);
  if (lo > 0 && Math.abs(times[lo - 1] - t) <= Math.abs(times[lo] - t)) return lo - 1;
  return lo;
}

// The other camera's frame for the chosen camera's position. While playing, a request in
// flight is let finish rather than superseded, so the pane keeps drawing at any speed.
async function showSecond({ force = false } = {}) {
  const cam = updateBothToggle();
  if (!cam || !state.timeline) return;
  if (state.playing && second.frames.controller) return;
  const { seq, signal } = second.frames.begin();
  try {
    const timeline = await loadOtherTimeline(cam);
    if (!second.frames.current(seq)) return;
    const t = state.timeline.t_s[state.pos] ?? 0;
    const row = timeline.rows[nearestIndex(timeline.t_s, t)];
    const params = { ...frameParams(row), width: cam.width < 640 ? 640 : undefined };
    const key = JSON.stringify(params);
    if (!force && key === second.shownKey) return; // on show already
    const { bitmap } = await getBitmap("frame", params, signal);
    if (!second.frames.current(seq)) return bitmap.close?.();
    second.draw(bitmap, row);
    second.shownKey = key;
    second.wrap.dataset.camera = cam.camera;
    stats.secondShown += 1;
  } catch (err) {
    if (isAbort(err) || !second.frames.current(seq)) return;
    setStatus(`${cam.camera}: ${err.message}`, true);
  } finally {
    second.frames.finish(seq);
  }
}

bothToggle.addEventListener("change", () => {
  showSecond();
  bothToggle.blur(); // the viewer's keys go on working after a click here
});

on("row", (row) => showRow(row));
on("view", () => {
  showRow(currentRow());
  showSecond({ force: true }); // a tab shown again, or other overlays
});
on("moved", () => showSecond());
on("timeline", () => {
  other.timeline = null;
  second.shownKey = null;
  updateBothToggle();
});
