"""The model's output per index row, for the audits that compare labels with what the model sees.

A predictions table has one row per index row it covers:

| column | meaning |
|---|---|
| `row` | index row |
| `u_pred`, `v_pred` | position readout (argmax of P) [recording px] |
| `psi_pred` | heading readout [rad] (with `flip_tta`, the test-time flip's) |
| `led_<name>_prob` | LED-on probability readout (with `flip_tta`, the test-time flip's) |
| `p_peak` | share of P_n's mass in the 3x3 cells around its argmax: how sure the model is that a robot is there (P_n is a softmax over cells, so it always sums to one) |
| `p_max_logit` | the largest logit of P: how strongly the model sees a robot anywhere (unlike `p_peak` it does not saturate; the LED audit compares it with the rows where no robot is in view) |
| `held_out` | the model that made this prediction did not train on this row |
| `u_ref_offset`, `v_ref_offset` | that model's own constant offset from the reference point on the recordings of its data config [recording px] (0 where it has none; `reference_offset`) |
| `u_ref_tolerance`, `v_ref_tolerance` | how far that offset moves between those recordings: a 95% prediction interval's half-width [recording px] (0 where unknown) |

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
from scipy import stats
from tqdm import tqdm

from ledpretext.augment import mirror_permutation_for
from ledpretext.checkpoint import Checkpoint, check_led_layout, load_checkpoint
from ledpretext.config import check_exclusion_list
from ledpretext.configio import from_dict
from ledpretext.data import DataConfig, read_exclusions, split_index
from ledpretext.errors import ConfigError, LedpretextError
from ledpretext.predictor import Prediction, Predictor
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
            check_exclusion_list(data.exclude)  # a binary file: ConfigError, not a decode error
            excluded = read_exclusions(data.exclude)
        except ConfigError:
            note += f"; its exclusion list {data.exclude} is not readable here (ignored)"
        else:
            # An LED entry only hid one label: the model still trained on the frame.
            rows = np.array(
                [row for rec_name, row, led in excluded if rec_name == name and not led], np.int64
            )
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
    flip_tta: bool = False,
) -> tuple[pd.DataFrame, list[str]]:
    """The predictions table for every row of `rec`, and one note per checkpoint.

    Frames that do not decode get no prediction (NaN); the data audit reports them. With
    `flip_tta` each frame is also read mirrored and heading and LED probabilities are the test-time
    flip's (`readout.flip_average`; measured better headings, docs/method.md); position, `p_peak`
    and `p_max_logit` stay the plain pass's, so that they match the model's own reference offset
    (`reference_offset`, plain readout). A robot whose LEDs have no mirror partners is read plainly,
    with a note.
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
    columns = [
        "u_pred", "v_pred", "psi_pred", *(f"led_{k}_prob" for k in names), "p_peak", "p_max_logit"
    ]  # fmt: skip
    # Each model predicts the rows it did not train on (and the first one the rows none held out).
    asked = ~np.stack([t.mask for t in trained])
    asked[0] |= ~held_out
    preds = np.full((len(ckpts), len(index), len(columns)), np.nan)
    notes = [f"{p}: {t.note}" for p, t in zip(checkpoints, trained, strict=True)]
    predictors = [Predictor.from_loaded(c, device=device) for c in ckpts]
    mirrors: list[np.ndarray | None] = []
    for path, ckpt in zip(checkpoints, ckpts, strict=True):
        try:
            mirrors.append(mirror_permutation_for(ckpt.robot) if flip_tta else None)
        except ValueError as exc:
            mirrors.append(None)
            notes.append(f"{path}: read without the test-time flip ({exc})")
    bar = tqdm(
        total=int(asked.sum()), desc="predict", unit="row", disable=not progress, leave=False
    )
    for k, predictor in enumerate(predictors):
        rows = np.flatnonzero(asked[k])
        if len(rows):
            preds[k, rows] = _predict(rec, predictor, rows, batch_size, bar, mirrors[k])
    bar.close()
    # Position and presence from one model: two models' peaks may sit on different parts of the
    # robot, and their average on neither. LED probabilities and heading pool every model that
    # held the row out (docs/audits.md): the label audit's precision is limited by the model's own
    # errors, and it reads an LED only where the heading faces it.
    values = preds[model_of_row, np.arange(len(index))]
    leds = slice(3, 3 + len(names))
    values[:, leds] = ensemble_leds(preds[:, :, leds])
    values[:, 2] = ensemble_headings(preds[:, :, 2])
    if len(ckpts) > 1:
        pooled = asked.sum(axis=0)
        notes.append(
            f"LED probabilities and heading: mean logit and circular mean of "
            f"{pooled.min()}-{pooled.max()} models per row "
            f"({np.mean(pooled > 1):.0%} of rows from more than one)"
        )
    for j, column in enumerate(columns):
        out[column] = values[:, j]
    refs = []
    for path, predictor in zip(checkpoints, predictors, strict=True):
        ref = reference_offset(predictor, Path(rec.path), batch_size)
        refs.append(ref)
        notes.append(f"{path}: {ref.note}")
    widths = np.array([rec.cameras[c].width for c in index["camera"]], np.float64)
    heights = np.array([rec.cameras[c].height for c in index["camera"]], np.float64)
    offset = np.array([r.offset for r in refs])[model_of_row]
    tolerance = np.array([r.tolerance for r in refs])[model_of_row]
    out["u_ref_offset"] = offset[:, 0] * widths
    out["v_ref_offset"] = offset[:, 1] * heights
    out["u_ref_tolerance"] = tolerance[:, 0] * widths
    out["v_ref_tolerance"] = tolerance[:, 1] * heights
    return out, notes


