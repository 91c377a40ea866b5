// The plots page: an evaluation's summary numbers and its error plots (PNG from the server).

import { query } from "./api.js";
import { html, setHTML } from "./html.js";
import { fmt, state } from "./state.js";

const select = document.getElementById("plot-eval");
const summary = document.getElementById("summary");
const plots = document.getElementById("plots");
const KINDS = [
  ["histograms", "Error histograms (visible samples)"],
  ["heading", "Error vs true heading: median and interquartile band per 15° bin"],
  ["distance", "Error vs distance to the peer"],
  ["leds", "Predicted LED probabilities of facing LEDs, split by the true state"],
];

export function setPlotEvals(evals) {
  const keep = evals.find((e) => e.id === select.value);
  setHTML(select, evals.length
    ? html`${evals.map((e) => html`<option value="${e.id}">${e.id}</option>`)}`
    : html`<option value="">no evaluations under the runs folder</option>`);
  if (evals.length) show(keep ? keep.id : evals[0].id);
}

function card(title, value, sub = "") {
  return html`<div class="card"><span>${title}</span><b>${value}</b><span>${sub}</span></div>`;
}

export function show(id) {
  select.value = id;
  const ev = state.evals.find((e) => e.id === id);
  if (!ev) return;
  const s = ev.summary;
  setHTML(summary, html`${[
    card("visible samples", fmt(s.n_visible, 0), `${ev.rows} rows, split ${ev.split}`),
    card("median E_uv", fmt(s.E_uv_median, 1, " px"), `95% CI ${fmt(s.E_uv_median_lo)}–${fmt(s.E_uv_median_hi)}`),
    card("median E_psi", fmt(s.E_psi_median, 1, "°"), `95% CI ${fmt(s.E_psi_median_lo)}–${fmt(s.E_psi_median_hi)}`),
    card("LED AUC", fmt(s.led_auc, 3), "facing, known LEDs"),
    card("checkpoint", ev.checkpoint || "—", `epoch ${fmt(s.epoch, 0)}`),
  ]}`);
  const figures = KINDS.map(
    ([kind, caption]) =>
      html`<figure><img alt="${caption}" data-kind="${kind}" src="/api/plot${query({ eval: id, kind })}"><figcaption>${caption}</figcaption></figure>`,
  );
  setHTML(plots, html`${figures}`);
}

select.addEventListener("change", () => show(select.value));
