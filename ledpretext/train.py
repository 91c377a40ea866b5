"""Training: `TrainConfig` (the CLI's, the dashboard form's and the checkpoint's config) and the loop.

The loop reads top to bottom: load frames once, then per epoch train, validate, log, checkpoint.
Pretext runs select their best epoch on the validation *pretext* loss, so no pose label is used
anywhere in a pretext run; pose metrics on the validation split are logged for the reader only.
"""

from __future__ import annotations

import copy
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tqdm import tqdm

from ledpretext import readout
from ledpretext.augment import (
    AugmentConfig,
    apply_augment,
    hflip,
    mirror_permutation_for,
    permute_leds,
)
from ledpretext.checkpoint import (
    check_led_layout,
    deferred_termination,
    load_checkpoint,
    load_optimizer,
    save_checkpoint,
    save_optimizer,
)
from ledpretext.configio import to_dict
from ledpretext.data import DataConfig, FrameSet, led_layout, load_frames, split_rows
from ledpretext.errors import CheckpointError, ConfigError, RecordingError
from ledpretext.losses import check_p_blur, flip_consistency, pretext_loss, upperbound_loss
from ledpretext.metrics import heading_error, position_error
from ledpretext.model import MODELS, LedFCN, ModelConfig, ModelOutput, build_model
from ledpretext.recording import Recording
from ledpretext.robots import RobotDescription


@dataclass
class LossConfig:
    kind: Literal["pretext", "upperbound"] = "pretext"  # LED labels only, or u, v, psi labels
    clamp: Literal["relu", "shifted"] = "relu"  # W_l = max(0, cos) or (1 + cos) / 2
    p_norm: Literal["softmax", "sum"] = (
        "softmax"  # P_n: spatial softmax of P's logits, or P / sum P
    )
    disc_diameter_px: float = 20.0  # upperbound position target disc, at 640 px image width
    # Upperbound heading loss weighted by P_n without moving P ("detached"), by P_n ("pred": the
    # heading term then drags P's peak about a cell off the robot, docs/results.md), or by the disc.
    heading_weight: Literal["pred", "detached", "target"] = "detached"
    # Pretext schedule of W (docs/method.md, "Position first, heading second"): uniform LED
    # weights for the first `heading_start_epochs`, then a linear blend into the cosine weights
    # over `heading_ramp_epochs`. 0 and 0 = the paper's loss from the first step.
    heading_start_epochs: float = 0.0
    heading_ramp_epochs: float = 0.0
    # Weight of the pretext's auxiliary LED term (losses.pretext_loss, docs/method.md); 0 = off.
    led_aux: float = 0.0
    # Weight and sharpness of the pretext's MIL term (LSE-pooled LED maps vs the frame's labels).
    led_mil: float = 0.0
    mil_sharpness: float = 4.0
    # Pretext flip consistency (losses.flip_consistency, docs/method.md): the first quarter of each
    # batch is also seen mirrored (1.25x the compute), and P and Psi of the pair must agree, from
    # `flip_start_epochs` on (a uniform P agrees with its mirror: from the first step the term
    # holds the pretext at chance).
    flip_consistency: float = 0.0
    flip_start_epochs: float = 0.0
    # Pretext terms of unknown LED labels (an exclusion list's LED entries, gaps in the LED
    # stream): "drop" them (a zero term, which pulls Psi and P toward the unknown LED), or
    # "impute" the frame's mean known-label BCE per cell (no gradient; losses.pretext_loss).
    # Measured in step (d) of docs/audits.md: no better, so the paper's masking stays.
    masked_labels: Literal["drop", "impute"] = "drop"
    # Pretext: from this epoch on (0-based; 0 = never) W is clamped (1 + cos) / 2 whatever `clamp`
    # says. The shifted clamp cannot start training (docs/method.md, "The clamp of W"), so it can
    # only take over once the relu run has left chance; model selection starts over there, since
    # the two losses differ in value (the shifted W keeps weight on LEDs that cannot be read).
    shifted_from_epoch: int = 0
    # Pretext: P_n smoothed by a p_blur x p_blur box of cells where it weighs the loss (odd; 1 =
    # the paper's loss; losses.smooth_p, docs/method.md, "Smoothing P_n in the loss").
    p_blur: int = 1


def clamp_at(config: LossConfig, epoch: int) -> Literal["relu", "shifted"]:
    """The W clamp of (0-based) `epoch`: `clamp`, or "shifted" from `shifted_from_epoch` on."""
    if config.shifted_from_epoch > 0 and epoch >= config.shifted_from_epoch:
        return "shifted"
    return config.clamp


