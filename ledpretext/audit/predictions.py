"""The model's output per index row, for the audits that compare labels with what the model sees.

A predictions table has one row per index row it covers:

| column | meaning |
|---|---|
| `row` | index row |
| `u_pred`, `v_pred` | position readout (argmax of P) [recording px] |
| `psi_pred` | heading readout [rad] |
| `led_<name>_prob` | LED-on probability readout |
| `p_peak` | share of P_n's mass in the 3x3 cells around its argmax: how sure the model is that a robot is there (P_n is a softmax over cells, so it always sums to one) |
| `held_out` | the model that made this prediction did not train on this row |
| `u_ref_offset`, `v_ref_offset` | that model's own constant offset from the reference point on its validation rows [recording px] (0 where it has none; `reference_offset`) |

`predict_rows` makes one from checkpoints; tests and other callers may build one by hand (only the
columns an audit reads are needed). With several checkpoints each row is predicted by the first
one that did not train on it (cross-fitting: confident learning wants out-of-sample
probabilities, and a network that memorized a wrong label agrees with it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from ledpretext import readout
from ledpretext.checkpoint import Checkpoint, check_led_layout, load_checkpoint
from ledpretext.configio import from_dict
from ledpretext.data import DataConfig, apply_self_mask, decode_frame, read_exclusions, split_index
from ledpretext.errors import ConfigError, LedpretextError
from ledpretext.evaluate import load_model
from ledpretext.recording import Recording


@dataclass(frozen=True)
class TrainedRows:
    """Which rows of a recording a checkpoint trained on, and how that was decided."""

    mask: np.ndarray  # (rows,) bool
    note: str


def trained_rows(ckpt: Checkpoint, rec: Recording) -> TrainedRows:
    """The rows of `rec` in the checkpoint's training split (after its only_visible filter and its
    exclusion list), recomputed from the training config the checkpoint carries."""
    n = len(rec.index)
    try:
        data = from_dict(DataConfig, ckpt.config.get("data", {}), prefix="data.")
    except ConfigError as exc:
        return TrainedRows(np.ones(n, bool), f"unreadable data config ({exc}): all rows in-sample")
    name = Path(rec.path).name
    known = [Path(p) for p in data.all_recordings()]
    if not any(_same_file(p, rec.path) for p in known):
        if any(p.name == name for p in known):
            note = f"trained on a recording named {name} elsewhere: all rows treated as in-sample"
            return TrainedRows(np.ones(n, bool), note)
        return TrainedRows(np.zeros(n, bool), "the checkpoint never saw this recording")
    table = split_index(rec, data)
    mask = (table["split"] == "train").to_numpy().copy()  # pandas may hand out a read-only view
    if data.only_visible:
        mask &= table["visible"].to_numpy(bool)
    note = "training split recomputed from the checkpoint's data config"
    if data.exclude is not None:
        try:
            excluded = read_exclusions(data.exclude)
        except ConfigError:
            note += f"; its exclusion list {data.exclude} is not readable here (ignored)"
        else:
            rows = np.array([row for rec_name, row in excluded if rec_name == name], np.int64)
            rows = rows[(rows >= 0) & (rows < n)]
            mask[rows] = False
            note += f"; {len(rows)} rows left out by its exclusion list"
    return TrainedRows(mask, note)


def _same_file(a: Path, b: Path) -> bool:
    try:
        return Path(a).resolve() == Path(b).resolve()
    except OSError:
        return False


def assign_models(trained: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(model index per row, held_out per row): the first model that did not train on a row."""
    stacked = np.stack(trained)  # (models, rows)
    held = ~stacked
    any_held = held.any(axis=0)
    first = np.where(any_held, held.argmax(axis=0), 0)
    return first, np.asarray(any_held, bool)


