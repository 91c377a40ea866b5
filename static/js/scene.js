// The 3D scene (viser, its own port) in an iframe that exists only while the pane is open; it
// follows this tab's row, and only this tab's: the iframe's websocket path carries the tab's id.

import { getJSON, sendJSON } from "./api.js";
import { currentRow, on, state, stats } from "./state.js";

const pane = document.getElementById("scene-pane");
const toggle = document.getElementById("scene-toggle");
const badge = document.getElementById("scene-status");
const note = document.getElementById("scene-note");
const OPEN_KEY = "ledpretext.scene.open";
// Each scene update costs a render (in software on many machines), so the scene follows the
// viewer at a distance: a row is sent once the viewer has drawn its frame and the timeline has
// rested SETTLE_MS (longer than a person takes between two steps), or after MAX_WAIT_MS of
// continuous movement (stepping or playback), and never more than one per MIN_INTERVAL_MS. The
// latest row wins; the ones in between are never sent.
const MIN_INTERVAL_MS = 330;
const SETTLE_MS = 700;
const MAX_WAIT_MS = 1500;
const POLL_MS = 2000;
const TAB = randomId(); // a fresh id per page load: a reloaded tab starts a new scene

let frame = null; // the iframe, while open
let pollTimer = null;
let pending = null;
let pendingSince = 0; // when the oldest unsent move came
let lastMove = 0;
let inFlight = false;
let lastSent = 0;
let flushTimer = null;
let checkedRenderer = false;

stats.scene = { tab: TAB, open: false, sent: 0, client: null };

function randomId() {
  const bytes = crypto.getRandomValues(new Uint8Array(12)); // randomUUID needs a secure origin
  return Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("");
}

export function initScene(config) {
  if (!config.viser_port) {
    badge.textContent = "disabled";
    badge.className = "badge off";
    toggle.hidden = true;
    pane.hidden = false;
    pane.replaceChildren(Object.assign(document.createElement("p"), {
      className: "muted", textContent: "The 3D scene is disabled (no viser port).",
    }));
    return;
  }
  toggle.addEventListener("click", () => setOpen(!frame));
  document.addEventListener("visibilitychange", () => { if (!document.hidden) flush(); });
  // Left open: it opens again once the viewer's first frame is drawn, which it never delays.
  if (localStorage.getItem(OPEN_KEY) === "1") afterFirstFrame(() => { if (!frame) setOpen(true); });
}

function afterFirstFrame(fn) {
  const start = () => requestAnimationFrame(() => setTimeout(fn, 0));
  if (stats.framesShown > 0) start();
  else {
    const wait = setInterval(() => {
      if (stats.framesShown > 0) { clearInterval(wait); start(); }
    }, 50);
  }
}

// The scene on another site than the page: Chromium then renders it in a process of its own
// (site isolation), so its WebGL and React work never block the viewer's main thread; on the
// same site they share one. Loopback has two names for that; the token's cookie is only sent to
// the page's own host, so with a token the scene stays there.
export function sceneHost(hostname, tokenRequired) {
  if (tokenRequired) return hostname;
  if (hostname === "127.0.0.1") return "localhost";
  if (hostname === "localhost") return "127.0.0.1";
  return hostname;
}

function sceneUrl(port) {
  const host = sceneHost(location.hostname, state.config.token_required);
  const ws = location.protocol === "https:" ? "wss:" : "ws:";
  const socket = `${ws}//${host}:${port}/tab/${TAB}`;
  return `${location.protocol}//${host}:${port}/?websocket=${encodeURIComponent(socket)}`;
}

