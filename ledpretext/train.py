"""Training: a recipe's stages in one run folder, each read top to bottom as load frames, then
per epoch train, validate, select, checkpoint.

A Pretext run loads its frames without any motion-capture column (`load_frames(pose=False)`) and
selects its best epoch on the validation *pretext* loss, so no pose label reaches its training or
its model selection. Epochs count over all stages: a two-stage run of 12 + 4 epochs has epochs
1-16 in one `metrics.jsonl` and one `checkpoints/` folder, and `best.safetensors` is the last
stage's best.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tqdm import tqdm

from ledpretext.augment import apply_augment, mirror_permutation_for
from ledpretext.checkpoint import (
    check_led_layout,
    deferred_termination,
    load_checkpoint,
    load_optimizer,
    save_checkpoint,
    save_optimizer,
)
from ledpretext.config import LossConfig, OptimConfig, TrainConfig
from ledpretext.configio import to_dict
from ledpretext.data import (
    FrameSet,
    contrast_partners,
    led_layout,
    led_period_s,
    load_frames,
    split_rows,
)
from ledpretext.errors import CheckpointError, ConfigError, RecordingError
from ledpretext.fsio import output_error, write_text
from ledpretext.losses import pretext_loss, upperbound_loss
from ledpretext.metrics import heading_error, position_error
from ledpretext.model import LedFCN, ModelOutput, build_model
from ledpretext.predictor import Predictor, resolve_device
from ledpretext.progress import ProgressLog
from ledpretext.recipes import StagePlan, stage_plans
from ledpretext.recording import Recording
from ledpretext.robots import RobotDescription

Batch = dict[str, torch.Tensor]
PAIR_WINDOW_PERIODS = 3.0  # data.pair_window_s = None: pairs within this many LED periods


def train(config: TrainConfig, *, stop_after: int | None = None) -> Path:
    """Train every stage of `config`'s recipe; returns the path of the best checkpoint.

    `stop_after` ends the run after that many epochs (counted over all stages) with every
    schedule as configured: a probe of how a run starts (`benchmarks/reproduce_table.py
    --first-attempts`). The run can be resumed from there."""
    plans = checked_plans(config)
    if config.threads:
        torch.set_num_threads(config.threads)
    device = resolve_device(config.device)
    # The recordings are opened and checked before the run folder is touched: a bad one leaves
    # no folder or progress file that looks like a run (frames are decoded later, "loading").
    # All are closed when the run ends, however it ends.
    with contextlib.ExitStack() as opened:
        recordings = [opened.enter_context(Recording.open(p)) for p in config.data.all_recordings()]
        return _run(config, plans, recordings, device, stop_after)


def _run(
    config: TrainConfig,
    plans: Sequence[StagePlan],
    recordings: Sequence[Recording],
    device: torch.device,
    stop_after: int | None,
) -> Path:
    """The stages of `train` on recordings already open."""
    robot = check_data(config, recordings)
    run_dir = Path(config.run_dir)
    if config.resume and (run_dir / "stages.json").exists():
        _check_resumable(run_dir, StageLog.load(run_dir, plans))
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise output_error(exc, run_dir) from exc
    progress = ProgressLog(run_dir, sum(p.config.optim.epochs for p in plans))
    progress.phase("loading")
    for plan in plans:
        plan.config.model.n_leds = len(robot.leds)  # the recordings' LED count
    _write_json(run_dir / "config.json", to_dict(config))
    log = StageLog.load(run_dir, plans) if config.resume else StageLog.fresh(run_dir, plans)
    init = config.init_from
    for plan in plans:
        if stop_after is not None and log.first_epoch(plan.index) >= stop_after:
            progress.phase("stopped", epoch=stop_after)
            return run_dir / "best.safetensors"
        if not log.done(plan.index):
            _train_stage(
                plan, len(plans), recordings, robot, device, progress, log, init, stop_after
            )
        if not log.done(plan.index):  # stopped inside the stage
            progress.phase("stopped", epoch=stop_after)
            return run_dir / "best.safetensors"
        init = log.best_path(plan.index)
    progress.phase("done", epoch=progress.epochs)
    return run_dir / "best.safetensors"


def checked_plans(config: TrainConfig) -> list[StagePlan]:
    """The run's stages, each config checked (a bad later stage is refused before any frame)."""
    config.validate()
    plans = stage_plans(config)
    for plan in plans[1:]:
        try:
            plan.config.validate()
        except ConfigError as exc:
            raise ConfigError(
                f"stage {plan.name}: {exc.problem}",  # the problem already names its field
                field="stage",
            ) from exc
    return plans


