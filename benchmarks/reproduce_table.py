"""Reproduce the paper's Table I on synthetic recordings: Dummy Mean, Pretext, Upperbound.

    python benchmarks/reproduce_table.py            # CPU recipes, 3 replicas (under 2 h on 2 cores)
    python benchmarks/reproduce_table.py --room-seeds 611,612,613:614:615   # other rooms
    python benchmarks/reproduce_table.py --combine benchmarks/out/table/cpu/rooms-101-102-103-204-303 \\
        benchmarks/out/table/cpu/rooms-611-612-613-614-615      # one table over both room sets
    python benchmarks/reproduce_table.py --first-attempts 4 # does the Pretext leave chance at once?
    python benchmarks/reproduce_table.py --quick    # a few minutes: smoke run, numbers meaningless
    python benchmarks/reproduce_table.py --full     # the paper recipe at 640x360 (GPU)

The models are trained by the library's recipes (`ledpretext.recipes`: `cpu` and
`cpu-upperbound`, or `paper` with --full), exactly as `ledpretext train --recipe` trains them;
this script only generates the rooms, runs the replicas and makes the table. Train, validation
and test recordings are separate rooms (seeds), cached under the output folder; each replica
is evaluated on the visible test frames with the paper's readout and with the test-time flip.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import shutil
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from ledpretext.config import TrainConfig
from ledpretext.configio import to_dict
from ledpretext.data import DataConfig, led_layout, load_frames, split_rows
from ledpretext.evaluate import (
    EvalConfig,
    dummy_mean_table,
    evaluate,
    point_plot,
    table_markdown,
    table_one,
    write_results,
)
from ledpretext.metrics import led_auc
from ledpretext.recipes import first_stage
from ledpretext.recording import Recording
from ledpretext.synth import SynthConfig, generate, truth_path
from ledpretext.train import chance_loss, restart_epoch, steps_per_epoch, train

# Recording lengths [min] and recipes per setting. --quick shortens the recipes' epochs (a smoke
# run); the others train the recipes as they are.
SETTINGS = {
    "quick": dict(train=2.0, val=1.0, test=1.0, recipes=("cpu", "cpu-upperbound"),
                  epochs=(1, 1)),
    "cpu": dict(train=15.0, val=5.0, test=10.0, recipes=("cpu", "cpu-upperbound"), epochs=None),
    "full": dict(train=60.0, val=20.0, test=20.0, recipes=("paper", "none"), epochs=None),
}  # fmt: skip
DEFAULT_ROOMS = "101,102,103:204:303"
# The rooms of --first-attempts: set before any of their results was seen (the default rooms and
# 131-143 are where the recipe's start was measured while it was chosen; docs/results.md).
FIRST_ATTEMPT_ROOMS = ("151,152,153:254:353", "161,162,163:264:363", "171,172,173:274:373")
# LEDs re-randomize every second (the paper: 5 s). With ~30x fewer frames than the paper's 116k,
# more label draws per frame keep the LED labels from being memorized through the scene
# (docs/method.md, "Training"). Everything else is the synthetic lab's default.
BENCH_SYNTH = SynthConfig(led_period_s=1.0)
FLIP = " (flip TTA)"


@dataclasses.dataclass(frozen=True)
class Rooms:
    """Seeds of the training rooms, the validation room and the test room."""

    train: tuple[int, ...]
    val: int
    test: int

    @classmethod
    def parse(cls, text: str) -> Rooms:
        try:
            train, val, test = text.split(":")
            return cls(tuple(int(s) for s in train.split(",")), int(val), int(test))
        except ValueError:
            raise ValueError(f"room seeds {text!r} are not TRAIN,...:VAL:TEST") from None

    @property
    def tag(self) -> str:
        return "rooms-" + "-".join(str(s) for s in (*self.train, self.val, self.test))


def _generate(args: tuple[SynthConfig, Path]) -> Path:
    config, path = args
    partial = path.with_name(f".{path.name}.partial")  # an interrupted run never leaves half a file
    truth = generate(config, partial, progress=False)
    truth.to_parquet(path.with_suffix(".truth.parquet"))  # the renderer's truth, for analysis
    os.replace(partial, path)
    return path


def make_recordings(
    data_dir: Path, setting: dict, rooms: Rooms, pool: ProcessPoolExecutor | None
) -> dict[str, tuple[Path, ...]]:
    """Train / val / test recordings of the given rooms, generated in parallel (or one by one
    without a pool), cached."""
    plan = [("train", seed, setting["train"]) for seed in rooms.train]
    plan += [("val", rooms.val, setting["val"]), ("test", rooms.test, setting["test"])]
    paths: dict[str, tuple[Path, ...]] = {"train": (), "val": (), "test": ()}
    todo = []
    for split, seed, mins in plan:
        base = BENCH_SYNTH
        name = f"{split}_{mins:g}min_seed{seed}_led{base.led_period_s:g}s_obst{base.n_obstacles}"
        path = data_dir / f"{name}.mcap"
        paths[split] += (path,)
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            todo.append((dataclasses.replace(base, minutes=mins, seed=seed), path))
    for path in (pool.map if pool is not None else map)(_generate, todo):
        print(f"generated {path.name}", flush=True)
    return paths


def run_config(recipe: str, data: DataConfig, run_dir: Path, seed: int, threads: int,
               epochs: tuple[int, ...] | None) -> TrainConfig:  # fmt: skip
    """A replica's run: the recipe's first stage with the benchmark's data and folder."""
    config = first_stage(
        recipe,
        TrainConfig(data=data, run_dir=run_dir, seed=seed, threads=threads, progress=False),
    )
    if recipe == "none":  # the full setting's Upperbound: the paper network, supervised
        config = first_stage("paper", config)
        config = dataclasses.replace(
            config, recipe="none", loss=dataclasses.replace(config.loss, kind="upperbound"),
            data=dataclasses.replace(config.data, only_visible=True),
        )  # fmt: skip
    if epochs is not None:  # --quick: a smoke run
        config.optim.epochs = epochs[0]
        config.stage = tuple(f"{k + 2}.optim.epochs={e}" for k, e in enumerate(epochs[1:]))
        if config.recipe == "none":
            config.stage = ()
    return config


