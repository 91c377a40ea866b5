// The audit review page: the findings of the current recording's latest audit by kind and score,
// the frame of the picked finding with the overlays that show it, reviews of one finding or of a
// selection (stored in the server's SQLite store), the exclusion list export, and an audit of the
// recording run as a job (followed here; its findings shown when it ends).

import { getJSON, query, sendJSON } from "./api.js";
import { appendHTML, html, setHTML, sitePath } from "./html.js";
import { emit, fmt, on, setStatus, state, typingIn } from "./state.js";

const $ = (id) => document.getElementById(id);
const panel = $("tab-audit");
const table = $("audit-table");
const body = table.querySelector("tbody");
const kindSelect = $("audit-kind");
const exportKind = $("audit-export-kind");
const minScore = $("audit-min-score");
const verdictSelect = $("audit-verdict");
const frame = $("audit-frame");
const frameNote = $("audit-frame-note");
const detail = $("audit-detail");
const selectAll = $("audit-select-all");
const VERDICT_TEXT = { bad_label: "bad label", fine: "fine", unsure: "unsure" };

const view = {
  recording: null, sort: "score", desc: true, offset: 0, limit: 50, total: 0,
  findings: [], current: -1, selected: new Set(), run: null, kinds: null,
};
window.__dash.audit = view; // the browser tests read it
let seq = 0;

const active = () => panel.classList.contains("active");

async function loadKinds() {
  if (view.kinds) return;
  view.kinds = await getJSON("audit/kinds");
  const options = html`${view.kinds.map((k) => html`<option value="${k.name}" title="${k.title}">${k.name}</option>`)}`;
  appendHTML(kindSelect, options);
  appendHTML(exportKind, options);
}

export async function refresh({ keep = false } = {}) {
  if (!state.recording) return;
  const mine = ++seq;
  if (view.recording !== state.recording) {
    view.recording = state.recording;
    view.offset = 0;
    view.selected.clear();
    keep = false;
  }
  try {
    await loadKinds();
    const page = await getJSON("audit/findings", {
      recording: view.recording,
      kind: kindSelect.value ? [kindSelect.value] : undefined,
      min_score: minScore.value,
      verdict: verdictSelect.value,
      sort: view.sort,
      desc: view.desc,
      offset: view.offset,
      limit: view.limit,
    });
    if (mine !== seq) return;
    const currentId = keep ? view.findings[view.current]?.id : null;
    view.total = page.total;
    view.findings = page.findings;
    view.run = page.run;
    renderRun(page);
    renderRows();
    const again = view.findings.findIndex((f) => f.id === currentId);
    pick(again >= 0 ? again : view.findings.length ? 0 : -1);
    table.dataset.loaded = String(mine);
  } catch (err) {
    setStatus(err.message, true);
  }
}

function renderRun(page) {
  const run = page.run;
  const info = $("audit-run");
  if (!run) {
    info.textContent = `no audit of ${page.recording} yet: run  ledpretext audit <recording> --checkpoint <ckpt>  (findings go to the runs folder's ledpretext.sqlite)`;
    $("audit-kinds").replaceChildren();
    return;
  }
  const offsets = run.clock_offsets
    .map((o) => `${o.camera}→${o.peer} ${o.offset_ms >= 0 ? "+" : ""}${o.offset_ms.toFixed(0)} ms${o.significant ? "" : " (n.s.)"}`)
    .join(", ");
  const models = run.checkpoints.length ? `model ${run.checkpoints.join(", ")}` : "no model audits";
  const clocks = offsets ? ` · LED clock offsets: ${offsets}` : "";
  const notes = run.notes.length
    ? html` · <span title="${run.notes.join("\n")}">${run.notes.length} note${run.notes.length > 1 ? "s" : ""}</span>`
    : "";
  setHTML(info, html`audit #${run.id} of <b>${run.recording}</b> · ${run.finished_at} · ${models}${clocks}${notes}`);
  const chips = Object.entries(page.counts)
    .sort((a, b) => b[1].total - a[1].total)
    .map(([kind, c]) => {
      const title = view.kinds.find((k) => k.name === kind)?.title || kind;
      const on = kindSelect.value === kind ? " on" : "";
      return html`<button class="chip${on}" data-kind="${kind}" title="${title}">${kind} <b>${c.total}</b><span class="muted"> · ${c.unreviewed} open</span></button>`;
    });
  setHTML($("audit-kinds"), html`${chips}`);
}

function verdictBadge(verdict) {
  return verdict ? html`<span class="verdict v-${verdict}">${VERDICT_TEXT[verdict]}</span>` : html`<span class="muted">—</span>`;
}

