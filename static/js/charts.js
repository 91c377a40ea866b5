// Interactive charts on uPlot (static/vendor/uplot, MIT) in the page's dark theme: lines, dots,
// scatters, bars and error bars; hover shows values, drag zooms (double-click resets) and a click
// on a point of a pickable series hands that point to the caller.

import uPlot from "../vendor/uplot/uPlot.esm.js";

const AXIS = "#8a93a3";
const GRID = "#232935";
const PICK_PX = 12; // a click or hover this close to a point picks it
const charts = new WeakMap(); // container -> {plot, observer, view, signature}

// A round number at or above `value` (1, 2, 2.5, 5 x 10^k), so an axis ends on a tick.
function niceCeil(value) {
  if (!(value > 0)) return 1;
  const base = 10 ** Math.floor(Math.log10(value));
  return [1, 2, 2.5, 5, 10].map((m) => m * base).find((v) => v >= value - 1e-12);
}

// The y range of an axis: from 0 for errors and losses that are >= 0 (a lone value then sits at
// its own height, not at the top of a range made of itself), else padded min..max.
export function valueRange(values, fixed = null) {
  if (fixed) return fixed;
  const finite = values.filter(Number.isFinite);
  if (!finite.length) return [0, 1];
  const lo = Math.min(...finite), hi = Math.max(...finite);
  if (lo >= 0) return [0, niceCeil(hi * 1.15)];
  if (lo === hi) return [lo - 1, hi + 1];
  const pad = (hi - lo) * 0.08;
  return [lo - pad, hi + pad];
}

// The x range: the caller's span padded by 3% each side, so points on its edges show whole.
function xRange(xs, xMin, xMax) {
  const finite = xs.filter(Number.isFinite);
  const lo = Math.min(xMin ?? Infinity, ...finite), hi = Math.max(xMax ?? -Infinity, ...finite);
  if (!Number.isFinite(lo)) return [0, 1];
  const span = hi - lo || Math.max(1, Math.abs(lo));
  return [lo - span * 0.03, hi + span * 0.03];
}

// Series with their own x values onto one sorted x axis (uPlot's aligned data), remembering for
// each series which of its points sits at each position.
function align(series) {
  const xs = [...new Set(series.flatMap((s) => s.points.map((p) => p[0])))].filter(Number.isFinite).sort((a, b) => a - b);
  const at = new Map(xs.map((x, i) => [x, i]));
  const columns = series.map(() => new Array(xs.length).fill(null));
  const origin = series.map(() => new Array(xs.length).fill(-1));
  series.forEach((s, k) => {
    s.points.forEach(([x, y], i) => {
      const j = at.get(x);
      if (j === undefined || !Number.isFinite(y)) return;
      if (columns[k][j] !== null) return; // two points of one series on one x: the first shows
      columns[k][j] = y;
      origin[k][j] = i;
    });
  });
  return { data: [xs, ...columns], origin };
}

function seriesOptions(s) {
  const base = { label: s.name, stroke: s.colour, width: s.width ?? 1.6, scale: s.axis === "right" ? "right" : "y", spanGaps: true, ...(s.dash ? { dash: [4, 4] } : {}) };
  if (s.kind === "scatter") {
    return { ...base, width: 0, paths: () => null, points: { show: true, size: s.size ?? 4, stroke: s.colour, fill: s.fill ?? s.colour, width: 0 } };
  }
  if (s.kind === "bars") {
    return { ...base, width: 1, fill: s.fill ?? `${s.colour}99`, paths: uPlot.paths.bars({ size: [0.92, Infinity], align: 0 }), points: { show: false } };
  }
  if (s.kind === "whiskers") {
    return { ...base, width: 0, paths: () => null, points: { show: true, size: 8, stroke: s.colour, fill: s.colour } };
  }
  return { ...base, points: { show: Boolean(s.dots), size: 6, stroke: s.colour, fill: s.colour } };
}

