// Runs comparison: Table I over chosen evaluations (replicas grouped) with its point plot; two
// checkpoints on the same frame with the difference of their P maps and the frames where B is
// worse than A; a slider through a run's epoch checkpoints on one frame.

import { ApiError, getJSON, query } from "./api.js";
import { lineChart } from "./charts.js";
import { appendHTML, html, joinHtml, setHTML } from "./html.js";
import { emit, fmt, on, state } from "./state.js";

const evalList = document.getElementById("cmp-evals");
const tableBody = document.querySelector("#cmp-table tbody");
const tableNote = document.getElementById("cmp-table-note");
const plot = document.getElementById("cmp-plot");
const pick = {
  recording: document.getElementById("cmp-recording"),
  a: document.getElementById("cmp-a"),
  b: document.getElementById("cmp-b"),
  row: document.getElementById("cmp-row"),
  by: document.getElementById("cmp-by"),
};
const evo = {
  run: document.getElementById("evo-run"),
  recording: document.getElementById("evo-recording"),
  row: document.getElementById("evo-row"),
  layers: document.getElementById("evo-layers"),
  slider: document.getElementById("evo-slider"),
  label: document.getElementById("evo-label"),
  img: document.getElementById("evo-img"),
  metrics: document.getElementById("evo-metrics"),
  steps: [],
};
const chosen = new Set(); // evaluation ids in Table I
let seeded = false;
let tableSeq = 0;

function option(value, text) {
  const el = document.createElement("option");
  el.value = value;
  el.textContent = text;
  return el;
}

// An image from the API into <img>, with the server's message in its caption when refused.
async function loadImage(img, path, params) {
  const caption = img.closest("figure")?.querySelector("figcaption");
  const base = caption?.dataset.base ?? caption?.textContent ?? "";
  if (caption && caption.dataset.base === undefined) caption.dataset.base = base;
  const seq = (Number(img.dataset.seq) || 0) + 1;
  img.dataset.seq = String(seq);
  try {
    const response = await fetch(`/api/${path}${query(params)}`, { credentials: "same-origin" });
    if (!response.ok) {
      const body = await response.json().catch(() => ({}));
      throw new ApiError(response.status, body.detail || response.statusText);
    }
    const url = URL.createObjectURL(await response.blob());
    if (img.dataset.seq !== String(seq)) return URL.revokeObjectURL(url);
    if (img.src.startsWith("blob:")) URL.revokeObjectURL(img.src);
    img.src = url;
    img.dataset.loaded = JSON.stringify(params);
    img.classList.remove("failed");
    if (caption) caption.textContent = caption.dataset.base;
  } catch (err) {
    img.classList.add("failed");
    img.removeAttribute("src");
    if (caption) caption.textContent = `${caption.dataset.base}: ${err.message}`;
  }
}

// --- Table I ---

function fillEvals() {
  evalList.replaceChildren();
  if (!state.evals.length) {
    setHTML(evalList, html`<span class="muted">no evaluations below the runs folder yet: evaluate a checkpoint first</span>`);
  }
  if (!seeded && state.evals.length) {
    state.evals.slice(0, 8).forEach((e) => chosen.add(e.id));
    seeded = true;
  }
  for (const ev of state.evals) {
    const label = document.createElement("label");
    const box = document.createElement("input");
    box.type = "checkbox";
    box.value = ev.id;
    box.checked = chosen.has(ev.id);
    box.addEventListener("change", () => {
      if (box.checked) chosen.add(ev.id);
      else chosen.delete(ev.id);
      refreshTable();
    });
    const s = ev.summary;
    label.append(box, ` ${ev.id} `);
    const small = document.createElement("small");
    small.className = "muted";
    small.textContent = `${s.loss ?? ""} · epoch ${fmt(s.epoch, 0)} · ${ev.split} · ${fmt(s.n_visible, 0)} visible`;
    label.append(small);
    evalList.append(label);
  }
}

// Chosen evaluations that exist (one chosen from a job may wait for the lists to refresh).
function chosenIds() {
  return state.evals.filter((e) => chosen.has(e.id)).map((e) => e.id);
}

