"""Label-quality audits on a faulty synthetic recording: do they find what was injected, and does
leaving their findings out of training help?

    python benchmarks/bench_audit.py --quick    # a few minutes end to end; numbers meaningless
    python benchmarks/bench_audit.py            # CPU budget: 20-minute recording, recipe training
    python benchmarks/bench_audit.py --folds 1  # one model; its training rows are predicted in-sample
    python benchmarks/bench_audit.py --quick --oracle 1.5  # no training: a stand-in model (below)
    python benchmarks/bench_audit.py --no-retrain --checkpoint CKPT  # audit with a given model
    python benchmarks/bench_audit.py --checkpoint CKPT --init-from CKPT --replicas 3  # (d) by
        # fine-tuning a model of other rooms (the recipe from scratch on one room stays at chance)

(a) generates a faulty recording (5% of LED labels flipped, LED messages delayed by 300 ms, three
    mocap dropouts) and its clean twin (same seed: the same frames, the true labels); LED changes
    come at random phases to the frames (`led_jitter_s`), as a robot's own timer does
(b) trains Pretext models on the faulty recording with the project's recipe (`TrainConfig`
    defaults); with --folds 2 two models on alternating time blocks of its training split, so every
    row is predicted by a model that did not train on it (confident learning's cross-fitting);
    `--checkpoint` uses given models instead (a Table I Pretext, trained on other rooms);
    `--fold-init CKPT` makes the fold models fine-tunings of CKPT (measured: no better)
(c) runs every audit and prints: recall and precision of the flipped labels on facing LEDs of
    peers in view (and the recall on those the image shows, the visible LEDs: a hidden LED's label
    cannot be judged from images),
    the clock offset against the injected one, the mocap dropouts found, and the findings on the
    clean twin (same predictions, since the frames are the same: every finding there is false)
(d) trains again with the exported exclusion list (findings of the label kinds, `--exclude-kinds`,
    scoring >= 0.5; an LED finding as that LED's label, `--whole-frames` as its frame) and prints
    E_uv / E_psi of both models on the test split of the clean twin and on every frame of another
    clean room (`--eval-room-seed`, default --seed + 1), side by side (`--no-retrain` skips it);
    `--init-from CKPT` fine-tunes that model on the faulty recording instead of training
    from scratch (with and without the list, `--replicas` seeds each), and prints the starting
    model's errors too; `--clean-control` also fine-tunes on the clean twin (the same frames,
    every label right): the most any list could gain

`--oracle SPREAD` skips (b) and (d): the predictions are the renderer's truth plus noise (LED
logits +-2.5 with Gaussian noise of that std, presence from the peer's drawn pixels, positions
within 3 px): what the audits do with a model that reads LEDs that well, until the recipe trains one.

Everything goes to --out (recordings are cached there); the numbers also to bench_audit.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import multiprocessing as mp
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from ledpretext.audit import AuditConfig, AuditStore, ExclusionRule
from ledpretext.audit.exclusions import write_exclusion_list
from ledpretext.audit.leds import lone_visible
from ledpretext.audit.predictions import predict_rows
from ledpretext.audit.run import audit_recording
from ledpretext.checkpoint import load_checkpoint
from ledpretext.config import TrainConfig
from ledpretext.configio import to_dict
from ledpretext.data import DataConfig, SplitConfig, load_frames, split_index
from ledpretext.evaluate import per_sample_table
from ledpretext.metrics import summarize
from ledpretext.predictor import Predictor, resolve_device
from ledpretext.recording import Recording
from ledpretext.synth import FaultConfig, SynthConfig, generate
from ledpretext.synth.generate import START_NS
from ledpretext.train import train

INJECTED_DELAY_S = 0.3
LED_NAMES = ("bf", "bb", "tl", "tr")  # the synthetic RoboMaster's LEDs
FLIP_SHARE = 0.05

# name -> recording minutes, image size, what of the recipe a short run must change
SETTINGS = {
    "quick": dict(minutes=1.5, size=(160, 90), epochs=1, batch=16, block_s=10.0, guard_s=1.0),
    "cpu": dict(minutes=20.0, size=(640, 360), epochs=None, batch=None, block_s=None, guard_s=None),
}


def dropouts(minutes: float) -> tuple[tuple[float, float], ...]:
    """Three dropouts of 2, 3.5 and 0.8 s at a quarter, half and three quarters of the recording."""
    d = minutes * 60
    return ((0.25 * d, 0.25 * d + 2.0), (0.5 * d, 0.5 * d + 3.5), (0.75 * d, 0.75 * d + 0.8))


def synth_configs(
    minutes: float,
    size: tuple[int, int],
    seed: int,
    led_period_s: float = 5.0,
    fps: float = SynthConfig.fps,
) -> tuple[SynthConfig, SynthConfig]:
    faults = FaultConfig(
        flip_led_share=FLIP_SHARE, led_delay_s=INJECTED_DELAY_S, mocap_dropouts=dropouts(minutes)
    )
    # LEDs re-randomize every 5 s as the paper's robots do, each change up to 0.3 periods off the
    # frame clock; the LED-label audit pools the frames of one LED message, so the period matters.
    base = SynthConfig(
        minutes=minutes,
        seed=seed,
        width=size[0],
        height=size[1],
        led_period_s=led_period_s,
        led_jitter_s=0.3 * led_period_s,
        fps=fps,
    )
    return dataclasses.replace(base, faults=faults), base


def recording_tag(minutes: float, seed: int, led_period_s: float, fps: float) -> str:
    """A generated room's cache name: per length, seed, LED period and (where not the default)
    frame rate."""
    fps_tag = "" if fps == SynthConfig.fps else f"_{fps:g}fps"
    return f"{minutes:g}min_seed{seed}_led{led_period_s:g}s{fps_tag}"


def _generate(args: tuple[SynthConfig, Path]) -> pd.DataFrame:
    config, path = args
    truth_file = path.with_name(path.stem + ".truth.parquet")
    if path.exists() and truth_file.exists():
        return pd.read_parquet(truth_file)
    truth = generate(config, path, progress=False)
    truth.to_parquet(truth_file, index=False)
    return truth


def recipe(
    recording: Path,
    run_dir: Path,
    setting: dict,
    seed: int,
    exclude: Path | None = None,
    init_from: Path | None = None,
    epochs: int = 5,
):
    """TrainConfig defaults (the cpu recipe, both stages); a short setting shortens only what it
    must. With `init_from`, a fine-tuning of that model, one stage: `epochs` epochs at a quarter
    of the recipe's learning rate (a new room, not a new task: the weights should move, not start
    over)."""
    config = TrainConfig(run_dir=run_dir, seed=seed, progress=False, init_from=init_from)
    if init_from is not None:
        config.recipe = "none"
    config.data = dataclasses.replace(config.data, recordings=(recording,), exclude=exclude)
    if init_from is not None:
        config.optim = dataclasses.replace(
            config.optim, epochs=epochs, lr=config.optim.lr / 4, warmup_epochs=0.5
        )
    if setting["block_s"] is not None:
        config.data.split = dataclasses.replace(
            config.data.split, block_s=setting["block_s"], guard_s=setting["guard_s"]
        )
    if setting["epochs"] is not None:
        config.optim = dataclasses.replace(
            config.optim, epochs=setting["epochs"], batch_size=setting["batch"], warmup_epochs=0.2
        )
        if config.recipe != "none":
            config.stage = ("wide.optim.epochs=1",)
    return config


def trained(config: TrainConfig) -> Path:
    """Train once; a finished run of the same config, exclusion list and start checkpoint is
    reused (the files' contents count, not only their paths: a retrained Table I model at the same
    path must not reuse fine-tunings of the previous one)."""
    done = Path(config.run_dir) / "done"
    excluded = Path(config.data.exclude).read_text() if config.data.exclude else ""
    start = Path(config.init_from).read_bytes() if config.init_from else b""
    key = hashlib.sha256(
        (json.dumps(to_dict(config)) + excluded).encode() + hashlib.sha256(start).digest()
    ).hexdigest()
    if not done.exists() or done.read_text() != key:
        shutil.rmtree(config.run_dir, ignore_errors=True)  # no resume from another config
        train(config)
        done.write_text(key)
    return Path(config.run_dir) / "best.safetensors"


def fold_exclusions(rec: Recording, data: DataConfig, folds: int, out: Path) -> list[Path]:
    """Per fold, an exclusion list of the training rows of the other folds (time blocks of the
    split's block length; rows within the split's guard of a fold boundary go to no fold)."""
    table = split_index(rec, data)
    train_rows = table["split"].to_numpy() == "train"
    t = (table["t_ns"].to_numpy() - table["t_ns"].min()) * 1e-9
    block = np.floor(t / data.split.block_s).astype(np.int64)
    blocks = np.unique(block[train_rows])
    fold_of_block = dict(
        zip(blocks, np.random.default_rng(7).permutation(len(blocks)) % folds, strict=True)
    )
    fold = np.array([fold_of_block.get(b, -1) for b in block])
    offset = t - block * data.split.block_s
    near = (offset < data.split.guard_s) | (offset > data.split.block_s - data.split.guard_s)
    name = Path(rec.path).name
    paths = []
    for k in range(folds):
        leave = train_rows & ((fold != k) | near)
        rows = table["row"].to_numpy()[leave]
        paths.append(
            write_exclusion_list(
                out / f"fold{k}.exclude.csv",
                [(name, int(r)) for r in rows],
                [f"fold {k} of {folds}"],
            )
        )
    return paths


def led_scores(
    index: pd.DataFrame,
    truth: pd.DataFrame,
    found: list,
    names: tuple[str, ...],
    held_out: np.ndarray,
) -> dict:
    """Recall and precision of the led_label findings against the flipped labels on visible,
    facing LEDs (also split by held-out and in-sample predictions); and of the led_lag findings
    against the labels wrong only because of the delay. `led_label_seen` is the recall on the
    flipped labels of LEDs the image shows (the renderer's `seen_<led>`: drawn, facing, not
    hidden), with the precision of all led_label findings: a label whose LED no frame shows
    cannot be judged from images, and 41% of the facing rows' flips are such (docs/audits.md)."""
    lone = lone_visible(index)
    rows = index["row"].to_numpy()
    flipped, stale, seen = set(), set(), set()
    for name in names:
        label = index[f"led_{name}"].to_numpy()
        wrong = (label >= 0) & (label != truth[f"led_{name}"].to_numpy().astype(int))
        flip = truth[f"flipped_{name}"].to_numpy(bool)
        facing = index[f"facing_{name}"].to_numpy(bool) & lone
        flipped |= {(int(r), name) for r in rows[wrong & flip & facing]}
        shown = truth[f"seen_{name}"].to_numpy(bool)
        seen |= {(int(r), name) for r in rows[wrong & flip & facing & shown]}
        stale |= {(int(r), name) for r in rows[wrong & ~flip]}
    held = set(rows[held_out].tolist())
    out = {}
    for key, kind, truth_set, keep in (
        ("led_label", "led_label", flipped, None),
        ("led_label_held_out", "led_label", {x for x in flipped if x[0] in held}, True),
        ("led_label_in_sample", "led_label", {x for x in flipped if x[0] not in held}, False),
        ("led_lag", "led_lag", stale, None),
    ):
        got = {(f.row, f.subject) for f in found if f.kind == kind}
        if keep is not None:
            got = {x for x in got if (x[0] in held) == keep}
        hit = len(got & truth_set)
        out[key] = {
            "recall": hit / len(truth_set) if truth_set else float("nan"),
            "precision": hit / len(got) if got else float("nan"),
            "hits": hit,
            "truth": len(truth_set),
            "found": len(got),
        }
    got = {(f.row, f.subject) for f in found if f.kind == "led_label"}
    hit = len(got & seen)
    out["led_label_seen"] = {
        **out["led_label"],
        "recall": hit / len(seen) if seen else float("nan"),
        "recall_hits": hit,
        "recall_truth": len(seen),
    }
    return out


