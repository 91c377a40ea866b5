// The timeline: scrubber, play/pause at real time (the recording's frame rate) and faster,
// keyboard steps, and the strip plot of per-frame errors and LED states along time.

import { currentRow, emit, setStatus, state, stats } from "./state.js";
import { html, setHTML } from "./html.js";
import { drawFrame, fetchFrame, showError, showRow } from "./viewer.js";

const scrubber = document.getElementById("scrubber");
const position = document.getElementById("position");
const playButton = document.getElementById("play");
const speedSelect = document.getElementById("speed");
const strip = document.getElementById("strip");
const sctx = strip.getContext("2d");
const stripSource = document.getElementById("strip-source");

const LABEL_W = 58;
const ICON_PLAY = html`<svg viewBox="0 0 16 16" width="14" height="14" aria-hidden="true"><path fill="currentColor" d="M5 3v10l8-5z"/></svg>`;
const ICON_PAUSE = html`<svg viewBox="0 0 16 16" width="14" height="14" aria-hidden="true"><path fill="currentColor" d="M4 3h3v10H4zM9 3h3v10H9z"/></svg>`;
const COLOURS = { vis: "#223522", uv: "#4ea3f0", psi: "#f0954e", on: "#ff3b30", off: "#2a2f3a", grid: "#262b36" };

export function seek(pos) {
  const n = state.timeline?.rows.length || 0;
  if (!n) return;
  state.pos = Math.max(0, Math.min(n - 1, Math.round(pos)));
  updatePositionUI();
  emit("row", currentRow());
  emit("moved", currentRow());
}

function updatePositionUI() {
  const tl = state.timeline;
  if (!tl) return;
  const n = tl.rows.length;
  scrubber.max = String(Math.max(0, n - 1));
  scrubber.value = String(state.pos);
  const t = tl.t_s[state.pos] ?? 0;
  position.textContent = `frame ${state.pos + 1}/${n} · row ${currentRow()} · ${t.toFixed(2)} s`;
  drawStrip();
}

export function setTimeline(timeline, pos = 0) {
  stop();
  state.timeline = timeline;
  state.pos = Math.max(0, Math.min(timeline.rows.length - 1, pos));
  stripSource.textContent = timeline.errors_source
    ? `errors from evaluation ${timeline.errors_source}`
    : state.checkpoint ? "no evaluation of this checkpoint covers this recording: errors not shown" : "";
  updatePositionUI();
}

// --- playback ---

function sleep(ms) {
  return new Promise((resolve) => setTimeout(resolve, ms));
}

export function stop() {
  state.playing = false;
  setHTML(playButton, ICON_PLAY);
  playButton.dataset.state = "paused";
  playButton.title = "play (Space)";
}

export async function play() {
  const tl = state.timeline;
  if (!tl || state.playing) return;
  if (state.pos >= tl.rows.length - 1) state.pos = 0;
  state.playing = true;
  setHTML(playButton, ICON_PAUSE);
  playButton.dataset.state = "playing";
  playButton.title = "pause (Space)";
  stats.playStarted = 0;
  stats.playFrames = 0;
  const ahead = new Map(); // pos -> Promise of a decoded frame
  const depth = 8;
  let next = state.pos + 1;
  let due = performance.now();
  while (state.playing && next < tl.rows.length && state.timeline === tl) {
    for (let k = next; k < Math.min(tl.rows.length, next + depth); k++) {
      if (!ahead.has(k)) {
        const request = fetchFrame(tl.rows[k]);
        request.catch(() => {});
        ahead.set(k, request);
      }
    }
    let frame;
    try {
      frame = await ahead.get(next);
    } catch (err) {
      showError(err.message);
      break;
    }
    ahead.delete(next);
    const speed = Number(state.speed);
    if (speed > 0) {
      const interval = 1000 / (tl.fps * speed);
      // Due times follow a schedule; when frames come late the schedule restarts (no bursts).
      due = Math.max(due + interval, performance.now() - interval);
      const wait = due - performance.now();
      if (wait > 1) await sleep(wait);
    }
    if (!state.playing || state.timeline !== tl) {
      frame.bitmap.close?.();
      break;
    }
    drawFrame(frame.bitmap, tl.rows[next]);
    if (!stats.playStarted) stats.playStarted = performance.now(); // rate from the first frame on
    else stats.playFrames += 1;
    state.pos = next;
    updatePositionUI();
    emit("moved", currentRow());
    next += 1;
  }
  for (const request of ahead.values()) request.then((f) => f.bitmap.close?.()).catch(() => {});
  const seconds = (performance.now() - stats.playStarted) / 1000;
  if (stats.playFrames > 1) setStatus(`played ${stats.playFrames} frames at ${(stats.playFrames / seconds).toFixed(1)} fps`);
  stop();
  showRow(currentRow());
}