def predict_rows(
    rec: Recording,
    checkpoints: Sequence[Path],
    *,
    device: str | torch.device = "cpu",
    batch_size: int = 64,
    progress: bool = False,
) -> tuple[pd.DataFrame, list[str]]:
    """The predictions table for every row of `rec`, and one note per checkpoint.

    Frames that do not decode get no prediction (NaN); the data audit reports them.
    """
    if not checkpoints:
        raise ValueError("give at least one checkpoint")
    ckpts = [load_checkpoint(p) for p in checkpoints]
    for ckpt in ckpts:
        for robot in rec.robots.values():
            check_led_layout(ckpt, robot, rec.path)
    trained = [trained_rows(c, rec) for c in ckpts]
    model_of_row, held_out = assign_models([t.mask for t in trained])
    index = rec.index
    names = rec.led_names
    out = pd.DataFrame({"row": index["row"].to_numpy(), "held_out": held_out})
    columns = ["u_pred", "v_pred", "psi_pred", *(f"led_{k}_prob" for k in names), "p_peak"]
    # Each model predicts the rows it did not train on (and the first one the rows none held out).
    asked = ~np.stack([t.mask for t in trained])
    asked[0] |= ~held_out
    preds = np.full((len(ckpts), len(index), len(columns)), np.nan)
    notes = [f"{p}: {t.note}" for p, t in zip(checkpoints, trained, strict=True)]
    bar = tqdm(
        total=int(asked.sum()), desc="predict", unit="row", disable=not progress, leave=False
    )
    for k, ckpt in enumerate(ckpts):
        rows = np.flatnonzero(asked[k])
        if len(rows):
            preds[k, rows] = _predict(rec, ckpt, rows, device, batch_size, bar)
    bar.close()
    # Position, heading and presence from one model: two models' peaks may sit on different parts
    # of the robot, and their average on neither. LED probabilities pool every model that held the
    # row out (docs/audits.md): the label audit's precision is limited by the model's own errors.
    values = preds[model_of_row, np.arange(len(index))]
    leds = slice(3, 3 + len(names))
    values[:, leds] = ensemble_leds(preds[:, :, leds])
    if len(ckpts) > 1:
        pooled = asked.sum(axis=0)
        notes.append(
            f"LED probabilities: mean logit of {pooled.min()}-{pooled.max()} models per row "
            f"({np.mean(pooled > 1):.0%} of rows from more than one)"
        )
    for j, column in enumerate(columns):
        out[column] = values[:, j]
    shares = []
    for path, ckpt in zip(checkpoints, ckpts, strict=True):
        share, note = reference_offset(ckpt, Path(rec.path), device, batch_size)
        shares.append(share or (0.0, 0.0))
        notes.append(f"{path}: {note}")
    widths = np.array([rec.cameras[c].width for c in index["camera"]], np.float64)
    heights = np.array([rec.cameras[c].height for c in index["camera"]], np.float64)
    share_of_row = np.array(shares)[model_of_row]
    out["u_ref_offset"] = share_of_row[:, 0] * widths
    out["v_ref_offset"] = share_of_row[:, 1] * heights
    return out, notes


def reference_offset(
    ckpt: Checkpoint, audited: Path, device: str | torch.device, batch_size: int = 64
) -> tuple[tuple[float, float] | None, str]:
    """The checkpoint's constant offset from the reference point on its validation rows with a
    visible peer, as shares of the image width and height, and a note saying where it came from.

    The constant c of d = c + k / depth (projection.fit_offsets), on validation recordings other
    than the audited one: a pretext model's P sits a cell or two off the reference point at every
    distance, which the calibration audit would otherwise report as the camera's. The audit then
    asks whether the audited camera differs from the recordings the model was validated on.
    None (no correction) when those recordings are not here or have no such rows.
    """
    from ledpretext.audit.projection import fit_offsets, robust_rows  # it imports `aligned`

    try:
        data = from_dict(DataConfig, ckpt.config.get("data", {}), prefix="data.")
    except ConfigError as exc:
        return None, f"no reference offset (unreadable data config: {exc})"
    du, dv, depth, widths, heights = [], [], [], [], []
    with tqdm(disable=True) as bar:
        for path in data.all_recordings():
            if _same_file(Path(path), audited) or not Path(path).is_file():
                continue
            try:
                with Recording.open(Path(path)) as rec:
                    table = split_index(rec, data)
                    rows = np.flatnonzero(
                        (table["split"] == "val").to_numpy() & table["visible"].to_numpy(bool)
                    )
                    if not len(rows):
                        continue
                    pred = _predict(rec, ckpt, rows, device, batch_size, bar)
                    cams = table["camera"].to_numpy()[rows]
                    widths.append([rec.cameras[c].width for c in cams])
                    heights.append([rec.cameras[c].height for c in cams])
                    du.append(pred[:, 0] - table["u"].to_numpy()[rows])
                    dv.append(pred[:, 1] - table["v"].to_numpy()[rows])
                    depth.append(table["depth"].to_numpy()[rows])
            except LedpretextError:
                continue  # an unreadable validation recording gives no reference
    if not du:
        return None, "no reference offset (no validation rows of other recordings here)"
    u, v, d = np.concatenate(du), np.concatenate(dv), np.concatenate(depth)
    ok = robust_rows(u, v, d)
    if ok.sum() < 30:
        return None, f"no reference offset (only {int(ok.sum())} validation rows)"
    w, h = np.concatenate(widths)[ok], np.concatenate(heights)[ok]
    c, _ = fit_offsets(u[ok] / w, v[ok] / h, 1.0 / d[ok])
    note = (
        f"own offset on {int(ok.sum())} validation rows: ({c[0]:+.3f}, {c[1]:+.3f}) of the image "
        "(subtracted before the calibration audit)"
    )
    return (float(c[0]), float(c[1])), note