def dropouts_found(found: list, spans_s: tuple, t0_ns: int, robots: list[str]) -> dict:
    """Per injected span: which robots' mocap_gap findings cover it."""
    result = {}
    for start, end in spans_s:
        covering = {
            f.subject
            for f in found
            if f.kind == "mocap_gap"
            and f.data["start_ns"] <= t0_ns + start * 1e9 + 0.05e9
            and f.data["end_ns"] >= t0_ns + end * 1e9 - 0.05e9
        }
        result[f"{start:.1f}-{end:.1f} s"] = sorted(covering)
    return {"spans": result, "found": sum(set(v) == set(robots) for v in result.values())}


def split_errors(
    checkpoint: Path, recording: Path, split: SplitConfig | None, device: torch.device
) -> dict:
    """Median E_uv / E_psi (95% CI) of a checkpoint on the test split of `recording` (every frame
    with `split` None), and the medians on the visible frames where obstacles hide at most 5% of
    the peer (`*_unhidden`, from the renderer's truth beside the recording): "visible" is mocap's
    geometry, and a split whose peer is mostly behind obstacles measures occlusion, not the
    labels (docs/audits.md)."""
    ckpt = load_checkpoint(checkpoint)
    predictor = Predictor.from_loaded(ckpt, device=device)
    if split is None:
        data = DataConfig(test_recordings=(recording,))
    else:
        data = DataConfig(recordings=(recording,), split=split)
    with Recording.open(recording) as rec:
        frames = load_frames(
            [rec], data, "test", predictor.input_size, only_visible=False, progress=False
        )
    table = per_sample_table(frames, predictor.predict_frameset(frames), ckpt.robot.led_names)
    summary = summarize(table, n_bootstrap=1000)
    truth_file = recording.with_name(recording.stem + ".truth.parquet")
    if truth_file.exists():
        keys = ["t_ns", "camera", "peer"]
        truth = pd.read_parquet(truth_file, columns=[*keys, "occluded_fraction"])
        seen = table[table["visible"]].merge(truth, on=keys, how="left")
        seen = seen[seen["occluded_fraction"] <= 0.05]
        summary["n_unhidden"] = len(seen)
        summary["E_uv_median_unhidden"] = float(seen["E_uv"].median())
        summary["E_psi_median_unhidden"] = float(seen["E_psi"].median())
    return summary


