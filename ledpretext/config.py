"""The training entry point's config: `TrainConfig` and its loss and optimizer sections.

One dataclass tree is what `ledpretext train` parses, what the dashboard's Train form fills in and
what every checkpoint records. Its defaults are the first stage of the `cpu` recipe
(`ledpretext.recipes`); each default's comment says what it does, docs/method.md why.
"""

from __future__ import annotations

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
    shifted_from_epoch: int = 2
    # P and Psi see each cell's LED loss minus what its own prediction pays for a random label
    # (losses.uninformed_bce): merely confident LED maps on the robot no longer push P off it.
    led_baseline: bool = True
    led_aux: float = 0.25  # weight of the auxiliary LED term: every LED map learns where P points
    # Weight of the LED loss on every cell: where an LED map cannot read an LED it learns to say
    # 1/2, so no accidentally confident cell draws P, and the presence score means something.
    led_uniform: float = 0.1
    # Weight and sharpness of the contrastive MIL term over the batch's frame pairs: the LED maps
    # learn to fire on a lit LED before P points anywhere (losses.contrastive_mil); 0 = off.
    led_mil: float = 1.0
    mil_sharpness: float = 4.0
    p_blur: int = 3  # P_n smoothed by a box of this many cells where it weighs the loss; 1 = paper
    disc_diameter_px: float = 20.0  # Upperbound position target disc, at 640 px image width


@dataclass
class OptimConfig:
    epochs: int = 12  # passes over the training split
    batch_size: int = 32  # frames per optimizer step (even: Pretext batches are frame pairs)
    lr: float = 2e-3  # peak learning rate (AdamW), the reference code's
    weight_decay: float = 1e-4  # decoupled (AdamW)
    warmup_epochs: float = 0.25  # linear warm-up from 0, then cosine decay to `min_lr_ratio * lr`
    min_lr_ratio: float = 0.05  # where the cosine decay ends, as a share of lr
    grad_clip: float = 1.0  # max global gradient norm; 0 disables
    # Restart at chance (Pretext from fresh weights): at the end of the first epoch past
    # `restart_steps` steps, a run whose best validation pretext loss is still above
    # `chance_ratio` x ln 2 / n starts again from fresh weights, at most `restarts` times.
    restart_steps: int = 1000  # when to check, in optimizer steps; 0 = never
    restarts: int = 2  # fresh starts at most, each with seed + 1000 x attempt
    chance_ratio: float = 0.97  # "still at chance"; also: no epoch above it is ever `best`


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
    seed: int = 0  # weights, batch order and augmentation
    resume: bool = False  # continue from run_dir/last.safetensors if present
    # Start from this checkpoint's weights (fine-tuning: same network and LEDs, a fresh optimizer
    # and schedule); none = random weights. A resumed run continues from its own last weights.
    init_from: Path | None = None
    threads: int = 0  # torch CPU threads; 0 = all cores
    device: str = "auto"  # "auto" (cuda if available), "cpu", "cuda"
    progress: bool = True  # progress bars on the terminal

    def validate(self) -> None:
        from ledpretext.recipes import get_recipe

        get_recipe(self.recipe)  # a ConfigError naming `recipe` if unknown
        self.data.validate()
        if self.model.builder not in MODELS:
            raise ConfigError(
                f"unknown model builder {self.model.builder!r} (known: {', '.join(MODELS)})",
                field="model.builder",
            )
        o, loss = self.optim, self.loss
        positive = {"optim.epochs": o.epochs, "optim.batch_size": o.batch_size}
        for name, value in positive.items():
            if value < 1:
                raise ConfigError(f"must be >= 1, got {value}", field=name)
        if not o.lr > 0:
            raise ConfigError(f"must be > 0, got {o.lr}", field="optim.lr")
        non_negative = {
            "optim.warmup_epochs": o.warmup_epochs,
            "optim.weight_decay": o.weight_decay,
            "optim.grad_clip": o.grad_clip,
            "optim.restart_steps": o.restart_steps,
            "optim.restarts": o.restarts,
            "loss.led_aux": loss.led_aux,
            "loss.led_uniform": loss.led_uniform,
            "loss.led_mil": loss.led_mil,
            "loss.shifted_from_epoch": loss.shifted_from_epoch,
        }
        for name, value in non_negative.items():
            if value < 0:
                raise ConfigError(f"must be >= 0, got {value}", field=name)
        if not 0 <= o.min_lr_ratio <= 1:
            raise ConfigError(
                f"must be in [0, 1], got {o.min_lr_ratio}", field="optim.min_lr_ratio"
            )
        if not 0 < o.chance_ratio <= 1:
            raise ConfigError(
                f"must be in (0, 1], got {o.chance_ratio}", field="optim.chance_ratio"
            )
        if not loss.mil_sharpness > 0:
            raise ConfigError(f"must be > 0, got {loss.mil_sharpness}", field="loss.mil_sharpness")
        if not loss.disc_diameter_px > 0:
            raise ConfigError(
                f"must be > 0, got {loss.disc_diameter_px}", field="loss.disc_diameter_px"
            )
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
        if self.threads < 0:
            raise ConfigError(f"must be >= 0, got {self.threads}", field="threads")
        if not 0 <= self.seed < 2**63 - 1000 * (o.restarts + 1):
            raise ConfigError(f"must be in [0, 2^63), got {self.seed}", field="seed")
        if self.device not in ("auto", "cpu", "cuda") and not self.device.startswith("cuda:"):
            raise ConfigError(
                f"must be auto, cpu, cuda or cuda:N, got {self.device!r}", field="device"
            )


__all__ = ["LossConfig", "OptimConfig", "TrainConfig"]
