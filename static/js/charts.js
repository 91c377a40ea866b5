// Small line charts on a canvas (no library): the jobs page's loss and metric curves.

const AXIS = "#8a93a3";
const GRID = "#232935";

function niceRange(lo, hi) {
  if (!Number.isFinite(lo) || !Number.isFinite(hi)) return [0, 1];
  if (lo === hi) return lo === 0 ? [0, 1] : [Math.min(0, lo), Math.max(0, hi) * 1.1 || 1];
  const pad = (hi - lo) * 0.08;
  return [lo - pad, hi + pad];
}

function ticks(lo, hi, count = 4) {
  const step = (hi - lo) / count;
  return Array.from({ length: count + 1 }, (_, i) => lo + i * step);
}

// A tick label with as many decimals as the tick spacing needs (0.162, 0.164: not 0.16, 0.16).
function label(value, step) {
  const decimals = Math.min(6, Math.max(0, 1 - Math.floor(Math.log10(Math.abs(step) || 1))));
  return value.toFixed(decimals);
}

// series: [{name, colour, points: [[x, y], ...], axis: "left" | "right", dots, width}]
export function lineChart(canvas, series, { xLabel = "", xMin = 0, xMax = null, empty = "no data yet" } = {}) {
  const ratio = window.devicePixelRatio || 1;
  const cssW = canvas.clientWidth || canvas.width;
  const cssH = canvas.clientHeight || canvas.height;
  if (canvas.width !== Math.round(cssW * ratio)) canvas.width = Math.round(cssW * ratio);
  if (canvas.height !== Math.round(cssH * ratio)) canvas.height = Math.round(cssH * ratio);
  const ctx = canvas.getContext("2d");
  ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
  ctx.clearRect(0, 0, cssW, cssH);
  ctx.font = "11px system-ui, sans-serif";
  const left = 48, right = series.some((s) => s.axis === "right") ? 48 : 12, top = 22, bottom = 26;
  const w = cssW - left - right, h = cssH - top - bottom;
  const all = series.flatMap((s) => s.points.filter((p) => Number.isFinite(p[1])));
  if (!all.length) {
    ctx.fillStyle = AXIS;
    ctx.fillText(empty, left + 8, top + h / 2);
    canvas.dataset.points = "0";
    return;
  }
  const xs = all.map((p) => p[0]);
  const x0 = Math.min(xMin, ...xs), x1 = Math.max(xMax ?? 0, ...xs, x0 + 1e-9);
  const yRange = (axis) => {
    const ys = series.filter((s) => (s.axis || "left") === axis).flatMap((s) => s.points.map((p) => p[1]).filter(Number.isFinite));
    return niceRange(Math.min(...ys), Math.max(...ys));
  };
  const ranges = { left: yRange("left"), right: series.some((s) => s.axis === "right") ? yRange("right") : null };
  const px = (x) => left + ((x - x0) / (x1 - x0 || 1)) * w;
  const py = (y, axis) => {
    const [lo, hi] = ranges[axis];
    return top + h - ((y - lo) / (hi - lo || 1)) * h;
  };

  ctx.strokeStyle = GRID;
  ctx.fillStyle = AXIS;
  ctx.lineWidth = 1;
  const step = (range, count = 4) => (range[1] - range[0]) / count;
  for (const t of ticks(...ranges.left)) {
    const y = py(t, "left");
    ctx.beginPath(); ctx.moveTo(left, y); ctx.lineTo(left + w, y); ctx.stroke();
    ctx.textAlign = "right"; ctx.fillText(label(t, step(ranges.left)), left - 6, y + 4);
  }
  if (ranges.right) {
    for (const t of ticks(...ranges.right)) {
      ctx.textAlign = "left"; ctx.fillText(label(t, step(ranges.right)), left + w + 6, py(t, "right") + 4);
    }
  }
  const xCount = Math.min(6, Math.max(1, Math.ceil(x1 - x0)));
  for (const t of ticks(x0, x1, xCount)) {
    ctx.textAlign = "center"; ctx.fillText(label(t, step([x0, x1], xCount)), px(t), top + h + 15);
  }
  ctx.textAlign = "right"; ctx.fillText(xLabel, left + w, top + h + 25 > cssH ? cssH - 2 : top + h + 25);

  let legendX = left;
  let count = 0;
  for (const s of series) {
    const axis = s.axis || "left";
    const points = s.points.filter((p) => Number.isFinite(p[1]));
    count += points.length;
    ctx.strokeStyle = s.colour;
    ctx.fillStyle = s.colour;
    ctx.lineWidth = s.width || 1.6;
    ctx.beginPath();
    points.forEach(([x, y], i) => (i ? ctx.lineTo(px(x), py(y, axis)) : ctx.moveTo(px(x), py(y, axis))));
    ctx.stroke();
    if (s.dots || points.length === 1) {
      for (const [x, y] of points) { ctx.beginPath(); ctx.arc(px(x), py(y, axis), 3, 0, 2 * Math.PI); ctx.fill(); }
    }
    ctx.textAlign = "left";
    ctx.fillRect(legendX, 7, 10, 3);
    ctx.fillStyle = AXIS;
    const text = `${s.name}${axis === "right" ? " (right)" : ""}`;
    ctx.fillText(text, legendX + 14, 12);
    legendX += 24 + ctx.measureText(text).width;
  }
  canvas.dataset.points = String(count);
}
