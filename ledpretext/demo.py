"""The dashboard's demo: a short synthetic room and the shipped model, evaluated once.

`ensure_demo(data_dir, runs_dir)` generates `demo.mcap` (a few minutes of the synthetic lab in a
room the shipped model never saw), puts the shipped checkpoint (`DEMO_MODEL`, the `cpu` recipe
trained by `benchmarks/train_demo_model.py`) into the runs folder and evaluates it on every
frame of the room, so the viewer, the timeline's error strip and the error browser open on a
model that works. Later calls reuse what is there. The Train tab still trains your own.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from ledpretext.errors import CheckpointError

DEMO_RECORDING = "demo.mcap"  # file name below the data folder
DEMO_RUN = "demo"  # run folder below the runs folder
# The shipped model: the cpu recipe on the Table I benchmark's training rooms (its provenance
# header names the command, the commit and the rooms).
DEMO_MODEL = Path(__file__).parent / "assets" / "demo_cpu.safetensors"
DEMO_SEED = 7  # the demo room: no seed the shipped model was trained or selected on


def demo_synth_config():
    """The demo recording: 3 minutes of the synthetic two-robot lab at the paper's 640x360."""
    from ledpretext.synth import SynthConfig

    return SynthConfig(minutes=3.0, seed=DEMO_SEED, width=640, height=360)


@dataclass(frozen=True)
class DemoFiles:
    recording: Path
    checkpoint: Path
    evaluation: Path  # folder with per_sample.parquet and summary.json
    summary: dict


def ensure_demo(data_dir: Path, runs_dir: Path, progress: bool = True) -> DemoFiles:
    """Make (the first time) or reuse the demo recording, checkpoint and evaluation."""
    import json

    from ledpretext.evaluate import EvalConfig, evaluate
    from ledpretext.synth import generate

    data_dir, runs_dir = Path(data_dir), Path(runs_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    recording = data_dir / DEMO_RECORDING
    run_dir = runs_dir / DEMO_RUN
    checkpoint = run_dir / "best.safetensors"
    evaluation = run_dir / "eval" / "all"

    if not DEMO_MODEL.is_file():
        raise CheckpointError(
            "the shipped demo model is missing from this install; reinstall ledpretext, or "
            "make it with python benchmarks/train_demo_model.py",
            DEMO_MODEL,
        )
    if not recording.is_file():
        _say(progress, f"[demo 1/3] generating the demo room {recording} (once)")
        partial = recording.with_name(f".{recording.name}.partial")
        generate(demo_synth_config(), partial, progress=progress)
        os.replace(partial, recording)  # a crash never leaves a half-written demo.mcap
    if not checkpoint.is_file() or _digest(checkpoint) != _digest(DEMO_MODEL):
        _say(progress, f"[demo 2/3] the shipped model -> {checkpoint}")
        run_dir.mkdir(parents=True, exist_ok=True)
        partial = checkpoint.with_name(checkpoint.name + ".tmp")
        shutil.copyfile(DEMO_MODEL, partial)
        os.replace(partial, checkpoint)
    table, summary_file = evaluation / "per_sample.parquet", evaluation / "summary.json"
    if not table.is_file() or table.stat().st_mtime < checkpoint.stat().st_mtime:
        _say(progress, "[demo 3/3] evaluating it on every frame of the demo room (once)")
        summary = evaluate(
            EvalConfig(
                checkpoint=checkpoint, recordings=(recording,), split="all", out_dir=evaluation,
                progress=progress,
            )
        )  # fmt: skip
    else:
        summary = json.loads(summary_file.read_text())
    _say(
        progress,
        f"demo model on the demo room ({int(summary['n_visible'])} frames with the peer in "
        f"view): median E_uv {summary['E_uv_median']:.1f} px, median E_psi "
        f"{summary['E_psi_median']:.1f} deg, presence AUC {summary.get('presence_auc', float('nan')):.3f}",
    )
    return DemoFiles(recording, checkpoint, evaluation, summary)


def _digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _say(progress: bool, text: str) -> None:
    if progress:
        print(text, flush=True)