def oracle_predictions(
    truth: pd.DataFrame, names: tuple[str, ...], spread: float, seed: int
) -> pd.DataFrame:
    """A stand-in for a model that reads the LEDs: the true states (and poses) plus noise."""
    rng = np.random.default_rng(seed)
    n = len(truth)
    pred = pd.DataFrame({"row": np.arange(n), "held_out": True})
    for name in names:
        z = np.where(truth[f"led_{name}"].to_numpy(bool), 2.5, -2.5) + rng.normal(0, spread, n)
        pred[f"led_{name}_prob"] = 1 / (1 + np.exp(-z))
    seen = truth["visible"].to_numpy(bool) & (truth["peer_pixels"].to_numpy() > 0)
    presence = np.where(seen, 0.0, -3.0) + rng.normal(0, 0.6, n)
    pred["p_peak"] = 1 / (1 + np.exp(-presence))
    pred["p_max_logit"] = presence
    pred["u_pred"] = truth["u"].to_numpy() + rng.normal(0, 3, n)
    pred["v_pred"] = truth["v"].to_numpy() + rng.normal(0, 3, n)
    pred["psi_pred"] = truth["psi"].to_numpy()
    return pred


def clean_findings(found: list, truth: pd.DataFrame, summary: dict | None = None) -> dict:
    """Findings on the clean twin per kind, with "in view but hidden" apart: a projected_inside
    finding where the drawn peer is (almost) fully occluded is the model being right about a
    geometric label, not a false finding. With the audit's summary, also the LED messages the
    false led_label rows come from, of those judged: the message is what the audit judges (each
    of its facing rows is a finding), so one wrong verdict is several rows."""
    hidden = (truth["peer_pixels"].to_numpy() == 0) | (
        truth["occluded_fraction"].fillna(1.0).to_numpy() >= 0.9
    )
    false: dict[str, int] = {}
    occluded = 0
    for f in found:
        if f.kind == "projected_inside" and f.row is not None and hidden[f.row]:
            occluded += 1
        else:
            false[f.kind] = false.get(f.kind, 0) + 1
    led = (summary or {}).get("led_labels", [])
    messages = {
        "flagged": sum(s["flagged_messages"] for s in led),
        "judged": sum(s["messages"] for s in led),
    }
    return {"false": false, "hidden_peer": occluded, "led_messages": messages}


