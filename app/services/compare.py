"""Runs side by side: Table I over chosen evaluations (replicas grouped), the frames where one
checkpoint does worse than another, and the difference of their P maps on one frame (pure).

Replicas are evaluations of runs whose training configs differ only in what makes a replica
(the seed, where it ran), made with the same kind of checkpoint (best, last, epoch_003) on the
same frames (split and recordings). A group is named after its loss kind and, where several
groups share that name, after the fields that tell them apart.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import cv2
import numpy as np
import pandas as pd

from app.services.inference import FrameMaps
from ledpretext.configio import flatten

# Training-config fields that replicas may differ in (and that say nothing about the model).
REPLICA_FIELDS = frozenset({"seed", "run_dir", "resume", "progress", "threads", "device"})


@dataclass(frozen=True)
class EvalItem:
    """An evaluation to compare, with what grouping needs to know about it."""

    eval_id: str
    run: str
    config: Mapping[str, Any]  # training config of its checkpoint ({} when unknown)
    checkpoint: str  # file name stem: best, last, epoch_003
    split: str
    recordings: tuple[str, ...]  # file names


def model_fields(item: EvalItem) -> dict[str, Any]:
    """What makes an evaluation's model (and frames) what it is; replicas share all of it."""
    fields = {
        k: v for k, v in flatten(item.config).items() if k.split(".")[0] not in REPLICA_FIELDS
    }
    fields["data.recordings"] = sorted(
        str(p).rsplit("/", 1)[-1] for p in fields.get("data.recordings") or []
    )
    for key in ("data.train_recordings", "data.val_recordings", "data.test_recordings"):
        if key in fields:
            fields[key] = sorted(str(p).rsplit("/", 1)[-1] for p in fields[key] or [])
    return fields | {
        "checkpoint": item.checkpoint,
        "eval.split": item.split,
        "eval.recordings": sorted(item.recordings),
    }


def group_replicas(items: Sequence[EvalItem]) -> dict[str, list[EvalItem]]:
    """Label -> replicas, in the order first seen. A run counts once per group; a second
    evaluation of the same run (not a replica) gets a group of its own."""
    groups: list[tuple[dict[str, Any], list[EvalItem]]] = []
    for item in items:
        fields = model_fields(item) if item.config else {"eval": item.eval_id}
        for known, members in groups:
            if known == fields and all(m.run != item.run for m in members):
                members.append(item)
                break
        else:
            groups.append((fields, [item]))
    labels = _labels([fields for fields, _ in groups], [members for _, members in groups])
    return {label: members for label, (_, members) in zip(labels, groups, strict=True)}


def _labels(fields: Sequence[dict[str, Any]], members: Sequence[list[EvalItem]]) -> list[str]:
    """'Pretext', or 'Pretext (model.builder=cpu_160x90)' where several groups are Pretext."""
    base = [
        str(f.get("loss.kind", "")).capitalize() or m[0].eval_id
        for f, m in zip(fields, members, strict=True)
    ]
    out = []
    for k, name in enumerate(base):
        rivals = [j for j, other in enumerate(base) if other == name and j != k]
        if not rivals:
            out.append(name)
            continue
        keys = sorted(
            {key for j in rivals for key in set(fields[k]) | set(fields[j])
             if fields[k].get(key) != fields[j].get(key)},
            key=lambda key: (key.count("."), key),
        )  # fmt: skip
        shown = ", ".join(f"{key}={_short(fields[k].get(key))}" for key in keys[:3])
        out.append(f"{name} ({shown})" if shown else f"{name} ({members[k][0].run})")
    # Still equal (a second evaluation of one run, same config): name it by its evaluation.
    seen: set[str] = set()
    for k, label in enumerate(list(out)):
        if label in seen:
            out[k] = f"{label} · {members[k][0].eval_id}"
        seen.add(label)
    return out


def _short(value: Any) -> str:
    if isinstance(value, list):
        return "+".join(str(v) for v in value) or "[]"
    if isinstance(value, float):
        return f"{value:g}"
    return json.dumps(value) if value is None or isinstance(value, bool) else str(value)


# --- B worse than A ---


