// The plots page: an evaluation's summary numbers and its error plots, drawn here from the
// server's plot data (/api/plot_data): hover for values, drag to zoom (double-click resets),
// click a sample's point to open its frame in the viewer.

import { getJSON } from "./api.js";
import { lineChart } from "./charts.js";
import { html, setHTML } from "./html.js";
import { emit, fmt, setStatus, state } from "./state.js";

const select = document.getElementById("plot-eval");
const summary = document.getElementById("summary");
const plots = document.getElementById("plots");
const KINDS = [
  ["histograms", "Error histograms of the visible samples (E_uv cut at its 99th percentile)"],
  ["heading", "Error vs true heading: samples, median and quartiles per 15° bin; click a sample to open it"],
  ["distance", "Error vs distance to the peer: samples, median and quartiles per bin; click a sample to open it"],
  ["leds", "Predicted LED probabilities of facing LEDs, split by the true state"],
];
let seq = 0;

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
  const mine = ++seq;
  setHTML(plots, html`${KINDS.map(([kind, caption]) => html`<figure data-kind="${kind}" data-state="loading">
    <h4></h4><div class="pair${kind === "leds" ? " many" : ""}"></div>
    <figcaption>${caption} · drag to zoom, double-click to reset</figcaption></figure>`)}`);
  for (const [kind] of KINDS) {
    getJSON("plot_data", { eval: id, kind })
      .then((data) => { if (mine === seq) draw(plots.querySelector(`figure[data-kind="${kind}"]`), data, ev); })
      .catch((err) => setStatus(`plot ${kind}: ${err.message}`, true));
  }
}

function series(s, samples) {
  const points = s.x.map((x, i) => [x, s.y[i]]);
  const out = { name: s.name, colour: s.colour, points, kind: s.kind, pick: s.pick, dash: s.dash };
  if (s.kind === "scatter") Object.assign(out, { fill: `${s.colour}55`, size: 4, sample: s.sample, samples });
  if (s.kind === "line") out.width = s.dash ? 1 : 2;
  return out;
}

function draw(figure, data, ev) {
  figure.querySelector("h4").textContent = data.note ? `${data.title} · ${data.note}` : data.title;
  const pair = figure.querySelector(".pair");
  pair.replaceChildren();
  for (const panel of data.panels) {
    const box = document.createElement("div");
    box.className = "chart";
    const head = document.createElement("div");
    head.className = "muted small";
    head.textContent = panel.title;
    pair.append(wrap(head, box));
    const list = panel.series.map((s) => series(s, data.samples));
    const sampleOf = (hit) => data.samples[list[hit.series].sample[hit.index]];
    lineChart(box, list, {
      xLabel: panel.x_label,
      yLabel: panel.y_label,
      yRange: panel.y_range,
      height: data.kind === "leds" ? 170 : 220,
      describe: (hit) => {
        const s = sampleOf(hit);
        return s ? `row ${s.row} · ${s.camera} · E_uv ${fmt(s.E_uv)} px · E_psi ${fmt(s.E_psi)}° · x ${fmt(hit.x, 2)}` : "";
      },
      onPick: (hit) => {
        const s = sampleOf(hit);
        if (!s) return;
        if (!s.recording) {
          setStatus("this sample's recording is not in the data folder", true);
          return;
        }
        emit("open", { recording: s.recording, row: s.row, camera: s.camera, peer: s.peer, checkpoint: ev.checkpoint || state.checkpoint });
      },
    });
  }
  figure.dataset.state = "ready";
}

function wrap(head, box) {
  const cell = document.createElement("div");
  cell.append(head, box);
  return cell;
}

select.addEventListener("change", () => show(select.value));