// Error bars (lo..hi per point) of "whiskers" series, after the series are drawn.
function drawWhiskers(u, series, origin) {
  const ctx = u.ctx;
  series.forEach((s, k) => {
    if (s.kind !== "whiskers") return;
    ctx.save();
    ctx.strokeStyle = s.colour;
    ctx.lineWidth = 1.5 * uPlot.pxRatio;
    origin[k].forEach((i, j) => {
      if (i < 0) return;
      const x = u.valToPos(u.data[0][j], "x", true);
      const [lo, hi] = [s.lo[i], s.hi[i]].map((v) => u.valToPos(v, u.series[k + 1].scale, true));
      const cap = 5 * uPlot.pxRatio;
      ctx.beginPath();
      ctx.moveTo(x, lo); ctx.lineTo(x, hi);
      ctx.moveTo(x - cap, lo); ctx.lineTo(x + cap, lo);
      ctx.moveTo(x - cap, hi); ctx.lineTo(x + cap, hi);
      ctx.stroke();
    });
    ctx.restore();
  });
}

// The point of a pickable series nearest to (left, top) in the plot area, within PICK_PX.
function nearest(u, series, origin, left, top) {
  let best = null;
  series.forEach((s, k) => {
    if (!s.pick) return;
    const ys = u.data[k + 1];
    const scale = u.series[k + 1].scale;
    for (let j = 0; j < ys.length; j++) {
      if (ys[j] === null) continue;
      const dx = u.valToPos(u.data[0][j], "x") - left;
      if (Math.abs(dx) > PICK_PX) continue;
      const d = Math.hypot(dx, u.valToPos(ys[j], scale) - top);
      if (d <= PICK_PX && (!best || d < best.d)) best = { d, series: k, index: origin[k][j], x: u.data[0][j], y: ys[j] };
    }
  });
  return best;
}

// Hover and click on the plot area: a tooltip for the nearest pickable point, onPick on a click
// (a press and release without a drag, which zooms).
function wirePicking(u, el, view) {
  const tip = document.createElement("div");
  tip.className = "chart-tip";
  tip.hidden = true;
  u.over.append(tip);
  let down = null;
  u.over.addEventListener("mousemove", (event) => {
    const hit = nearest(u, view.series, view.origin, event.offsetX, event.offsetY);
    tip.hidden = !hit;
    u.over.style.cursor = hit && view.options.onPick ? "pointer" : "";
    if (!hit) return;
    const { describe } = view.options;
    tip.textContent = describe ? describe(hit) : `${view.series[hit.series].name}: ${hit.y.toFixed(2)}`;
    const flip = event.offsetX > u.over.clientWidth * 0.6;
    tip.style.left = flip ? "" : `${event.offsetX + 12}px`;
    tip.style.right = flip ? `${u.over.clientWidth - event.offsetX + 12}px` : "";
    tip.style.top = `${Math.max(0, event.offsetY - 28)}px`;
  });
  u.over.addEventListener("mouseleave", () => { tip.hidden = true; });
  u.over.addEventListener("mousedown", (event) => { down = [event.clientX, event.clientY]; });
  u.over.addEventListener("mouseup", (event) => {
    const { onPick } = view.options;
    if (!down || !onPick) return;
    const moved = Math.hypot(event.clientX - down[0], event.clientY - down[1]);
    down = null;
    if (moved > 3) return;
    const hit = nearest(u, view.series, view.origin, event.offsetX, event.offsetY);
    if (hit) onPick(hit);
  });
  el.dataset.pickable = view.options.onPick ? "1" : "";
}

function axes({ xLabel, yLabel, rightLabel, hasRight, xValues }) {
  const common = { stroke: AXIS, grid: { stroke: GRID, width: 1 }, ticks: { stroke: GRID, width: 1 }, font: "11px system-ui, sans-serif", labelFont: "11px system-ui, sans-serif" };
  const out = [
    { ...common, label: xLabel, labelSize: 18, ...(xValues ? { values: xValues } : {}) },
    { ...common, scale: "y", label: yLabel, labelSize: yLabel ? 18 : 0, size: 50 },
  ];
  if (hasRight) out.push({ ...common, scale: "right", side: 1, label: rightLabel, labelSize: rightLabel ? 18 : 0, size: 50, grid: { show: false } });
  return out;
}