export function togglePlay() {
  if (state.playing) stop();
  else play();
}

// --- strip plot ---

function xOf(i, n, width) {
  return LABEL_W + ((width - LABEL_W) * (i + 0.5)) / Math.max(1, n);
}

let stripCache = null; // { key, canvas }: the static part of the strip for one timeline and size

export function drawStrip() {
  const tl = state.timeline;
  const dpr = window.devicePixelRatio || 1;
  const width = strip.clientWidth || 800;
  const height = strip.clientHeight || 132;
  if (strip.width !== Math.round(width * dpr)) {
    strip.width = Math.round(width * dpr);
    strip.height = Math.round(height * dpr);
  }
  sctx.setTransform(1, 0, 0, 1, 0, 0);
  sctx.clearRect(0, 0, strip.width, strip.height);
  if (!tl) return;
  const key = `${width}x${height}@${dpr}`;
  if (!stripCache || stripCache.timeline !== tl || stripCache.key !== key) {
    stripCache = { timeline: tl, key, canvas: renderStrip(tl, width, height, dpr) };
  }
  sctx.drawImage(stripCache.canvas, 0, 0);
  // cursor
  sctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  const cx = xOf(state.pos, tl.rows.length, width);
  sctx.strokeStyle = "#ffffff";
  sctx.lineWidth = 1;
  sctx.beginPath();
  sctx.moveTo(cx + 0.5, 0);
  sctx.lineTo(cx + 0.5, height);
  sctx.stroke();
}

