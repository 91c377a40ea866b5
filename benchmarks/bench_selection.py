"""How large a validation split must be for model selection to pick a good epoch.

    python benchmarks/bench_selection.py RUN_DIR [RUN_DIR ...] --val VAL.mcap --test TEST.mcap

For each finished run (a Table I Pretext replica, say), every epoch's checkpoint is read on the
validation recording (the calibrated pretext loss per frame, as training selects: LED labels
only) and on the test recording (median E_uv, for the reader). Then validation subsets of
several sizes are drawn (contiguous stretches of frames, as a short recording gives) and each
picks its epoch as training would: the lowest calibrated loss among the epochs of the last stage
that left chance. Printed per size: how often the pick is the full split's, and the test E_uv of
the picks against the best epoch's.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import torch

from ledpretext.checkpoint import load_checkpoint
from ledpretext.config import LossConfig, TrainConfig
from ledpretext.configio import from_dict
from ledpretext.data import DataConfig, load_frames
from ledpretext.evaluate import EvalConfig, evaluate
from ledpretext.losses import pretext_loss
from ledpretext.predictor import load_model
from ledpretext.recording import Recording
from ledpretext.train import TEMPERATURES, batch_of, clamp_at, eligible

SIZES = (50, 100, 200, 400, 800)


def per_frame_losses(checkpoint: Path, val: Path, epoch_in_stage: int) -> np.ndarray:
    """(frames, temperatures) pretext loss of each validation frame."""
    ckpt = load_checkpoint(checkpoint)
    model = load_model(ckpt).to(memory_format=torch.channels_last)
    loss = from_dict(LossConfig, ckpt.config["loss"], prefix="loss.")
    with Recording.open(val) as rec:
        frames = load_frames([rec], DataConfig(val_recordings=(val,)), "val", model.input_size,
                             pose=False, progress=False)  # fmt: skip
    azimuths = torch.as_tensor(ckpt.robot.led_azimuths, dtype=torch.float32)
    rows = []
    with torch.no_grad():
        for start in range(0, len(frames), 64):
            idx = torch.arange(start, min(start + 64, len(frames)))
            batch = batch_of(frames, idx, torch.device("cpu"))
            out = model(batch["image"])
            for i in range(len(idx)):
                one = out.select(slice(i, i + 1))
                rows.append([
                    float(pretext_loss(
                        dataclasses.replace(one, led_logit=one.led_logit / t),
                        batch["leds"][i : i + 1], batch["led_mask"][i : i + 1], azimuths,
                        clamp=clamp_at(loss, epoch_in_stage), p_blur=loss.p_blur,
                    )[1]["pretext"])
                    for t in TEMPERATURES
                ])  # fmt: skip
    return np.asarray(rows)


def pick(losses: dict[int, np.ndarray], rows: np.ndarray, config: TrainConfig) -> int | None:
    """The epoch training would select on these validation frames: the lowest calibrated loss
    among the epochs that left chance (`train.eligible`, with the run's config)."""
    scores = {epoch: per_frame[rows].mean(axis=0).min() for epoch, per_frame in losses.items()}
    left = {epoch: score for epoch, score in scores.items() if eligible(config, float(score))}
    return min(left, key=left.get) if left else None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--val", type=Path, required=True)
    parser.add_argument("--test", type=Path, required=True)
    parser.add_argument("--draws", type=int, default=200)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    results: dict[int, list[tuple[bool, float, float]]] = {n: [] for n in SIZES}
    for run in args.runs:
        stages = json.loads((run / "stages.json").read_text())["stages"]
        last = stages[-1]
        epochs = range(last["first_epoch"] + 1, last["first_epoch"] + last["epochs"] + 1)
        losses, test_uv = {}, {}
        for epoch in epochs:
            path = run / "checkpoints" / f"epoch_{epoch:03d}.safetensors"
            losses[epoch] = per_frame_losses(path, args.val, epoch - last["first_epoch"] - 1)
            summary = evaluate(EvalConfig(checkpoint=path, recordings=(args.test,), split="all",
                                          out_dir=run / "eval" / "selection" / str(epoch),
                                          bootstrap=10, progress=False))  # fmt: skip
            test_uv[epoch] = summary["E_uv_median"]
        n_val = len(next(iter(losses.values())))
        config = from_dict(
            TrainConfig,
            load_checkpoint(run / "checkpoints" / f"epoch_{epochs[-1]:03d}.safetensors").config,
        )

        full = pick(losses, np.arange(n_val), config)
        best = min(test_uv, key=test_uv.get)
        print(f"{run}: {len(losses)} epochs; the full split ({n_val} frames) picks epoch {full} "
              f"({test_uv[full]:.1f} px on the test room), the best is epoch {best} "
              f"({test_uv[best]:.1f} px)")  # fmt: skip
        for n in SIZES:
            for _ in range(args.draws):
                start = int(rng.integers(0, max(1, n_val - n)))
                chosen = pick(losses, np.arange(start, min(n_val, start + n)), config)
                uv = test_uv[chosen] if chosen is not None else float("nan")
                results[n].append((chosen == full, uv, test_uv[best]))
    print("\nvalidation frames | picks the full split's epoch | test E_uv of the pick (median, "
          "90th percentile) | of the best epoch")  # fmt: skip
    for n, rows in results.items():
        same = np.mean([r[0] for r in rows])
        uv = np.array([r[1] for r in rows])
        print(f"{n:5d} | {same:.0%} | {np.nanmedian(uv):.1f}, {np.nanpercentile(uv, 90):.1f} px | "
              f"{np.mean([r[2] for r in rows]):.1f} px")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