def rank_frames(a: pd.DataFrame, b: pd.DataFrame, by: str) -> pd.DataFrame:
    """Visible frames both per-sample tables cover, B's error minus A's in `by`, worst first."""
    keep = ["row", "t_ns", "camera", "E_uv", "E_psi"]
    left = a.loc[a["visible"].astype(bool), keep].drop_duplicates("row")
    right = b.loc[b["visible"].astype(bool), keep].drop_duplicates("row")
    both = left.merge(right[["row", "E_uv", "E_psi"]], on="row", suffixes=("_a", "_b"))
    both = both[np.isfinite(both[f"{by}_a"]) & np.isfinite(both[f"{by}_b"])].copy()
    both["delta"] = both[f"{by}_b"] - both[f"{by}_a"]
    return both.sort_values(["delta", "row"], ascending=[False, True], kind="stable")


# --- P difference ---


def p_on_frame(maps: FrameMaps, width: int, height: int) -> np.ndarray:
    """P on the frame's pixels (height, width); NaN where the output grid stops short."""
    h, w = maps.grid
    sy, sx = maps.stride
    in_w, in_h = maps.input_size
    ext_w = min(width, round(w * sx * width / in_w))
    ext_h = min(height, round(h * sy * height / in_h))
    out = np.full((height, width), np.nan, np.float32)
    if ext_w > 0 and ext_h > 0:
        out[:ext_h, :ext_w] = cv2.resize(
            maps.p.astype(np.float32), (ext_w, ext_h), interpolation=cv2.INTER_NEAREST
        )
    return out


@lru_cache(maxsize=1)
def _diverging_lut() -> np.ndarray:
    """256 BGR colours from blue (A's P higher) through white to red (B's higher)."""
    import matplotlib

    rgb = matplotlib.colormaps["RdBu_r"](np.linspace(0, 1, 256))[:, :3]
    return (rgb[:, ::-1] * 255).astype(np.uint8)


def render_p_difference(
    rgb: np.ndarray, p_a: np.ndarray, p_b: np.ndarray, out_width: int | None = None
) -> np.ndarray:
    """P_B - P_A over the dimmed grey frame (BGR): red where B believes more, blue where A does;
    opacity grows with the difference. A bar bottom left gives the scale (-1..1)."""
    diff = p_b - p_a
    height, width = rgb.shape[:2]
    grey = cv2.cvtColor(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2BGR)
    base = (grey.astype(np.float32) * 0.55).astype(np.uint8)
    finite = np.isfinite(diff)
    d = np.where(finite, np.clip(diff, -1.0, 1.0), 0.0)
    index = np.round((d + 1.0) * 127.5).astype(np.uint8)
    colour = _diverging_lut()[index]
    alpha = np.where(finite, np.clip(np.abs(d) * 2.0, 0.0, 0.9), 0.0)[..., None]
    img = (base * (1 - alpha) + colour * alpha).astype(np.uint8)
    if out_width and out_width != width:
        out_h = max(1, round(height * out_width / width))
        img = cv2.resize(img, (out_width, out_h), interpolation=cv2.INTER_LINEAR)
    largest = float(np.nanmax(np.abs(diff))) if finite.any() else 0.0
    _scale_bar(img, largest)
    return img


def _scale_bar(img: np.ndarray, largest: float) -> None:
    ui = max(0.6, img.shape[1] / 640.0)
    w, h = int(120 * ui), max(6, int(8 * ui))
    x0, y0 = int(10 * ui), img.shape[0] - int(14 * ui) - h
    top = max(0, y0 - int(18 * ui))
    cv2.rectangle(img, (x0 - 6, top), (x0 + w + 6, img.shape[0] - 2), (24, 24, 28), -1)
    ramp = _diverging_lut()[np.linspace(0, 255, w).astype(np.uint8)][None, :, :]
    img[y0 : y0 + h, x0 : x0 + w] = np.repeat(ramp, h, axis=0)
    font, size, colour = cv2.FONT_HERSHEY_SIMPLEX, 0.34 * ui, (235, 235, 235)
    cv2.putText(img, f"P_B - P_A (max |d| {largest:.2f})", (x0, y0 - int(5 * ui)), font, size,
                colour, 1, cv2.LINE_AA)  # fmt: skip
    cv2.putText(img, "-1 A", (x0, y0 + h + int(11 * ui)), font, size, colour, 1, cv2.LINE_AA)
    cv2.putText(img, "B +1", (x0 + w - int(28 * ui), y0 + h + int(11 * ui)), font, size, colour,
                1, cv2.LINE_AA)  # fmt: skip
