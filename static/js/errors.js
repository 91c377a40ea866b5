// The per-sample error browser: server-side filtering, sorting and paging of an evaluation's
// table, a thumbnail per row, per-sample tags (good / bad / review and a note, stored on the
// server) with a filter and an exclusion-list export; clicking a row opens that frame in the
// viewer. The filters live in the URL hash (state.setFilters; main.js writes and reads it).

import { getJSON, query, sendJSON } from "./api.js";
import { html, setHTML, sitePath } from "./html.js";
import { emit, fmt, on, setFilters, setStatus, state } from "./state.js";

const evalSelect = document.getElementById("eval");
const recordingFilter = document.getElementById("f-recording");
const visibleOnly = document.getElementById("f-visible");
const table = document.getElementById("samples");
const head = table.querySelector("thead");
const body = table.querySelector("tbody");
const label = document.getElementById("pg-label");
const sizeSelect = document.getElementById("pg-size");
const tagFilter = document.getElementById("f-tag");
const exportResult = document.getElementById("tag-export-result");
const TAGS = ["good", "bad", "review"];
const THUMB_WIDTH = 96; // px: the frame endpoint's smallest widths are cheap to decode and send

const view = { eval: null, sort: "E_uv", desc: true, offset: 0, total: 0, leds: [] };
let seq = 0;
let debounce = null;

const BASE_COLUMNS = [
  ["recording_name", "Recording", null, false],
  ["row", "Row", "row", true],
  ["t_s", "t [s]", "t_s", true],
  ["camera", "Camera", null, false],
  ["visible", "In view", null, false],
  ["depth", "Distance [m]", "depth", true],
  ["E_uv", "E_uv [px]", "E_uv", true],
  ["E_psi", "E_psi [deg]", "E_psi", true],
  ["led_err", "LED err (max)", "led_err", true],
];

function columns() {
  return [...BASE_COLUMNS, ...view.leds.map((k) => [`led_err_${k}`, `err ${k}`, `led_err_${k}`, true]),
    ["tag", "Tag", null, false], ["note", "Note", null, false]];
}

export function setEvals(evals) {
  setHTML(evalSelect, evals.length
    ? html`${evals.map((e) => html`<option value="${e.id}">${e.id} (${e.rows} rows)</option>`)}`
    : html`<option value="">no evaluations under the runs folder</option>`);
  // Keep the evaluation shown when the list is refreshed (a job added one).
  const keep = evals.find((e) => e.id === view.eval);
  if (evals.length) selectEval(keep ? keep.id : evals[0].id);
}

export function selectEval(id) {
  view.eval = id;
  evalSelect.value = id;
  fillRecordings();
  view.offset = 0;
  refresh();
}

function fillRecordings() {
  const ev = state.evals.find((e) => e.id === view.eval);
  const options = (ev?.recordings || []).map((r) => html`<option value="${r}">${r}</option>`);
  setHTML(recordingFilter, html`<option value="">all</option>${options}`);
}

function ranges() {
  const out = [];
  document.querySelectorAll(".filters .range").forEach((el) => {
    const lo = el.querySelector('[data-bound="lo"]').value;
    const hi = el.querySelector('[data-bound="hi"]').value;
    if (lo !== "" || hi !== "") out.push(`${el.dataset.col}:${lo}:${hi}`);
  });
  return out;
}

export async function refresh() {
  if (!view.eval) return;
  const mine = ++seq;
  try {
    const page = await getJSON("samples", {
      eval: view.eval,
      sort: view.sort,
      desc: view.desc,
      offset: view.offset,
      limit: Number(sizeSelect.value),
      visible_only: visibleOnly.checked,
      recording: recordingFilter.value || undefined,
      range: ranges(),
      tag: tagFilter.value,
    });
    if (mine !== seq) return;
    view.total = page.total;
    view.leds = page.led_names;
    render(page);
  } catch (err) {
    setStatus(err.message, true);
  }
}

// The recording's cell: a lazily loaded small frame (ground truth only: no network runs for a
// thumbnail) beside the recording's name.
function frameCell(r) {
  if (!r.recording) return html`<td class="frame-cell"><span class="thumb na">—</span>${r.recording_name}</td>`;
  const src = `/api/frame${query({ recording: r.recording, row: r.row, overlays: "gt", width: THUMB_WIDTH })}`;
  return html`<td class="frame-cell"><img class="thumb" loading="lazy" decoding="async" alt="" width="${THUMB_WIDTH}" src="${src}">${r.recording_name}</td>`;
}

