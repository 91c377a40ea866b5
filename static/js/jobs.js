// The jobs page: the job list (polled), and one job live through server-sent events
// (/api/jobs/{id}/events): state and progress, loss and metric curves, log tail; cancel, resume,
// evaluate and open-in-viewer actions.

import { ApiError, getJSON } from "./api.js";
import { lineChart } from "./charts.js";
import { html, setHTML } from "./html.js";
import { emit, fmt, on, setStatus, state } from "./state.js";

const tbody = document.querySelector("#jobs-table tbody");
const empty = document.getElementById("jobs-empty");
const badge = document.getElementById("jobs-active");
const detail = document.getElementById("job-detail");
const logEl = document.getElementById("job-log");
const buttons = {
  cancel: document.getElementById("job-cancel"),
  resume: document.getElementById("job-resume"),
  evaluate: document.getElementById("job-evaluate"),
  open: document.getElementById("job-open"),
};
const resumeBox = document.getElementById("job-resume-box");
const resumeEpochs = document.getElementById("job-resume-epochs");
const TERMINAL = new Set(["succeeded", "failed", "cancelled"]);
const MAX_LOG_LINES = 2000;

const live = { id: null, source: null, job: null, epochs: [], steps: [], log: [] };
let known = new Map(); // id -> "state:checkpoints" (to notice ends and new checkpoints)
let listTimer = null;

function duration(seconds) {
  if (seconds === null || seconds === undefined || !Number.isFinite(seconds)) return "—";
  const s = Math.max(0, Math.round(seconds));
  const h = Math.floor(s / 3600), m = Math.floor((s % 3600) / 60), r = s % 60;
  return h ? `${h}:${String(m).padStart(2, "0")}:${String(r).padStart(2, "0")}` : `${m}:${String(r).padStart(2, "0")}`;
}

// Wall-clock seconds from the job's start to its end (or now): the one figure the list's
// "Took" and the detail's elapsed time both show.
export function jobSeconds(job, now = Date.now() / 1000) {
  if (!job.started_at) return null;
  return Math.max(0, (job.finished_at || now) - job.started_at);
}

// Short enough for the list's column: the time today, else month, day and time.
function when(unix, short = false) {
  if (!unix) return "—";
  const d = new Date(unix * 1000);
  const today = new Date().toDateString() === d.toDateString();
  if (today) return d.toLocaleTimeString([], { hour: "2-digit", minute: "2-digit", second: short ? undefined : "2-digit" });
  return short ? d.toLocaleString([], { month: "short", day: "numeric", hour: "2-digit", minute: "2-digit" }) : d.toLocaleString();
}

function percent(job) {
  const f = job.progress?.fraction;
  return f === null || f === undefined ? (job.state === "queued" ? "queued" : "—") : `${Math.round(f * 100)}%`;
}

// --- the list ---

async function refreshList() {
  let jobs;
  try {
    jobs = await getJSON("jobs", { limit: 100 });
  } catch (err) {
    if (err instanceof ApiError && err.status === 503) {
      empty.textContent = err.message;
      empty.hidden = false;
      return;
    }
    throw err;
  }
  empty.hidden = jobs.length > 0;
  tbody.replaceChildren();
  for (const job of jobs) {
    const tr = document.createElement("tr");
    tr.dataset.job = job.id;
    tr.dataset.state = job.state;
    tr.classList.toggle("selected", job.id === live.id);
    setHTML(tr, html`<td class="mono">${job.id}</td><td>${job.kind}</td><td class="name" title="${job.name}">${job.name}</td>
      <td><span class="badge state-${job.state}">${job.state}</span></td><td class="num">${percent(job)}</td>
      <td data-col="created" title="${when(job.created_at)}">${when(job.created_at, true)}</td><td class="num" data-col="took">${duration(jobSeconds(job))}</td>`);
    tr.addEventListener("click", () => selectJob(job.id));
    tbody.append(tr);
  }
  const active = jobs.filter((j) => !TERMINAL.has(j.state)).length;
  badge.hidden = active === 0;
  badge.textContent = String(active);
  let changed = false;
  const next = new Map();
  for (const job of jobs) {
    const mark = `${job.state}:${(job.outputs.checkpoints || []).length}:${job.outputs.eval ? 1 : 0}`;
    next.set(job.id, mark);
    if (known.has(job.id) && known.get(job.id) !== mark) changed = true;
  }
  known = next;
  if (changed) emit("catalog-refresh");
  clearTimeout(listTimer);
  listTimer = setTimeout(() => refreshList().catch(() => {}), active ? 1500 : 4000);
}

