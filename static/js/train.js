// The Train and Evaluate forms: built from the server's schemas, checked and launched through
// /api/jobs/{train,eval}; a refusal shows next to the field it names and starts nothing.

import { ApiError, getJSON } from "./api.js";
import { buildForm, clearErrors, fillExclusions, markError, readForm, setValue } from "./forms.js";
import { emit, on, state } from "./state.js";

const forms = {}; // kind -> {form, handle}

async function post(path, body) {
  const response = await fetch(`/api/${path}`, {
    method: "POST",
    credentials: "same-origin",
    headers: { "Content-Type": "application/json" },
    body: JSON.stringify(body),
  });
  const data = await response.json().catch(() => ({}));
  if (!response.ok) {
    const error = new ApiError(response.status, typeof data.detail === "string" ? data.detail : `${response.status} ${response.statusText}`);
    error.field = data.field || null;
    throw error;
  }
  return data;
}

function status(form, text, kind = "") {
  const el = form.querySelector('[data-role="status"]');
  el.textContent = text;
  el.className = `form-status ${kind}`;
}

function request(kind) {
  const { form, handle } = forms[kind];
  const name = form.querySelector('[data-field="name"] input').value.trim();
  return { name: name || null, config: readForm(handle) };
}

async function submit(kind, launch) {
  const { form } = forms[kind];
  clearErrors(form);
  status(form, launch ? "launching…" : "checking…");
  form.dataset.result = "";
  try {
    const body = request(kind);
    if (!launch) {
      const checked = await post(`jobs/${kind}/check`, body);
      status(form, `ok: would write ${checked.out_dir}/`, "ok");
      form.dataset.result = "ok";
      return;
    }
    const job = await post(`jobs/${kind}`, body);
    status(form, `launched job ${job.id} (${job.name})`, "ok");
    form.dataset.result = "launched";
    if (kind === "train") form.querySelector('[data-field="name"] input').value = "";
    emit("job-launched", job);
  } catch (err) {
    const message = err.field && err.message.startsWith(`${err.field}: `) ? err.message.slice(err.field.length + 2) : err.message;
    const shown = err.field ? markError(form, err.field, message) : null;
    status(form, shown ? `refused: ${err.field} (see the field)` : `refused: ${err.message}`, "error");
    form.dataset.result = "refused";
    form.dataset.errorField = err.field || "";
  }
}

// Exclusion lists written by the audit page; none yet (or no audit store) is an empty list.
async function exclusionLists() {
  try {
    return await getJSON("audit/exclusions");
  } catch {
    return [];
  }
}

async function refreshExclusions() {
  const select = forms.train?.form.querySelector('.field[data-field="data.exclude"] select');
  if (select) fillExclusions(select, await exclusionLists());
}

async function build(kind, form, params = {}) {
  const [schema, exclusions] = await Promise.all([getJSON(`jobs/forms/${kind}`, params), exclusionLists()]);
  const kept = forms[kind] ? readForm(forms[kind].handle) : null;
  const handle = buildForm(form.querySelector('[data-role="fields"]'), schema, {
    recordings: state.recordings,
    checkpoints: state.checkpoints,
    exclusions,
  });
  form.querySelector('[data-role="config-name"]').textContent = schema.config;
  form.querySelector('[data-role="name-help"]').textContent = schema.name_help;
  forms[kind] = { form, handle, schema };
  if (kept) {
    // Another recipe: its defaults replace the folded fields, what the run is of stays.
    for (const section of schema.sections) {
      for (const field of section.fields) {
        if (field.advanced || field.path === "recipe") continue;
        let value = kept;
        for (const part of field.path.split(".")) value = value?.[part];
        if (value !== undefined) setValue(handle, field.path, value);
      }
    }
  }
  const recipe = form.querySelector('.field[data-field="recipe"] select');
  if (recipe) form.dataset.recipe = recipe.value; // the recipe whose defaults the form shows
  recipe?.addEventListener("change", () => {
    build(kind, form, { recipe: recipe.value }).catch((err) => status(form, `refused: ${err.message}`, "error"));
  });
}

async function setup(kind, elementId) {
  const form = document.getElementById(elementId);
  await build(kind, form);
  form.addEventListener("submit", (event) => {
    event.preventDefault();
    submit(kind, true);
  });
  form.querySelector('[data-role="check"]').addEventListener("click", () => submit(kind, false));
  form.dataset.ready = "1";
}

// Fill the Evaluate form (from a job, a checkpoint or the comparison page) and show it.
export function prefillEval({ checkpoint, recordings = [], split = null }) {
  const entry = forms.eval;
  if (!entry) return;
  refreshChoices();
  const select = entry.form.querySelector('.field[data-field="checkpoint"] select');
  if (checkpoint && ![...select.options].some((o) => o.value === checkpoint)) {
    const option = document.createElement("option"); // newer than the lists: a job just wrote it
    option.value = checkpoint;
    option.textContent = checkpoint;
    select.append(option);
  }
  setValue(entry.handle, "checkpoint", checkpoint);
  setValue(entry.handle, "recordings", recordings);
  if (split) setValue(entry.handle, "split", split);
  entry.form.querySelector('[data-field="name"] input').value = "";
  clearErrors(entry.form);
  status(entry.form, "");
  emit("select-tab", "train");
  entry.form.scrollIntoView({ block: "start" });
}

// New checkpoints appear in the forms' pickers (Evaluate's checkpoint, Train's init_from),
// keeping what is chosen.
function refreshChoices() {
  for (const entry of [forms.eval, forms.train]) {
    const select = entry?.form.querySelector('.field[data-kind="checkpoint"] select');
    if (!select) continue;
    const chosen = select.value;
    const known = new Set([...select.options].map((o) => o.value));
    for (const c of state.checkpoints) {
      if (known.has(c.id)) continue;
      const option = document.createElement("option");
      option.value = c.id;
      option.textContent = `${c.id} · epoch ${c.epoch} · ${c.loss}`;
      select.append(option);
    }
    select.value = chosen;
  }
}

on("catalog", refreshChoices);
on("exclusions", refreshExclusions);
on("tab", (name) => {
  if (name === "train") refreshExclusions();
});
on("evaluate", prefillEval);

export async function initLaunch() {
  await Promise.all([setup("train", "train-form"), setup("eval", "eval-form")]);
}