function tagCell(r) {
  if (!r.recording) return html`<td class="na">—</td><td></td>`;
  const options = TAGS.map((t) => html`<option value="${t}"${t === r.tag ? html` selected` : ""}>${t}</option>`);
  return html`<td><select data-tag class="tag-${r.tag || "none"}" title="tag this sample"><option value="">—</option>${options}</select></td>
    <td><input type="text" data-note maxlength="500" placeholder="note" value="${r.note}" title="a note on this sample (Enter saves)"></td>`;
}

function cell(key, value) {
  if (key === "visible") return html`<td>${value ? "yes" : "no"}</td>`;
  if (typeof value === "string") return html`<td>${value}</td>`;
  if (value === null || value === undefined) return html`<td class="num na">—</td>`;
  const digits = key === "row" ? 0 : key.startsWith("led_err") || key === "depth" ? 3 : key === "t_s" ? 2 : 1;
  const bad = (key === "E_uv" && value > 50) || (key === "E_psi" && value > 45) || (key.startsWith("led_err") && value > 0.5);
  return html`<td class="num${bad ? " bad" : ""}">${fmt(value, digits)}</td>`;
}

function render(page) {
  const cols = columns();
  const titles = cols.map(([key, title, sortKey, numeric]) => {
    const sorted = sortKey && sortKey === view.sort;
    const cls = [numeric ? "num" : "", sorted ? "sorted" : "", sorted && view.desc ? "desc" : ""].join(" ");
    return html`<th class="${cls}" data-sort="${sortKey || ""}" title="${sortKey ? "sort" : ""}">${title}</th>`;
  });
  setHTML(head, html`<tr>${titles}</tr>`);
  const rows = page.rows.map((r, n) => {
    const values = cols.filter(([key]) => !["recording_name", "tag", "note"].includes(key))
      .map(([key]) => cell(key, key.startsWith("led_err_") ? r.led_errs[key.slice(8)] : r[key]));
    return html`<tr data-index="${n}" data-row="${r.row}" data-recording="${r.recording || ""}" data-camera="${r.camera}" data-peer="${r.peer}" data-tag="${r.tag || ""}">${frameCell(r)}${values}${tagCell(r)}</tr>`;
  });
  setHTML(body, html`${rows}`);
  const size = Number(sizeSelect.value);
  const pages = Math.max(1, Math.ceil(page.total / size));
  const current = Math.floor(view.offset / size) + 1;
  label.textContent = `page ${current}/${pages} · ${page.total.toLocaleString()} of ${page.total_unfiltered.toLocaleString()} rows`;
  table.dataset.total = String(page.total);
  table.dataset.sort = `${view.sort}:${view.desc ? "desc" : "asc"}`;
}

head.addEventListener("click", (event) => {
  const th = event.target.closest("th");
  if (!th || !th.dataset.sort) return;
  if (view.sort === th.dataset.sort) view.desc = !view.desc;
  else {
    view.sort = th.dataset.sort;
    view.desc = ["E_uv", "E_psi", "led_err"].includes(view.sort) || view.sort.startsWith("led_err_");
  }
  view.offset = 0;
  setFilters(currentFilters());
  refresh();
});

body.addEventListener("click", (event) => {
  const tr = event.target.closest("tr");
  if (!tr || event.target.closest("select, input")) return; // tagging, not opening
  const ev = state.evals.find((e) => e.id === view.eval);
  if (!tr.dataset.recording) {
    setStatus("this sample's recording is not in the data folder", true);
    return;
  }
  emit("open", {
    recording: tr.dataset.recording,
    row: Number(tr.dataset.row),
    camera: tr.dataset.camera,
    peer: tr.dataset.peer,
    checkpoint: ev?.checkpoint || state.checkpoint,
  });
});

// --- tags ---

async function saveTag(tr) {
  const select = tr.querySelector("select[data-tag]");
  const note = tr.querySelector("input[data-note]");
  try {
    const saved = await sendJSON("PUT", "tags", {
      recording: tr.dataset.recording, row: Number(tr.dataset.row), tag: select.value || null, note: note.value,
    });
    tr.dataset.tag = saved.tag || "";
    select.className = `tag-${saved.tag || "none"}`;
    setStatus(`row ${saved.row}: ${saved.tag ? `tagged ${saved.tag}` : "no tag"}${saved.note ? ` · ${saved.note}` : ""}`);
  } catch (err) {
    setStatus(err.message, true);
  }
}

