"""Train the model the demo ships: the `cpu` recipe on the Table I benchmark's training rooms.

    python benchmarks/train_demo_model.py                 # trains it (about 40 min on 2 cores)
    python benchmarks/train_demo_model.py --from-run benchmarks/out/table/cpu/rooms-101-102-103-204-303/runs/pretext_r0

`--from-run` takes a finished run of the very same config (Table I's seed-0 Pretext replica is
one) instead of training again. The weights go to ledpretext/assets/demo_cpu.safetensors with
the run's config, and a provenance header naming this command, the git commit and the rooms.
The demo (`ledpretext serve --demo`) evaluates it on a room it never saw.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from ledpretext.checkpoint import load_checkpoint, save_checkpoint
from ledpretext.config import TrainConfig
from ledpretext.data import DataConfig
from ledpretext.demo import DEMO_MODEL, DEMO_SEED
from ledpretext.predictor import load_model
from ledpretext.recipes import first_stage
from ledpretext.train import train

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).parent))
import reproduce_table as table  # noqa: E402  (the benchmark beside this script)


def demo_config(data_dir: Path, run_dir: Path) -> TrainConfig:
    """The cpu recipe, seed 0, on the default Table I rooms (as reproduce_table.py trains it)."""
    rooms = table.Rooms.parse(table.DEFAULT_ROOMS)
    assert DEMO_SEED not in (*rooms.train, rooms.val, rooms.test)  # the demo room is unseen
    setting = table.SETTINGS["cpu"]
    paths = table.make_recordings(data_dir, setting, rooms, None)
    data = DataConfig(
        train_recordings=paths["train"], val_recordings=paths["val"], test_recordings=paths["test"]
    )
    return first_stage("cpu", TrainConfig(data=data, run_dir=run_dir, seed=0, threads=0))


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True,
                             text=True, check=True)  # fmt: skip
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=ROOT, capture_output=True, text=True).stdout.strip()  # fmt: skip
        return out.stdout.strip() + ("+changes" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("--data", type=Path, default=Path("benchmarks/out/table/data"))
    parser.add_argument("--run-dir", type=Path, default=Path("benchmarks/out/demo_model"))
    parser.add_argument("--from-run", type=Path, default=None,
                        help="a finished run of the same config to take the weights from")  # fmt: skip
    parser.add_argument("--out", type=Path, default=DEMO_MODEL)
    args = parser.parse_args()
    config = demo_config(args.data, args.from_run or args.run_dir)
    run_dir = Path(config.run_dir)
    if args.from_run is not None:
        # The folder may be named another way than the benchmark named it.
        if not table.same_config(config, also_ignore=("run_dir",)):
            parser.error(f"{run_dir} was trained with another config than the demo's")
        if json.loads((run_dir / "progress.json").read_text()).get("phase") != "done":
            parser.error(f"{run_dir} has not finished")
    else:
        started = time.perf_counter()
        train(config)
        print(f"trained in {(time.perf_counter() - started) / 60:.1f} min")
    best = load_checkpoint(run_dir / "best.safetensors")
    command = "python benchmarks/train_demo_model.py" + (
        f" --from-run {args.from_run}" if args.from_run else ""
    )
    provenance = best.provenance | {
        "command": command,
        "git_commit": git_commit(),
        "trained_on": [Path(p).name for p in config.data.train_recordings],
        "selected_on": [Path(p).name for p in config.data.val_recordings],
        "made": time.strftime("%Y-%m-%d"),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(args.out, load_model(best), best.config, best.robot, best.epoch,
                    best.metrics, provenance)  # fmt: skip
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KiB, epoch {best.epoch})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