async function refreshTable() {
  const ids = chosenIds();
  const seq = ++tableSeq;
  if (!ids.length) {
    tableBody.replaceChildren();
    tableNote.textContent = "Choose evaluations above.";
    plot.hidden = true;
    document.getElementById("cmp-table").dataset.evals = "";
    return;
  }
  let table;
  try {
    table = await getJSON("compare/table", { eval: ids });
  } catch (err) {
    tableNote.textContent = err.message;
    return;
  }
  if (seq !== tableSeq) return;
  tableBody.replaceChildren();
  table.rows.forEach((r, k) => {
    const tr = document.createElement("tr");
    tr.dataset.model = r.model;
    setHTML(tr, html`<td class="num">${k + 1}</td><td>${r.model}</td><td class="num">${r.replicas}</td>
      <td class="num" data-col="E_uv">${fmt(r.E_uv)}</td><td>[${fmt(r.E_uv_lo)}, ${fmt(r.E_uv_hi)}]</td>
      <td class="num" data-col="E_psi">${fmt(r.E_psi)}</td><td>[${fmt(r.E_psi_lo)}, ${fmt(r.E_psi_hi)}]</td>
      <td class="mono">${r.E_uv_replicas}; ${r.E_psi_replicas}</td><td class="num">${r.n_visible}</td>
      <td class="mono small">${joinHtml(r.members, html`<br>`)}</td>`);
    tableBody.append(tr);
  });
  document.getElementById("cmp-table").dataset.evals = ids.join(",");
  tableNote.textContent = `${ids.length} evaluation${ids.length > 1 ? "s" : ""} in ${table.rows.length} row${table.rows.length > 1 ? "s" : ""}.`;
  drawPointPlot(table.rows, ids);
}

// The paper's point plot of Table I, drawn here: per row its median E_uv and E_psi with the 95% CI
// as an error bar, titled with the splits the evaluations are of.
function drawPointPlot(rows, ids) {
  const splits = [...new Set(state.evals.filter((e) => ids.includes(e.id)).map((e) => e.split))];
  plot.querySelector("h4").textContent = `Median errors on visible samples of split${splits.length > 1 ? "s" : ""} ${splits.join(", ")} (95% CI)`;
  plot.hidden = false;
  const ticks = (u, values) => values.map((v) => (Number.isInteger(v) && v >= 1 && v <= rows.length ? String(v) : ""));
  for (const [id, column, unit, colour] of [["cmp-plot-uv", "E_uv", "px", "#4ea3f0"], ["cmp-plot-psi", "E_psi", "deg", "#f0954e"]]) {
    const points = rows.map((r, k) => [k + 1, r[column]]);
    lineChart(document.getElementById(id), [{
      name: `median ${column} [${unit}]`, colour, kind: "whiskers", pick: true, points,
      lo: rows.map((r) => r[`${column}_lo`]), hi: rows.map((r) => r[`${column}_hi`]),
    }], {
      xLabel: "row of Table I", yLabel: `median ${column} [${unit}]`, xMin: 0.5, xMax: rows.length + 0.5, height: 200, xValues: ticks,
      describe: (hit) => {
        const r = rows[hit.index];
        return `${hit.index + 1}. ${r.model}: ${fmt(r[column])} ${unit} [${fmt(r[`${column}_lo`])}, ${fmt(r[`${column}_hi`])}]`;
      },
    });
  }
}

// --- two checkpoints, one frame ---

function fitting(recordingId) {
  const rec = state.recordings.find((r) => r.id === recordingId);
  const leds = JSON.stringify(rec?.led_names || []);
  return state.checkpoints.filter((c) => JSON.stringify(c.led_names) === leds);
}

// A and B: what the user picked, else (until they pick) the best checkpoints of the two first
// runs, evaluated ones first, so that the ranking below has evaluations to compare.
function defaultPair(fits) {
  const rank = (c) => (c.name === "best.safetensors" ? 0 : 2) + (c.evals.length ? 0 : 1);
  const sorted = [...fits].sort((x, y) => rank(x) - rank(y));
  const a = sorted[0];
  const b = sorted.find((c) => c.run !== a?.run) || sorted.find((c) => c.id !== a?.id) || a;
  return [a?.id ?? "", b?.id ?? ""];
}