@dataclass(frozen=True)
class ReferenceOffset:
    """A checkpoint's own constant offset from the reference point, as shares of the image
    width and height, and how far it moves between recordings (0, 0 where unknown)."""

    offset: tuple[float, float] = (0.0, 0.0)
    tolerance: tuple[float, float] = (0.0, 0.0)  # 95% prediction interval's half-width, per axis
    note: str = "no reference offset"
    per_recording: tuple[tuple[float, float], ...] = ()  # each recording's own c, same units


def reference_offset(
    predictor: Predictor,
    audited: Path,
    batch_size: int = 64,
    rows_per_recording: int = 600,
) -> ReferenceOffset:
    """The checkpoint's constant offset from the reference point on the recordings it was trained
    and validated with (other than the audited one), and how much it varies between them.

    The constant c of d = c + k / depth (projection.fit_offsets), per recording, on up to
    `rows_per_recording` visible rows spread over it (training rows too: c is where on the robot
    P sits, a habit of the model, not a memorized label). A pretext model's P sits a cell or two
    off the reference point at every distance, which the calibration audit would otherwise report
    as the camera's; and where it sits moves between rooms (with the sides of the robot each room
    shows; docs/audits.md), so the audit needs that spread too. The offset is the mean over
    recordings, the tolerance the half-width of a 95% prediction interval for one more recording
    (`between_rooms`): the audit then asks whether the audited camera is off by more than this
    model's offset moves between rooms. No correction when those recordings are not here.
    """
    from ledpretext.audit.projection import fit_offsets, robust_rows  # it imports `aligned`

    assert predictor.checkpoint is not None
    try:
        data = from_dict(DataConfig, predictor.checkpoint.config.get("data", {}), prefix="data.")
    except ConfigError as exc:
        return ReferenceOffset(note=f"no reference offset (unreadable data config: {exc})")
    per_room: list[np.ndarray] = []
    n_rows = 0
    with tqdm(disable=True) as bar:
        for path in data.all_recordings():
            if _same_file(Path(path), audited) or not Path(path).is_file():
                continue
            try:
                with Recording.open(Path(path)) as rec:
                    index = rec.index
                    rows = np.flatnonzero(index["visible"].to_numpy(bool))
                    if len(rows) > rows_per_recording:
                        rows = rows[np.linspace(0, len(rows) - 1, rows_per_recording).astype(int)]
                    if len(rows) < 30:
                        continue
                    pred = _predict(rec, predictor, rows, batch_size, bar)
                    cams = index["camera"].to_numpy()[rows]
                    w = np.array([rec.cameras[c].width for c in cams], np.float64)
                    h = np.array([rec.cameras[c].height for c in cams], np.float64)
                    du = (pred[:, 0] - index["u"].to_numpy()[rows]) / w
                    dv = (pred[:, 1] - index["v"].to_numpy()[rows]) / h
                    depth = index["depth"].to_numpy()[rows]
            except LedpretextError:
                continue  # an unreadable recording gives no reference
            # robust_rows works in pixels-like units: judge the rows at the image's scale
            ok = robust_rows(du * w, dv * h, depth)
            if ok.sum() < 30:
                continue
            per_room.append(fit_offsets(du[ok], dv[ok], 1.0 / depth[ok])[0])
            n_rows += int(ok.sum())
    if not per_room:
        return ReferenceOffset(
            note="no reference offset (no visible rows of other recordings of its data config here)"
        )
    offset, tolerance = between_rooms(np.array(per_room))
    note = (
        f"own offset on {n_rows} rows of {len(per_room)} recording(s): "
        f"({offset[0]:+.3f}, {offset[1]:+.3f}) of the image (subtracted before the calibration "
        "audit)"
    )
    note += (
        f"; between recordings it moves by up to ({tolerance[0]:.3f}, {tolerance[1]:.3f}) "
        "(95% prediction interval), which the audit tolerates"
        if len(per_room) >= 3  # between_rooms' minimum for a spread
        else "; too few recordings for its spread"
    )
    each = tuple((float(cu), float(cv)) for cu, cv in per_room)
    return ReferenceOffset(offset, tolerance, note, each)