def audit_models(
    faulty: Path,
    base: TrainConfig,
    setting: dict,
    seed: int,
    folds: int,
    out: Path,
    init_from: Path | None = None,
    epochs: int = 5,
) -> list[Path]:
    """(b) The models whose predictions the audit uses: one, or one per fold of the time blocks;
    with `init_from`, fine-tunings of that model (one per fold) instead of training from scratch."""
    if folds == 1 and init_from is None:
        return [trained(base)]
    with Recording.open(faulty) as rec:
        lists = fold_exclusions(rec, base.data, folds, out) if folds > 1 else [None]
    prefix = "fold_ft" if init_from is not None else "fold"
    return [
        trained(recipe(faulty, out / f"{prefix}{k}", setting, seed, lists[k], init_from, epochs))
        for k in range(folds)
    ]


def finetuned_errors(
    args: argparse.Namespace,
    faulty: Path,
    clean: Path,
    evaluations: dict[str, tuple[Path, SplitConfig | None]],
    exclude: Path,
    setting: dict,
    out: Path,
    device: torch.device,
) -> dict[str, dict[str, dict]]:
    """(d) by fine-tuning: the start model, then per seed without / with the exclusion list, each
    measured on every (recording, split) of `evaluations` (the fine-tunings train on the faulty
    recording's train split). With `--clean-control` also fine-tuned on the clean twin's train
    split: the same frames with every label right, what a perfect audit could reach at most."""

    def measure(checkpoint: Path) -> dict[str, dict]:
        return {k: split_errors(checkpoint, rec, split, device) for k, (rec, split) in evaluations.items()}  # fmt: skip

    errors = {"start model": measure(args.init_from)}
    run_name = "excluded_frames" if args.whole_frames else "excluded"
    variants = [("without", faulty, None, "all"), ("with exclusions", faulty, exclude, run_name)]
    if args.clean_control:
        variants.append(("clean labels", clean, None, "clean"))
    for seed in range(args.replicas):
        for label, recording, listed, kind in variants:
            run = out / f"finetune_{kind}_s{seed}"
            config = recipe(
                recording, run, setting, seed, listed, args.init_from, args.finetune_epochs
            )
            t0 = time.perf_counter()
            errors[f"{label}, seed {seed}"] = measure(trained(config))
            print(
                f"(d) {label}, seed {seed}: {(time.perf_counter() - t0) / 60:.1f} min", flush=True
            )
    for label, *_ in variants:
        runs = [v for k, v in errors.items() if k.startswith(label + ",")]
        errors[f"{label}, mean"] = {
            where: {
                key: float(np.mean([r[where][key] for r in runs]))
                for key in runs[0][where]
                if isinstance(runs[0][where][key], int | float)
            }
            for where in evaluations
        }
    # Per evaluation: model -> summary.
    return {where: {model: e[where] for model, e in errors.items()} for where in evaluations}