# How a run executes, not what it learns: a run that differs only here is the same run.
RUN_ONLY_FIELDS = ("threads", "progress", "device", "resume")


def same_config(config: TrainConfig, also_ignore: Sequence[str] = ()) -> bool:
    """The run folder holds a run (finished or not) of this very config."""
    saved_file = Path(config.run_dir) / "config.json"
    if not saved_file.exists():
        return False
    saved = json.loads(saved_file.read_text())
    new = json.loads(json.dumps(to_dict(config)))
    ignore = (*RUN_ONLY_FIELDS, *also_ignore)
    return {k: v for k, v in saved.items() if k not in ignore} == {
        k: v for k, v in new.items() if k not in ignore
    }


def reusable(config: TrainConfig) -> bool:
    """A finished run of this very config: the benchmark reuses it."""
    return (Path(config.run_dir) / "done").exists() and same_config(config)


def resumable(config: TrainConfig) -> bool:
    """An interrupted run of this very config: the benchmark continues it where it stopped."""
    run_dir = Path(config.run_dir)
    return (
        (run_dir / "stages.json").exists()
        and (run_dir / "last.safetensors").exists()
        and same_config(config)
    )


def train_and_evaluate(config: TrainConfig) -> dict:
    """One replica (in its own process, one thread): its recipe's stages, then the test split
    read plainly and with the test-time flip."""
    run_dir = Path(config.run_dir)
    t0 = time.perf_counter()
    if resumable(config) and not reusable(config):
        print(f"resuming the interrupted run {run_dir}", flush=True)
        train(dataclasses.replace(config, resume=True))
        (run_dir / "done").write_text("best.safetensors\n")
    elif not reusable(config):
        shutil.rmtree(run_dir, ignore_errors=True)  # another config's checkpoints and metrics
        train(config)
        (run_dir / "done").write_text("best.safetensors\n")
    best = run_dir / "best.safetensors"
    summary = evaluate(EvalConfig(checkpoint=best, split="test", progress=False))
    flip = evaluate(EvalConfig(checkpoint=best, split="test", flip_tta=True, progress=False))
    summary["flip"] = {k: flip[k] for k in ("E_uv_median", "E_psi_median", "presence_auc")}
    summary["seconds"] = time.perf_counter() - t0
    stages = json.loads((run_dir / "stages.json").read_text())
    summary["attempt"] = stages["attempt"]
    return summary


