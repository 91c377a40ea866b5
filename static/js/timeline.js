// The timeline: scrubber, play/pause at real time (the recording's frame rate) and faster with a
// bounded look-ahead, and the strip plot of per-frame errors and LED states
// along time, with the recording's audit findings and a time axis. The keys are main.js's.

import { getJSON } from "./api.js";
import { currentRow, emit, on, setStatus, state, stats } from "./state.js";
import { html, setHTML } from "./html.js";
import { drawFrame, fetchFrame, firstAtOrAfter, isAbort, settleRow, showError, showRow } from "./viewer.js";

const scrubber = document.getElementById("scrubber");
const position = document.getElementById("position");
const playButton = document.getElementById("play");
const speedSelect = document.getElementById("speed");
const strip = document.getElementById("strip");
const sctx = strip.getContext("2d");
const stripSource = document.getElementById("strip-source");

const LABEL_W = 58;
const AXIS_H = 16; // the time axis under the bands [CSS px]
const PREFETCH = 8; // frames requested ahead during playback
const FINDINGS_LIMIT = 500; // the audit API's largest page: the highest scores first
const TICK_STEPS = [0.1, 0.2, 0.5, 1, 2, 5, 10, 15, 30, 60, 120, 300, 600, 900, 1800, 3600];
const ICON_PLAY = html`<svg viewBox="0 0 16 16" width="14" height="14" aria-hidden="true"><path fill="currentColor" d="M5 3v10l8-5z"/></svg>`;
const ICON_PAUSE = html`<svg viewBox="0 0 16 16" width="14" height="14" aria-hidden="true"><path fill="currentColor" d="M4 3h3v10H4zM9 3h3v10H9z"/></svg>`;
const COLOURS = {
  vis: "#223522", uv: "#4ea3f0", psi: "#f0954e", on: "#ff3b30", off: "#2a2f3a", grid: "#262b36",
  finding: "#ffb347", axis: "#3a4252",
};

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

let playRun = 0; // which play() loop is the live one
let ahead = new Map(); // during playback: pos -> { request: Promise of a decoded frame, controller }

export function stop() {
  state.playing = false;
  dropAhead(ahead); // what the player fetched ahead is not needed any more
  setHTML(playButton, ICON_PLAY);
  playButton.dataset.state = "paused";
  playButton.title = "play (Space)";
}

// A request for the frame at position `pos`, abortable when playback stops first.
function prefetch(tl, pos) {
  const controller = new AbortController();
  const request = fetchFrame(tl.rows[pos], controller.signal);
  request.catch(() => {}); // awaited later, or aborted
  stats.prefetched += 1;
  return { request, controller };
}