def audit(path: Path, predictions: pd.DataFrame, config: AuditConfig) -> tuple:
    """(c) Every audit of one recording; returns the result and its index."""
    with Recording.open(path) as rec:
        return (
            audit_recording(rec, predictions, config),
            rec.index,
            rec.led_names,
            sorted(rec.robots),
        )


# (d)'s exclusion list by default: the findings about the label streams training reads (LED
# labels and the mocap behind the in-view filter). The projection findings of a model whose
# presence score is weak are mostly its own misses (683 on the clean twin with the 20-epoch
# Table I model): excluding them took the hard frames out and made (d) worse (docs/audits.md).
LABEL_KINDS = ("led_label", "led_lag", "mocap_gap", "mocap_jump", "mocap_held")


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="a few minutes; a smoke test only")
    parser.add_argument(
        "--folds", type=int, default=2, help="cross-fitted models (1: a single model)"
    )
    parser.add_argument("--minutes", type=float, default=None, help="override the recording length")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument(
        "--checkpoint",
        type=Path,
        nargs="+",
        default=None,
        help="audit with these models instead of fold models (e.g. a Table I Pretext checkpoint: "
        "trained on other rooms, so every row is held out)",
    )
    parser.add_argument(
        "--led-period", type=float, default=5.0, help="LED re-randomization period [s]"
    )
    parser.add_argument(
        "--fps",
        type=float,
        default=SynthConfig.fps,
        help="camera frame rate [Hz] (the paper's robots: 3); with the LED period it sets how "
        "many frames show one LED message",
    )
    parser.add_argument(
        "--oracle",
        type=float,
        default=0.0,
        help="LED logit noise of a stand-in model (no training)",
    )
    parser.add_argument(
        "--no-retrain", action="store_true", help="skip (d), the training with the exclusion list"
    )
    parser.add_argument(
        "--init-from",
        type=Path,
        default=None,
        help="(d) fine-tunes this checkpoint instead of training from scratch",
    )
    parser.add_argument(
        "--fold-init",
        type=Path,
        default=None,
        help="(b) the fold models are fine-tunings of this checkpoint (a model of other rooms "
        "adapted to the audited one; each fold's rows still predicted by a model that did not "
        "train on them)",
    )
    parser.add_argument(
        "--finetune-epochs", type=int, default=5, help="epochs of each fine-tuning, (b) and (d)"
    )
    parser.add_argument("--replicas", type=int, default=1, help="(d) seeds with and without")
    parser.add_argument(
        "--exclude-kinds",
        default=",".join(LABEL_KINDS),
        help="(d) excludes rows with findings of these kinds (comma-separated; '' = every kind)",
    )
    parser.add_argument(
        "--whole-frames",
        action="store_true",
        help="(d) the list leaves out the whole frame of an LED finding, not only that LED's label",
    )
    parser.add_argument(
        "--eval-room-seed",
        type=int,
        default=None,
        help="(d) also measures on every frame of the clean room of this seed (default: --seed "
        "+ 1; -1: none)",
    )
    parser.add_argument(
        "--clean-control",
        action="store_true",
        help="(d) with --init-from, also fine-tunes on the clean twin (every label right): the "
        "most any exclusion list could gain",
    )
    parser.add_argument("--out", type=Path, default=Path("benchmarks/out/audit"))
    args = parser.parse_args()
    if args.eval_room_seed is None:
        args.eval_room_seed = args.seed + 1
    name = "quick" if args.quick else "cpu"
    setting = dict(SETTINGS[name])
    minutes = args.minutes or setting["minutes"]
    out = args.out / name
    (out / "data").mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    device = resolve_device("auto")

    # (a) the faulty recording and its clean twin
    faulty_cfg, clean_cfg = synth_configs(
        minutes, setting["size"], args.seed, args.led_period, args.fps
    )
    tag = recording_tag(minutes, args.seed, args.led_period, args.fps)
    faulty, clean = out / "data" / f"faulty_{tag}.mcap", out / "data" / f"clean_{tag}.mcap"
    with ProcessPoolExecutor(max_workers=2, mp_context=mp.get_context("spawn")) as pool:
        truth, _ = pool.map(_generate, [(faulty_cfg, faulty), (clean_cfg, clean)])
    print(f"(a) {faulty.name} and {clean.name}: {minutes:g} min, {len(truth)} rows", flush=True)

    # (b) models on the faulty recording (or the stand-in)
    base = recipe(faulty, out / "runs" / "base", setting, args.seed)
    if args.oracle > 0:
        checkpoints, notes = [], [f"oracle predictions (LED logit noise {args.oracle:g})"]
        predictions = oracle_predictions(truth, LED_NAMES, args.oracle, args.seed)
    else:
        checkpoints = list(args.checkpoint or ())
        if not checkpoints:
            runs, start = out / "runs", args.fold_init
            checkpoints = audit_models(
                faulty, base, setting, args.seed, args.folds, runs, start, args.finetune_epochs
            )
        print(f"(b) {len(checkpoints)} model(s), {time.perf_counter() - started:.0f} s", flush=True)
        with Recording.open(faulty) as rec:
            predictions, notes = predict_rows(
                rec, checkpoints, device=device, flip_tta=AuditConfig().flip_tta
            )

    # (c) every audit; the twin gets the same predictions (same frames, same rows)
    store_name = "oracle.sqlite" if args.oracle > 0 else "ledpretext.sqlite"
    config = AuditConfig(store=out / "runs" / store_name, progress=False)
    result, index, names, robots = audit(faulty, predictions, config)
    clean_result, clean_index, _, _ = audit(clean, predictions, config)
    for other in (clean_index, truth):
        for column in ("t_ns", "camera", "peer"):
            assert (other[column].to_numpy() == index[column].to_numpy()).all(), "rows differ"
    store = AuditStore(config.store)
    for path, res in ((faulty, result), (clean, clean_result)):
        store.save_run(
            path,
            res.findings,
            started_at="bench",
            checkpoints=[str(c) for c in checkpoints],
            summary=res.summary,
        )
    held_out = predictions.set_index("row")["held_out"].reindex(index["row"]).to_numpy(bool)
    leds = led_scores(index, truth, result.findings, names, held_out)
    mocap = dropouts_found(result.findings, faulty_cfg.faults.mocap_dropouts, START_NS, robots)

    twin = clean_findings(clean_result.findings, truth, clean_result.summary)
    kinds = tuple(k for k in args.exclude_kinds.split(",") if k)
    rule = ExclusionRule("score", 0.5, kinds=kinds, per_led=not args.whole_frames)
    entries = store.exclusion_entries(faulty.name, rule)
    rows = sorted({row for row, _ in entries})
    # What predicted the rows: fold models this run trained, given checkpoints or the stand-in.
    models = (
        "oracle" if args.oracle > 0
        else f"{len(checkpoints)} given model(s)" if args.checkpoint
        else f"{args.folds} fold model(s)"
    )  # fmt: skip
    report(name, minutes, models, time.perf_counter() - started, leds, result, mocap, twin,
           notes)  # fmt: skip

    # (d) with and without the exclusion list
    exclude = write_exclusion_list(
        out / "runs" / "exclude.csv",
        [(faulty.name, r, led) for r, led in entries],
        [rule.describe()],
    )
    errors: dict[str, dict[str, dict]] = {}
    if args.oracle == 0 and not args.no_retrain:
        evaluations = {"test split of the clean twin": (clean, base.data.split)}
        if args.eval_room_seed >= 0:
            # The twin's test split is two minutes of one room (most of its peers hidden on
            # seed 11); every frame of another clean room measures the same models on ten times
            # as many visible frames (docs/audits.md, step (d)).
            room_cfg = synth_configs(
                minutes, setting["size"], args.eval_room_seed, args.led_period, args.fps
            )[1]
            room_tag = recording_tag(minutes, args.eval_room_seed, args.led_period, args.fps)
            room = out / "data" / f"clean_{room_tag}.mcap"
            _generate((room_cfg, room))
            evaluations[f"every frame of another clean room ({room.name})"] = (room, None)
        if args.init_from is not None:
            errors = finetuned_errors(
                args, faulty, clean, evaluations, exclude, setting, out / "runs", device
            )
        else:
            own = args.folds == 1 and not args.checkpoint and args.fold_init is None
            without = checkpoints[0] if own else trained(base)
            with_list = trained(
                recipe(faulty, out / "runs" / "excluded", setting, args.seed, exclude)
            )
            errors = {
                where: {
                    "without": split_errors(without, rec, split, device),
                    "with exclusions": split_errors(with_list, rec, split, device),
                }
                for where, (rec, split) in evaluations.items()
            }
    elapsed = time.perf_counter() - started

    frames = sum(not led for _, led in entries)
    listed = f"{frames} frames and {len(entries) - frames} LED labels of {len(rows)} rows"
    report_training(listed, errors, elapsed, rule.describe())
    numbers = {
        "setting": name, "minutes": minutes, "folds": args.folds, "seconds": elapsed,
        "led": leds, "clock_offsets": result.summary.get("clock_offsets"), "mocap": mocap,
        "clean": twin, "faulty_counts": result.counts(),
        "excluded_rows": len(rows), "excluded_frames": frames,
        "excluded_led_labels": len(entries) - frames, "errors": errors,
    }  # fmt: skip
    (out / "bench_audit.json").write_text(json.dumps(numbers, indent=2, default=str))
    return 0