def between_rooms(c: np.ndarray) -> tuple[tuple[float, float], tuple[float, float]]:
    """(m, 2) per-recording offsets -> (mean, half-width of a 95% prediction interval for one
    more recording), per axis; the half-width is (0, 0) below three recordings (no spread to
    speak of)."""
    mean = c.mean(axis=0)
    m = len(c)
    if m < 3:
        return (float(mean[0]), float(mean[1])), (0.0, 0.0)
    half = stats.t.ppf(0.975, m - 1) * c.std(axis=0, ddof=1) * np.sqrt(1 + 1 / m)
    return (float(mean[0]), float(mean[1])), (float(half[0]), float(half[1]))


def ensemble_leds(probs: np.ndarray) -> np.ndarray:
    """(models, rows, n) LED probabilities, NaN where a model did not predict -> (rows, n): the
    sigmoid of the mean logit of the models that did (NaN where none did)."""
    p = np.clip(probs, 1e-6, 1 - 1e-6)
    logit = np.log(p) - np.log1p(-p)
    known = np.isfinite(logit)
    count = known.sum(axis=0)
    mean = np.where(known, logit, 0.0).sum(axis=0) / np.maximum(count, 1)
    return np.where(count > 0, 1.0 / (1.0 + np.exp(-mean)), np.nan)


def ensemble_headings(psi: np.ndarray) -> np.ndarray:
    """(models, rows) headings [rad], NaN where a model did not predict -> (rows,): the circular
    mean of the models that did (NaN where none did)."""
    known = np.isfinite(psi)
    s = np.where(known, np.sin(psi), 0.0).sum(axis=0)
    c = np.where(known, np.cos(psi), 0.0).sum(axis=0)
    return np.where(known.any(axis=0), np.arctan2(s, c), np.nan)


def _predict(
    rec: Recording,
    predictor: Predictor,
    rows: np.ndarray,
    batch_size: int,
    bar: tqdm,
    mirror: np.ndarray | None = None,
) -> np.ndarray:
    """(len(rows), 3 + n + 2) readouts of one checkpoint, in recording pixels: u, v, psi, the LED
    probabilities, p_peak, p_max_logit; with `mirror` (the LED mirror permutation) heading and
    LED probabilities are the test-time flip's, the rest the plain pass's."""
    result = np.full((len(rows), 5 + len(rec.led_names)), np.nan)
    for start in range(0, len(rows), batch_size):
        part = rows[start : start + batch_size]
        jpegs = [rec.jpeg(int(row)) for row in part]
        try:
            pred, ok = predictor.predict(jpegs, flip_mirror=mirror), np.arange(len(part))
        except LedpretextError:  # an undecodable frame: read the others one by one
            pred, ok = _predict_decodable(predictor, jpegs, mirror)
        bar.update(len(part))
        if len(ok):
            result[start + ok] = np.column_stack(
                [pred.uv_plain, pred.psi, pred.led_prob, pred.p_peak, pred.p_max_logit]
            )
    return result


def _predict_decodable(
    predictor: Predictor, jpegs: Sequence[bytes], mirror: np.ndarray | None
) -> tuple[Prediction, np.ndarray]:
    """The frames that decode, and their positions in `jpegs` (the data audit names the rest)."""
    ok = []
    for i, jpeg in enumerate(jpegs):
        try:
            predictor.network_input([jpeg])
        except LedpretextError:
            continue
        ok.append(i)
    return predictor.predict([jpegs[i] for i in ok], flip_mirror=mirror), np.array(ok, np.int64)


def aligned(predictions: pd.DataFrame, index: pd.DataFrame, column: str) -> np.ndarray:
    """`column` of the predictions for every index row (NaN, or False for held_out, if absent)."""
    if column not in predictions:
        return np.full(len(index), np.nan)
    series = pd.Series(predictions[column].to_numpy(), index=predictions["row"].to_numpy())
    values = series.reindex(index["row"].to_numpy()).to_numpy()
    if column == "held_out":
        return np.asarray(pd.Series(values).fillna(False).to_numpy(bool))
    return values.astype(np.float64)