// Drop what was fetched ahead: abort what is in flight, free what arrived.
function dropAhead(pending) {
  for (const { request, controller } of pending.values()) {
    controller.abort();
    request.then((f) => f.bitmap.close?.(), () => {});
    stats.prefetchDropped += 1;
  }
  pending.clear();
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
  stats.prefetchMax = 0;
  const run = ++playRun;
  ahead = new Map();
  let next = state.pos + 1;
  let due = performance.now();
  const live = () => state.playing && run === playRun && state.timeline === tl;
  while (live() && next < tl.rows.length) {
    for (let k = next; k < Math.min(tl.rows.length, next + PREFETCH); k++) {
      if (!ahead.has(k)) ahead.set(k, prefetch(tl, k));
    }
    stats.prefetchMax = Math.max(stats.prefetchMax, ahead.size);
    let frame;
    try {
      frame = await ahead.get(next).request;
    } catch (err) {
      if (!isAbort(err)) showError(err.message);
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
    if (!live()) {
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
  if (run !== playRun) return; // a newer play() owns the player now
  const seconds = (performance.now() - stats.playStarted) / 1000;
  if (stats.playFrames > 1) setStatus(`played ${stats.playFrames} frames at ${(stats.playFrames / seconds).toFixed(1)} fps`);
  stop();
  // Paused on a drawn frame: only its facts and maps are missing. A seek that stopped playback
  // has its own request under way.
  if (stats.lastRow === currentRow()) settleRow(currentRow());
  else if (stats.shownRequest === stats.requested) showRow(currentRow());
}

export function togglePlay() {
  if (state.playing) stop();
  else play();
}

// --- strip plot ---

function xOf(i, n, width) {
  return LABEL_W + ((width - LABEL_W) * (i + 0.5)) / Math.max(1, n);
}

let stripCache = null; // { timeline, findings, key, canvas }: the strip without its cursor
let findings = { timeline: null, items: [], total: 0 }; // the latest audit's, on this timeline

// The bands of the strip, top to bottom [CSS px]: the time axis and the audit row at the bottom.
function bandsOf(height) {
  const axis = height - AXIS_H;
  return { vis: [2, 10], uv: [13, 40], psi: [43, 66], leds: [69, axis - 13], audit: [axis - 11, axis - 2], axis: [axis, height] };
}

export function drawStrip() {
  const tl = state.timeline;
  const dpr = window.devicePixelRatio || 1;
  const width = strip.clientWidth || 800;
  const height = strip.clientHeight || 148;
  if (strip.width !== Math.round(width * dpr)) {
    strip.width = Math.round(width * dpr);
    strip.height = Math.round(height * dpr);
  }
  sctx.setTransform(1, 0, 0, 1, 0, 0);
  sctx.clearRect(0, 0, strip.width, strip.height);
  if (!tl) return;
  const key = `${width}x${height}@${dpr}`;
  if (!stripCache || stripCache.timeline !== tl || stripCache.findings !== findings || stripCache.key !== key) {
    stripCache = { timeline: tl, findings, key, canvas: renderStrip(tl, width, height, dpr) };
  }
  sctx.drawImage(stripCache.canvas, 0, 0);
  // cursor
  sctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  const cx = xOf(state.pos, tl.rows.length, width);
  sctx.strokeStyle = "#ffffff";
  sctx.lineWidth = 1;
  sctx.beginPath();
  sctx.moveTo(cx + 0.5, 0);
  sctx.lineTo(cx + 0.5, height - AXIS_H);
  sctx.stroke();
}

// The strip without the cursor: drawn once per timeline, findings and size, then reused.
function renderStrip(tl, width, height, dpr) {
  const canvas = document.createElement("canvas");
  canvas.width = Math.round(width * dpr);
  canvas.height = Math.round(height * dpr);
  const sctx = canvas.getContext("2d");
  sctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  const n = tl.rows.length;
  const leds = Object.keys(tl.leds);
  const plotW = width - LABEL_W;
  const bands = bandsOf(height);
  sctx.font = "10px system-ui, sans-serif";
  sctx.fillStyle = "#8a93a3";
  sctx.textBaseline = "middle";
  sctx.fillText("in view", 4, 6);
  const finiteUv = tl.E_uv.filter((v) => v !== null).sort((a, b) => a - b);
  const uvTop = finiteUv.length ? Math.max(1, finiteUv[Math.floor(finiteUv.length * 0.98)] || 1) : 1;
  sctx.fillText(finiteUv.length ? `E_uv ≤${uvTop.toFixed(0)}` : "E_uv", 4, (bands.uv[0] + bands.uv[1]) / 2);
  sctx.fillText("E_psi ≤180", 4, (bands.psi[0] + bands.psi[1]) / 2);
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
  drawFindings(sctx, tl, width, bands.audit);
  drawAxis(sctx, tl, width, bands.axis);
  return canvas;
}

// Audit findings as amber ticks, higher scores taller; click one to open its row.
function drawFindings(sctx, tl, width, band) {
  sctx.fillStyle = "#8a93a3";
  const mid = (band[0] + band[1]) / 2;
  sctx.fillText("audit", 4, mid);
  const own = findings.timeline === tl ? findings.items : [];
  if (!own.length) {
    sctx.fillStyle = "#5b6373";
    sctx.fillText(findings.timeline === tl && findings.total ? "no findings on this camera" : "no audit findings", LABEL_W + 4, mid);
    return;
  }
  sctx.fillStyle = COLOURS.finding;
  for (const f of own) {
    const h = (band[1] - band[0]) * (0.4 + 0.6 * Math.min(1, Math.max(0, f.score)));
    sctx.fillRect(Math.round(xOf(f.pos, tl.rows.length, width)) - 1, band[1] - h, 2, h);
  }
}

// A tick every `step` seconds, `step` chosen so labels sit about 90 px apart.
export function tickStep(span, plotW) {
  const wanted = span / Math.max(1, plotW / 90);
  return TICK_STEPS.find((s) => s >= wanted) ?? TICK_STEPS[TICK_STEPS.length - 1];
}

export function tickLabel(t, step, span) {
  if (span >= 120) {
    const m = Math.floor(t / 60);
    const sec = t - 60 * m;
    return `${m}:${sec.toFixed(step < 1 ? 1 : 0).padStart(step < 1 ? 4 : 2, "0")}`;
  }
  return `${t.toFixed(step < 1 ? 1 : 0)} s`;
}

// The fractional position at which the strip reaches time t (x is by position, not time).
function positionOf(times, t) {
  const lo = firstAtOrAfter(times, t);
  if (lo === 0 || times[lo] === times[lo - 1]) return lo;
  return lo - 1 + (t - times[lo - 1]) / (times[lo] - times[lo - 1]);
}

function drawAxis(sctx, tl, width, band) {
  const times = tl.t_s;
  const n = times.length;
  if (!n) return;
  const [t0, t1] = [times[0], times[n - 1]];
  const span = t1 - t0;
  const step = tickStep(span, width - LABEL_W);
  sctx.strokeStyle = COLOURS.axis;
  sctx.fillStyle = "#8a93a3";
  sctx.lineWidth = 1;
  sctx.textBaseline = "top";
  sctx.beginPath();
  sctx.moveTo(LABEL_W, band[0] + 0.5);
  sctx.lineTo(width, band[0] + 0.5);
  sctx.stroke();
  sctx.fillText("time", 4, band[0] + 3);
  const ticks = [];
  for (let t = Math.ceil(t0 / step - 1e-9) * step; t <= t1 + 1e-9; t += step) {
    const x = Math.round(xOf(positionOf(times, t), n, width)) + 0.5;
    sctx.beginPath();
    sctx.moveTo(x, band[0]);
    sctx.lineTo(x, band[0] + 4);
    sctx.stroke();
    const label = tickLabel(t, step, span);
    const w = sctx.measureText(label).width;
    sctx.fillText(label, Math.min(width - w - 2, Math.max(LABEL_W, x - w / 2)), band[0] + 5);
    ticks.push(Number(t.toFixed(3)));
  }
  strip.dataset.ticks = ticks.join(" "); // the tests read the axis from here
  strip.dataset.tickStep = String(step);
  sctx.textBaseline = "middle";
}

async function loadFindings(tl) {
  const recording = tl.recording;
  let page;
  try {
    page = await getJSON("audit/findings", { recording, limit: FINDINGS_LIMIT });
  } catch (err) {
    setStatus(`audit findings: ${err.message}`, true);
    return;
  }
  if (state.timeline !== tl) return; // another recording or camera by now
  const index = new Map(tl.rows.map((row, pos) => [row, pos]));
  const items = [];
  for (const f of page.findings) {
    const pos = index.get(f.open_row);
    if (pos !== undefined) items.push({ pos, row: f.open_row, id: f.id, kind: f.kind, score: f.score, explanation: f.explanation });
  }
  findings = { timeline: tl, items, total: page.total };
  window.__dash.stripFindings = items; // the browser tests read them
  drawStrip();
}

// The finding drawn nearest to x (within a few px) in the audit row, if any.
function findingAt(x, y, rect) {
  const tl = state.timeline;
  const band = bandsOf(rect.height).audit;
  if (!tl || findings.timeline !== tl || y < band[0] - 3 || y > band[1] + 3) return null;
  let best = null;
  for (const f of findings.items) {
    const d = Math.abs(xOf(f.pos, tl.rows.length, rect.width) - x);
    if (d <= 4 && (!best || d < best.d)) best = { d, f };
  }
  return best?.f ?? null;
}

function seekFromStrip(event) {
  const tl = state.timeline;
  if (!tl) return;
  const rect = strip.getBoundingClientRect();
  const x = event.clientX - rect.left;
  stop();
  const hit = findingAt(x, event.clientY - rect.top, rect);
  if (hit) {
    strip.dataset.openedFinding = String(hit.id);
    seek(hit.pos);
    return;
  }
  seek(Math.floor(((x - LABEL_W) / (rect.width - LABEL_W)) * tl.rows.length));
}

function describeUnder(event) {
  const rect = strip.getBoundingClientRect();
  const hit = findingAt(event.clientX - rect.left, event.clientY - rect.top, rect);
  strip.title = hit ? `${hit.kind} · score ${hit.score.toFixed(2)} · row ${hit.row}: ${hit.explanation}` : "click or drag to seek";
}

let dragging = false;
strip.addEventListener("mousedown", (e) => { dragging = true; seekFromStrip(e); });
window.addEventListener("mouseup", () => { dragging = false; });
strip.addEventListener("mousemove", (e) => {
  if (dragging) seekFromStrip(e);
  else describeUnder(e);
});
window.addEventListener("resize", () => drawStrip());
on("timeline", (tl) => loadFindings(tl));

// --- controls ---

scrubber.addEventListener("input", () => { stop(); seek(Number(scrubber.value)); });
playButton.addEventListener("click", togglePlay);
speedSelect.addEventListener("change", () => { state.speed = Number(speedSelect.value); });
document.getElementById("first").addEventListener("click", () => { stop(); seek(0); });
document.getElementById("last").addEventListener("click", () => { stop(); seek(1e9); });
document.getElementById("prev").addEventListener("click", () => { stop(); seek(state.pos - 1); });
document.getElementById("next").addEventListener("click", () => { stop(); seek(state.pos + 1); });
