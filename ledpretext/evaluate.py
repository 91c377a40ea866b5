"""Evaluation: per-sample tables, summaries with bootstrap CIs, and the paper's Table I.

Errors are reported in the recording's own pixels (640x360 for the paper's camera), whatever the
model's input resolution: predictions are scaled back from the input size.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Literal

import numpy as np
import pandas as pd

from ledpretext.augment import mirror_permutation_for
from ledpretext.baselines import DummyMean
from ledpretext.checkpoint import Checkpoint, check_led_layout, load_checkpoint
from ledpretext.config import Range, check_device, check_range
from ledpretext.configio import from_dict
from ledpretext.data import DataConfig, FrameSet, Split, load_frames, split_rows
from ledpretext.errors import CheckpointError, ConfigError, RecordingError
from ledpretext.fsio import atomic_output, output_error, write_text
from ledpretext.metrics import heading_error, position_error, summarize
from ledpretext.predictor import Backend, Predictor, resolve_device
from ledpretext.recording import Recording


@dataclass
class EvalConfig:
    checkpoint: Path  # a .safetensors checkpoint written by `ledpretext train`
    # Recordings to evaluate; empty = the recordings of the checkpoint's own training config.
    recordings: tuple[Path, ...] = ()
    # Which frames: a split of the checkpoint's data config ("test" by default), or "all" frames.
    split: Literal["test", "val", "train", "all"] = "test"
    out_dir: Path | None = None  # default: <run dir>/eval/<split>
    refine: bool = False  # sub-cell position refinement (off for the paper's numbers)
    # Test-time flip: also read each frame mirrored and average the two readouts (off for the
    # paper's numbers; docs/method.md, "Readouts"). Default folder <run>/eval/<split>_flip.
    flip_tta: bool = False
    bootstrap: int = 2000  # bootstrap resamples for the 95% confidence intervals, 1..100000
    device: str = "auto"  # "auto" (cuda if available), "cpu", "cuda", "cuda:N" or "mps"
    # Inference backend (ledpretext.predictor): "auto" takes the fastest that agrees with torch.
    backend: Backend = "auto"
    progress: bool = True

    def validate(self) -> None:
        # 100000 resamples of a large test split already take minutes; more is a typo.
        check_range("bootstrap", self.bootstrap, Range(1, 100_000, integer=True))
        check_device(self.device)


def per_sample_table(
    frames: FrameSet, pred: Mapping[str, np.ndarray], led_names: Sequence[str]
) -> pd.DataFrame:
    """One row per frame: truth, prediction and errors (pixels of the recording's camera)."""
    t = frames.table
    sx = (t["image_width"].to_numpy() / frames.images.shape[3]) if len(t) else 1.0
    sy = (t["image_height"].to_numpy() / frames.images.shape[2]) if len(t) else 1.0
    out = pd.DataFrame(
        {
            "recording": t["recording"].to_numpy() if len(t) else [],
            "row": t["row"].to_numpy() if len(t) else [],
            "t_ns": t["t_ns"].to_numpy() if len(t) else [],
            "camera": t["camera"].to_numpy() if len(t) else [],
            "peer": t["peer"].to_numpy() if len(t) else [],
            "visible": frames.visible.numpy(),
            "depth": t["depth"].to_numpy() if len(t) else [],
            "u_true": frames.u.numpy() * sx,
            "v_true": frames.v.numpy() * sy,
            "psi_true": frames.psi.numpy(),
            "u_pred": pred["u"] * sx,
            "v_pred": pred["v"] * sy,
            "psi_pred": pred["psi"],
            "presence": pred["presence"] if "presence" in pred else np.full(len(t), np.nan),
        }
    )
    out["E_uv"] = position_error(
        out[["u_pred", "v_pred"]].to_numpy(), out[["u_true", "v_true"]].to_numpy()
    )
    out["E_psi"] = heading_error(out["psi_pred"].to_numpy(), out["psi_true"].to_numpy())
    for k, name in enumerate(led_names):
        out[f"led_{name}_prob"] = pred["leds"][:, k] if len(out) else []
        out[f"led_{name}_true"] = frames.leds[:, k].numpy()
        out[f"led_{name}_known"] = frames.led_mask[:, k].numpy()
        out[f"facing_{name}"] = frames.facing[:, k].numpy()
    invisible = ~out["visible"].to_numpy()
    out.loc[invisible, ["E_uv", "E_psi"]] = np.nan  # no pose truth to compare with
    return out


def evaluate(config: EvalConfig) -> dict:
    """Evaluate a checkpoint; writes per_sample.parquet and summary.json, returns the summary."""
    config.validate()
    ckpt = load_checkpoint(config.checkpoint)
    mirror = flip_permutation(ckpt) if config.flip_tta else None  # before any frame is decoded
    data_cfg = from_dict(DataConfig, ckpt.config.get("data", {}), prefix="data.")
    paths = config.recordings or data_cfg.all_recordings()
    recordings = [Recording.open(p) for p in paths]
    for rec in recordings:
        for robot in rec.robots.values():
            check_led_layout(ckpt, robot, rec.path)
    predictor = Predictor.from_loaded(ckpt, config.backend, resolve_device(config.device))
    split_cfg, split = eval_split(recordings, data_cfg, config.split)
    frames = load_frames(
        recordings,
        split_cfg,
        split,
        predictor.input_size,
        only_visible=False,
        progress=config.progress,
    )
    if not bool(frames.visible.any()):
        names = ", ".join(str(p) for p in paths)
        raise RecordingError(f"no frame with a visible peer in the {config.split} split of {names}")
    pred = predictor.predict_frameset(frames, refine=config.refine, flip_mirror=mirror)
    table = per_sample_table(frames, pred, ckpt.robot.led_names)
    summary = summarize(table, n_bootstrap=config.bootstrap)
    summary |= {
        "checkpoint": str(config.checkpoint),
        "split": config.split,
        "epoch": ckpt.epoch,
        "loss": ckpt.config.get("loss", {}).get("kind", "?"),
        "recordings": [str(p) for p in paths],
        "flip_tta": config.flip_tta,
        "inference": predictor.describe(),  # which backend, and what its self-check measured
    }
    folder = config.split + ("_flip" if config.flip_tta else "")
    out_dir = Path(config.out_dir or Path(config.checkpoint).parent / "eval" / folder)
    write_results(out_dir, table, summary)
    return summary


def flip_permutation(ckpt: Checkpoint) -> np.ndarray:
    """The checkpoint robot's LED mirror permutation, for the test-time flip; a ConfigError naming
    `flip_tta` when an LED has no left-right partner (a mirrored frame could not be read)."""
    try:
        return mirror_permutation_for(ckpt.robot)
    except ValueError as exc:
        raise ConfigError(f"cannot mirror this robot's LEDs: {exc}", field="flip_tta") from exc


def eval_split(
    recordings: Sequence[Recording], data_cfg: DataConfig, split: str
) -> tuple[DataConfig, Split]:
    """The data config and split whose frames an evaluation reads: the checkpoint's own split of
    its training recordings, or, for "all" or recordings the model never saw, every frame."""
    known = {Path(p).resolve() for p in data_cfg.all_recordings()}
    seen = all(Path(r.path).resolve() in known for r in recordings)
    if split != "all" and seen:
        return data_cfg, split  # type: ignore[return-value]
    whole = DataConfig(
        test_recordings=tuple(r.path for r in recordings), self_mask=data_cfg.self_mask
    )
    return whole, "test"


def preflight(config: EvalConfig) -> Checkpoint:
    """Every check `evaluate` makes before it runs the network, without decoding frames (for
    launchers such as the dashboard): the checkpoint, the recordings, their LED layout, and a
    split with at least one visible frame. Errors name the EvalConfig field at fault."""
    config.validate()
    try:
        ckpt = load_checkpoint(config.checkpoint)
        data_cfg = from_dict(DataConfig, ckpt.config.get("data", {}), prefix="data.")
    except (CheckpointError, ConfigError) as exc:
        raise ConfigError(exc.problem, field="checkpoint") from exc
    paths = config.recordings or data_cfg.all_recordings()
    if not paths:
        raise ConfigError("the checkpoint names no recordings; give some", field="recordings")
    recordings: list[Recording] = []
    try:
        for path in paths:
            try:
                recordings.append(Recording.open(path))
            except RecordingError as exc:
                raise ConfigError(f"{Path(path).name}: {exc.problem}", field="recordings") from exc
        for rec in recordings:
            for robot in rec.robots.values():
                try:
                    check_led_layout(ckpt, robot, rec.path)
                except CheckpointError as exc:
                    raise ConfigError(exc.problem, field="recordings") from exc
        split_cfg, split = eval_split(recordings, data_cfg, config.split)
        rows = split_rows(recordings, split_cfg, split, only_visible=True)
        if not sum(len(part) for _, part in rows):
            names = ", ".join(Path(p).name for p in paths)
            raise ConfigError(
                f"no frame with a visible peer in the {config.split} split of {names}",
                field="split",
            )
    finally:
        for rec in recordings:
            rec.close()
    if config.flip_tta:
        flip_permutation(ckpt)
    return ckpt


def dummy_mean_table(train: FrameSet, test: FrameSet, led_names: Sequence[str]) -> pd.DataFrame:
    """The Dummy Mean baseline on `test`, fitted on the visible frames of `train`."""
    vis = train.visible.numpy()
    dummy = DummyMean.fit(train.u.numpy()[vis], train.v.numpy()[vis], train.psi.numpy()[vis])
    uv, psi = dummy.predict(len(test))
    leds = np.tile(train.leds.numpy().mean(0, keepdims=True), (len(test), 1))
    return per_sample_table(
        test, {"u": uv[:, 0], "v": uv[:, 1], "psi": psi, "leds": leds}, led_names
    )


def write_results(out_dir: Path, table: pd.DataFrame, summary: dict) -> None:
    """Both files atomically, the table first: a listed summary.json always has its table, and
    a full disk leaves neither a 0-byte nor a cut file (one OutputError line instead)."""
    text = json.dumps(summary, indent=2, default=_jsonable)  # before any file is touched
    stale = out_dir / "summary.json"  # an earlier run's: it must not pair with a new table
    try:
        stale.unlink(missing_ok=True)
    except OSError as exc:
        raise output_error(exc, stale) from exc
    with atomic_output(out_dir / "per_sample.parquet") as tmp:
        table.to_parquet(tmp, index=False)
    write_text(out_dir / "summary.json", text)


def _jsonable(value):
    if isinstance(value, np.generic):
        return value.item()
    return str(value)


# --- Table I: replicas grouped by model ---


def table_one(
    groups: Mapping[str, Sequence[pd.DataFrame]], n_bootstrap: int = 2000, seed: int = 0
) -> pd.DataFrame:
    """Mean over replicas of the median errors, with 95% CIs from a per-replica bootstrap."""
    rows = []
    for name, replicas in groups.items():
        row: dict[str, float | str | int] = {"model": name, "replicas": len(replicas)}
        for column in ("E_uv", "E_psi"):
            values = [r.loc[r["visible"], column].to_numpy() for r in replicas]
            medians = [float(np.median(v)) for v in values]
            low, high = _replica_bootstrap(values, n_bootstrap, seed)
            row[column] = float(np.mean(medians))
            row[f"{column}_lo"] = low
            row[f"{column}_hi"] = high
            row[f"{column}_replicas"] = ", ".join(f"{m:.1f}" for m in medians)
        row["n_visible"] = int(np.mean([r["visible"].sum() for r in replicas]))
        rows.append(row)
    return pd.DataFrame(rows)


def _replica_bootstrap(values: Sequence[np.ndarray], n: int, seed: int) -> tuple[float, float]:
    """CI of the mean-over-replicas median: resample samples within each replica."""
    rng = np.random.default_rng(seed)
    stats = np.zeros(n)
    for k in range(n):
        stats[k] = np.mean([np.median(v[rng.integers(0, len(v), len(v))]) for v in values])
    lo, hi = np.quantile(stats, [0.025, 0.975])
    return float(lo), float(hi)


def table_markdown(table: pd.DataFrame) -> str:
    lines = [
        "| Model | E_uv [px] | 95% CI | E_psi [deg] | 95% CI | replicas (E_uv; E_psi) |",
        "|---|---:|---|---:|---|---|",
    ]
    for _, r in table.iterrows():
        lines.append(
            f"| {r['model']} | {r['E_uv']:.1f} | [{r['E_uv_lo']:.1f}, {r['E_uv_hi']:.1f}] "
            f"| {r['E_psi']:.1f} | [{r['E_psi_lo']:.1f}, {r['E_psi_hi']:.1f}] "
            f"| {r['E_uv_replicas']}; {r['E_psi_replicas']} |"
        )
    return "\n".join(lines)


def point_plot(
    table: pd.DataFrame, path: Path | BinaryIO, samples: str = "visible test samples"
) -> Path | BinaryIO:
    """The paper's point plot: median errors with 95% CI bars, one row per model (PNG, to a file
    or a binary stream); `samples` names what the medians are over, for the title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(8, 1.3 + 0.45 * len(table)), sharey=True)
    y = np.arange(len(table))[::-1]
    for ax, column, unit in zip(axes, ("E_uv", "E_psi"), ("px", "deg"), strict=True):
        centre = table[column].to_numpy()
        err = np.stack([centre - table[f"{column}_lo"], table[f"{column}_hi"] - centre])
        ax.errorbar(centre, y, xerr=err, fmt="o", capsize=4, color="#1f4e79")
        ax.set_xlabel(f"median {column} [{unit}]")
        ax.set_xlim(left=0)
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(y, table["model"])
    fig.suptitle(f"Median errors on {samples} (95% CI)", fontsize=10)
    fig.tight_layout()
    try:
        if isinstance(path, Path):
            with atomic_output(path) as tmp:
                fig.savefig(tmp, dpi=120, format="png")
        else:
            fig.savefig(path, dpi=120, format="png")
    finally:
        plt.close(fig)
    return path
