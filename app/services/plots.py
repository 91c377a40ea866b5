"""Error plots of a per-sample table: histograms, error vs heading, error vs distance, and the
LED probabilities split by the true state; as data for the page's charts (`plot_data`) and as
PNG pictures for export (matplotlib, Agg).
"""

from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

PLOTS = {
    "histograms": "Error histograms",
    "heading": "Error vs true heading",
    "distance": "Error vs distance",
    "leds": "LED probabilities by true state",
}
UV_COLOUR = "#1f6fb4"
PSI_COLOUR = "#c2571a"


def render_plot(kind: str, table: pd.DataFrame, title: str = "") -> bytes:
    """PNG bytes of plot `kind` (a key of PLOTS) over the visible rows of a per-sample table."""
    vis = table[table["visible"].astype(bool)] if len(table) else table
    fig = {
        "histograms": _histograms,
        "heading": _vs_heading,
        "distance": _vs_distance,
        "leds": _leds,
    }[kind](vis, table)
    if title:
        fig.suptitle(title, fontsize=10, x=0.01, ha="left")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def _finite(values: pd.Series) -> np.ndarray:
    v = values.to_numpy(np.float64)
    return v[np.isfinite(v)]


def _histograms(vis: pd.DataFrame, _: pd.DataFrame):
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    for ax, column, unit, colour in (
        (axes[0], "E_uv", "px", UV_COLOUR),
        (axes[1], "E_psi", "deg", PSI_COLOUR),
    ):
        values = _finite(vis[column]) if column in vis else np.zeros(0)
        if len(values):
            top = np.percentile(values, 99) if column == "E_uv" else 180.0
            ax.hist(np.clip(values, 0, top), bins=40, range=(0, top), color=colour, alpha=0.85)
            median = float(np.median(values))
            ax.axvline(median, color="black", lw=1, ls="--")
            ax.text(median, ax.get_ylim()[1] * 0.92, f" median {median:.1f} {unit}", fontsize=8)
        ax.set_xlabel(f"{column} [{unit}]")
        ax.set_ylabel("visible samples")
        ax.grid(alpha=0.25)
        ax.set_title(f"{column}, n = {len(values)}", fontsize=9)
    return fig


def _binned(ax, x: np.ndarray, y: np.ndarray, edges: np.ndarray, colour: str, label: str) -> None:
    """Scatter plus the median and interquartile band per bin."""
    ax.scatter(x, y, s=4, alpha=0.18, color=colour, linewidths=0)
    centres, med, lo, hi = [], [], [], []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        sel = (x >= a) & (x < b) & np.isfinite(y)
        if sel.sum() >= 3:
            centres.append((a + b) / 2)
            q = np.percentile(y[sel], [25, 50, 75])
            lo.append(q[0])
            med.append(q[1])
            hi.append(q[2])
    if centres:
        ax.fill_between(centres, lo, hi, color=colour, alpha=0.22, lw=0)
        ax.plot(centres, med, color=colour, lw=2, label=f"median {label} (IQR band)")
        ax.legend(fontsize=7, loc="upper right")


def _error_panels(axes, vis: pd.DataFrame, x: np.ndarray, edges: np.ndarray, xlabel: str) -> None:
    """E_uv and E_psi binned along `x`, one panel each (median line with an IQR band)."""
    for ax, column, unit, colour in (
        (axes[0], "E_uv", "px", UV_COLOUR),
        (axes[1], "E_psi", "deg", PSI_COLOUR),
    ):
        y = vis[column].to_numpy(np.float64) if len(vis) else np.zeros(0)
        _binned(ax, x, y, edges, colour, column)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(f"{column} [{unit}]")
        ax.grid(alpha=0.25)
        if column == "E_uv" and len(y[np.isfinite(y)]):
            ax.set_ylim(0, np.percentile(y[np.isfinite(y)], 99) * 1.05 + 1e-6)
        if column == "E_psi":
            ax.set_ylim(0, 180)