def heading_mix(config: LossConfig, epoch: float) -> float:
    """The share of cosine (vs uniform) LED weights at fractional `epoch` (0 = start)."""
    if epoch < config.heading_start_epochs:
        return 0.0
    if config.heading_ramp_epochs <= 0:
        return 1.0
    return min(1.0, (epoch - config.heading_start_epochs) / config.heading_ramp_epochs)


@dataclass
class OptimConfig:
    epochs: int = 15  # passes over the training split
    batch_size: int = 32  # frames per optimizer step
    lr: float = 2e-3  # peak learning rate (AdamW), the reference code's
    weight_decay: float = 1e-4  # decoupled (AdamW)
    warmup_epochs: float = 1.0  # linear warm-up from 0, then cosine decay to `min_lr_ratio * lr`
    min_lr_ratio: float = 0.05  # where the cosine decay ends, as a share of lr
    grad_clip: float = 1.0  # max global gradient norm; 0 disables
    # Restart at chance (pretext only, docs/method.md): at the end of the first epoch past
    # `restart_steps` steps, a run whose validation loss is still above `chance_ratio` x ln 2 / n
    # starts again from fresh weights (not if that epoch is the last).
    restart_steps: int = 500  # when to check, in optimizer steps; 0 = never
    restarts: int = 2  # fresh starts at most, each with seed + 1000 x attempt
    chance_ratio: float = 0.97  # "still at chance": best validation loss above this x ln 2 / n
    # Weight averaging: validate, select and save an exponential moving average of the weights
    # (per step, with a warm-up: decay min(ema_decay, (1 + t) / (10 + t)) at step t); 0 = off.
    ema_decay: float = 0.0


def recipe_model() -> ModelConfig:
    """The CPU recipe's network (docs/method.md): 128x72 input, field 36 px, no output BatchNorm,
    position logit gain 4 (P_n at softmax temperature 1/4)."""
    return ModelConfig(builder="cpu_128x72", head_norm=False, p_gain=4.0)


def recipe_loss() -> LossConfig:
    """The CPU recipe's pretext loss (docs/method.md): the paper's, relu-clamped W, plus the
    auxiliary LED term (0.25: every LED map learns where P_n points) and the MIL term (1.0: the
    LED maps learn to fire on lit LEDs before P_n points anywhere). The flip consistency stays
    off: from epoch 2 it slowed learning (docs/method.md, "Flip consistency")."""
    return LossConfig(
        kind="pretext", clamp="relu", p_norm="softmax", led_aux=0.25, led_mil=1.0, mil_sharpness=4.0
    )


def recipe_augment() -> AugmentConfig:
    """Flips and mild brightness only: hue jitter recolours the LEDs and the front bumper, the very
    cues the pretext reads, and rotations/translations slowed the start of learning (docs/method.md)."""
    return AugmentConfig(hflip_p=0.5, affine_p=0.0, brightness=0.2, hue=0.0)


@dataclass
class TrainConfig:
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=recipe_model)
    loss: LossConfig = field(default_factory=recipe_loss)
    optim: OptimConfig = field(default_factory=OptimConfig)
    augment: AugmentConfig = field(default_factory=recipe_augment)
    run_dir: Path = Path("runs/run")  # checkpoints, metrics.jsonl and config.json go here
    seed: int = 0  # weights, batch order and augmentation
    resume: bool = False  # continue from run_dir/last.safetensors if present
    # Start from this checkpoint's weights (fine-tuning: same network and LEDs, a fresh optimizer
    # and schedule); none = random weights. A resumed run continues from its own last weights.
    init_from: Path | None = None
    threads: int = 0  # torch CPU threads; 0 = all cores
    device: str = "auto"  # "auto" (cuda if available), "cpu", "cuda"
    progress: bool = True  # tqdm bars

    def validate(self) -> None:
        self.data.validate()
        if self.model.builder not in MODELS:
            raise ConfigError(
                f"unknown model builder {self.model.builder!r} (known: {', '.join(MODELS)})",
                field="model.builder",
            )
        o = self.optim
        if not self.loss.mil_sharpness > 0:
            raise ConfigError(
                f"must be > 0, got {self.loss.mil_sharpness}", field="loss.mil_sharpness"
            )
        if o.epochs < 1:
            raise ConfigError(f"must be >= 1, got {o.epochs}", field="optim.epochs")
        if o.batch_size < 1:
            raise ConfigError(f"must be >= 1, got {o.batch_size}", field="optim.batch_size")
        if not o.lr > 0:
            raise ConfigError(f"must be > 0, got {o.lr}", field="optim.lr")
        if o.warmup_epochs < 0:
            raise ConfigError(f"must be >= 0, got {o.warmup_epochs}", field="optim.warmup_epochs")
        for name in ("restart_steps", "restarts"):
            if getattr(o, name) < 0:
                raise ConfigError(f"must be >= 0, got {getattr(o, name)}", field=f"optim.{name}")
        if not 0 <= o.ema_decay < 1:
            raise ConfigError(f"must be in [0, 1), got {o.ema_decay}", field="optim.ema_decay")
        if not 0 < o.chance_ratio <= 1:
            raise ConfigError(
                f"must be in (0, 1], got {o.chance_ratio}", field="optim.chance_ratio"
            )
        try:
            check_p_blur(self.loss.p_blur)
        except ValueError as e:
            raise ConfigError(str(e), field="loss.p_blur") from None
        for name in (
            "heading_start_epochs",
            "heading_ramp_epochs",
            "led_aux",
            "led_mil",
            "flip_consistency",
            "flip_start_epochs",
            "shifted_from_epoch",
        ):
            if getattr(self.loss, name) < 0:
                raise ConfigError(
                    f"must be >= 0, got {getattr(self.loss, name)}", field=f"loss.{name}"
                )