def ensemble_leds(probs: np.ndarray) -> np.ndarray:
    """(models, rows, n) LED probabilities, NaN where a model did not predict -> (rows, n): the
    sigmoid of the mean logit of the models that did (NaN where none did)."""
    p = np.clip(probs, 1e-6, 1 - 1e-6)
    logit = np.log(p) - np.log1p(-p)
    known = np.isfinite(logit)
    count = known.sum(axis=0)
    mean = np.where(known, logit, 0.0).sum(axis=0) / np.maximum(count, 1)
    return np.where(count > 0, 1.0 / (1.0 + np.exp(-mean)), np.nan)


def _predict(
    rec: Recording,
    ckpt: Checkpoint,
    rows: np.ndarray,
    device: str | torch.device,
    batch_size: int,
    bar: tqdm,
) -> np.ndarray:
    """(len(rows), 4 + n + 1) readouts of one checkpoint, in recording pixels."""
    device = torch.device(device)
    model, p_norm = load_model(ckpt, device)
    mask = ckpt.config.get("data", {}).get("self_mask", DataConfig().self_mask)
    self_mask = None if mask is None else tuple(float(x) for x in mask)
    size = tuple(model.input_size)
    index = rec.index
    n_out = 4 + len(rec.led_names)
    result = np.full((len(rows), n_out), np.nan)
    for start in range(0, len(rows), batch_size):
        part = rows[start : start + batch_size]
        images, ok = [], []
        for i, row in enumerate(part):
            try:
                images.append(decode_frame(rec.jpeg(int(row)), size))  # type: ignore[arg-type]
                ok.append(i)
            except LedpretextError:
                continue  # undecodable: no prediction (the data audit names it)
        bar.update(len(part))
        if not images:
            continue
        batch = np.stack(images)
        apply_self_mask(batch, self_mask)  # type: ignore[arg-type]
        tensor = torch.from_numpy(batch).permute(0, 3, 1, 2).float().div_(255.0).to(device)
        with torch.no_grad():
            out = model(tensor)
            p_n = readout.normalize_p(out.p_logit, out.p, p_norm)  # type: ignore[arg-type]
            uv = readout.position(out.p_logit, model.stride).cpu().numpy()
            psi = readout.heading(p_n, out.sin, out.cos).cpu().numpy()
            leds = readout.led_probabilities(p_n, out.led).cpu().numpy()
            peak = peak_mass(p_n).cpu().numpy()
        cams = index["camera"].to_numpy()[part[ok]]
        sx = np.array([rec.cameras[c].width / size[0] for c in cams])
        sy = np.array([rec.cameras[c].height / size[1] for c in cams])
        result[start + np.array(ok)] = np.column_stack(
            [uv[:, 0] * sx, uv[:, 1] * sy, psi, leds, peak]
        )
    return result


def peak_mass(p_n: torch.Tensor) -> torch.Tensor:
    """(B,) mass of the normalized map (B, h, w) in the 3x3 cells around its argmax."""
    pooled = torch.nn.functional.avg_pool2d(p_n[:, None], 3, stride=1, padding=1) * 9.0
    at = p_n.flatten(1).argmax(dim=1)
    return pooled.flatten(1).gather(1, at[:, None])[:, 0]


def aligned(predictions: pd.DataFrame, index: pd.DataFrame, column: str) -> np.ndarray:
    """`column` of the predictions for every index row (NaN, or False for held_out, if absent)."""
    if column not in predictions:
        return np.full(len(index), np.nan)
    series = pd.Series(predictions[column].to_numpy(), index=predictions["row"].to_numpy())
    values = series.reindex(index["row"].to_numpy()).to_numpy()
    if column == "held_out":
        return np.asarray(pd.Series(values).fillna(False).to_numpy(bool))
    return values.astype(np.float64)
