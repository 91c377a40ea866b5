// The frame view: the server-rendered frame + overlays on a canvas, hover inspection of the raw
// maps (P, P_n, Psi, LED values of the cell under the cursor) and the frame's facts.

import { getBitmap, getJSON } from "./api.js";
import { html, setHTML } from "./html.js";
import { currentRow, emit, fmt, frameParams, on, setStatus, state, stats } from "./state.js";

const canvas = document.getElementById("frame");
const ctx = canvas.getContext("2d");
const hoverCanvas = document.getElementById("hover-canvas");
const hctx = hoverCanvas.getContext("2d");
const errorBox = document.getElementById("frame-error");
const hoverList = document.getElementById("hover");
const infoList = document.getElementById("frameinfo");

let requestSeq = 0;
let shownSeq = 0;
let mapsTimer = null;
let lastHover = null;

export function fetchFrame(row, signal) {
  return getBitmap("frame", frameParams(row), signal);
}

// Draw a decoded frame (from the loader or the player) and mark which row it is.
export function drawFrame(bitmap, row) {
  if (canvas.width !== bitmap.width || canvas.height !== bitmap.height) {
    canvas.width = bitmap.width;
    canvas.height = bitmap.height;
    hoverCanvas.width = bitmap.width;
    hoverCanvas.height = bitmap.height;
    const wrap = document.getElementById("frame-wrap");
    wrap.style.aspectRatio = `${bitmap.width} / ${bitmap.height}`;
  }
  ctx.drawImage(bitmap, 0, 0);
  bitmap.close?.();
  canvas.dataset.row = String(row);
  stats.framesShown += 1;
  stats.lastRow = row;
  errorBox.hidden = true;
}

export function showError(message) {
  errorBox.textContent = message;
  errorBox.hidden = false;
  setStatus(message, true);
}

// Load and show one row (the latest request wins when requests overlap).
export async function showRow(row) {
  if (row === null || row === undefined) return;
  const seq = ++requestSeq;
  stats.requested = seq;
  try {
    const { bitmap, cache } = await fetchFrame(row);
    if (seq < shownSeq) return bitmap.close?.();
    shownSeq = seq;
    drawFrame(bitmap, row);
    stats.shownRequest = seq; // tests wait for the latest request's frame
    canvas.dataset.cache = cache || "";
    setStatus(`row ${row}${cache && cache !== "none" ? ` · maps ${cache === "hit" ? "cached" : "computed"}` : ""}`);
  } catch (err) {
    if (seq >= shownSeq) showError(err.message);
  }
  if (!state.playing) {
    loadInfo(row);
    scheduleMaps(row);
  }
}

async function loadInfo(row) {
  try {
    const info = await getJSON("frame_info", { recording: state.recording, row });
    if (currentRow() !== row) return;
    renderInfo(info);
  } catch (err) {
    setHTML(infoList, html`<dt>error</dt><dd title="${err.message}">${err.message}</dd>`);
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
  state.maps = null;
  if (!state.checkpoint) {
    renderHover(null);
    return;
  }
  mapsTimer = setTimeout(async () => {
    try {
      const maps = await getJSON("maps", { recording: state.recording, row, checkpoint: state.checkpoint });
      if (currentRow() !== row) return;
      state.maps = maps;
      hoverCanvas.dataset.mapsRow = String(row);
      loadInfo(row);
      if (lastHover) renderHover(lastHover);
      emit("maps", maps);
    } catch (err) {
      setHTML(hoverList, html`<dt>maps</dt><dd title="${err.message}">${err.message}</dd>`);
    }
  }, 120);
}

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

on("row", (row) => showRow(row));
on("view", () => showRow(currentRow()));