Batch = dict[str, torch.Tensor]
TRAINED_WEIGHTS = "last.train.safetensors"  # the optimizer's weights when averaging is on


def batch_of(frames: FrameSet, idx: torch.Tensor, device: torch.device) -> Batch:
    image = frames.images[idx].to(device, non_blocking=True).float().div_(255.0)
    return {
        # channels_last: oneDNN's convolutions run about 1.4x faster on CPU in this layout.
        "image": image.contiguous(memory_format=torch.channels_last),
        "leds": frames.leds[idx].to(device),
        "led_mask": frames.led_mask[idx].to(device),
        "u": frames.u[idx].to(device),
        "v": frames.v[idx].to(device),
        "psi": frames.psi[idx].to(device),
        "visible": frames.visible[idx].to(device),
    }


def compute_loss(
    config: LossConfig,
    out: ModelOutput,
    batch: Batch,
    azimuths: torch.Tensor,
    stride: int,
    width: int,
    led_names: tuple[str, ...] | None = None,
    mix: float = 1.0,
    epoch: int = 0,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The configured loss at (0-based) `epoch`; `mix` is the pretext's `heading_mix`
    (validation uses the full loss)."""
    if config.kind == "pretext":
        return pretext_loss(
            out,
            batch["leds"],
            batch["led_mask"],
            azimuths,
            clamp=clamp_at(config, epoch),
            p_norm=config.p_norm,
            heading_mix=mix,
            led_aux=config.led_aux,
            led_mil=config.led_mil,
            mil_sharpness=config.mil_sharpness,
            led_names=led_names,
            masked=config.masked_labels,
            p_blur=config.p_blur,
        )
    return upperbound_loss(
        out,
        batch["u"],
        batch["v"],
        batch["psi"],
        batch["visible"],
        stride,
        disc_diameter_px=config.disc_diameter_px * width / 640.0,
        p_norm=config.p_norm,
        heading_weight=config.heading_weight,
    )


def learning_rate(config: OptimConfig, step: int, steps_per_epoch: int) -> float:
    total = config.epochs * steps_per_epoch
    warmup = config.warmup_epochs * steps_per_epoch
    if step < warmup:
        return config.lr * (step + 1) / warmup
    progress = (step - warmup) / max(1.0, total - warmup)
    floor = config.min_lr_ratio
    return config.lr * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


@torch.no_grad()
def predict(
    model: LedFCN,
    frames: FrameSet,
    p_norm: str,
    batch_size: int = 64,
    device: torch.device | None = None,
    refine: bool = False,
    flip_mirror: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Readouts for every frame: position (u, v), heading psi, LED probabilities.

    `flip_mirror` (the LED mirror permutation, `mirror_permutation_for`) turns on the test-time
    flip: each frame is also read mirrored and the two readouts averaged (`readout.flip_average`).
    """
    device = device or next(model.parameters()).device
    model.eval()
    outputs: dict[str, list[np.ndarray]] = {"u": [], "v": [], "psi": [], "leds": []}
    read = readout.Readout(model.stride, p_norm, refine=refine)  # type: ignore[arg-type]
    mirror = None if flip_mirror is None else torch.as_tensor(flip_mirror, device=device)
    for start in range(0, len(frames), batch_size):
        idx = torch.arange(start, min(start + batch_size, len(frames)))
        image = frames.images[idx].to(device).float().div_(255.0)
        result = read(model(image))
        if mirror is not None:
            mirrored = read(model(image.flip(-1)))
            result = readout.flip_average(result, mirrored, float(image.shape[-1]), mirror)
        outputs["u"].append(result.uv[:, 0].cpu().numpy())
        outputs["v"].append(result.uv[:, 1].cpu().numpy())
        outputs["psi"].append(result.psi.cpu().numpy())
        outputs["leds"].append(result.led_prob.cpu().numpy())
    if not len(frames):
        n = frames.leds.shape[1]
        return {"u": np.zeros(0), "v": np.zeros(0), "psi": np.zeros(0), "leds": np.zeros((0, n))}
    return {k: np.concatenate(v) for k, v in outputs.items()}


@torch.no_grad()
def validate(
    model: LedFCN,
    frames: FrameSet,
    config: TrainConfig,
    azimuths: torch.Tensor,
    device: torch.device,
    epoch: int = 0,
) -> dict[str, float]:
    """Validation pretext (or upperbound) loss after (0-based) `epoch`, with that epoch's W clamp,
    plus pose errors on visible frames for the log."""
    model.eval()
    total, count = 0.0, 0
    width = model.input_size[0]
    for start in range(0, len(frames), 64):
        idx = torch.arange(start, min(start + 64, len(frames)))
        batch = batch_of(frames, idx, device)
        _, parts = compute_loss(
            config.loss, model(batch["image"]), batch, azimuths, model.stride, width, epoch=epoch
        )
        # The paper's loss with full cosine weights and without the auxiliary LED term: the
        # same yardstick for every epoch, whatever the schedule was doing at the time.
        total += float(parts[config.loss.kind]) * len(idx)
        count += len(idx)
    stats = {"val_loss": total / max(1, count)}
    visible = frames.visible.numpy()
    if visible.any():
        pred = predict(model, frames, config.loss.p_norm, device=device)
        true_uv = np.stack([frames.u.numpy(), frames.v.numpy()], 1)[visible]
        pred_uv = np.stack([pred["u"], pred["v"]], 1)[visible]
        scale = 640.0 / width  # report in 640-px-wide pixels, the paper's unit
        stats["val_E_uv_px640"] = float(np.median(position_error(pred_uv, true_uv)) * scale)
        stats["val_E_psi_deg"] = float(
            np.median(heading_error(pred["psi"][visible], frames.psi.numpy()[visible]))
        )
    return stats


def train_epoch(
    model: LedFCN,
    frames: FrameSet,
    optimizer: torch.optim.Optimizer,
    config: TrainConfig,
    azimuths: torch.Tensor,
    mirror: torch.Tensor | None,
    led_names: tuple[str, ...],
    epoch: int,
    generator: torch.Generator,
    device: torch.device,
    progress: ProgressLog | None = None,
    ema: WeightAverage | None = None,
) -> dict[str, float]:
    model.train()
    o = config.optim
    steps = steps_per_epoch(len(frames), o.batch_size)
    order = torch.randperm(len(frames), generator=generator)
    sums: dict[str, float] = {}
    width = model.input_size[0]
    bar = tqdm(
        range(steps), desc=f"epoch {epoch + 1}/{o.epochs}", disable=not config.progress, leave=False
    )
    for step in bar:
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(o, epoch * steps + step, steps)
        idx = order[step * o.batch_size : (step + 1) * o.batch_size]
        batch = apply_augment(batch_of(frames, idx, device), config.augment, mirror, generator)
        pairs = flip_pairs(config.loss, len(idx), epoch + step / steps)
        if pairs:
            batch = with_mirrors(batch, pairs, mirror)  # type: ignore[arg-type]
        mix = heading_mix(config.loss, epoch + step / steps)
        out = model(batch["image"])
        loss, parts = compute_loss(
            config.loss, out, batch, azimuths, model.stride, width, led_names, mix, epoch
        )
        if pairs:
            n = len(idx)
            flip, flip_parts = flip_consistency(
                out.select(slice(0, pairs)), out.select(slice(n, n + pairs)), config.loss.p_norm
            )
            loss = loss + config.loss.flip_consistency * flip
            parts = parts | flip_parts
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if o.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), o.grad_clip)
        optimizer.step()
        if ema is not None:
            ema.update(model)
        sums["loss"] = sums.get("loss", 0.0) + loss.item()
        sums["heading_mix"] = sums.get("heading_mix", 0.0) + mix
        for name, value in parts.items():
            if value.numel() == 1:
                sums[name] = sums.get(name, 0.0) + value.item()
        bar.set_postfix(loss=f"{sums['loss'] / (step + 1):.4f}")
        if progress is not None:
            progress.step(epoch + 1, step + 1, steps, loss.item())
    return {f"train_{k}": v / steps for k, v in sums.items()} | {
        "lr": optimizer.param_groups[0]["lr"]
    }