# --- one stage ---


def _train_stage(
    plan: StagePlan,
    n_stages: int,
    recordings: Sequence[Recording],
    robot: RobotDescription,
    device: torch.device,
    progress: ProgressLog,
    log: StageLog,
    init: Path | None,
    stop_after: int | None = None,
) -> None:
    config = plan.config
    pretext = config.loss.kind == "pretext"
    first_epoch = log.first_epoch(plan.index)  # global epochs before this stage
    epochs = config.optim.epochs
    attempt = log.attempt if plan.index == 0 else 0
    model, optimizer, generator = _fresh(config, attempt, device, init)
    size = model.input_size
    train_set = load_frames(
        recordings, config.data, "train", size, pose=not pretext, progress=config.progress
    )
    val_set = load_frames(
        recordings, config.data, "val", size, pose=not pretext, progress=config.progress
    )
    sampler = BatchSampler.for_frames(train_set, robot.led_names, config)
    run_dir = Path(config.run_dir)
    azimuths = torch.as_tensor(robot.led_azimuths, dtype=torch.float32, device=device)
    prior = led_prior(train_set).to(device)
    mirror = _mirror_or_none(robot, config)
    epoch, best = log.resume_point(plan.index)
    if epoch > 0:
        _resume(run_dir, model, optimizer, generator, first_epoch + epoch)
    context = StageContext(
        plan, n_stages, robot, azimuths, prior, mirror, device, sampler, first_epoch,
        model.stride, size[0],
    )  # fmt: skip
    progress.phase(
        "training",
        stage=plan.name,
        stage_index=plan.index + 1,
        stages=n_stages,
        start_epoch=first_epoch + epoch,
        epoch=first_epoch + epoch + 1,
        step=0,
        attempt=attempt,
        train_started=time.time(),
    )
    while epoch < epochs:
        if stop_after is not None and first_epoch + epoch >= stop_after:
            return
        started = time.perf_counter()
        stats = train_epoch(model, train_set, optimizer, context, epoch, generator, progress)
        progress.phase("validating", epoch=first_epoch + epoch + 1)
        if len(val_set):
            stats |= validate(model, val_set, context, epoch)
        if epoch > 0 and clamp_at(config.loss, epoch) != clamp_at(config.loss, epoch - 1):
            best = math.inf  # another loss from here: select among this clamp's epochs only
        selection = stats.get("val_loss_calibrated", stats.get("val_loss", stats["train_loss"]))
        improved = selection < best and eligible(config, selection)
        best = min(best, selection) if improved else best
        stats |= {
            "epoch": first_epoch + epoch + 1,
            "stage": plan.name,
            "attempt": attempt,
            "seconds": time.perf_counter() - started,
            "n_train": len(train_set),
            "n_val": len(val_set),
        }
        _log_epoch(run_dir, stats, progress.epochs)
        epoch += 1
        log.record_epoch(plan.index, epoch, selection, improved, best)
        if plan.index == 0 and restart_now(config, epoch, log, sampler):
            attempt += 1
            tqdm.write(
                f"epoch {first_epoch + epoch}: best validation loss {log.best_so_far:.4f} is still "
                f"at chance (ln 2 / n = {chance_loss(len(robot.leds)):.4f}): starting again from fresh "
                f"weights, attempt {attempt + 1} (seed {attempt_seed(config.seed, attempt)})"
            )
            model, optimizer, generator = _fresh(config, attempt, device, init)
            log.restart(attempt)
            epoch, best = 0, math.inf
            progress.phase("training", epoch=1, step=0, attempt=attempt, start_epoch=0,
                           train_started=time.time())  # fmt: skip
            continue
        _save(run_dir, model, plan, n_stages, robot, first_epoch + epoch, stats, optimizer,
              generator, improved, log)  # fmt: skip
    log.finish(plan.index)
    if log.best_epoch(plan.index) is None:
        tqdm.write(
            f"warning: stage {plan.name}: no epoch's validation pretext loss left chance "
            f"({config.optim.chance_ratio} x ln 2 / n); best.safetensors is its last epoch"
        )
        save_checkpoint(run_dir / "best.safetensors", model, to_dict(config), robot,
                        first_epoch + epochs, stats, provenance(plan, n_stages))  # fmt: skip
        log.record_last_as_best(plan.index, first_epoch + epochs)