function renderRows() {
  const rows = view.findings.map((f, i) => {
    const checked = view.selected.has(f.id) ? " checked" : "";
    const why = f.explanation ?? "";
    const cells = [
      html`<td class="check"><input type="checkbox" data-id="${f.id}"${checked}></td>`,
      html`<td><span class="kind">${f.kind}</span></td>`,
      html`<td class="num">${f.row ?? "—"}</td>`,
      html`<td class="num">${fmt(f.t_s, 2)}</td>`,
      html`<td>${f.camera || "—"}${f.peer ? ` → ${f.peer}` : ""}</td>`,
      html`<td>${f.subject || "—"}</td>`,
      html`<td class="num"><span class="score" style="--s:${f.score}">${f.score.toFixed(2)}</span></td>`,
      html`<td class="review">${verdictBadge(f.verdict)}</td>`,
      html`<td class="why" title="${why}">${why}</td>`,
    ];
    return html`<tr data-index="${i}" data-id="${f.id}" class="g-${f.group}">${cells}</tr>`;
  });
  setHTML(body, html`${rows}`);
  const pages = Math.max(1, Math.ceil(view.total / view.limit));
  $("audit-page").textContent = `page ${Math.floor(view.offset / view.limit) + 1}/${pages} · ${view.total.toLocaleString()} findings`;
  table.dataset.total = String(view.total);
  table.querySelectorAll("th[data-sort]").forEach((th) => {
    th.classList.toggle("sorted", th.dataset.sort === view.sort);
    th.classList.toggle("desc", th.dataset.sort === view.sort && view.desc);
  });
  selectAll.checked = view.findings.length > 0 && view.findings.every((f) => view.selected.has(f.id));
  updateSelected();
}

function updateSelected() {
  $("audit-selected").textContent = `${view.selected.size} selected`;
  for (const id of ["audit-mark-bad", "audit-mark-fine", "audit-mark-unsure", "audit-mark-clear"]) $(id).disabled = !view.selected.size;
}

function checkpointFor() {
  const own = view.run?.checkpoints?.find((id) => state.checkpoints.some((c) => c.id === id));
  return own || state.checkpoint || "";
}

function pick(index) {
  view.current = index;
  body.querySelectorAll("tr").forEach((tr) => tr.classList.toggle("current", Number(tr.dataset.index) === index));
  const f = view.findings[index];
  for (const id of ["audit-one-bad", "audit-one-fine", "audit-one-unsure"]) $(id).disabled = !f;
  $("audit-open").disabled = !f || f.open_row === null;
  if (!f) {
    frame.hidden = true;
    frameNote.textContent = view.run ? "no findings match the filters" : "";
    detail.textContent = "";
    return;
  }
  body.querySelector(`tr[data-index="${index}"]`)?.scrollIntoView({ block: "nearest" });
  const kind = view.kinds.find((k) => k.name === f.kind);
  const review = f.verdict ? `${VERDICT_TEXT[f.verdict]} at ${f.reviewed_at ?? ""}` : "none";
  setHTML(detail, html`<b>${f.kind}</b> · score ${f.score.toFixed(2)} (${kind?.score || ""}) · review: ${review}<br>${f.explanation ?? ""}`);
  if (f.open_row === null) {
    frame.hidden = true;
    frameNote.textContent = "this finding is about a whole stream: no frame to show";
    return;
  }
  const checkpoint = checkpointFor();
  const overlays = f.overlays.filter((o) => checkpoint || o === "gt");
  const src = `/api/frame${query({ recording: view.recording, row: f.open_row, checkpoint: checkpoint || undefined, overlays: overlays.join(","), led: f.led || undefined, opacity: 0.55, width: 640 })}`;
  frameNote.textContent = `row ${f.open_row}${f.row === null ? " (an example)" : ""} · overlays ${overlays.join(", ")}${f.led ? ` (LED ${f.led})` : ""}`;
  frame.hidden = false;
  frame.dataset.findingId = String(f.id);
  frame.src = src;
}

async function mark(ids, verdict) {
  if (!ids.length) return;
  try {
    const result = await sendJSON("POST", "audit/reviews", { ids, verdict });
    setStatus(`${result.updated} finding${result.updated > 1 ? "s" : ""} marked ${verdict ? VERDICT_TEXT[verdict] : "unreviewed"}`);
  } catch (err) {
    setStatus(err.message, true);
    return;
  }
  for (const f of view.findings) if (ids.includes(f.id)) f.verdict = verdict;
}