// The strip without the cursor: drawn once per timeline (and size), then reused every frame.
function renderStrip(tl, width, height, dpr) {
  const canvas = document.createElement("canvas");
  canvas.width = Math.round(width * dpr);
  canvas.height = Math.round(height * dpr);
  const sctx = canvas.getContext("2d");
  sctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  const n = tl.rows.length;
  const leds = Object.keys(tl.leds);
  const plotW = width - LABEL_W;
  const bands = { vis: [2, 10], uv: [14, 46], psi: [50, 80], leds: [84, height - 2] };
  sctx.font = "10px system-ui, sans-serif";
  sctx.fillStyle = "#8a93a3";
  sctx.textBaseline = "middle";
  sctx.fillText("in view", 4, 6);
  const finiteUv = tl.E_uv.filter((v) => v !== null).sort((a, b) => a - b);
  const uvTop = finiteUv.length ? Math.max(1, finiteUv[Math.floor(finiteUv.length * 0.98)] || 1) : 1;
  sctx.fillText(finiteUv.length ? `E_uv ≤${uvTop.toFixed(0)}` : "E_uv", 4, 30);
  sctx.fillText("E_psi ≤180", 4, 65);
  const ledH = (bands.leds[1] - bands.leds[0]) / Math.max(1, leds.length);
  leds.forEach((k, r) => sctx.fillText(`LED ${k}`, 4, bands.leds[0] + ledH * (r + 0.5)));
  const cw = plotW / Math.max(1, n);
  // visibility
  sctx.fillStyle = "#3d6b3d";
  for (let i = 0; i < n; i++) if (tl.visible[i]) sctx.fillRect(LABEL_W + i * cw, bands.vis[0], Math.max(1, cw), bands.vis[1] - bands.vis[0]);
  // error lines
  for (const [key, band, top, colour] of [["E_uv", bands.uv, uvTop, COLOURS.uv], ["E_psi", bands.psi, 180, COLOURS.psi]]) {
    sctx.strokeStyle = COLOURS.grid;
    sctx.strokeRect(LABEL_W + 0.5, band[0] + 0.5, plotW - 1, band[1] - band[0]);
    sctx.strokeStyle = colour;
    sctx.lineWidth = 1.2;
    sctx.beginPath();
    let pen = false;
    for (let i = 0; i < n; i++) {
      const v = tl[key][i];
      if (v === null) { pen = false; continue; }
      const y = band[1] - (Math.min(v, top) / top) * (band[1] - band[0]);
      const x = xOf(i, n, width);
      if (pen) sctx.lineTo(x, y); else sctx.moveTo(x, y);
      pen = true;
    }
    sctx.stroke();
  }
  // LED states: upper half truth, lower half predicted probability
  leds.forEach((k, r) => {
    const y0 = bands.leds[0] + ledH * r;
    const truth = tl.leds[k];
    const prob = tl.led_prob[k];
    for (let i = 0; i < n; i++) {
      const x = LABEL_W + i * cw;
      const w = Math.max(1, cw);
      if (truth[i] === 1 || truth[i] === 0) {
        sctx.fillStyle = truth[i] === 1 ? COLOURS.on : COLOURS.off;
        sctx.fillRect(x, y0 + 1, w, ledH / 2 - 1);
      }
      const p = prob[i];
      if (p !== null) {
        sctx.fillStyle = `rgba(255, 59, 48, ${p.toFixed(3)})`;
        sctx.fillRect(x, y0 + ledH / 2, w, ledH / 2 - 1);
      }
    }
  });
  return canvas;
}

function seekFromStrip(event) {
  const tl = state.timeline;
  if (!tl) return;
  const rect = strip.getBoundingClientRect();
  const x = event.clientX - rect.left - LABEL_W;
  const frac = x / (rect.width - LABEL_W);
  stop();
  seek(Math.floor(frac * tl.rows.length));
}

let dragging = false;
strip.addEventListener("mousedown", (e) => { dragging = true; seekFromStrip(e); });
window.addEventListener("mouseup", () => { dragging = false; });
strip.addEventListener("mousemove", (e) => { if (dragging) seekFromStrip(e); });
window.addEventListener("resize", () => drawStrip());

// --- controls ---

scrubber.addEventListener("input", () => { stop(); seek(Number(scrubber.value)); });
playButton.addEventListener("click", togglePlay);
speedSelect.addEventListener("change", () => { state.speed = Number(speedSelect.value); });
document.getElementById("first").addEventListener("click", () => { stop(); seek(0); });
document.getElementById("last").addEventListener("click", () => { stop(); seek(1e9); });
document.getElementById("prev").addEventListener("click", () => { stop(); seek(state.pos - 1); });
document.getElementById("next").addEventListener("click", () => { stop(); seek(state.pos + 1); });

document.addEventListener("keydown", (event) => {
  const tag = event.target.tagName;
  if (["INPUT", "SELECT", "TEXTAREA"].includes(tag) && event.target.type !== "range") return;
  if (!document.getElementById("tab-viewer").classList.contains("active")) return;
  const step = event.shiftKey ? 10 : 1;
  const actions = {
    ArrowRight: () => seek(state.pos + step),
    ArrowLeft: () => seek(state.pos - step),
    PageDown: () => seek(state.pos + 100),
    PageUp: () => seek(state.pos - 100),
    Home: () => seek(0),
    End: () => seek(1e9),
  };
  if (event.key === " ") {
    event.preventDefault();
    togglePlay();
  } else if (actions[event.key]) {
    event.preventDefault();
    stop();
    actions[event.key]();
  }
});