@dataclass(frozen=True)
class StageContext:
    """What every epoch of a stage reads and never changes."""

    plan: StagePlan
    n_stages: int
    robot: RobotDescription
    azimuths: torch.Tensor
    prior: torch.Tensor  # (n,) share of training frames with each LED on
    mirror: torch.Tensor | None
    device: torch.device
    sampler: BatchSampler
    first_epoch: int
    stride: int  # the network's output stride [input px per cell]
    width: int  # the network's input width [px]

    @property
    def config(self) -> TrainConfig:
        return self.plan.config


def train_epoch(
    model: LedFCN,
    frames: FrameSet,
    optimizer: torch.optim.Optimizer,
    ctx: StageContext,
    epoch: int,
    generator: torch.Generator,
    progress: ProgressLog | None = None,
) -> dict[str, float]:
    model.train()
    o = ctx.config.optim
    steps = ctx.sampler.steps
    sums: dict[str, float] = {}
    label = f"{ctx.plan.name} " if ctx.n_stages > 1 else ""
    bar = tqdm(
        total=steps,
        desc=f"{label}epoch {ctx.first_epoch + epoch + 1}/{progress.epochs if progress else '?'}",
        disable=not ctx.config.progress,
        leave=False,
    )
    for step, idx in enumerate(ctx.sampler.epoch(generator)):
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(o, epoch * steps + step, steps)
        batch = augmented_batch(frames, idx, ctx, generator)
        loss, parts = compute_loss(ctx, model(batch["image"]), batch, epoch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if o.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), o.grad_clip)
        optimizer.step()
        sums["loss"] = sums.get("loss", 0.0) + loss.item()
        for name, value in parts.items():
            if value.numel() == 1:
                sums[name] = sums.get(name, 0.0) + value.item()
        bar.update()
        bar.set_postfix(loss=f"{sums['loss'] / (step + 1):.4f}")
        if progress is not None:
            progress.step(ctx.first_epoch + epoch + 1, step + 1, steps, loss.item())
    bar.close()
    return {f"train_{k}": v / steps for k, v in sums.items()} | {
        "lr": optimizer.param_groups[0]["lr"]
    }


# LED-logit temperatures the calibrated validation loss tries (see `validate`).
TEMPERATURES = (0.8, 1.0, 1.25, 1.6, 2.0, 2.5, 3.2, 4.0, 5.0, 6.4, 8.0, 16.0)


@torch.no_grad()
def validate(model: LedFCN, frames: FrameSet, ctx: StageContext, epoch: int) -> dict[str, float]:
    """The validation loss after (0-based) `epoch`: the paper's pretext loss with that epoch's W
    clamp (no start-up term), or the upperbound loss, whose run also logs its pose errors.

    A Pretext run also logs `val_loss_calibrated`, the lowest pretext loss over a few LED-logit
    temperatures (and `val_led_temperature`, the one): how much the LED maps read where P points,
    whatever their confidence. On a room it never saw a model that found the robot can be
    overconfident enough to read above chance uncalibrated (33.8 px from the truth at 1.09 x
    chance; docs/notebook); a model that found nothing cannot go below chance at any temperature.
    Selection and the restart test read it.
    """
    model.eval()
    kind = ctx.config.loss.kind
    temperatures = TEMPERATURES if kind == "pretext" else (1.0,)
    totals = torch.zeros(len(temperatures), dtype=torch.float64)
    count = 0
    for start in range(0, len(frames), 64):
        idx = torch.arange(start, min(start + 64, len(frames)))
        batch = batch_of(frames, idx, ctx.device)
        out = model(batch["image"])
        for k, t in enumerate(temperatures):
            scaled = out if t == 1.0 else dataclasses.replace(out, led_logit=out.led_logit / t)
            _, parts = compute_loss(ctx, scaled, batch, epoch, training=False)
            totals[k] += float(parts[kind]) * len(idx)
        count += len(idx)
    losses = totals / max(1, count)
    stats = {"val_loss": float(losses[temperatures.index(1.0)])}
    if kind == "pretext":
        best = int(losses.argmin())
        stats |= {"val_loss_calibrated": float(losses[best]),
                  "val_led_temperature": temperatures[best]}  # fmt: skip
    if kind == "upperbound" and frames.has_pose and bool(frames.visible.any()):  # type: ignore[union-attr]
        visible = frames.visible.numpy()  # type: ignore[union-attr]
        pred = Predictor(model, device=ctx.device).predict_frameset(frames)
        true_uv = np.stack([frames.u.numpy(), frames.v.numpy()], 1)[visible]  # type: ignore[union-attr]
        pred_uv = np.stack([pred["u"], pred["v"]], 1)[visible]
        scale = 640.0 / model.input_size[0]  # report in 640-px-wide pixels, the paper's unit
        stats["val_E_uv_px640"] = float(np.median(position_error(pred_uv, true_uv)) * scale)
        psi = frames.psi.numpy()[visible]  # type: ignore[union-attr]
        stats["val_E_psi_deg"] = float(np.median(heading_error(pred["psi"][visible], psi)))
    return stats