// --- one job ---

export function selectJob(id) {
  if (live.source) live.source.close();
  Object.assign(live, { id, source: null, job: null, epochs: [], steps: [], log: [] });
  detail.hidden = false;
  detail.dataset.job = id;
  tbody.querySelectorAll("tr").forEach((tr) => tr.classList.toggle("selected", tr.dataset.job === id));
  logEl.textContent = "";
  const source = new EventSource(`/api/jobs/${encodeURIComponent(id)}/events`);
  live.source = source;
  const mine = (fn) => (event) => {
    if (live.id === id) fn(JSON.parse(event.data));
  };
  source.addEventListener("job", mine(renderJob));
  source.addEventListener("epochs", mine(({ reset, rows }) => {
    live.epochs = reset ? rows : mergeEpochs(live.epochs, rows);
    drawCurves();
  }));
  source.addEventListener("steps", mine(({ reset, rows }) => {
    live.steps = reset ? rows : live.steps.concat(rows);
    drawCurves();
  }));
  source.addEventListener("log", mine(({ reset, lines }) => {
    live.log = (reset ? lines : live.log.concat(lines)).slice(-MAX_LOG_LINES);
    const atBottom = logEl.scrollTop + logEl.clientHeight >= logEl.scrollHeight - 4;
    logEl.textContent = live.log.join("\n");
    if (atBottom || reset) logEl.scrollTop = logEl.scrollHeight;
  }));
  source.addEventListener("end", mine(() => {
    source.close();
    detail.dataset.stream = "ended";
    refreshList().catch(() => {});
  }));
  detail.dataset.stream = "open";
}

function mergeEpochs(rows, news) {
  const byEpoch = new Map(rows.map((r) => [r.epoch, r]));
  for (const r of news) byEpoch.set(r.epoch, r);
  return [...byEpoch.values()].sort((a, b) => a.epoch - b.epoch);
}

const KIND_TITLES = { train: "Training", eval: "Evaluation", audit: "Audit" };

function renderJob(job) {
  live.job = job;
  detail.dataset.state = job.state;
  detail.dataset.kind = job.kind;
  document.getElementById("job-title").textContent = `${KIND_TITLES[job.kind] || job.kind} ${job.name}`;
  const stateEl = document.getElementById("job-state");
  stateEl.textContent = job.cancel_requested && job.state === "running" ? "cancelling" : job.state;
  stateEl.className = `badge state-${job.state}`;
  const p = job.progress;
  const fraction = p ? p.fraction : 0;
  detail.dataset.fraction = String(fraction);
  document.getElementById("job-bar").style.width = `${(fraction * 100).toFixed(1)}%`;
  document.getElementById("job-bar").className = `state-${job.state}`;
  document.getElementById("job-percent").textContent = `${Math.round(fraction * 100)}%`;
  const facts = [["job", job.id], ["state", job.state]];
  if (job.kind === "train" && p) {
    facts.push(["phase", p.phase], ["epoch", `${p.epoch || "—"} / ${p.epochs}`], ["step", p.steps ? `${p.step} / ${p.steps}` : "—"],
      ["loss", fmt(p.loss, 4)], ["ETA", job.state === "running" ? duration(p.eta_s) : "—"], ["elapsed", duration(jobSeconds(job))]);
  } else if (job.kind === "audit" && p) {
    facts.push(["phase", p.phase], ["rows predicted", p.steps ? `${p.step} / ${p.steps}` : "—"], ["elapsed", duration(jobSeconds(job))]);
  } else if (p) {
    facts.push(["phase", p.phase], ["elapsed", duration(jobSeconds(job))]);
  }
  facts.push(["created", when(job.created_at)], ["exit code", job.exit_code ?? "—"], ["pid", job.pid ?? "—"]);
  if (job.resumed_from) facts.push(["resumes", job.resumed_from]);
  if (job.note) facts.push(["note", job.note]);
  const dl = document.getElementById("job-facts");
  dl.replaceChildren();
  for (const [k, v] of facts) {
    const dt = document.createElement("dt");
    dt.textContent = k;
    const dd = document.createElement("dd");
    dd.textContent = String(v);
    dd.title = String(v);
    dd.dataset.fact = k;
    dl.append(dt, dd);
  }
  const errorEl = document.getElementById("job-error");
  errorEl.hidden = !job.error;
  errorEl.textContent = job.error || "";

  const running = !TERMINAL.has(job.state);
  buttons.cancel.hidden = !running;
  buttons.cancel.disabled = job.cancel_requested;
  const train = job.kind === "train";
  resumeBox.hidden = !train || running || !job.outputs.last;
  buttons.resume.disabled = !(job.resumable || resumeEpochs.value);
  const checkpoint = job.outputs.best || job.outputs.last;
  buttons.evaluate.hidden = !train || !checkpoint;
  const audit = job.kind === "audit";
  buttons.open.hidden = !(train ? checkpoint : job.state === "succeeded" && (audit ? job.outputs.audit_of : job.config?.checkpoint));
  buttons.open.title = train ? "open the checkpoint in the viewer"
    : audit ? "open its findings in the Audit tab" : "open the evaluated checkpoint in the viewer, on the evaluation's first recording";
  document.getElementById("job-curves").hidden = !train;
  renderOutputs(job);
  drawCurves();
}