def _vs_heading(vis: pd.DataFrame, _: pd.DataFrame):
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2), sharex=True)
    psi = np.degrees(vis["psi_true"].to_numpy(np.float64)) if len(vis) else np.zeros(0)
    edges = np.linspace(-180, 180, 25)
    _error_panels(axes, vis, psi, edges, "true heading psi [deg]  (0 = camera sees the front)")
    for ax in axes:
        ax.set_xticks(np.arange(-180, 181, 90))
    return fig


def _vs_distance(vis: pd.DataFrame, _: pd.DataFrame):
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2), sharex=True)
    depth = vis["depth"].to_numpy(np.float64) if len(vis) else np.zeros(0)
    finite = depth[np.isfinite(depth)]
    top = float(np.percentile(finite, 99)) if len(finite) else 1.0
    edges = np.linspace(0, max(top, 0.5), 16)
    _error_panels(axes, vis, depth, edges, "distance to the peer (camera depth) [m]")
    return fig


def _led_columns(vis: pd.DataFrame) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """Per LED of the table: its name, predicted p(on), true state, and which samples score it
    (a known label on an LED facing the camera)."""
    names = [c[4:-5] for c in vis.columns if c.startswith("led_") and c.endswith("_prob")]
    out = []
    for name in names:
        scored = np.ones(len(vis), bool)
        for flag in (f"led_{name}_known", f"facing_{name}"):
            if flag in vis:
                scored &= vis[flag].to_numpy(bool)
        prob = vis[f"led_{name}_prob"].to_numpy(np.float64)
        out.append((name, prob, vis[f"led_{name}_true"].to_numpy(np.float64), scored))
    return out


def _leds(vis: pd.DataFrame, _: pd.DataFrame):
    leds = _led_columns(vis)
    fig, axes = plt.subplots(1, max(1, len(leds)), figsize=(9, 2.8), sharey=True, squeeze=False)
    for ax, (name, prob, truth, scored) in zip(axes[0], leds, strict=False):
        for state, colour, label in ((1, "#d62728", "on"), (0, "#555555", "off")):
            sel = scored & (truth == state)
            ax.hist(prob[sel], bins=20, range=(0, 1), alpha=0.6, color=colour, label=label)
        ax.set_title(f"{name} (facing, n = {int(scored.sum())})", fontsize=9)
        ax.set_xlabel("predicted p(on)")
        ax.grid(alpha=0.25)
    axes[0][0].set_ylabel("visible samples")
    axes[0][0].legend(fontsize=7)
    return fig


# --- the same plots as data, for the page's interactive charts ---

MAX_POINTS = 4000  # scatter points per plot: more adds nothing the eye can see, only bytes


def plot_data(kind: str, table: pd.DataFrame, seed: int = 0) -> dict:
    """Plot `kind` as panels of series (bars, scatter points, median and quartile lines) over the
    visible rows; scatter points name their table position in `positions` so a click can open
    the frame. JSON-ready: NaN becomes None."""
    vis = table[table["visible"].astype(bool)] if len(table) else table
    panels, positions, note = {
        "histograms": _histogram_data,
        "heading": _heading_data,
        "distance": _distance_data,
        "leds": _led_data,
    }[kind](vis, seed)
    return {"kind": kind, "panels": panels, "positions": positions, "note": note}


def _clean(values: np.ndarray) -> list[float | None]:
    return [round(float(v), 4) if np.isfinite(v) else None for v in values]


def _histogram_data(vis: pd.DataFrame, _: int) -> tuple[list[dict], list[int], str]:
    panels = []
    for column, unit, colour in (("E_uv", "px", UV_COLOUR), ("E_psi", "deg", PSI_COLOUR)):
        values = _finite(vis[column]) if column in vis else np.zeros(0)
        top = (
            (float(np.percentile(values, 99)) if column == "E_uv" else 180.0)
            if len(values)
            else 1.0
        )
        counts, edges = np.histogram(np.clip(values, 0, top), bins=40, range=(0, max(top, 1e-6)))
        median = float(np.median(values)) if len(values) else float("nan")
        panels.append({
            "title": f"{column}, n = {len(values)}, median {median:.1f} {unit}",
            "x_label": f"{column} [{unit}]",
            "y_label": "visible samples",
            "series": [{
                "name": "samples", "kind": "bars", "colour": colour,
                "x": _clean((edges[:-1] + edges[1:]) / 2), "y": _clean(counts.astype(float)),
            }],
        })  # fmt: skip
    return panels, [], ""


