"""Evaluation metrics on numpy arrays: errors, LED AUC, bootstrap intervals, summaries (pure).

`summarize` reads the per-sample table of `evaluate.per_sample_table` (one row per frame):
- `visible` (bool): the target robot is visible; only these rows are scored.
- `E_uv` [px] and `E_psi` [deg]: per-frame errors (`position_error`, `heading_error`).
- `presence` (optional): the "peer in view" score; `presence_auc` is its ROC AUC against
  `visible` over all rows.
- for each LED <x>: `led_<x>_prob` (predicted on-probability), `led_<x>_true` (0/1 label), and
  optionally `led_<x>_known` (bool: the label exists) and `facing_<x>` (bool: the LED faces the
  camera, `geometry.leds_facing_camera`); a missing optional column counts as all True.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Final

import numpy as np
import pandas as pd
from scipy.stats import rankdata

from ledpretext.geometry import angle_difference

COL_VISIBLE: Final = "visible"
COL_E_UV: Final = "E_uv"
COL_E_PSI: Final = "E_psi"
COL_PRESENCE: Final = "presence"


def led_column(name: str, what: str) -> str:
    """Column of LED `name`: what = "prob", "true", "known" or "facing"."""
    return f"facing_{name}" if what == "facing" else f"led_{name}_{what}"


def position_error(pred_uv: np.ndarray, true_uv: np.ndarray) -> np.ndarray:
    """(N,) Euclidean image-space distance [px] between (N, 2) predicted and true (u, v)."""
    return np.linalg.norm(np.asarray(pred_uv, float) - np.asarray(true_uv, float), axis=-1)


def heading_error(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """(N,) absolute heading error [deg] in [0, 180], correct across the +-180 deg seam (rad in)."""
    return np.degrees(angle_difference(pred, true))


def led_auc(prob: np.ndarray, truth: np.ndarray, mask: np.ndarray | None = None) -> float:
    """ROC AUC of LED-on probabilities against 0/1 labels over the entries where `mask` is True.

    Mann-Whitney form with average ranks for ties (a constant predictor scores 0.5). Returns NaN
    when the selected entries hold a single class (AUC is undefined).
    """
    prob = np.asarray(prob, dtype=np.float64).ravel()
    truth = np.asarray(truth).ravel()
    keep = np.isfinite(prob) & np.isfinite(truth.astype(np.float64))
    if mask is not None:
        keep &= np.asarray(mask, dtype=bool).ravel()
    prob, positive = prob[keep], truth[keep].astype(bool)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(prob)
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def bootstrap_ci(
    values: np.ndarray,
    stat: Callable[..., Any] = np.median,
    n: int = 2000,
    alpha: float = 0.05,
    seed: int | None = 0,
) -> tuple[float, float]:
    """Percentile bootstrap (1 - alpha) interval of `stat` over the finite `values`.

    `stat` is called as stat(resamples, axis=1) when it accepts `axis` (numpy reductions do),
    otherwise once per resample. Returns (nan, nan) for no finite values.
    """
    values = np.asarray(values, dtype=np.float64).ravel()
    values = values[np.isfinite(values)]
    if len(values) == 0:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    resamples = values[rng.integers(0, len(values), size=(n, len(values)))]
    try:
        stats = np.asarray(stat(resamples, axis=1), dtype=np.float64)
    except TypeError:
        stats = np.array([stat(row) for row in resamples], dtype=np.float64)
    lo, hi = np.quantile(stats, [alpha / 2, 1 - alpha / 2])
    return float(lo), float(hi)


def _led_names(df: pd.DataFrame) -> list[str]:
    """LEDs that have both a probability and a label column, in column order."""
    names = [c[4:-5] for c in df.columns if c.startswith("led_") and c.endswith("_prob")]
    return [name for name in names if led_column(name, "true") in df]


def _bool_column(df: pd.DataFrame, column: str) -> np.ndarray:
    return df[column].to_numpy(bool) if column in df else np.ones(len(df), bool)


def summarize(
    per_sample: pd.DataFrame,
    *,
    uv_threshold_px: float = 30.0,
    n_bootstrap: int = 2000,
    alpha: float = 0.05,
    seed: int | None = 0,
) -> dict[str, float]:
    """Table-I numbers over visible frames, with (1 - alpha) bootstrap CIs of the medians.

    Keys: n_visible; E_uv_median, E_uv_mean, E_uv_median_lo, E_uv_median_hi and the same for
    E_psi; E_uv_share_under_<t>px; led_auc (all facing, known LED labels of visible frames pooled)
    and led_auc_<x> per LED. A missing error column gives NaN entries, so a table without pose
    truth still summarizes its LEDs.
    """
    vis = per_sample[_bool_column(per_sample, COL_VISIBLE)]
    out: dict[str, float] = {"n_visible": float(len(vis))}
    for col in (COL_E_UV, COL_E_PSI):
        vals = vis[col].to_numpy(np.float64) if col in vis else np.array([])
        finite = vals[np.isfinite(vals)]
        out[f"{col}_median"] = float(np.median(finite)) if len(finite) else float("nan")
        out[f"{col}_mean"] = float(np.mean(finite)) if len(finite) else float("nan")
        lo, hi = bootstrap_ci(finite, np.median, n_bootstrap, alpha, seed)
        out[f"{col}_median_lo"], out[f"{col}_median_hi"] = lo, hi
        if col == COL_E_UV:
            share = float(np.mean(finite < uv_threshold_px)) if len(finite) else float("nan")
            out[f"{col}_share_under_{uv_threshold_px:g}px"] = share

    probs, truths, masks = [], [], []
    for name in _led_names(vis):
        prob = vis[led_column(name, "prob")].to_numpy(np.float64)
        truth = vis[led_column(name, "true")].to_numpy(np.float64)
        scored = _bool_column(vis, led_column(name, "facing")) & _bool_column(
            vis, led_column(name, "known")
        )
        out[f"led_auc_{name}"] = led_auc(prob, truth, scored)
        probs.append(prob)
        truths.append(truth)
        masks.append(scored)
    out["led_auc"] = (
        led_auc(np.concatenate(probs), np.concatenate(truths), np.concatenate(masks))
        if probs
        else float("nan")
    )
    # Presence against motion-capture visibility, over every frame (in view or not).
    if COL_PRESENCE in per_sample:
        score = per_sample[COL_PRESENCE].to_numpy(np.float64)
        out["presence_auc"] = led_auc(score, _bool_column(per_sample, COL_VISIBLE))
    return out