def first_attempt(config: TrainConfig) -> dict:
    """A Pretext run up to its restart check, with no restart: its validation pretext loss per
    epoch against chance (ln 2 / n), as the restart test reads it."""
    run_dir = Path(config.run_dir)
    recordings = [Recording.open(p) for p in config.data.all_recordings()]
    judged = restart_epoch(config.optim, steps_per_epoch(_train_frames(config, recordings),
                                                         config.optim.batch_size))  # fmt: skip
    config = dataclasses.replace(config, optim=dataclasses.replace(config.optim, restarts=0))
    if not (run_dir / "first_attempt.json").exists():
        shutil.rmtree(run_dir, ignore_errors=True)
        train(config, stop_after=judged)
        rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
        chance = chance_loss(len(led_layout(recordings).leds))
        result = {
            "judged_epoch": judged,
            "val_ratio": [r["val_loss_calibrated"] / chance for r in rows],
            "val_ratio_uncalibrated": [r["val_loss"] / chance for r in rows],
            "chance_ratio": config.optim.chance_ratio,
        }
        (run_dir / "first_attempt.json").write_text(json.dumps(result))
    return json.loads((run_dir / "first_attempt.json").read_text())


def _train_frames(config: TrainConfig, recordings: Sequence[Recording]) -> int:
    return sum(len(part) for _, part in split_rows(recordings, config.data, "train", pose=False))


def dummy_table(data: DataConfig) -> pd.DataFrame:
    """Dummy Mean: the visible training frames' mean u, v and circular-mean psi."""
    recordings = [Recording.open(p) for p in data.all_recordings()]
    size = (64, 36)  # the baseline needs labels only; tiny frames keep decoding cheap
    train_frames = load_frames(recordings, data, "train", size, only_visible=True, progress=False)
    test_frames = load_frames(recordings, data, "test", size, only_visible=False, progress=False)
    names = list(led_layout(recordings).led_names)
    return dummy_mean_table(train_frames, test_frames, names)


def presence_auc(table: pd.DataFrame) -> float:
    return led_auc(table["presence"].to_numpy(float), table["visible"].to_numpy(bool))


# A peer that motion capture puts in view but the image barely shows: over half of it hidden
# behind an obstacle or the frame's edge, or under this many pixels at 640x360.
HIDDEN_SHARE, FEW_PIXELS = 0.5, 200


def with_truth(table: pd.DataFrame, columns: Sequence[str]) -> pd.DataFrame:
    """A per-sample table with columns of the renderer's truth beside its recordings (and
    `any_seen`: some LED of the peer was seen), matched frame by frame."""
    truth = pd.concat(pd.read_parquet(truth_path(r)) for r in table["recording"].unique())
    seen = [c for c in truth.columns if c.startswith("seen_")]
    truth = truth.assign(any_seen=truth[seen].any(axis=1))[["t_ns", "camera", *columns]]
    return table.merge(truth, on=["t_ns", "camera"], how="left", validate="one_to_one")


def presence_auc_clear(table: pd.DataFrame) -> tuple[float, float]:
    """Presence AUC without the in-view frames whose peer the image barely shows (from the
    renderer's truth beside the test recording), and the share of in-view frames left out."""
    merged = with_truth(table, ["occluded_fraction", "peer_pixels"])
    visible = merged["visible"].to_numpy(bool)
    barely = visible & (
        (merged["occluded_fraction"].to_numpy(float) > HIDDEN_SHARE)
        | (merged["peer_pixels"].to_numpy(float) < FEW_PIXELS)
    )
    keep = ~barely
    auc = led_auc(merged["presence"].to_numpy(float)[keep], visible[keep])
    return auc, float(barely.sum() / max(1, visible.sum()))