def _sampled(n: int, seed: int) -> np.ndarray:
    """Positions 0..n-1, at most MAX_POINTS of them (a fixed random subset, in order)."""
    if n <= MAX_POINTS:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, MAX_POINTS, replace=False))


def _binned_data(
    vis: pd.DataFrame, x: np.ndarray, edges: np.ndarray, x_label: str, seed: int
) -> tuple[list[dict], list[int], str]:
    """E_uv and E_psi along `x`: a scatter of samples with the median and quartiles per bin."""
    keep = _sampled(len(vis), seed)
    positions = [int(p) for p in vis.index.to_numpy()[keep]]
    panels = []
    for column, unit, colour in (("E_uv", "px", UV_COLOUR), ("E_psi", "deg", PSI_COLOUR)):
        y = vis[column].to_numpy(np.float64) if len(vis) else np.zeros(0)
        centres, quartiles = [], []
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            sel = (x >= a) & (x < b) & np.isfinite(y)
            if sel.sum() >= 3:
                centres.append((a + b) / 2)
                quartiles.append(np.percentile(y[sel], [25, 50, 75]))
        q = np.array(quartiles).reshape(-1, 3)
        series = [{
            "name": "sample", "kind": "scatter", "colour": colour, "pick": True,
            "x": _clean(x[keep]), "y": _clean(y[keep]), "sample": list(range(len(keep))),
        }]  # fmt: skip
        for k, name in ((1, "median"), (0, "25%"), (2, "75%")):
            series.append({
                "name": name, "kind": "line", "colour": "#e8ecf2" if k == 1 else "#9aa3b2",
                "dash": k != 1, "x": _clean(np.array(centres)), "y": _clean(q[:, k]),
            })  # fmt: skip
        finite = y[np.isfinite(y)]
        top = float(np.percentile(finite, 99)) * 1.05 if column == "E_uv" and len(finite) else 180.0
        panels.append({
            "title": f"{column} [{unit}]", "x_label": x_label, "y_label": f"{column} [{unit}]",
            "y_range": [0.0, max(top, 1e-6)], "series": series,
        })  # fmt: skip
    note = (
        f"a random {len(keep)} of {len(vis)} visible samples shown" if len(keep) < len(vis) else ""
    )
    return panels, positions, note


def _heading_data(vis: pd.DataFrame, seed: int) -> tuple[list[dict], list[int], str]:
    psi = np.degrees(vis["psi_true"].to_numpy(np.float64)) if len(vis) else np.zeros(0)
    label = "true heading psi [deg] (0 = camera sees the front)"
    return _binned_data(vis, psi, np.linspace(-180, 180, 25), label, seed)


def _distance_data(vis: pd.DataFrame, seed: int) -> tuple[list[dict], list[int], str]:
    depth = vis["depth"].to_numpy(np.float64) if len(vis) else np.zeros(0)
    finite = depth[np.isfinite(depth)]
    top = float(np.percentile(finite, 99)) if len(finite) else 1.0
    label = "distance to the peer (camera depth) [m]"
    return _binned_data(vis, depth, np.linspace(0, max(top, 0.5), 16), label, seed)


def _led_data(vis: pd.DataFrame, _: int) -> tuple[list[dict], list[int], str]:
    edges = np.linspace(0, 1, 21)
    centres = _clean((edges[:-1] + edges[1:]) / 2)
    panels = []
    for name, prob, truth, scored in _led_columns(vis):
        series = []
        for state, colour, label in ((1, "#ff3b30", "true on"), (0, "#8a93a3", "true off")):
            counts, _ = np.histogram(prob[scored & (truth == state)], bins=edges)
            series.append({
                "name": label, "kind": "bars", "colour": colour, "x": centres,
                "y": _clean(counts.astype(float)),
            })  # fmt: skip
        panels.append({
            "title": f"{name} (facing, n = {int(scored.sum())})", "x_label": "predicted p(on)",
            "y_label": "visible samples", "series": series,
        })  # fmt: skip
    return panels, [], ""
