"""The training entry point's config: `TrainConfig` and its loss and optimizer sections.

One dataclass tree is what `ledpretext train` parses, what the dashboard's Train form fills in and
what every checkpoint records. Its defaults are the first stage of the `cpu` recipe
(`ledpretext.recipes`); each default's comment says what it does, docs/method.md why.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from ledpretext.augment import AugmentConfig
from ledpretext.data import DataConfig
from ledpretext.errors import ConfigError
from ledpretext.losses import check_p_blur
from ledpretext.model import MODELS, ModelConfig


@dataclass
class LossConfig:
    kind: Literal["pretext", "upperbound"] = "pretext"  # LED labels only, or u, v, psi labels
    clamp: Literal["relu", "shifted"] = "relu"  # W_l = max(0, cos) (the paper) or (1 + cos) / 2
    # From this (0-based) epoch on W is clamped (1 + cos) / 2 whatever `clamp` says: relu turns Psi
    # onto the better-read of two facing LEDs, the shifted clamp to their weighted mean; 0 = never.
    shifted_from_epoch: int = 2  # in [0, 10000]
    # P and Psi see each cell's LED loss minus what its own prediction pays for a random label
    # (losses.uninformed_bce): merely confident LED maps on the robot no longer push P off it.
    led_baseline: bool = True
    # Weight of the auxiliary LED term, [0, 100]: every LED map learns where P points.
    led_aux: float = 0.25
    # Weight of the LED loss on every cell: where an LED map cannot read an LED it learns to say
    # 1/2, so no accidentally confident cell draws P, and the presence score means something.
    led_uniform: float = 0.1  # in [0, 100]
    # Weight and sharpness of the contrastive MIL term over the batch's frame pairs: the LED maps
    # learn to fire on a lit LED before P points anywhere (losses.contrastive_mil); 0 = off.
    led_mil: float = 1.0  # in [0, 100]
    mil_sharpness: float = 4.0  # in (0, 100]
    p_blur: int = 3  # P_n smoothed by a box of this many cells where it weighs the loss; 1 = paper
    disc_diameter_px: float = 20.0  # Upperbound position target disc, at 640 px width, (0, 640]


@dataclass
class OptimConfig:
    # In 1..10000 (the dashboard's form shows the line comment only).
    epochs: int = 12  # passes over the training split
    # Frames per optimizer step, 1..131072 (even: Pretext batches are frame pairs)
    batch_size: int = 32
    lr: float = 2e-3  # peak learning rate (AdamW), the reference code's; in (0, 10]
    weight_decay: float = 1e-4  # decoupled (AdamW); in [0, 10^6]
    # Linear warm-up from 0 over this many epochs, [0, 10000], then cosine decay to
    # `min_lr_ratio * lr`
    warmup_epochs: float = 0.25
    min_lr_ratio: float = 0.05  # where the cosine decay ends, as a share of lr, [0, 1]
    grad_clip: float = 1.0  # max global gradient norm, [0, 10^6]; 0 disables
    # Restart at chance (Pretext from fresh weights): at the end of the first epoch past
    # `restart_steps` steps, a run whose best validation pretext loss is still above
    # `chance_ratio` x ln 2 / n starts again from fresh weights, at most `restarts` times.
    restart_steps: int = 1000  # when to check, in optimizer steps, 0..10^9; 0 = never
    restarts: int = 2  # fresh starts at most, 0..10, each with seed + 1000 x attempt
    chance_ratio: float = 0.97  # "still at chance", (0, 1]; also: no epoch above it is `best`


@dataclass
class TrainConfig:
    # The stages `ledpretext train` runs (ledpretext.recipes.RECIPES); the fields below are its
    # first stage, and each later stage changes some of them. "none": this config alone.
    recipe: str = "cpu"
    # Changes to a later stage, "STAGE.FIELD=VALUE" (e.g. "wide.optim.epochs=6"); STAGE is a
    # stage's name or its number (1 = the first).
    stage: tuple[str, ...] = ()
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    run_dir: Path = Path("runs/run")  # checkpoints, metrics.jsonl and config.json go here
    # In 0..2^32-1, what numpy's and torch's generators take whole.
    seed: int = 0  # weights, batch order and augmentation
    resume: bool = False  # continue from run_dir/last.safetensors if present
    # Start from this checkpoint's weights (fine-tuning: same network and LEDs, a fresh optimizer
    # and schedule); none = random weights. A resumed run continues from its own last weights.
    init_from: Path | None = None
    threads: int = 0  # torch CPU threads, 0..1024; 0 = all cores
    device: str = "auto"  # "auto" (cuda if available), "cpu", "cuda", "cuda:N" or "mps"
    progress: bool = True  # progress bars on the terminal

    def validate(self) -> None:
        from ledpretext.recipes import get_recipe

        get_recipe(self.recipe)  # a ConfigError naming `recipe` if unknown
        if self.model.builder not in MODELS:
            raise ConfigError(
                f"unknown model builder {self.model.builder!r} (known: {', '.join(MODELS)})",
                field="model.builder",
            )
        check_ranges(TRAIN_RANGES, self)
        check_device(self.device)
        self._check_model_and_data()
        self.data.validate()
        if self.data.exclude is not None:
            check_exclusion_list(self.data.exclude)
        o, loss = self.optim, self.loss
        try:
            check_p_blur(loss.p_blur)
        except ValueError as e:
            raise ConfigError(str(e), field="loss.p_blur") from None
        if loss.kind == "pretext":
            if self.data.only_visible:
                raise ConfigError(
                    "a Pretext run uses no pose label, and the visibility filter comes from "
                    "motion capture; it is for the Upperbound",
                    field="data.only_visible",
                )
            if o.batch_size % 2:
                raise ConfigError(
                    f"must be even for a Pretext run (its batches are frame pairs), got "
                    f"{o.batch_size}",
                    field="optim.batch_size",
                )

    def _check_model_and_data(self) -> None:
        """The optional numbers of the model and data sections (None = their default)."""
        m, d = self.model, self.data
        if m.width is not None:
            check_range("model.width", m.width, Range(0, 16, low_open=True))
        if m.input_width is not None:
            check_range("model.input_width", m.input_width, Range(16, 4096, integer=True))
        check_range("model.p_gain", m.p_gain, Range(0, 1000, low_open=True))
        if d.pair_window_s is not None:
            check_range("data.pair_window_s", d.pair_window_s, Range(0, 3600))
        if d.self_mask is not None:
            for value in d.self_mask:
                check_range("data.self_mask", value, Range(0, 1))
            x0, y0, x1, y1 = d.self_mask
            if not (x0 < x1 and y0 < y1):
                raise ConfigError(
                    f"must be (x0, y0, x1, y1) with x0 < x1 and y0 < y1, got {d.self_mask}",
                    field="data.self_mask",
                )


@dataclass(frozen=True)
class Range:
    """The values a numeric config field accepts: [low, high], finite, `low` excluded if
    `low_open`; `integer` fields refuse fractions (tyro parses ints, a JSON form may not)."""

    low: float
    high: float
    low_open: bool = False
    integer: bool = False

    def describe(self) -> str:
        what = "an integer" if self.integer else "a number"
        return (
            f"{what} in {'(' if self.low_open else '['}{_number(self.low)}, {_number(self.high)}]"
        )

    def accepts(self, value: object) -> bool:
        if isinstance(value, bool) or not isinstance(value, int | float):
            return False
        if self.integer and not (isinstance(value, int) or float(value).is_integer()):
            return False
        if isinstance(value, float) and not math.isfinite(value):  # ints past 1e308 stay ints
            return False
        above = value > self.low if self.low_open else value >= self.low
        return above and value <= self.high


def _number(x: float) -> str:
    """A bound as people write it: 4294967295 and 1000000, not 4.29497e+09; 0.5 as is."""
    return str(int(x)) if float(x).is_integer() else f"{x:g}"


def check_range(field: str, value: object, allowed: Range) -> None:
    """ConfigError naming `field` unless `value` is in `allowed` (NaN and inf never are)."""
    if not allowed.accepts(value):
        shown = repr(value)
        if len(shown) > 40:  # a 400-digit integer stays readable in one line
            shown = f"{shown[:12]}... ({len(shown)} characters)"
        raise ConfigError(f"must be {allowed.describe()}, got {shown}", field=field)


def check_ranges(ranges: dict[str, Range], config: object) -> None:
    """`check_range` for each dotted field of `config` in `ranges`."""
    for name, allowed in ranges.items():
        value: object = config
        for part in name.split("."):
            value = getattr(value, part)
        check_range(name, value, allowed)


def check_exclusion_list(path: Path, field: str = "data.exclude") -> None:
    """ConfigError naming `field` unless `path` is a readable UTF-8 text file: a binary file
    given as an exclusion list must be one line, not a decoding traceback (the lines themselves
    are checked by `data.read_exclusions`)."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ConfigError(
            f"cannot read exclusion list {path}: {exc.strerror or exc}", field=field
        ) from exc
    try:
        data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{path} is not a text file (byte {exc.start} is not UTF-8): expected an exclusion "
            "list as `ledpretext audit-export` writes it",
            field=field,
        ) from None
    if b"\0" in data:
        raise ConfigError(
            f"{path} is not a text file (it holds NUL bytes): expected an exclusion list",
            field=field,
        )