def no_led_seen_share(table: pd.DataFrame) -> float:
    """The share of in-view test frames in which the renderer saw none of the peer's LEDs
    (occluded or facing away): no LED-read score can tell them from an empty frame."""
    merged = with_truth(table, ["any_seen"])
    visible = merged["visible"].to_numpy(bool)
    return float((visible & ~merged["any_seen"].to_numpy(bool)).sum() / max(1, visible.sum()))


def targets(table: pd.DataFrame, groups: dict[str, list[pd.DataFrame]]) -> list[str]:
    """The issue's checks, as lines: every Pretext run and their mean against the Dummy's, the
    Pretext against the Upperbound (same readout), presence AUC."""
    rows = table.set_index("model")
    dummy = rows.loc["Dummy Mean"]
    lines = []
    for name, row in rows.drop(index="Dummy Mean").iterrows():
        lines.append(
            f"{name}: E_uv {row['E_uv'] / dummy['E_uv']:.2f}x Dummy, "
            f"E_psi {row['E_psi'] / dummy['E_psi']:.2f}x Dummy"
        )
    for suffix in ("", FLIP):
        if f"Pretext{suffix}" not in groups:
            continue
        runs = groups[f"Pretext{suffix}"]
        uv = [float(np.median(r.loc[r["visible"], "E_uv"])) / dummy["E_uv"] for r in runs]
        psi = [float(np.median(r.loc[r["visible"], "E_psi"])) / dummy["E_psi"] for r in runs]
        auc = [presence_auc(r) for r in runs]
        lines.append(
            f"Pretext{suffix} per run: E_uv {', '.join(f'{x:.2f}' for x in uv)}x Dummy "
            f"(each <= 0.25: {'yes' if max(uv) <= 0.25 else 'no'}), E_psi "
            f"{', '.join(f'{x:.2f}' for x in psi)}x (each <= 0.5: "
            f"{'yes' if max(psi) <= 0.5 else 'no'}); mean {np.mean(uv):.2f}x / {np.mean(psi):.2f}x "
            f"(<= 0.20 / 0.40: {'yes' if np.mean(uv) <= 0.2 and np.mean(psi) <= 0.4 else 'no'}); "
            f"presence AUC {', '.join(f'{a:.3f}' for a in auc)} "
            f"(>= 0.95: {'yes' if min(auc) >= 0.95 else 'no'})"
        )
        clear = [presence_auc_clear(r) for r in runs]
        lines.append(
            f"Pretext{suffix} presence AUC without the in-view frames whose peer is over "
            f"{HIDDEN_SHARE:.0%} hidden or under {FEW_PIXELS} px ("
            f"{', '.join(f'{share:.0%}' for _, share in clear)} of the in-view frames): "
            f"{', '.join(f'{a:.3f}' for a, _ in clear)}"
        )
        unseen = no_led_seen_share(runs[0])
        lines.append(
            f"In-view frames that show none of the peer's LEDs: {unseen:.0%}; a presence score "
            f"read from the LEDs ranks them like frames without the peer, so its AUC against "
            f"motion capture's visibility is about {1 - unseen / 2:.3f} at most"
        )
        if f"Upperbound{suffix}" in rows.index:
            p, u = rows.loc[f"Pretext{suffix}"], rows.loc[f"Upperbound{suffix}"]
            lines.append(
                f"Pretext{suffix}: E_uv {p['E_uv'] / u['E_uv']:.2f}x Upperbound{suffix}, "
                f"E_psi {p['E_psi'] / u['E_psi']:.2f}x (stretch <= 1.45 / 2.0)"
            )
    return lines