function renderOutputs(job) {
  const box = document.getElementById("job-outputs");
  box.replaceChildren();
  if (job.kind === "train") {
    const ids = [job.outputs.best, job.outputs.last, ...(job.outputs.checkpoints || [])].filter(Boolean);
    if (!ids.length) {
      setHTML(box, html`<span class="muted">no checkpoint yet (one per epoch)</span>`);
      return;
    }
    box.append(label("Checkpoints"));
    for (const id of ids) {
      const chip = document.createElement("span");
      chip.className = "chip";
      chip.dataset.checkpoint = id;
      setHTML(chip, html`<span class="mono">${id}</span> <button class="btn small" data-act="view">view</button> <button class="btn small" data-act="eval">evaluate</button>`);
      chip.querySelector('[data-act="view"]').addEventListener("click", () => emit("open-checkpoint", id));
      chip.querySelector('[data-act="eval"]').addEventListener("click", () => emit("evaluate", { checkpoint: id }));
      box.append(chip);
    }
  } else if (job.outputs.summary) {
    const s = job.outputs.summary;
    box.append(label("Result"));
    const text = document.createElement("span");
    text.className = "mono";
    text.dataset.role = "summary";
    text.textContent = `${fmt(s.n_visible, 0)} visible frames · median E_uv ${fmt(s.E_uv_median)} px [${fmt(s.E_uv_median_lo)}, ${fmt(s.E_uv_median_hi)}] · median E_psi ${fmt(s.E_psi_median)}° [${fmt(s.E_psi_median_lo)}, ${fmt(s.E_psi_median_hi)}] · LED AUC ${fmt(s.led_auc, 3)}`;
    const compare = document.createElement("button");
    compare.className = "btn small";
    compare.textContent = "compare";
    compare.addEventListener("click", () => emit("compare-eval", job.outputs.eval));
    box.append(text, " ", compare);
  }
}

function label(text) {
  const el = document.createElement("b");
  el.className = "outputs-label";
  el.textContent = text;
  return el;
}