DEVICES = ("auto", "cpu", "cuda", "mps")  # and "cuda:N", a GPU by its index
_CUDA_INDEX = re.compile(r"cuda:(0|[1-9][0-9]{0,2})")


def check_device(device: object, field: str = "device") -> None:
    """ConfigError naming `field` unless `device` is one of DEVICES or cuda:N (N < 1000) and
    this machine has it (a job asking for a missing GPU fails before launch, in one line)."""
    if not (isinstance(device, str) and (device in DEVICES or _CUDA_INDEX.fullmatch(device))):
        raise ConfigError(f"must be auto, cpu, cuda, cuda:N or mps, got {device!r}", field=field)
    import torch

    if device.startswith("cuda"):
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        index = int(device.partition(":")[2] or 0)
        if index >= count:
            have = f"{count} CUDA device(s)" if count else "no CUDA device"
            raise ConfigError(f"{device} is not available: this machine has {have}", field=field)
    elif device == "mps" and not torch.backends.mps.is_available():
        raise ConfigError("mps is not available on this machine", field=field)


SEEDS = Range(0, 2**32 - 1, integer=True)  # what numpy's and torch's generators take whole

# Bounds of the TrainConfig's numeric fields, each far beyond any useful run but small enough
# that a typo cannot exhaust the machine (epochs 1e12) or poison the optimizer (lr inf).
TRAIN_RANGES: dict[str, Range] = {
    "optim.epochs": Range(1, 10_000, integer=True),
    "optim.batch_size": Range(1, 2**17, integer=True),
    "optim.lr": Range(0, 10, low_open=True),
    "optim.weight_decay": Range(0, 1e6),
    "optim.warmup_epochs": Range(0, 10_000),
    "optim.min_lr_ratio": Range(0, 1),
    "optim.grad_clip": Range(0, 1e6),
    "optim.restart_steps": Range(0, 10**9, integer=True),
    "optim.restarts": Range(0, 10, integer=True),
    "optim.chance_ratio": Range(0, 1, low_open=True),
    "loss.shifted_from_epoch": Range(0, 10_000, integer=True),
    "loss.led_aux": Range(0, 100),
    "loss.led_uniform": Range(0, 100),
    "loss.led_mil": Range(0, 100),
    "loss.mil_sharpness": Range(0, 100, low_open=True),
    "loss.p_blur": Range(1, 99, integer=True),
    "loss.disc_diameter_px": Range(0, 640, low_open=True),
    "model.n_leds": Range(1, 64, integer=True),
    "augment.hflip_p": Range(0, 1),
    "augment.affine_p": Range(0, 1),
    "augment.color_p": Range(0, 1),
    "augment.noise_p": Range(0, 1),
    "augment.max_translate": Range(0, 1),
    "augment.brightness": Range(0, 1),
    "augment.contrast": Range(0, 1),
    "augment.saturation": Range(0, 1),
    "augment.noise_amplitude": Range(0, 1),
    "augment.hue": Range(0, 0.5),
    "augment.max_rot_deg": Range(0, 180),
    "data.split.block_s": Range(0, 1e6, low_open=True),
    "data.split.guard_s": Range(0, 1e6),
    "data.split.seed": SEEDS,
    "threads": Range(0, 1024, integer=True),
    "seed": SEEDS,
}


__all__ = [
    "DEVICES",
    "LossConfig",
    "OptimConfig",
    "Range",
    "TrainConfig",
    "check_device",
    "check_exclusion_list",
    "check_range",
    "check_ranges",
]