def uses_flip_consistency(config: LossConfig) -> bool:
    return config.kind == "pretext" and config.flip_consistency > 0


def flip_pairs(config: LossConfig, batch_size: int, epoch: float) -> int:
    """How many samples of a batch are also seen mirrored for the flip-consistency term at
    fractional `epoch` (0 before `flip_start_epochs`)."""
    if not uses_flip_consistency(config) or epoch < config.flip_start_epochs:
        return 0
    return max(1, batch_size // 4)


def with_mirrors(batch: Batch, pairs: int, mirror: torch.Tensor) -> Batch:
    """The batch followed by mirror images of its first `pairs` samples, labels mirrored too."""
    head = {k: v[:pairs] for k, v in batch.items()}
    image, u, psi, leds = hflip(head["image"], head["u"], head["psi"], head["leds"], mirror)
    mirrored = head | {
        "image": image,
        "u": u,
        "psi": psi,
        "leds": leds,
        "led_mask": permute_leds(head["led_mask"], mirror),
    }
    out = {k: torch.cat([batch[k], mirrored[k]]) for k in batch}
    out["image"] = out["image"].contiguous(memory_format=torch.channels_last)
    return out


class WeightAverage:
    """An exponential moving average of a model's weights and buffers (BatchNorm statistics too).

    The decay warms up, min(decay, (1 + t) / (10 + t)) after t updates, so the average follows
    the weights closely early on (the restart-at-chance test judges it after ~500 steps) and
    averages over about 1 / (1 - decay) steps late in the schedule. Tried because averaging the
    last 6 of 20 epoch checkpoints of a Pretext run helped a probe; in the benchmark it did not
    help, so the recipe leaves it off (docs/method.md, "Weight averaging").
    """

    def __init__(self, model: LedFCN, decay: float) -> None:
        self.module = copy.deepcopy(model)
        for param in self.module.parameters():
            param.requires_grad_(False)
        self.decay = decay
        self.updates = 0

    @torch.no_grad()
    def update(self, model: LedFCN) -> None:
        self.updates += 1
        decay = min(self.decay, (1 + self.updates) / (10 + self.updates))
        mine, theirs = self.module.state_dict(), model.state_dict()
        for name, value in mine.items():
            if value.is_floating_point():
                value.lerp_(theirs[name], 1.0 - decay)
            else:
                value.copy_(theirs[name])  # BatchNorm's batch counter


def _ema_or_none(config: TrainConfig, model: LedFCN) -> WeightAverage | None:
    return WeightAverage(model, config.optim.ema_decay) if config.optim.ema_decay > 0 else None


def train(config: TrainConfig) -> Path:
    """Train and return the path of the best checkpoint (by validation loss)."""
    config.validate()
    if config.threads:
        torch.set_num_threads(config.threads)
    device = resolve_device(config.device)
    run_dir = Path(config.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    progress = ProgressLog(run_dir, config.optim.epochs)
    progress.phase("loading")

    recordings = [Recording.open(p) for p in config.data.all_recordings()]
    robot = check_data(config, recordings)
    if config.model.n_leds != len(robot.leds):
        # The LED count is the recording's: a config built for another layout is corrected, noted.
        config.model.n_leds = len(robot.leds)
    attempt = _resumed_attempt(config, run_dir)
    model, optimizer, generator = _fresh(config, attempt, device)
    train_set = load_frames(
        recordings, config.data, "train", model.input_size, progress=config.progress
    )
    # Validation frames pass the same filter as the training ones: a model trained on in-view
    # frames always finds a robot, so its pretext loss on empty frames says nothing about learning
    # and would pick the wrong epoch (docs/method.md, "Model selection").
    val_set = load_frames(
        recordings, config.data, "val", model.input_size, progress=config.progress
    )
    azimuths = torch.as_tensor(robot.led_azimuths, dtype=torch.float32, device=device)
    mirror = _mirror_or_none(robot, config.augment, config.loss)
    ema = _ema_or_none(config, model)
    start_epoch, best = _maybe_resume(config, run_dir, model, optimizer, generator, ema)
    _save_attempt(run_dir, attempt)
    _write_json(run_dir / "config.json", to_dict(config))
    progress.phase(
        "training",
        start_epoch=start_epoch,
        epoch=start_epoch + 1,
        step=0,
        train_started=time.time(),
    )

    epoch = start_epoch
    while epoch < config.optim.epochs:
        started = time.perf_counter()
        stats = train_epoch(
            model,
            train_set,
            optimizer,
            config,
            azimuths,
            mirror,
            robot.led_names,
            epoch,
            generator,
            device,
            progress,
            ema,
        )
        progress.phase("validating", epoch=epoch + 1)
        evaluated = model if ema is None else ema.module  # what is judged and saved
        if len(val_set):
            stats |= validate(evaluated, val_set, config, azimuths, device, epoch)
        if epoch > 0 and clamp_at(config.loss, epoch) != clamp_at(config.loss, epoch - 1):
            best = math.inf  # another loss from here: select among this clamp's epochs only
        stats |= {
            "epoch": epoch + 1,
            "attempt": attempt,
            "seconds": time.perf_counter() - started,
            "n_train": len(train_set),
            "n_val": len(val_set),
        }
        selection = stats.get("val_loss", stats["train_loss"])
        improved = selection < best
        best = min(best, selection)
        _log_epoch(run_dir, stats)
        epoch += 1
        best_val = best if "val_loss" in stats else None
        if attempt < config.optim.restarts and at_chance(
            config,
            epoch,
            best_val,
            len(robot.leds),
            steps_per_epoch(len(train_set), config.optim.batch_size),
        ):
            attempt += 1
            chance = math.log(2) / len(robot.leds)
            seed = attempt_seed(config.seed, attempt)
            tqdm.write(
                f"epoch {epoch}: best validation loss {best_val:.4f} is still at chance "
                f"(ln 2 / n = {chance:.4f}): starting again from fresh weights, attempt "
                f"{attempt + 1} (seed {seed})"
            )
            _clear_attempt(run_dir)
            model, optimizer, generator = _fresh(config, attempt, device)
            ema = _ema_or_none(config, model)
            epoch, best = 0, math.inf
            _save_attempt(run_dir, attempt)
            # The new attempt's own clock: a watcher's ETA comes from its pace, not the lost one's.
            progress.phase(
                "training",
                epoch=1,
                step=0,
                attempt=attempt,
                start_epoch=0,
                train_started=time.time(),
            )
            continue
        _save(
            run_dir, model, config, robot, epoch, stats, optimizer, generator, best, improved, ema
        )
    progress.phase("done", epoch=config.optim.epochs)
    return run_dir / "best.safetensors"


def attempt_seed(seed: int, attempt: int) -> int:
    """The seed of a restart: far from the replica seeds 0, 1, 2, ... so attempts never share one."""
    return seed + 1000 * attempt


def steps_per_epoch(n_frames: int, batch_size: int) -> int:
    """Optimizer steps of one epoch: the last partial batch is dropped (BatchNorm likes full ones)."""
    return max(1, n_frames // batch_size)


def restart_epoch(config: OptimConfig, steps_per_epoch: int) -> int:
    """The epoch after which a run is judged: the first to end past `restart_steps` steps."""
    return max(1, math.ceil(config.restart_steps / steps_per_epoch))


def at_chance(
    config: TrainConfig, epoch: int, best_val_loss: float | None, n_leds: int, steps_per_epoch: int
) -> bool:
    """Whether a pretext run is still at the loss of an uninformed model when it is judged.

    An LED map that knows nothing predicts 1/2 wherever P_n points, so with W normalized over
    the LEDs the paper's loss is ln 2 / n. The benchmark runs that learned left it within 550
    steps (val loss 0.72-0.74 x chance); one that had not by then never did (docs/method.md).
    The best validation loss of the attempt so far is judged, not the last: a run that has left
    chance may wobble back toward it for an epoch while the learning rate is high.
    """
    o = config.optim
    if config.loss.kind != "pretext" or o.restart_steps == 0 or best_val_loss is None:
        return False
    judged = restart_epoch(o, steps_per_epoch)
    if judged >= o.epochs or epoch != judged:
        return False  # not now, or nothing left to restart into
    return best_val_loss > o.chance_ratio * math.log(2) / n_leds


def _fresh(
    config: TrainConfig, attempt: int, device: torch.device
) -> tuple[LedFCN, torch.optim.Optimizer, torch.Generator]:
    """New weights, optimizer and batch/augmentation generator for one attempt."""
    seed = attempt_seed(config.seed, attempt)
    torch.manual_seed(seed)
    model = build_model(config.model)
    if config.init_from is not None:  # checked by check_init before any frame was decoded
        model.load_state_dict(load_checkpoint(config.init_from).state_dict)
    model = model.to(device, memory_format=torch.channels_last)
    optimizer = torch.optim.AdamW(
        model.parameters(), lr=config.optim.lr, weight_decay=config.optim.weight_decay
    )
    return model, optimizer, torch.Generator().manual_seed(seed)


def _resumed_attempt(config: TrainConfig, run_dir: Path) -> int:
    """The attempt a resumed run was in (attempt.json; a restart deletes the older weights)."""
    path = run_dir / "attempt.json"
    if not config.resume or not path.exists():
        return 0
    return int(json.loads(path.read_text())["attempt"])


def _save_attempt(run_dir: Path, attempt: int) -> None:
    _write_json(run_dir / "attempt.json", {"attempt": attempt})


def _clear_attempt(run_dir: Path) -> None:
    """A restarted attempt leaves no checkpoint behind: best, last and the epoch files are its."""
    for path in [*run_dir.glob("checkpoints/epoch_*.safetensors"), run_dir / "best.safetensors"]:
        path.unlink(missing_ok=True)
    for name in ("last.safetensors", TRAINED_WEIGHTS, "last.optim.pt"):
        (run_dir / name).unlink(missing_ok=True)


def check_data(config: TrainConfig, recordings: Sequence[Recording]) -> RobotDescription:
    """The recordings' LED layout, after what their indexes can tell before a frame is decoded:
    one layout for all robots, mirror partners when flips are on, a split of at least one batch.
    """
    try:
        robot = led_layout(recordings)
    except RecordingError as exc:
        where = f"{Path(exc.path).name}: " if exc.path else ""
        raise ConfigError(where + exc.problem, field="data.recordings") from exc
    _mirror_or_none(robot, config.augment, config.loss)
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
    # The LED count is the LED check's; the input size may differ (the same weights run at any).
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
    config.validate()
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


def _mirror_or_none(
    robot: RobotDescription, augment: AugmentConfig, loss: LossConfig | None = None
) -> torch.Tensor | None:
    """The LED mirror permutation, when flips or the flip-consistency term need one."""
    if augment.hflip_p <= 0 and (loss is None or not uses_flip_consistency(loss)):
        return None
    try:
        return torch.as_tensor(mirror_permutation_for(robot))
    except ValueError as exc:
        raise ConfigError(
            f"horizontal flip needs mirror-symmetric LEDs: {exc}",
            field="augment.hflip_p" if augment.hflip_p > 0 else "loss.flip_consistency",
        ) from exc


def _maybe_resume(
    config: TrainConfig,
    run_dir: Path,
    model: LedFCN,
    optimizer: torch.optim.Optimizer,
    generator: torch.Generator,
    ema: WeightAverage | None = None,
) -> tuple[int, float]:
    """Load the last epoch's state into model, optimizer, generator and the weight average (with
    averaging on, last.safetensors holds the average and last.train.safetensors the weights the
    optimizer trains)."""
    last = run_dir / "last.safetensors"
    if not config.resume or not last.exists():
        return 0, math.inf
    ckpt = load_checkpoint(last)
    # The optimizer's own weights: last.safetensors unless the run was trained with averaging.
    path = run_dir / TRAINED_WEIGHTS
    if ema is not None and not path.exists():
        raise CheckpointError(
            f"cannot resume with optim.ema_decay > 0: {TRAINED_WEIGHTS} is missing (the run "
            "was trained without weight averaging)",
            path,
        )
    trained = load_checkpoint(path) if path.exists() else ckpt
    pairs = [(model, trained)] + ([(ema.module, ckpt)] if ema is not None else [])
    for target, source in pairs:
        try:
            target.load_state_dict(source.state_dict)
        except RuntimeError as exc:
            raise CheckpointError(
                f"cannot resume: weights do not fit model {config.model.builder}: {exc}",
                source.path,
            ) from exc
    state = load_optimizer(run_dir / "last.optim.pt")
    saved_epoch = state.get("epoch", ckpt.epoch)  # runs saved before it was recorded lack it
    if saved_epoch != ckpt.epoch:
        raise CheckpointError(
            f"cannot resume: last.safetensors is epoch {ckpt.epoch} but last.optim.pt is epoch "
            f"{saved_epoch} (the run stopped while saving); start it again without resume, or "
            "from a saved epoch with init_from",
            run_dir / "last.optim.pt",
        )
    optimizer.load_state_dict(state["optimizer"])
    generator.set_state(state["generator"])
    if ema is not None:
        ema.updates = int(state.get("ema_updates", 0))
    return ckpt.epoch, float(state.get("best", math.inf))


@deferred_termination()  # a fresh hold on every call (contextlib's context decorator)
def _save(
    run_dir: Path,
    model: LedFCN,
    config: TrainConfig,
    robot: RobotDescription,
    epoch: int,
    stats: dict[str, float],
    optimizer: torch.optim.Optimizer,
    generator: torch.Generator,
    best: float,
    improved: bool,
    ema: WeightAverage | None = None,
) -> None:
    """Every epoch keeps its own checkpoint (for the evolution view), plus last and best. With
    weight averaging these hold the average (what was validated); the trained weights go to
    last.train.safetensors for resuming. A cancel (SIGTERM) or Ctrl-C meanwhile waits until all
    of them are written: resuming needs weights and optimizer state of the same epoch."""
    cfg = to_dict(config)
    evaluated = model if ema is None else ema.module
    save_checkpoint(
        run_dir / "checkpoints" / f"epoch_{epoch:03d}.safetensors",
        evaluated,
        cfg,
        robot,
        epoch,
        stats,
    )
    save_checkpoint(run_dir / "last.safetensors", evaluated, cfg, robot, epoch, stats)
    if ema is not None:
        save_checkpoint(run_dir / TRAINED_WEIGHTS, model, cfg, robot, epoch, stats)
    else:  # a run resumed without averaging: last.safetensors is the trained weights again
        (run_dir / TRAINED_WEIGHTS).unlink(missing_ok=True)
    if improved:
        save_checkpoint(run_dir / "best.safetensors", evaluated, cfg, robot, epoch, stats)
    extra = {"generator": generator.get_state(), "best": best, "epoch": epoch}
    if ema is not None:
        extra["ema_updates"] = ema.updates
    save_optimizer(run_dir / "last.optim.pt", optimizer, extra)


def _log_epoch(run_dir: Path, stats: dict[str, Any]) -> None:
    with open(run_dir / "metrics.jsonl", "a") as f:
        f.write(json.dumps(stats) + "\n")
    # One line per epoch on stdout too: a run's log (a dashboard job's log file) tells its story.
    shown = ("train_loss", "val_loss", "val_E_uv_px640", "val_E_psi_deg", "lr", "seconds")
    parts = [f"{k} {stats[k]:.4g}" for k in shown if k in stats]
    tqdm.write(f"epoch {stats['epoch']}: " + ", ".join(parts))


class ProgressLog:
    """Where a running training stands, for whoever watches it (the dashboard's jobs page).

    `progress.json` holds the latest state (phase, epoch, step, running loss), replaced atomically;
    `steps.jsonl` gets the mean training loss of the steps since its previous line. Both are
    written at most every `interval_s` while training (phase changes at once), so a slow disk or a
    tiny batch never makes the loop wait on them.
    """

    def __init__(self, run_dir: Path, epochs: int, interval_s: float = 1.0) -> None:
        self.run_dir = Path(run_dir)
        self.epochs = epochs
        self.interval_s = interval_s
        self.started = time.time()
        self._last = -math.inf
        self._state: dict[str, Any] = {"phase": "loading", "epoch": 0, "step": 0, "steps": 0}
        self._epoch_loss = (0.0, 0)  # (sum, steps) of the current epoch
        self._pending = (0.0, 0)  # (sum, steps) since the last steps.jsonl line

    def phase(self, phase: str, **fields: Any) -> None:
        self._state |= {"phase": phase, **fields}
        self._write()

    def step(self, epoch: int, step: int, steps: int, loss: float) -> None:
        if self._state.get("epoch") != epoch:
            self._epoch_loss = (0.0, 0)
        total, count = self._epoch_loss
        self._epoch_loss = (total + loss, count + 1)
        pending, n = self._pending
        self._pending = (pending + loss, n + 1)
        self._state |= {"phase": "training", "epoch": epoch, "step": step, "steps": steps}
        self._state["loss"] = self._epoch_loss[0] / self._epoch_loss[1]
        if time.monotonic() - self._last >= self.interval_s or step == steps:
            self._append_steps()
            self._write()

    def _append_steps(self) -> None:
        pending, n = self._pending
        if not n:
            return
        line = {k: self._state[k] for k in ("epoch", "step", "steps")}
        line |= {"loss": pending / n, "time": time.time()}
        with open(self.run_dir / "steps.jsonl", "a") as f:
            f.write(json.dumps(line) + "\n")
        self._pending = (0.0, 0)

    def _write(self) -> None:
        self._last = time.monotonic()
        data = self._state | {"epochs": self.epochs, "started": self.started, "time": time.time()}
        tmp = self.run_dir / "progress.json.tmp"
        tmp.write_text(json.dumps(data))
        os.replace(tmp, self.run_dir / "progress.json")


def _write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=2))