def write_table(out: Path, groups: dict[str, list[pd.DataFrame]], header: str) -> None:
    # The paper's readout first, then the same runs read with the test-time flip.
    order = ["Dummy Mean"] + sorted((k for k in groups if k != "Dummy Mean"),
                                    key=lambda k: k.endswith(FLIP))  # fmt: skip
    groups = {k: groups[k] for k in order}
    table = table_one(groups)
    lines = targets(table, groups)
    out.mkdir(parents=True, exist_ok=True)
    point_plot(table, out / "table_plot.png")
    markdown = table_markdown(table)
    (out / "table.md").write_text(f"{header}\n\n{markdown}\n\n" + "\n".join(lines) + "\n")
    table.to_csv(out / "table.csv", index=False)
    print(f"\n{header}\n\n{markdown}\n" + "\n".join(lines), flush=True)


def load_groups(folder: Path) -> dict[str, list[pd.DataFrame]]:
    """The per-sample tables of a finished Table I folder, grouped by model."""
    groups: dict[str, list[pd.DataFrame]] = {}
    groups["Dummy Mean"] = [pd.read_parquet(folder / "runs" / "dummy" / "per_sample.parquet")]
    for kind, name in (("pretext", "Pretext"), ("upperbound", "Upperbound")):
        for run in sorted((folder / "runs").glob(f"{kind}_r*")):
            for sub, suffix in (("test", ""), ("test_flip", FLIP)):
                table = run / "eval" / sub / "per_sample.parquet"
                if table.exists():
                    groups.setdefault(name + suffix, []).append(pd.read_parquet(table))
    return groups


def combine(folders: Sequence[Path], out: Path) -> int:
    """One table over the replicas of several room sets (each Dummy is its own room's)."""
    pooled: dict[str, list[pd.DataFrame]] = {}
    for folder in folders:
        for name, tables in load_groups(folder).items():
            pooled.setdefault(name, []).extend(tables)
    names = ", ".join(f.name for f in folders)
    write_table(
        out, pooled, f"Table I over {names} ({len(pooled.get('Pretext', []))} Pretext runs)"
    )
    return 0


def first_attempts(args: argparse.Namespace, setting: dict, pool: ProcessPoolExecutor) -> int:
    sets = [Rooms.parse(r) for r in (args.room_sets or FIRST_ATTEMPT_ROOMS)]
    jobs = []
    for rooms in sets:
        paths = make_recordings(args.out.parent / "data", setting, rooms, pool)
        data = DataConfig(train_recordings=paths["train"], val_recordings=paths["val"],
                          test_recordings=paths["test"])  # fmt: skip
        for seed in range(args.first_attempts):
            run_dir = args.out / "first_attempts" / rooms.tag / f"pretext_r{seed}"
            jobs.append((rooms, seed, run_config(setting["recipes"][0], data, run_dir, seed,
                                                 args.threads, setting["epochs"])))  # fmt: skip
    results = list(pool.map(first_attempt, [c for _, _, c in jobs]))
    left = 0
    print("\nFirst attempts (calibrated validation pretext loss / chance after each epoch, the "
          "uncalibrated in brackets; the restart test reads the judged epoch):")  # fmt: skip
    for (rooms, seed, _), r in zip(jobs, results, strict=True):
        judged = r["judged_epoch"]
        best = min(r["val_ratio"][:judged])
        ok = best < r["chance_ratio"]
        left += ok
        ratios = ", ".join(f"{x:.3f} ({y:.3f})" for x, y in
                           zip(r["val_ratio"], r["val_ratio_uncalibrated"], strict=True))  # fmt: skip
        print(f"  {rooms.tag} seed {seed}: {ratios} -> {'left chance' if ok else 'AT CHANCE'} "
              f"by epoch {judged}")  # fmt: skip
    print(f"{left} of {len(jobs)} first attempts left chance without a restart", flush=True)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="a few minutes; a smoke test only")
    mode.add_argument("--full", action="store_true", help="the paper recipe at 640x360, for a GPU")
    parser.add_argument("--replicas", type=int, default=3)
    parser.add_argument("--models", default="pretext,upperbound")
    parser.add_argument("--room-seeds", default=DEFAULT_ROOMS, help="TRAIN,...:VAL:TEST seeds")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/out/table"))
    parser.add_argument("--workers", type=int, default=0,
                        help="runs side by side (default: 3 on a CPU, 1 with a GPU)")  # fmt: skip
    parser.add_argument("--first-attempts", type=int, default=0, metavar="N",
                        help="train only the first epochs of N replica seeds per room set and "
                        "count how many leave chance without a restart")  # fmt: skip
    parser.add_argument("--room-sets", nargs="+", default=None, metavar="ROOMS",
                        help="room sets of --first-attempts (default: "
                        f"{' '.join(FIRST_ATTEMPT_ROOMS)})")  # fmt: skip
    parser.add_argument("--combine", nargs="+", type=Path, default=None, metavar="FOLDER",
                        help="one table over finished Table I folders (room sets)")  # fmt: skip
    return parser