// Fill the pickers; returns whether A or B changed.
function fillPair() {
  const before = { a: pick.a.value, b: pick.b.value };
  const keep = { recording: pick.recording.value, a: pick.a.value, b: pick.b.value };
  pick.recording.replaceChildren();
  for (const r of state.recordings) pick.recording.append(option(r.id, r.id));
  if (state.recordings.some((r) => r.id === keep.recording)) pick.recording.value = keep.recording;
  const fits = fitting(pick.recording.value);
  const [autoA, autoB] = defaultPair(fits);
  for (const [key, select, auto] of [["a", pick.a, autoA], ["b", pick.b, autoB]]) {
    select.replaceChildren();
    for (const c of fits) select.append(option(c.id, `${c.id} · epoch ${c.epoch}`));
    const mine = select.dataset.user && fits.some((c) => c.id === keep[key]);
    select.value = mine ? keep[key] : auto;
  }
  return pick.a.value !== before.a || pick.b.value !== before.b;
}

function showPair() {
  const recording = pick.recording.value;
  const row = Number(pick.row.value) || 0;
  if (!recording || !pick.a.value || !pick.b.value) return;
  const frame = { recording, row, overlays: "p,gt,pred", opacity: 0.55, width: 640 };
  loadImage(document.getElementById("cmp-img-a"), "frame", { ...frame, checkpoint: pick.a.value });
  loadImage(document.getElementById("cmp-img-b"), "frame", { ...frame, checkpoint: pick.b.value });
  loadImage(document.getElementById("cmp-img-diff"), "compare/pdiff", { recording, row, a: pick.a.value, b: pick.b.value, width: 640 });
}

async function refreshRanking() {
  const body = document.querySelector("#cmp-ranking tbody");
  const missing = document.getElementById("cmp-ranking-missing");
  const note = document.getElementById("cmp-ranking-note");
  body.replaceChildren();
  const params = { recording: pick.recording.value, a: pick.a.value, b: pick.b.value, by: pick.by.value };
  if (!params.recording || !params.a || !params.b) return;
  let ranking;
  try {
    ranking = await getJSON("compare/frames", params);
  } catch (err) {
    missing.hidden = false;
    missing.replaceChildren();
    missing.append(err.message, " ");
    for (const [name, id] of [["A", params.a], ["B", params.b]]) {
      if (!err.message.includes(`(${id})`)) continue; // only the one without an evaluation
      const button = document.createElement("button");
      button.className = "btn small";
      button.textContent = `Evaluate ${name} on ${params.recording}…`;
      button.addEventListener("click", () => emit("evaluate", { checkpoint: id, recordings: [params.recording], split: "all" }));
      missing.append(button, " ");
    }
    note.textContent = "";
    return;
  }
  missing.hidden = true;
  note.textContent = `${ranking.worse} of ${ranking.compared} visible frames (from ${ranking.a_eval} and ${ranking.b_eval}); click a row to view it.`;
  const unit = params.by === "E_uv" ? "px" : "°";
  for (const r of ranking.rows) {
    const tr = document.createElement("tr");
    tr.dataset.row = String(r.row);
    const a = params.by === "E_uv" ? r.E_uv_a : r.E_psi_a;
    const b = params.by === "E_uv" ? r.E_uv_b : r.E_psi_b;
    setHTML(tr, html`<td class="num">${r.row}</td><td class="num">${fmt(r.t_s, 1)}</td><td>${r.camera}</td>
      <td class="num">${fmt(a)} ${unit}</td><td class="num">${fmt(b)} ${unit}</td><td class="num bad">+${fmt(r.delta)}</td>`);
    tr.addEventListener("click", () => {
      pick.row.value = String(r.row);
      showPair();
    });
    body.append(tr);
  }
  if (ranking.rows.length && !pick.row.dataset.touched) {
    pick.row.value = String(ranking.rows[0].row);
    showPair();
  }
}