// series: [{name, colour, points: [[x, y], ...], axis: "left" | "right", kind: "line" | "scatter" |
// "bars" | "whiskers", dots, width, pick, lo, hi}]; options: xLabel, yLabel, rightLabel, xMin, xMax,
// yRange, rightRange, height, empty, onPick(hit), describe(hit), xValues. Drawing the same series
// (names and kinds) again updates the chart in place and keeps a zoom the user made.
export function lineChart(el, series, options = {}) {
  const { height = 220, empty = "no data yet" } = options;
  const count = series.reduce((n, s) => n + s.points.filter((p) => Number.isFinite(p[1])).length, 0);
  el.dataset.points = String(count);
  if (!count) {
    destroy(el);
    const note = document.createElement("div");
    note.className = "chart-empty muted";
    note.style.height = `${height}px`;
    note.textContent = empty;
    el.replaceChildren(note);
    return null;
  }
  const view = layout(series, options);
  const signature = JSON.stringify([series.map((s) => [s.name, s.kind, s.axis]), options.xLabel, options.yLabel]);
  const known = charts.get(el);
  if (known && known.signature === signature) {
    Object.assign(known.view, view);
    known.plot.setData(view.data, !known.view.zoomed);
    return known.plot;
  }
  destroy(el);
  el.replaceChildren();
  return create(el, view, series, options, signature);
}

// Aligned data and the axes' ranges of a drawing.
function layout(series, options) {
  const { xMin = null, xMax = null, yRange = null, rightRange = null } = options;
  const { data, origin } = align(series);
  const hasRight = series.some((s) => s.axis === "right");
  const along = (right) => series.filter((s) => (s.axis === "right") === right).flatMap((s) => [
    ...s.points.map((p) => p[1]), ...(s.hi || []), ...(s.lo || []),
  ]);
  const [x0, x1] = xRange(data[0], xMin, xMax);
  return {
    data, origin, series, options, hasRight, x0, x1,
    y: valueRange(along(false), yRange),
    right: hasRight ? valueRange(along(true), rightRange) : null,
  };
}

function create(el, view, series, options, signature) {
  const { height = 220 } = options;
  // uPlot asks the range functions on every change of scale: unzoomed they answer the whole
  // view; after a drag (x only) the x span asked for, and the y axes fit what is in it (a fixed
  // range, like 0..180 deg, stays).
  const fit = (lo, hi, whole, fixed) => (fixed || !view.zoomed ? whole : valueRange([lo, hi]));
  const opts = {
    width: Math.max(200, el.clientWidth || 560),
    height,
    legend: { show: true, live: true },
    cursor: { drag: { x: true, y: false }, points: { size: 7 }, bind: { dblclick: () => null } },
    scales: {
      x: { time: false, range: (u, lo, hi) => (view.zoomed ? [lo, hi] : [view.x0, view.x1]) },
      y: { range: (u, lo, hi) => fit(lo, hi, view.y, options.yRange) },
      ...(view.hasRight ? { right: { range: (u, lo, hi) => fit(lo, hi, view.right, options.rightRange) } } : {}),
    },
    axes: axes({ ...options, hasRight: view.hasRight }),
    series: [{ label: options.xLabel || "x", value: (u, v) => (v == null ? "—" : Number(v.toFixed(3)).toString()) }, ...series.map(seriesOptions)],
    hooks: {
      draw: [(u) => drawWhiskers(u, view.series, view.origin)],
      setSelect: [(u) => { if (u.select.width > 3) view.zoomed = true; }],
    },
  };
  const plot = new uPlot(opts, view.data, el);
  // Double-click: back to the whole view (in place of uPlot's reset, which fits the data alone).
  plot.over.addEventListener("dblclick", () => {
    view.zoomed = false;
    plot.setScale("x", { min: view.x0, max: view.x1 });
  });
  if (series.some((s) => s.pick)) wirePicking(plot, el, view);
  const observer = new ResizeObserver(() => {
    const width = el.clientWidth;
    if (width > 0 && Math.abs(width - plot.width) > 1) plot.setSize({ width, height });
  });
  observer.observe(el);
  charts.set(el, { plot, observer, view, signature });
  return plot;
}

export function destroy(el) {
  const chart = charts.get(el);
  if (!chart) return;
  chart.observer.disconnect();
  chart.plot.destroy();
  charts.delete(el);
}

// Where point `index` of series `k` is drawn, in page pixels (null if not drawn): what the browser
// tests hover and click.
export function pointAt(el, k, index) {
  const chart = charts.get(el);
  if (!chart) return null;
  const { plot, view } = chart;
  const j = view.origin[k]?.indexOf(index);
  if (j === undefined || j < 0) return null;
  const box = plot.over.getBoundingClientRect();
  return {
    x: box.left + plot.valToPos(plot.data[0][j], "x"),
    y: box.top + plot.valToPos(plot.data[k + 1][j], plot.series[k + 1].scale),
    box: { left: box.left, top: box.top, right: box.right, bottom: box.bottom },
  };
}