def main() -> int:
    parser = build_parser()
    args = parser.parse_args()
    name = "quick" if args.quick else "full" if args.full else "cpu"
    setting = SETTINGS[name]
    if args.combine:
        return combine(args.combine, args.out / name / "combined")
    try:
        rooms = Rooms.parse(args.room_seeds)
        for sets in args.room_sets or ():
            Rooms.parse(sets)
    except ValueError as e:
        parser.error(str(e))
    gpu = torch.cuda.is_available()
    workers = args.workers or (1 if gpu else 3)
    args.threads = 0 if gpu else 1  # on a CPU, one thread per run and several runs side by side
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
    started = time.perf_counter()
    args.out = args.out / name
    if args.first_attempts:
        code = first_attempts(args, setting, pool)
        print(f"({(time.perf_counter() - started) / 60:.1f} min)")
        return code
    out = args.out / rooms.tag
    paths = make_recordings(args.out.parent / "data", setting, rooms, pool)
    data = DataConfig(train_recordings=paths["train"], val_recordings=paths["val"],
                      test_recordings=paths["test"])  # fmt: skip
    kinds = args.models.split(",")
    recipes = dict(zip(("pretext", "upperbound"), setting["recipes"], strict=True))
    configs = [
        run_config(
            recipes[kind], data, out / "runs" / f"{kind}_r{r}", r, args.threads, setting["epochs"]
        )  # fmt: skip
        for kind in kinds  # the Pretext runs first: they are the long ones
        for r in range(args.replicas)
    ]
    groups: dict[str, list[pd.DataFrame]] = {}
    for config, summary in zip(configs, pool.map(train_and_evaluate, configs), strict=True):
        kind = config.loss.kind
        flip = summary["flip"]
        print(f"{kind} seed {config.seed} (attempt {summary['attempt'] + 1}): "
              f"E_uv {summary['E_uv_median']:.1f} px, E_psi {summary['E_psi_median']:.1f} deg, "
              f"presence AUC {summary.get('presence_auc', float('nan')):.3f}; flip TTA "
              f"{flip['E_uv_median']:.1f} px, {flip['E_psi_median']:.1f} deg "
              f"({summary['seconds'] / 60:.1f} min)", flush=True)  # fmt: skip
        for folder, suffix in (("test", ""), ("test_flip", FLIP)):
            table = pd.read_parquet(Path(config.run_dir) / "eval" / folder / "per_sample.parquet")
            groups.setdefault(kind.capitalize() + suffix, []).append(table)
    pool.shutdown()
    dummy = dummy_table(data)
    write_results(out / "runs" / "dummy", dummy, {})
    groups = {"Dummy Mean": [dummy], **groups}
    elapsed = time.perf_counter() - started
    recipes_used = ", ".join(sorted({c.recipe for c in configs}))
    write_table(out, groups, f"Table I ({name}, recipes {recipes_used}, {rooms.tag}, "
                f"{args.replicas} replicas, {elapsed / 60:.1f} min, {workers} runs side by side)")  # fmt: skip
    (out / "run.json").write_text(json.dumps({"setting": name, "seconds": elapsed,
                                              "rooms": dataclasses.asdict(rooms)}))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