// --- checkpoint evolution ---

function fillRuns() {
  const keep = evo.run.value;
  const runs = [...new Set(state.checkpoints.filter((c) => /^epoch_\d+\.safetensors$/.test(c.name)).map((c) => c.run))];
  evo.run.replaceChildren();
  for (const run of runs) evo.run.append(option(run, run));
  if (runs.includes(keep)) evo.run.value = keep;
  const keepRec = evo.recording.value;
  evo.recording.replaceChildren();
  for (const r of state.recordings) evo.recording.append(option(r.id, r.id));
  if (state.recordings.some((r) => r.id === keepRec)) evo.recording.value = keepRec;
}

async function loadEvolution() {
  if (!evo.run.value) {
    evo.label.textContent = "no run with epoch checkpoints yet";
    return;
  }
  const result = await getJSON("compare/evolution", { run: evo.run.value });
  evo.steps = result.checkpoints;
  evo.slider.max = String(Math.max(0, evo.steps.length - 1));
  evo.slider.value = evo.slider.max;
  showEpoch();
}

function showEpoch() {
  const step = evo.steps[Number(evo.slider.value)];
  if (!step) return;
  const m = step.metrics;
  evo.label.textContent = `epoch ${step.epoch} (${Number(evo.slider.value) + 1} of ${evo.steps.length})`;
  evo.metrics.replaceChildren();
  for (const [k, label] of [["train_loss", "train loss"], ["val_loss", "val loss"], ["val_loss_calibrated", "val loss, calibrated"], ["val_E_uv_px640", "val E_uv [px]"], ["val_E_psi_deg", "val E_psi [deg]"]]) {
    if (!(k in m)) continue;
    appendHTML(evo.metrics, html`<dt>${label}</dt><dd>${fmt(m[k], k.endsWith("loss") ? 4 : 1)}</dd>`);
  }
  loadImage(evo.img, "frame", {
    recording: evo.recording.value,
    row: Number(evo.row.value) || 0,
    checkpoint: step.checkpoint,
    overlays: evo.layers.value,
    opacity: 0.6,
    width: 640,
  });
}

// --- wiring ---

// Returns whether the pair of checkpoints changed.
function refreshAll() {
  fillEvals();
  const changed = fillPair();
  fillRuns();
  return changed;
}

pick.recording.addEventListener("change", () => {
  fillPair();
  showPair();
  refreshRanking();
});
for (const select of [pick.a, pick.b]) select.addEventListener("change", () => { select.dataset.user = "1"; showPair(); refreshRanking(); });
pick.by.addEventListener("change", refreshRanking);
pick.row.addEventListener("change", () => { pick.row.dataset.touched = "1"; showPair(); });
document.getElementById("cmp-prev").addEventListener("click", () => { pick.row.value = String(Math.max(0, Number(pick.row.value) - 1)); pick.row.dataset.touched = "1"; showPair(); });
document.getElementById("cmp-next").addEventListener("click", () => { pick.row.value = String(Number(pick.row.value) + 1); pick.row.dataset.touched = "1"; showPair(); });
evo.run.addEventListener("change", () => loadEvolution().catch(() => {}));
for (const el of [evo.recording, evo.row, evo.layers]) el.addEventListener("change", showEpoch);
evo.slider.addEventListener("input", showEpoch);

let opened = false;
on("tab", (name) => {
  if (name !== "compare") return;
  const changed = refreshAll();
  refreshTable();
  if (!opened || changed) {
    showPair();
    refreshRanking();
  }
  if (!opened) loadEvolution().catch(() => {});
  opened = true;
});
on("catalog", () => {
  const changed = refreshAll();
  if (!opened) return;
  refreshTable();
  if (changed) {
    showPair();
    refreshRanking();
  }
});
on("compare-eval", (id) => {
  if (id) chosen.add(id);
  emit("catalog-refresh"); // the evaluation may be newer than the lists
  emit("select-tab", "compare");
});