def report(name, minutes, models, elapsed, leds, result, mocap, clean, notes) -> None:
    def rp(d: dict) -> str:
        return f"recall {d['recall']:.2f} ({d['hits']}/{d['truth']}), precision {d['precision']:.2f} ({d['hits']}/{d['found']})"

    print(f"\nLabel-quality audit benchmark ({name}: {minutes:g}-min recording, {models}, "
          f"{elapsed / 60:.1f} min, torch threads {torch.get_num_threads()})")  # fmt: skip
    print(
        f"flipped LED labels (peer in view, LED facing the camera; {FLIP_SHARE:.0%} injected): "
        f"{rp(leds['led_label'])}"
    )
    shown = leds["led_label_seen"]
    print(
        f"  of the flips whose LED the image shows (the visible LEDs): recall {shown['recall']:.2f} "
        f"({shown['recall_hits']}/{shown['recall_truth']}), precision {shown['precision']:.2f}"
    )
    print(f"  on rows with held-out predictions: {rp(leds['led_label_held_out'])}")
    print(f"  on rows with in-sample predictions: {rp(leds['led_label_in_sample'])}")
    print(f"stale LED labels (the {INJECTED_DELAY_S * 1000:.0f} ms delay): {rp(leds['led_lag'])}")
    for e in result.summary.get("clock_offsets", []):
        print(f"clock offset {e['camera']} -> {e['peer']}: {e['offset_ms']:+.0f} ms "
              f"(95% CI {e['ci_ms'][0]:+.0f} .. {e['ci_ms'][1]:+.0f}, confidence {e['confidence']:.2f}, "
              f"{'significant' if e['significant'] else 'not significant'}); injected "
              f"{INJECTED_DELAY_S * 1000:+.0f} ms, error {e['offset_ms'] - INJECTED_DELAY_S * 1000:+.0f} ms")  # fmt: skip
    print(f"mocap dropouts found (every robot): {mocap['found']}/{len(mocap['spans'])} "
          f"{json.dumps(mocap['spans'])}")  # fmt: skip
    print(f"findings on the faulty recording: {json.dumps(result.counts())}")
    hidden = result.summary.get("projection", {}).get("explained_by_occlusion", 0)
    print(f"  in-view frames the model misses behind a carved occluder (not findings): {hidden}")
    false = clean["false"]
    print(
        f"false findings on the clean twin: {sum(false.values())} {json.dumps(false)} (and "
        f"{clean['hidden_peer']} projected_inside where the peer is in view but hidden)"
    )
    messages = clean["led_messages"]  # clean_findings always counts them (0 without a model)
    if messages["judged"]:
        print(
            f"  led_label on the clean twin: {false.get('led_label', 0)} rows from "
            f"{messages['flagged']} of the {messages['judged']} LED messages judged"
        )
    for note in result.summary.get("notes", []) + notes:
        print(f"note: {note}", flush=True)