function setOpen(open) {
  localStorage.setItem(OPEN_KEY, open ? "1" : "0");
  toggle.textContent = open ? "Close" : "Open";
  toggle.setAttribute("aria-expanded", String(open));
  toggle.title = open ? "close the 3D scene (its renders stop)" : "open the 3D scene of this tab's row";
  stats.scene.open = open;
  pane.hidden = !open;
  clearInterval(pollTimer);
  if (!open) {
    frame?.remove(); // the viewer disconnects: no renders, no updates
    frame = null;
    pending = null;
    note.hidden = true;
    badge.textContent = "closed";
    badge.className = "badge";
    badge.dataset.clients = "0";
    return;
  }
  if (!checkedRenderer) {
    checkedRenderer = true;
    note.textContent = softwareNote();
  }
  note.hidden = !note.textContent;
  // The row first: the scene starts on it when the new viewer connects.
  const row = currentRow();
  if (row !== null && state.recording) {
    pending = { recording: state.recording, row, tab: TAB };
    pendingSince = lastMove = 0; // due at once: the new viewer starts on it
    flush();
  }
  frame = Object.assign(document.createElement("iframe"), { id: "scene", title: "3D scene (viser)" });
  frame.src = sceneUrl(state.config.viser_port);
  pane.replaceChildren(frame);
  badge.textContent = "connecting…";
  badge.className = "badge";
  poll();
  pollTimer = setInterval(poll, POLL_MS);
}

// WebGL drawn by the CPU (no GPU, blocklisted driver, remote desktop) makes every scene render
// compete with the viewer for the CPU: say so where the scene is.
function softwareNote() {
  const canvas = document.createElement("canvas");
  const gl = canvas.getContext("webgl2") || canvas.getContext("webgl");
  if (!gl) return "This browser has no WebGL: the 3D scene cannot be drawn.";
  const info = gl.getExtension("WEBGL_debug_renderer_info");
  const renderer = String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
  gl.getExtension("WEBGL_lose_context")?.loseContext();
  const match = renderer.match(/SwiftShader|llvmpipe|softpipe|Software/i);
  if (!match) return "";
  return `WebGL is rendered in software here (${match[0]}): the 3D scene takes CPU from the viewer. ` +
    "It follows the viewer once the timeline rests (every 1.5 s while stepping or playing); close it while you scrub, or turn on the browser's hardware acceleration.";
}

async function poll() {
  if (!frame) return;
  try {
    const scene = await getJSON("scene", { tab: TAB });
    if (!frame) return;
    const mine = scene.client !== null && scene.client !== undefined;
    stats.scene.client = mine ? scene.client : null;
    badge.textContent = mine ? `connected · viewer ${scene.client}` : "connecting…";
    badge.className = `badge ${mine ? "ok" : ""}`;
    badge.title = `${scene.clients} viewer${scene.clients === 1 ? "" : "s"} connected to the scene server`;
    badge.dataset.clients = String(scene.clients);
    badge.dataset.client = mine ? String(scene.client) : "";
  } catch (_) {
    badge.textContent = "unreachable";
    badge.className = "badge off";
  }
}

async function flush() {
  clearTimeout(flushTimer);
  if (inFlight || !pending || document.hidden) return;
  const now = performance.now();
  const due = Math.max(lastSent + MIN_INTERVAL_MS, Math.min(lastMove + SETTLE_MS, pendingSince + MAX_WAIT_MS));
  const drawing = stats.requested !== stats.shownRequest; // the viewer's own frame goes first
  if (due > now || drawing) {
    flushTimer = setTimeout(flush, drawing ? 30 : due - now);
    return;
  }
  const body = pending;
  pending = null;
  inFlight = true;
  lastSent = performance.now();
  try {
    await sendJSON("PUT", "scene", body);
    stats.scene.sent += 1;
  } catch (_) {
    /* the scene is optional: the viewer keeps working */
  } finally {
    inFlight = false;
    if (pending) flush();
  }
}

on("moved", (row) => {
  if (!frame || row === null) return;
  lastMove = performance.now();
  if (!pending) pendingSince = lastMove;
  pending = { recording: state.recording, row, tab: TAB };
  flush();
});
