"""The dashboard's demo data: a synthetic recording and a small checkpoint, made once.

`ensure_demo(data_dir, runs_dir)` generates `demo.mcap` (about 5 minutes of the synthetic lab at
640x360), trains a small pretext checkpoint on it and evaluates it on all frames, so the viewer,
the timeline's error strip and the error browser have data. Later calls reuse what is there;
an interrupted training resumes. The recipe is `demo_train_config` (one place to tune it).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

DEMO_RECORDING = "demo.mcap"  # file name below the data folder
DEMO_RUN = "demo"  # run folder below the runs folder


def demo_synth_config():
    """The demo recording: 5 minutes of the synthetic two-robot lab at the paper's 640x360."""
    from ledpretext.synth import SynthConfig

    return SynthConfig(minutes=5.0, seed=1, width=640, height=360)


def demo_train_config(recording: Path, run_dir: Path, progress: bool = True):
    """The demo checkpoint's recipe: a pretext run of the CPU model, a few minutes on 2 cores.

    Tune the demo here (and only here): builder, epochs, batch size, learning rate, splits.
    """
    from ledpretext.data import DataConfig, SplitConfig
    from ledpretext.train import OptimConfig, TrainConfig, recipe_loss, recipe_model

    return TrainConfig(
        data=DataConfig(
            recordings=(recording,),
            split=SplitConfig(block_s=30.0, val_share=0.1, test_share=0.2, guard_s=2.0),
        ),
        model=recipe_model(),  # cpu_128x72: the demo trains in about a minute on 2 cores
        loss=recipe_loss(),
        optim=OptimConfig(epochs=10, batch_size=32, lr=2e-3, warmup_epochs=0.5),
        run_dir=run_dir,
        resume=True,  # an interrupted demo training picks up where it stopped
        progress=progress,
    )


@dataclass(frozen=True)
class DemoFiles:
    recording: Path
    checkpoint: Path
    evaluation: Path  # folder with per_sample.parquet and summary.json


def ensure_demo(data_dir: Path, runs_dir: Path, progress: bool = True) -> DemoFiles:
    """Make (the first time) or reuse the demo recording, checkpoint and evaluation."""
    from ledpretext.checkpoint import load_checkpoint
    from ledpretext.evaluate import EvalConfig, evaluate
    from ledpretext.synth import generate
    from ledpretext.train import train

    data_dir, runs_dir = Path(data_dir), Path(runs_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    recording = data_dir / DEMO_RECORDING
    run_dir = runs_dir / DEMO_RUN
    best = run_dir / "best.safetensors"
    evaluation = run_dir / "eval" / "all"

    if not recording.is_file():
        _say(progress, f"[demo 1/3] generating the demo recording {recording} (once)")
        partial = recording.with_name(f".{recording.name}.partial")
        generate(demo_synth_config(), partial, progress=progress)
        os.replace(partial, recording)  # a crash never leaves a half-written demo.mcap

    config = demo_train_config(recording, run_dir, progress)
    last = run_dir / "last.safetensors"
    trained = (
        best.is_file() and last.is_file() and load_checkpoint(last).epoch >= config.optim.epochs
    )
    if not trained:
        _say(progress, f"[demo 2/3] training the demo checkpoint in {run_dir} (once)")
        train(config)

    table = evaluation / "per_sample.parquet"
    if not table.is_file() or table.stat().st_mtime < best.stat().st_mtime:
        _say(progress, "[demo 3/3] evaluating the demo checkpoint on all frames (once)")
        evaluate(
            EvalConfig(
                checkpoint=best, recordings=(recording,), split="all", out_dir=evaluation,
                progress=progress,
            )
        )  # fmt: skip
    return DemoFiles(recording, best, evaluation)


def _say(progress: bool, text: str) -> None:
    if progress:
        print(text, flush=True)