def report_training(listed: str, errors: dict, elapsed: float, rule: str) -> None:
    if not errors:
        print(f"\n(d) skipped; the exclusion list has {listed} ({elapsed / 60:.1f} min)")
        return
    for where, models in errors.items():
        print(f"\ntraining without / with the exclusion list ({listed}: {rule}), {where}:")
        report_errors(models)
        first = next(iter(models.values()))  # every model is measured on the same frames
        if "n_unhidden" in first:
            # A split whose peers are mostly hidden measures occlusion, not the labels (the
            # twin's 2-minute split on seed 11: two thirds; docs/audits.md, step (d)).
            print(f"  {first['n_visible']:.0f} frames in view, {first['n_unhidden']} of them with "
                  "the peer at most 5% hidden")  # fmt: skip
        if verdict := list_verdict(models):
            print(f"  {verdict}")


def list_verdict(models: dict[str, dict]) -> str:
    """How often the list lowered each error: per seed (the model with the list against the one
    without it of the same seed), and on the means."""
    pairs = {}
    for key in models:
        suffix = key.removeprefix("without")
        if key.startswith("without") and f"with exclusions{suffix}" in models:
            pairs[suffix] = (models[key], models[f"with exclusions{suffix}"])
    mean = pairs.pop(", mean", None)
    seeds = list(pairs.values())
    parts = []
    for metric, name, unit in (
        ("E_uv_median", "E_uv", "px"),
        ("E_psi_median", "E_psi", "deg"),
        ("E_uv_median_unhidden", "E_uv (peer <= 5% hidden)", "px"),
        ("E_psi_median_unhidden", "E_psi (peer <= 5% hidden)", "deg"),
    ):
        if not seeds or not all(metric in a and metric in b for a, b in seeds):
            continue
        lower = sum(b[metric] < a[metric] for a, b in seeds)
        text = f"{name} lower in {lower} of {len(seeds)} seed(s)"
        if mean is not None:
            text += f" (means {mean[0][metric]:.1f} -> {mean[1][metric]:.1f} {unit})"
        parts.append(text)
    return "with the list: " + "; ".join(parts) if parts else ""


def report_errors(errors: dict) -> None:
    print(f"  {'model':<24} {'E_uv [px]':<24} {'E_psi [deg]':<24} LED AUC  "
          "E_uv / E_psi, peer <= 5% hidden")  # fmt: skip
    for label, s in errors.items():
        unhidden = (
            f"  {s['E_uv_median_unhidden']:6.1f} / {s['E_psi_median_unhidden']:.1f}"
            if "E_uv_median_unhidden" in s
            else ""
        )
        if label.endswith("mean"):  # of the seeds' medians; their CIs do not average
            print(f"  {label:<24} {s['E_uv_median']:6.1f}{'':<18} {s['E_psi_median']:6.1f}"
                  f"{'':<18} {s['led_auc']:.3f}{unhidden}")  # fmt: skip
            continue
        print(f"  {label:<24} {s['E_uv_median']:6.1f} [{s['E_uv_median_lo']:.1f}, {s['E_uv_median_hi']:.1f}]"
              f"{'':<5} {s['E_psi_median']:6.1f} [{s['E_psi_median_lo']:.1f}, {s['E_psi_median_hi']:.1f}]"
              f"{'':<5} {s['led_auc']:.3f}{unhidden}")  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