def compute_loss(
    ctx: StageContext, out: ModelOutput, batch: Batch, epoch: int, training: bool = True
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The stage's loss at (0-based) `epoch`; a training batch's first rows are frame pairs."""
    loss = ctx.config.loss
    if loss.kind == "pretext":
        return pretext_loss(
            out,
            batch["leds"],
            batch["led_mask"],
            ctx.azimuths,
            clamp=clamp_at(loss, epoch),
            led_prior=ctx.prior if loss.led_baseline else None,
            led_aux=loss.led_aux,
            led_uniform=loss.led_uniform,
            led_mil=loss.led_mil,
            mil_sharpness=loss.mil_sharpness,
            pairs=ctx.sampler.pairs if training else 0,
            p_blur=loss.p_blur,
            led_names=ctx.robot.led_names,
        )
    return upperbound_loss(
        out,
        batch["u"],
        batch["v"],
        batch["psi"],
        batch["visible"],
        ctx.stride,
        disc_diameter_px=loss.disc_diameter_px * ctx.width / 640.0,
    )


# --- batches ---


class BatchSampler:
    """The frame indices of each step. A Pretext stage draws pairs: the first half of a batch
    are frames in a random order, the second half their `contrast_partners` (the same camera a
    few seconds earlier or later, other LED states), so `losses.contrastive_mil` can compare
    them; other stages, or frames without partners, draw frames one by one. An epoch has
    `n_frames // batch_size` steps either way (the last partial batch is dropped: BatchNorm likes
    full ones)."""

    def __init__(self, n_frames: int, batch_size: int, partners: np.ndarray | None) -> None:
        self.n_frames = n_frames
        self.batch_size = batch_size
        self.steps = steps_per_epoch(n_frames, batch_size)
        self.partners = None
        if partners is not None and (partners >= 0).any():
            self.partners = torch.as_tensor(partners)
            self.anchors = torch.as_tensor(np.flatnonzero(partners >= 0))
        self.pairs = batch_size // 2 if self.partners is not None else 0

    @classmethod
    def for_frames(
        cls, frames: FrameSet, led_names: Sequence[str], config: TrainConfig
    ) -> BatchSampler:
        batch = config.optim.batch_size
        if config.loss.kind != "pretext":
            return cls(len(frames), batch, None)
        window = config.data.pair_window_s
        if window is None:
            period = led_period_s(frames.table, led_names)
            window = PAIR_WINDOW_PERIODS * period if period else 0.0
        partners = contrast_partners(frames.table, led_names, window) if window > 0 else None
        return cls(len(frames), batch, partners)

    def epoch(self, generator: torch.Generator) -> Iterator[torch.Tensor]:
        if self.partners is None:
            order = torch.randperm(self.n_frames, generator=generator)
            for step in range(self.steps):
                yield order[step * self.batch_size : (step + 1) * self.batch_size]
            return
        order = torch.randperm(len(self.anchors), generator=generator)
        for step in range(self.steps):
            picks = order[(torch.arange(self.pairs) + step * self.pairs) % len(order)]
            anchors = self.anchors[picks]
            yield torch.cat([anchors, self.partners[anchors]])


def steps_per_epoch(n_frames: int, batch_size: int) -> int:
    """Optimizer steps of one epoch: the last partial batch is dropped (BatchNorm likes full ones)."""
    return max(1, n_frames // batch_size)


def batch_of(frames: FrameSet, idx: torch.Tensor, device: torch.device) -> Batch:
    batch = {
        "image": frames.network_images(idx, device),
        "leds": frames.leds[idx].to(device),
        "led_mask": frames.led_mask[idx].to(device),
    }
    if frames.has_pose:
        for key in ("u", "v", "psi", "visible"):
            batch[key] = getattr(frames, key)[idx].to(device)
    return batch


def augmented_batch(
    frames: FrameSet, idx: torch.Tensor, ctx: StageContext, generator: torch.Generator
) -> Batch:
    """The batch, augmented; the two frames of a pair get the same flip and brightness, so their
    backgrounds stay alike (the draws for the first half are repeated for the second)."""
    batch = batch_of(frames, idx, ctx.device)
    augment = ctx.config.augment
    pairs = ctx.sampler.pairs
    if not pairs:
        return apply_augment(batch, augment, ctx.mirror, generator)
    first = {k: v[:pairs] for k, v in batch.items()}
    second = {k: v[pairs:] for k, v in batch.items()}
    state = generator.get_state()
    first = apply_augment(first, augment, ctx.mirror, generator)
    after = generator.get_state()
    generator.set_state(state)
    second = apply_augment(second, augment, ctx.mirror, generator)
    generator.set_state(after)
    out = {k: torch.cat([first[k], second[k]]) for k in batch}
    out["image"] = out["image"].contiguous(memory_format=torch.channels_last)
    return out


def led_prior(frames: FrameSet) -> torch.Tensor:
    """(n,) the share of training frames with each LED on, over its known labels (1/2 where an
    LED has none)."""
    known = frames.led_mask.to(torch.float32)
    on = (frames.leds * known).sum(dim=0)
    count = known.sum(dim=0)
    return torch.where(count > 0, on / count.clamp_min(1.0), torch.full_like(on, 0.5))


# --- schedule, selection, restarts ---


def clamp_at(config: LossConfig, epoch: int) -> Literal["relu", "shifted"]:
    """The W clamp of (0-based) `epoch`: `clamp`, or "shifted" from `shifted_from_epoch` on."""
    if config.shifted_from_epoch > 0 and epoch >= config.shifted_from_epoch:
        return "shifted"
    return config.clamp


def learning_rate(config: OptimConfig, step: int, steps_per_epoch: int) -> float:
    total = config.epochs * steps_per_epoch
    warmup = config.warmup_epochs * steps_per_epoch
    if step < warmup:
        return config.lr * (step + 1) / warmup
    progress = (step - warmup) / max(1.0, total - warmup)
    floor = config.min_lr_ratio
    return config.lr * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


def chance_loss(n_leds: int) -> float:
    """The paper's loss of an uninformed model: every LED map at 1/2, W normalized over LEDs."""
    return math.log(2) / n_leds


def chance_threshold(config: TrainConfig) -> float:
    """The validation pretext loss below which a run has left chance (`optim.chance_ratio`)."""
    return config.optim.chance_ratio * chance_loss(config.model.n_leds)


def eligible(config: TrainConfig, val_loss: float) -> bool:
    """Whether an epoch may be a run's best: a Pretext epoch only once its validation pretext
    loss has left chance (an epoch at chance has found nothing, however its loss compares)."""
    if config.loss.kind != "pretext":
        return True
    return val_loss < chance_threshold(config)


def restart_epoch(config: OptimConfig, steps_per_epoch: int) -> int:
    """The epoch after which a run is judged: the first to end past `restart_steps` steps."""
    return max(1, math.ceil(config.restart_steps / steps_per_epoch))


def restart_now(config: TrainConfig, epoch: int, log: StageLog, sampler: BatchSampler) -> bool:
    """Whether a Pretext run from fresh weights is still at the loss of an uninformed model
    after `epoch` (1-based, just finished) epochs, when it is judged, with a restart left.

    The best validation loss of the attempt so far is judged, not the last: a run that has left
    chance may wobble back toward it for an epoch while the learning rate is high.
    """
    o = config.optim
    if config.loss.kind != "pretext" or o.restart_steps == 0 or log.attempt >= o.restarts:
        return False
    judged = restart_epoch(o, sampler.steps)
    if judged >= o.epochs or epoch != judged:
        return False  # not now, or nothing left to restart into
    return log.best_so_far >= chance_threshold(config)


def attempt_seed(seed: int, attempt: int) -> int:
    """The seed of a restart: far from the replica seeds 0, 1, 2, ... so attempts never share one."""
    return seed + 1000 * attempt


def _fresh(
    config: TrainConfig, attempt: int, device: torch.device, init: Path | None
) -> tuple[LedFCN, torch.optim.Optimizer, torch.Generator]:
    """New weights (or `init`'s), optimizer and batch/augmentation generator for one attempt."""
    seed = attempt_seed(config.seed, attempt)
    torch.manual_seed(seed)
    model = build_model(config.model)
    if init is not None:  # checked by check_init (the user's) or written by the previous stage
        model.load_state_dict(load_checkpoint(init).state_dict)
    model = model.to(device, memory_format=torch.channels_last)
    optimizer = torch.optim.AdamW(
        model.parameters(), lr=config.optim.lr, weight_decay=config.optim.weight_decay
    )
    return model, optimizer, torch.Generator().manual_seed(seed)


# --- the run folder's record of its stages ---


class StageLog:
    """`stages.json`: per stage its first global epoch, epochs done, best epoch and loss; plus
    the first stage's restart attempt. What `resume` reads to continue where a run stopped."""

    def __init__(self, run_dir: Path, data: dict[str, Any]) -> None:
        self.path = Path(run_dir) / "stages.json"
        self.data = data

    @classmethod
    def fresh(cls, run_dir: Path, plans: Sequence[StagePlan]) -> StageLog:
        first = np.cumsum([0] + [p.config.optim.epochs for p in plans])[:-1]
        stages = [
            {"name": p.name, "first_epoch": int(f), "epochs": p.config.optim.epochs, "done": 0,
             "best_epoch": None, "best": None, "finished": False}
            for p, f in zip(plans, first, strict=True)
        ]  # fmt: skip
        log = cls(run_dir, {"attempt": 0, "best_so_far": None, "stages": stages})
        log.write()
        return log

    @classmethod
    def load(cls, run_dir: Path, plans: Sequence[StagePlan]) -> StageLog:
        path = Path(run_dir) / "stages.json"
        if not path.exists():
            return cls.fresh(run_dir, plans)
        try:
            data = json.loads(path.read_text())
            names = [s["name"] for s in data["stages"]]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise CheckpointError(f"cannot resume: unreadable stage record: {exc}", path) from exc
        if names != [p.name for p in plans]:
            raise CheckpointError(
                f"cannot resume: the run has stages {', '.join(names)}, this config "
                f"{', '.join(p.name for p in plans)} (another recipe)",
                path,
            )
        log = cls(run_dir, data)
        log._set_epochs([p.config.optim.epochs for p in plans])
        return log

    def _set_epochs(self, epochs: Sequence[int]) -> None:
        """A resumed run may be given more (or fewer) epochs per stage than it started with: the
        stages' first epochs move, and a stage is finished once it has done its epochs. A stage
        that later ones were built on keeps what it did."""
        first = 0
        for k, (stage, count) in enumerate(zip(self.data["stages"], epochs, strict=True)):
            later_started = any(s["done"] > 0 for s in self.data["stages"][k + 1 :])
            if count != stage["epochs"] and later_started:
                raise CheckpointError(
                    f"cannot resume with {count} epochs for stage {stage['name']}: the next "
                    f"stage was trained from its {stage['epochs']}",
                    self.path,
                )
            stage.update(first_epoch=first, epochs=count, finished=stage["done"] >= count)
            first += count

    def write(self) -> None:
        _write_json(self.path, self.data)

    def _stage(self, index: int) -> dict[str, Any]:
        return self.data["stages"][index]

    @property
    def attempt(self) -> int:
        return int(self.data["attempt"])

    @property
    def best_so_far(self) -> float:
        """The first stage's best validation loss of this attempt (any epoch, eligible or not)."""
        value = self.data["best_so_far"]
        return math.inf if value is None else float(value)

    def first_epoch(self, index: int) -> int:
        return int(self._stage(index)["first_epoch"])

    def done(self, index: int) -> bool:
        return bool(self._stage(index)["finished"])

    def best_epoch(self, index: int) -> int | None:
        return self._stage(index)["best_epoch"]

    def best_path(self, index: int) -> Path:
        epoch = self.best_epoch(index)
        return self.path.parent / "checkpoints" / f"epoch_{epoch:03d}.safetensors"

    def resume_point(self, index: int) -> tuple[int, float]:
        """(epochs of this stage done, its best selection loss) to continue from."""
        stage = self._stage(index)
        best = stage["best"]
        return int(stage["done"]), math.inf if best is None else float(best)

    def record_epoch(
        self, index: int, epoch: int, selection: float, improved: bool, best: float
    ) -> None:
        """After (1-based, within the stage) `epoch`; written with the epoch's checkpoints."""
        stage = self._stage(index)
        stage["done"] = epoch
        if improved:
            stage["best_epoch"] = stage["first_epoch"] + epoch
        stage["best"] = None if math.isinf(best) else best
        if index == 0:
            self.data["best_so_far"] = min(self.best_so_far, selection)

    def record_last_as_best(self, index: int, epoch: int) -> None:
        self._stage(index)["best_epoch"] = epoch
        self._stage(index)["never_left_chance"] = True
        self.write()

    def restart(self, attempt: int) -> None:
        """A new attempt of the first stage: its epochs and checkpoints are gone."""
        for path in (self.path.parent / "checkpoints").glob("epoch_*.safetensors"):
            path.unlink()
        for name in ("best.safetensors", "last.safetensors", "last.optim.pt"):
            (self.path.parent / name).unlink(missing_ok=True)
        self.data["attempt"] = attempt
        self.data["best_so_far"] = None
        self._stage(0).update(done=0, best_epoch=None, best=None)
        self.write()

    def finish(self, index: int) -> None:
        self._stage(index)["finished"] = True
        self.write()


def provenance(plan: StagePlan, n_stages: int) -> dict[str, Any]:
    """What a checkpoint says about where in its run it was made."""
    return {
        "recipe": plan.config.recipe,
        "stage": plan.name,
        "stage_index": plan.index + 1,
        "stages": n_stages,
    }


def _resume(
    run_dir: Path,
    model: LedFCN,
    optimizer: torch.optim.Optimizer,
    generator: torch.Generator,
    epoch: int,
) -> None:
    """Load the state after global `epoch` (last.safetensors and last.optim.pt) into model,
    optimizer and generator."""
    ckpt = load_checkpoint(run_dir / "last.safetensors")
    if ckpt.epoch != epoch:
        raise CheckpointError(
            f"cannot resume: last.safetensors is epoch {ckpt.epoch}, stages.json says {epoch} "
            "(the run stopped while saving); start it again without resume",
            ckpt.path,
        )
    try:
        model.load_state_dict(ckpt.state_dict)
    except RuntimeError as exc:
        raise CheckpointError(
            f"cannot resume: weights do not fit the model: {exc}", ckpt.path
        ) from exc
    state = load_optimizer(run_dir / "last.optim.pt")
    if state.get("epoch", ckpt.epoch) != ckpt.epoch:
        raise CheckpointError(
            f"cannot resume: last.safetensors is epoch {ckpt.epoch} but last.optim.pt is epoch "
            f"{state.get('epoch')} (the run stopped while saving); start it again without "
            "resume, or from a saved epoch with init_from",
            run_dir / "last.optim.pt",
        )
    try:
        optimizer.load_state_dict(state["optimizer"])
        generator.set_state(state["generator"])
    except (KeyError, ValueError, RuntimeError, TypeError) as exc:
        raise CheckpointError(
            "cannot resume: the optimizer state does not fit this model and optimizer",
            run_dir / "last.optim.pt",
        ) from exc


def _check_resumable(run_dir: Path, log: StageLog) -> None:
    """The files `_resume` reads, read before the run folder is written: a broken one fails the
    resume in one line and leaves the run as it was (config.json, progress.json untouched)."""
    try:
        started = any(int(stage["done"]) > 0 for stage in log.data["stages"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"cannot resume: malformed stage record ({exc})", log.path) from exc
    if started:
        load_checkpoint(run_dir / "last.safetensors")
        load_optimizer(run_dir / "last.optim.pt")


@deferred_termination()  # a fresh hold on every call (contextlib's context decorator)
def _save(
    run_dir: Path,
    model: LedFCN,
    plan: StagePlan,
    n_stages: int,
    robot: RobotDescription,
    epoch: int,
    stats: dict[str, Any],
    optimizer: torch.optim.Optimizer,
    generator: torch.Generator,
    improved: bool,
    log: StageLog,
) -> None:
    """Every epoch keeps its own checkpoint (for the evolution view), plus last and best, and the
    stage record. A cancel (SIGTERM) or Ctrl-C meanwhile waits until all of them are written:
    resuming needs weights, optimizer state and record of the same epoch."""
    cfg = to_dict(plan.config)
    origin = provenance(plan, n_stages)
    save_checkpoint(run_dir / "checkpoints" / f"epoch_{epoch:03d}.safetensors", model, cfg,
                    robot, epoch, stats, origin)  # fmt: skip
    save_checkpoint(run_dir / "last.safetensors", model, cfg, robot, epoch, stats, origin)
    if improved:
        save_checkpoint(run_dir / "best.safetensors", model, cfg, robot, epoch, stats, origin)
    save_optimizer(
        run_dir / "last.optim.pt", optimizer, {"generator": generator.get_state(), "epoch": epoch}
    )
    log.write()


def _log_epoch(run_dir: Path, stats: dict[str, Any], epochs: int) -> None:
    path = run_dir / "metrics.jsonl"
    try:
        with open(path, "a") as f:
            f.write(json.dumps(stats) + "\n")
    except OSError as exc:
        raise output_error(exc, path) from exc
    # One line per epoch on stdout too: a run's log (a dashboard job's log file) tells its story.
    shown = ("train_loss", "val_loss", "val_loss_calibrated", "val_E_uv_px640", "val_E_psi_deg",
             "lr", "seconds")  # fmt: skip
    parts = [f"{k} {stats[k]:.4g}" for k in shown if k in stats]
    tqdm.write(f"epoch {stats['epoch']}/{epochs} [{stats['stage']}]: " + ", ".join(parts))


def _write_json(path: Path, data: Any) -> None:
    write_text(path, json.dumps(data, indent=2))


# --- checks before any frame is decoded ---


def check_data(config: TrainConfig, recordings: Sequence[Recording]) -> RobotDescription:
    """The recordings' LED layout, after what their indexes can tell before a frame is decoded:
    one layout for all robots, mirror partners when flips are on, a split of at least one batch.
    """
    try:
        robot = led_layout(recordings)
    except RecordingError as exc:
        where = f"{Path(exc.path).name}: " if exc.path else ""
        raise ConfigError(where + exc.problem, field="data.recordings") from exc
    _mirror_or_none(robot, config)
    check_init(config, robot)
    n_train = sum(len(part) for _, part in split_rows(recordings, config.data, "train"))
    if n_train < config.optim.batch_size:
        raise ConfigError(
            f"the training split has {n_train} frames, fewer than one batch "
            f"({config.optim.batch_size})",
            field="optim.batch_size",
        )
    return robot


def check_init(config: TrainConfig, robot: RobotDescription) -> None:
    """The `init_from` checkpoint, if any, is readable and fits: the same network (every model
    field but the LED count, which the LED check covers, and the input width, at which the same
    weights run as well) and the recordings' LED layout."""
    if config.init_from is None:
        return
    try:
        ckpt = load_checkpoint(config.init_from)
        check_led_layout(ckpt, robot, Path(config.data.all_recordings()[0]).name)
    except CheckpointError as exc:
        raise ConfigError(
            f"{Path(config.init_from).name}: {exc.problem}", field="init_from"
        ) from exc
    theirs = ckpt.config.get("model", {})
    ours = to_dict(config.model)
    differ = [k for k in ours if k not in ("n_leds", "input_width") and theirs.get(k) != ours[k]]
    if differ:
        detail = ", ".join(
            f"model.{k} is {theirs.get(k)!r} there, {ours[k]!r} here" for k in differ
        )
        raise ConfigError(
            f"{Path(config.init_from).name} is another network ({detail}); set the same model "
            "fields to fine-tune it",
            field="init_from",
        )


def preflight(config: TrainConfig) -> RobotDescription:
    """Every check `train` makes before its first step, without decoding frames (for launchers
    such as the dashboard, which reject a bad config before a job starts)."""
    checked_plans(config)
    recordings = []
    try:
        for path in config.data.all_recordings():
            try:
                recordings.append(Recording.open(path))
            except RecordingError as exc:
                problem = f"{Path(path).name}: {exc.problem}"
                raise ConfigError(problem, field="data.recordings") from exc
        return check_data(config, recordings)
    finally:
        for rec in recordings:
            rec.close()


def _mirror_or_none(robot: RobotDescription, config: TrainConfig) -> torch.Tensor | None:
    """The LED mirror permutation, when flips need one."""
    if config.augment.hflip_p <= 0:
        return None
    try:
        return torch.as_tensor(mirror_permutation_for(robot))
    except ValueError as exc:
        raise ConfigError(
            f"horizontal flip needs mirror-symmetric LEDs: {exc}", field="augment.hflip_p"
        ) from exc