function drawCurves() {
  if (!live.job || live.job.kind !== "train") return;
  const steps = live.steps.map((r) => [r.epoch - 1 + (r.steps ? r.step / r.steps : 1), r.loss]);
  const epochs = live.epochs;
  // Epochs over all of a recipe's stages (progress.json counts them), else the config's own.
  const total = live.job.progress?.epochs || live.job.config?.optim?.epochs || 1;
  const calibrated = epochs.some((r) => r.val_loss_calibrated != null);
  // x from 0 to the last epoch: a one-epoch run's points sit at x = 1, inside the padded range.
  lineChart(document.getElementById("curve-loss"), [
    { name: "step loss", colour: "#4e7fb0", points: steps, width: 1, dots: steps.length === 1 },
    { name: "train", colour: "#5aa9ff", points: epochs.map((r) => [r.epoch, r.train_loss]), dots: true },
    { name: "validation", colour: "#f0954e", points: epochs.map((r) => [r.epoch, r.val_loss]), dots: true },
    ...(calibrated ? [{ name: "validation, calibrated", colour: "#5adc5a", points: epochs.map((r) => [r.epoch, r.val_loss_calibrated]), dots: true }] : []),
  ], { xLabel: "epoch", xMin: 0, xMax: total });
  drawMetrics(document.getElementById("curve-metrics"), epochs, total, calibrated);
}

// Validation E_uv (left axis) and E_psi (right axis, its full 0..180 deg scale) per epoch: a
// single epoch's two values then sit at their own heights, not both at the top of ranges made of
// themselves.
export function drawMetrics(el, epochs, total, calibrated = false) {
  lineChart(el, [
    { name: "E_uv [px]", colour: "#4ea3f0", points: epochs.map((r) => [r.epoch, r.val_E_uv_px640]), dots: true },
    { name: "E_psi [deg]", colour: "#f0954e", points: epochs.map((r) => [r.epoch, r.val_E_psi_deg]), dots: true, axis: "right" },
  ], {
    xLabel: "epoch", xMin: 0, xMax: total, yLabel: "E_uv [px]", rightLabel: "E_psi [deg]", rightRange: [0, 180],
    empty: calibrated ? "a Pretext run sees no pose label: evaluate its checkpoint for E_uv and E_psi" : "metrics come once an epoch ends",
  });
}

// --- actions ---

async function act(path, body = undefined) {
  const response = await fetch(`/api/${path}`, {
    method: "POST",
    credentials: "same-origin",
    headers: { "Content-Type": "application/json" },
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  const data = await response.json().catch(() => ({}));
  if (!response.ok) throw new ApiError(response.status, data.detail || response.statusText);
  return data;
}

buttons.cancel.addEventListener("click", async () => {
  if (!live.job) return;
  buttons.cancel.disabled = true;
  buttons.cancel.textContent = "Cancelling…";
  try {
    await act(`jobs/${live.job.id}/cancel`);
  } catch (err) {
    setStatus(err.message, true);
  } finally {
    buttons.cancel.textContent = "Cancel";
    refreshList().catch(() => {});
  }
});

buttons.resume.addEventListener("click", async () => {
  if (!live.job) return;
  const epochs = resumeEpochs.value ? Number(resumeEpochs.value) : null;
  try {
    const job = await act(`jobs/${live.job.id}/resume`, { epochs });
    resumeEpochs.value = "";
    await refreshList();
    selectJob(job.id);
  } catch (err) {
    setStatus(err.message, true);
  }
});
resumeEpochs.addEventListener("input", () => {
  if (live.job) buttons.resume.disabled = !(live.job.resumable || resumeEpochs.value);
});

buttons.evaluate.addEventListener("click", () => {
  const out = live.job?.outputs || {};
  emit("evaluate", { checkpoint: out.best || out.last, split: "test" });
});

buttons.open.addEventListener("click", () => {
  const job = live.job;
  if (!job) return;
  if (job.kind === "train") emit("open-checkpoint", job.outputs.best || job.outputs.last);
  else if (job.kind === "audit") emit("open-audit", { recording: job.outputs.audit_of });
  else openEvaluation(job);
});

// An evaluation job in the viewer: its checkpoint on the first recording it covered (from the
// evaluation's listing), else on the recording shown.
function openEvaluation(job) {
  const ev = state.evals.find((e) => e.id === job.outputs.eval);
  const recording = ev?.recordings.find((id) => state.recordings.some((r) => r.id === id));
  const checkpoint = ev?.checkpoint || job.config.checkpoint;
  if (recording) emit("open", { recording, row: null, checkpoint });
  else emit("open-checkpoint", checkpoint);
}

on("job-launched", async (job) => {
  emit("select-tab", "jobs");
  await refreshList();
  selectJob(job.id);
});

export function initJobs() {
  refreshList().catch((err) => setStatus(err.message, true));
}