async function markCurrent(verdict) {
  const f = view.findings[view.current];
  if (!f) return;
  await mark([f.id], verdict);
  const next = Math.min(view.current + 1, view.findings.length - 1);
  renderRows();
  pick(next);
  refreshCounts();
}

async function markSelected(verdict) {
  await mark([...view.selected], verdict);
  view.selected.clear();
  await refresh({ keep: true });
}

// Counts and the run line follow reviews without reloading the page of findings.
async function refreshCounts() {
  const mine = seq;
  const page = await getJSON("audit/findings", { recording: view.recording, limit: 1 });
  if (mine === seq) renderRun({ ...page, run: page.run });
}

async function exportList() {
  const mode = document.querySelector('input[name="audit-export-mode"]:checked').value;
  const out = $("audit-export-result");
  try {
    const result = await sendJSON("POST", "audit/exclusions", {
      recording: view.recording,
      mode,
      min_score: Number($("audit-export-score").value || 0.5),
      kinds: exportKind.value ? [exportKind.value] : [],
      include_unsure: $("audit-export-unsure").checked,
    });
    const counts = `${result.rows} rows: ${result.frames} whole frames, ${result.led_labels} LED labels (${result.rule ?? ""})`;
    const link = html`<a id="audit-export-link" href="${sitePath(result.download_url)}" download>download</a>`;
    setHTML(out, html`wrote <span class="mono">RUNS/${result.id}</span>: ${counts} · ${link}<br>train with <span class="mono">ledpretext train --exclude RUNS/${result.id} …</span>`);
    out.dataset.rows = String(result.rows);
    out.dataset.id = result.id;
    emit("exclusions"); // the Train form offers the new list
  } catch (err) {
    out.textContent = err.message;
    setStatus(err.message, true);
  }
}

body.addEventListener("click", (event) => {
  const box = event.target.closest('input[type="checkbox"]');
  if (box) {
    const id = Number(box.dataset.id);
    if (box.checked) view.selected.add(id);
    else view.selected.delete(id);
    updateSelected();
    return;
  }
  const tr = event.target.closest("tr");
  if (tr) pick(Number(tr.dataset.index));
});
selectAll.addEventListener("change", () => {
  for (const f of view.findings) {
    if (selectAll.checked) view.selected.add(f.id);
    else view.selected.delete(f.id);
  }
  renderRows();
  pick(view.current);
});
table.querySelector("thead").addEventListener("click", (event) => {
  const th = event.target.closest("th[data-sort]");
  if (!th) return;
  if (view.sort === th.dataset.sort) view.desc = !view.desc;
  else {
    view.sort = th.dataset.sort;
    view.desc = view.sort === "score";
  }
  view.offset = 0;
  refresh();
});
$("audit-kinds").addEventListener("click", (event) => {
  const chip = event.target.closest(".chip");
  if (!chip) return;
  kindSelect.value = kindSelect.value === chip.dataset.kind ? "" : chip.dataset.kind;
  view.offset = 0;
  refresh();
});
for (const control of [kindSelect, verdictSelect]) control.addEventListener("change", () => { view.offset = 0; refresh(); });
let debounce = null;
minScore.addEventListener("input", () => {
  clearTimeout(debounce);
  debounce = setTimeout(() => { view.offset = 0; refresh(); }, 250);
});
$("audit-prev").addEventListener("click", () => { view.offset = Math.max(0, view.offset - view.limit); refresh(); });
$("audit-next").addEventListener("click", () => {
  if (view.offset + view.limit < view.total) { view.offset += view.limit; refresh(); }
});
$("audit-mark-bad").addEventListener("click", () => markSelected("bad_label"));
$("audit-mark-fine").addEventListener("click", () => markSelected("fine"));
$("audit-mark-unsure").addEventListener("click", () => markSelected("unsure"));
$("audit-mark-clear").addEventListener("click", () => markSelected(null));
$("audit-one-bad").addEventListener("click", () => markCurrent("bad_label"));
$("audit-one-fine").addEventListener("click", () => markCurrent("fine"));
$("audit-one-unsure").addEventListener("click", () => markCurrent("unsure"));
$("audit-export-go").addEventListener("click", exportList);
$("audit-open").addEventListener("click", () => {
  const f = view.findings[view.current];
  if (!f || f.open_row === null) return;
  emit("open", {
    recording: view.recording, row: f.open_row, camera: f.camera || undefined, peer: f.peer || undefined,
    checkpoint: checkpointFor(), overlays: f.overlays, led: f.led,
  });
});
frame.addEventListener("load", () => { frame.dataset.shown = frame.dataset.findingId; });
frame.addEventListener("error", () => { frameNote.textContent = "the frame could not be shown (see the status line)"; });