body.addEventListener("change", (event) => {
  const tr = event.target.closest("tr");
  if (tr && event.target.matches("select[data-tag], input[data-note]")) saveTag(tr);
});
body.addEventListener("keydown", (event) => {
  if (event.key === "Enter" && event.target.matches("input[data-note]")) event.target.blur(); // blur fires change
});

async function exportExclusions() {
  const tags = document.getElementById("tag-export-review").checked ? ["bad", "review"] : ["bad"];
  exportResult.replaceChildren();
  try {
    const file = await sendJSON("POST", "tags/exclusions", { tags, recording: recordingFilter.value || null });
    const link = document.createElement("a");
    link.href = sitePath(file.download_url);
    link.textContent = file.name;
    link.download = file.name;
    exportResult.append(`${file.rows} row${file.rows === 1 ? "" : "s"} tagged ${tags.join(" or ")} → runs/${file.id} (`, link,
      "); the Train form offers it for data.exclude");
    exportResult.dataset.file = file.id;
    emit("exclusions"); // the Train form offers the new list
  } catch (err) {
    exportResult.textContent = err.message;
  }
}
document.getElementById("tag-export").addEventListener("click", exportExclusions);

// --- filters, and their place in the URL hash ---

function currentFilters() {
  const out = { eval: view.eval, tag: tagFilter.value === "any" ? "" : tagFilter.value, recording: recordingFilter.value };
  out.visible = visibleOnly.checked ? "" : "0"; // the default (visible only) is left out
  out.sort = view.sort === "E_uv" && view.desc ? "" : `${view.sort}:${view.desc ? "desc" : "asc"}`;
  document.querySelectorAll(".filters .range").forEach((el) => {
    const lo = el.querySelector('[data-bound="lo"]').value;
    const hi = el.querySelector('[data-bound="hi"]').value;
    out[el.dataset.col] = lo !== "" || hi !== "" ? `${lo}:${hi}` : "";
  });
  return out;
}

// Filters from a link: the controls take them, then the table reloads.
function applyFilters(filters) {
  if (filters.eval && filters.eval !== view.eval && state.evals.some((e) => e.id === filters.eval)) {
    view.eval = filters.eval;
    evalSelect.value = filters.eval;
    fillRecordings();
  }
  tagFilter.value = ["tagged", "untagged", ...TAGS].includes(filters.tag) ? filters.tag : "any";
  visibleOnly.checked = filters.visible !== "0";
  recordingFilter.value = [...recordingFilter.options].some((o) => o.value === filters.recording) ? filters.recording : "";
  const [sort, direction] = (filters.sort || "E_uv:desc").split(":");
  view.sort = sort;
  view.desc = direction !== "asc";
  document.querySelectorAll(".filters .range").forEach((el) => {
    const [lo = "", hi = ""] = (filters[el.dataset.col] || "").split(":");
    el.querySelector('[data-bound="lo"]').value = lo;
    el.querySelector('[data-bound="hi"]').value = hi;
  });
  view.offset = 0;
  refresh();
}
on("filters", applyFilters);

function changed() {
  clearTimeout(debounce);
  debounce = setTimeout(() => {
    view.offset = 0;
    setFilters(currentFilters());
    refresh();
  }, 250);
}

document.querySelectorAll(".filters .range input").forEach((el) => el.addEventListener("input", changed));
visibleOnly.addEventListener("change", changed);
recordingFilter.addEventListener("change", changed);
tagFilter.addEventListener("change", changed);
sizeSelect.addEventListener("change", changed);
evalSelect.addEventListener("change", () => {
  selectEval(evalSelect.value);
  setFilters(currentFilters());
});
document.getElementById("f-clear").addEventListener("click", () => {
  document.querySelectorAll(".filters .range input").forEach((el) => { el.value = ""; });
  changed();
});

function go(offset) {
  const size = Number(sizeSelect.value);
  const last = Math.max(0, Math.ceil(view.total / size) - 1) * size;
  view.offset = Math.max(0, Math.min(last, offset));
  refresh();
}
document.getElementById("pg-first").addEventListener("click", () => go(0));
document.getElementById("pg-prev").addEventListener("click", () => go(view.offset - Number(sizeSelect.value)));
document.getElementById("pg-next").addEventListener("click", () => go(view.offset + Number(sizeSelect.value)));
document.getElementById("pg-last").addEventListener("click", () => go(1e12));