document.addEventListener("keydown", (event) => {
  if (!active() || typingIn(event.target)) return;  // a ticked checkbox keeps the keys working
  const actions = {
    j: () => pick(Math.min(view.current + 1, view.findings.length - 1)),
    ArrowDown: () => pick(Math.min(view.current + 1, view.findings.length - 1)),
    k: () => pick(Math.max(view.current - 1, 0)),
    ArrowUp: () => pick(Math.max(view.current - 1, 0)),
    b: () => markCurrent("bad_label"),
    f: () => markCurrent("fine"),
    u: () => markCurrent("unsure"),
    o: () => $("audit-open").click(),
  };
  if (actions[event.key]) {
    event.preventDefault();
    actions[event.key]();
  }
});

// --- an audit of this recording, run as a job ---

const launchSelect = $("audit-checkpoint");
const launchButton = $("audit-start");
const jobNote = $("audit-job");
const JOB_POLL_MS = 1500;
const launch = { job: null, timer: null }; // the audit job this page started and is following
view.launch = launch;

function fillLaunch() {
  const leds = JSON.stringify(state.recordingInfo?.led_names ?? []);
  const fits = state.checkpoints.filter((c) => JSON.stringify(c.led_names) === leds);
  launchSelect.replaceChildren(Object.assign(document.createElement("option"), {
    value: "", textContent: "none: mocap and data audits only",
  }));
  for (const c of fits) launchSelect.append(Object.assign(document.createElement("option"), { value: c.id, textContent: c.id }));
  const wanted = checkpointFor();
  launchSelect.value = fits.some((c) => c.id === wanted) ? wanted : fits[0]?.id ?? "";
}

function describeJob(job) {
  const p = job.progress;
  if (job.state === "queued") return `audit job ${job.id} queued (Jobs tab)`;
  if (job.state === "running") {
    const rows = p && p.steps ? ` · ${p.step}/${p.steps} rows predicted` : "";
    return `audit job ${job.id}: ${p ? p.phase : "starting"} ${Math.round(100 * (p?.fraction ?? 0))}%${rows}`;
  }
  if (job.state === "succeeded") return `audit job ${job.id} done: audit #${job.outputs.audit_run}, ${job.outputs.findings} findings`;
  return `audit job ${job.id} ${job.state}${job.error ? `: ${job.error}` : ""}`;
}

async function followJob() {
  clearTimeout(launch.timer);
  if (!launch.job) return;
  try {
    const job = await getJSON(`jobs/${launch.job.id}`);
    launch.job = job;
    jobNote.textContent = describeJob(job);
    jobNote.classList.toggle("error", job.state === "failed");
    jobNote.dataset.state = job.state;
    if (["queued", "running"].includes(job.state)) {
      launch.timer = setTimeout(followJob, JOB_POLL_MS);
      return;
    }
    launchButton.disabled = false;
    // Its findings, once it succeeded: the latest audit of the recording it audited.
    if (job.state === "succeeded" && job.outputs.audit_of === state.recording) refresh();
  } catch (err) {
    jobNote.textContent = err.message;
    launch.timer = setTimeout(followJob, JOB_POLL_MS * 4);
  }
}

launchButton.addEventListener("click", async () => {
  if (!state.recording) return;
  launchButton.disabled = true;
  try {
    const checkpoints = launchSelect.value ? [launchSelect.value] : [];
    launch.job = await sendJSON("POST", "audit/jobs", { recording: state.recording, checkpoints });
    jobNote.textContent = describeJob(launch.job);
    followJob();
  } catch (err) {
    launchButton.disabled = false;
    jobNote.textContent = err.message;
    jobNote.classList.add("error");
  }
});

// "Open" on an audit job of the job list: its recording's findings in this tab (another
// recording is loaded in the viewer first, as every tab shows the page's recording).
let openAfter = null;
function showAudit() {
  emit("select-tab", "audit");
  fillLaunch();
  refresh();
}
on("open-audit", ({ recording } = {}) => {
  if (!recording || recording === state.recording) return showAudit();
  openAfter = recording;
  emit("open", { recording, row: null });
});
on("timeline", () => {
  if (openAfter && state.recording === openAfter) {
    openAfter = null;
    showAudit();
  }
});

document.querySelector('.tabs button[data-tab="audit"]').addEventListener("click", () => { fillLaunch(); refresh(); });
on("catalog", () => { if (active()) fillLaunch(); });
on("timeline", () => { if (active() && state.recording !== view.recording) refresh(); });
