"""Training recipes as data: named lists of stages, each a set of changes to the training config.

`ledpretext train --recipe NAME`, the dashboard's Train form, the demo model and the Table I
benchmark all read `RECIPES`. A recipe's first stage changes the fields it names on top of the
config's defaults (flags and form fields override those in turn); each later stage starts from
the previous stage's best weights and changes fields of the first stage's config. Every choice
carries one clause of why; docs/method.md has the measurements.

This module imports the configs, never the training loop.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from ledpretext.configio import from_dict, to_dict
from ledpretext.errors import ConfigError


@dataclass(frozen=True)
class Choice:
    """One field a stage sets, and why."""

    value: Any
    why: str


@dataclass(frozen=True)
class Stage:
    name: str  # short, unique in its recipe: "base", "wide"
    summary: str  # one line for progress displays and docs
    changes: Mapping[str, Choice] = field(default_factory=dict)  # dotted field -> choice

    def values(self) -> dict[str, Any]:
        """Dotted field -> the value this stage gives it."""
        return {path: choice.value for path, choice in self.changes.items()}


@dataclass(frozen=True)
class Recipe:
    name: str
    summary: str
    stages: tuple[Stage, ...]


def _c(value: Any, why: str) -> Choice:
    return Choice(value, why)


# The CPU recipe's first stage is the config's defaults: `ledpretext train` without flags is it,
# and tests/test_recipes.py compares the two field by field.
CPU_BASE = Stage(
    "base",
    "cpu_128x72 at 128x72, the Pretext loss with its start-up terms",
    {
        "model.builder": _c("cpu_128x72", "a 36 px field at 128x72 keeps the paper's quarter-width locality at a CPU's cost"),
        "model.head_norm": _c(False, "a BatchNorm on the output maps pins P's logits over the batch"),
        "model.p_gain": _c(4.0, "P_n at softmax temperature 1/4 concentrates fast enough to leave chance"),
        "loss.led_baseline": _c(True, "confident but uninformed LED maps on the robot no longer push P away"),
        "loss.led_mil": _c(1.0, "contrastive MIL on frame pairs teaches the LED maps before P points anywhere"),
        "loss.led_aux": _c(0.25, "every LED map learns where P points, whatever the heading says"),
        "loss.led_uniform": _c(0.1, "LED maps say 1/2 where they cannot read, so no stray confidence draws P"),
        "loss.p_blur": _c(3, "a peak pays its neighbourhood's loss, so P sits on the body, not on a lit LED"),
        "loss.shifted_from_epoch": _c(2, "after the start, (1 + cos) / 2 stops the pull of Psi onto the lit LED"),
        "data.pair_window_s": _c(None, "pairs within three LED periods show the same scene with other LED states"),
        "optim.epochs": _c(12, "the budget that fits three replicas in two hours on two cores"),
        "optim.warmup_epochs": _c(0.25, "a long warm-up only delays leaving chance"),
        "optim.restart_steps": _c(1000, "a run judged at 500 steps was still leaving chance (0.99 of it, 0.88 at 1,000)"),
        "augment.hue": _c(0.0, "hue jitter recolours the LEDs the pretext reads"),
        "augment.affine_p": _c(0.0, "rotations and shifts slowed the start"),
    },
)  # fmt: skip
CPU_WIDE = Stage(
    "wide",
    "the same network fine-tuned at 160x90",
    {
        "model.input_width": _c(160, "the robot drawn 1.25x larger is found more precisely; the weights run at any size"),
        "optim.epochs": _c(4, "four epochs take the gain of the larger input"),
        "optim.lr": _c(5e-4, "a quarter of the first stage's: a fine-tuning"),
        "optim.warmup_epochs": _c(0.5, "a short warm-up for the new optimizer state"),
        "loss.clamp": _c("shifted", "the first stage ended with it"),
        "loss.shifted_from_epoch": _c(0, "already shifted"),
    },
)  # fmt: skip

UB_BASE = Stage(
    "base",
    "cpu_128x72 at 128x72, supervised with u, v and psi",
    {
        "loss.kind": _c("upperbound", "trained with the pose labels the Pretext never sees"),
        "data.only_visible": _c(True, "its loss reads only frames with the peer in view"),
        "optim.epochs": _c(5, "it converges in a few epochs; a shorter budget can only weaken it"),
        "optim.warmup_epochs": _c(1.0, "its position map trained worse with the short warm-up"),
    },
)  # fmt: skip
UB_WIDE = Stage(
    "wide",
    "the same network fine-tuned at 160x90",
    {
        "model.input_width": _c(160, "the same second stage as the Pretext's"),
        "optim.epochs": _c(2, "a fine-tuning of a converged model"),
        "optim.lr": _c(5e-4, "a quarter of the first stage's"),
        "optim.warmup_epochs": _c(0.5, "as the Pretext's second stage"),
    },
)  # fmt: skip

PAPER = Stage(
    "base",
    "the paper's network at 640x360 for a GPU, every frame",
    {
        "model.builder": _c("paper", "the reference model_s_wide: 640x360, stride 8, a 184 px field"),
        "optim.epochs": _c(40, "a GPU's budget; the paper trains 100 epochs on 116k frames"),
        "optim.lr": _c(1e-3, "half the CPU recipe's for a 4x larger batch of pixels"),
        "loss.p_blur": _c(7, "the CPU recipe's 60 px box in this network's 8 px cells"),
    },
)  # fmt: skip

RECIPES: dict[str, Recipe] = {
    "cpu": Recipe("cpu", "the Table I Pretext on a CPU: 128x72, then 160x90", (CPU_BASE, CPU_WIDE)),
    "cpu-upperbound": Recipe(
        "cpu-upperbound", "the Table I Upperbound on a CPU: 128x72, then 160x90", (UB_BASE, UB_WIDE)
    ),
    "paper": Recipe("paper", "the paper's resolution on a GPU: 640x360, one stage", (PAPER,)),
}
NO_RECIPE = "none"  # `--recipe none`: the given config as the only stage


def recipe_names() -> tuple[str, ...]:
    return (*RECIPES, NO_RECIPE)


def get_recipe(name: str) -> Recipe | None:
    if name == NO_RECIPE:
        return None
    if name not in RECIPES:
        raise ConfigError(
            f"unknown recipe {name!r} (known: {', '.join(recipe_names())})", field="recipe"
        )
    return RECIPES[name]


def apply_changes(config: Any, changes: Mapping[str, Any]) -> Any:
    """`config` (a TrainConfig) with dotted fields set to new values, checked like a config file
    (a bad field or value raises ConfigError naming it)."""
    data = to_dict(config)
    for path, value in changes.items():
        node = data
        *parents, key = path.split(".")
        for part in parents:
            if not isinstance(node.get(part), dict):
                raise ConfigError("no such section", field=path)
            node = node[part]
        if key not in node:
            raise ConfigError("no such field", field=path)
        node[key] = to_dict(value)
    return from_dict(type(config), data)


def first_stage(recipe_name: str, config: Any) -> Any:
    """The defaults a recipe's first stage gives `config` (its fields become flags' defaults)."""
    recipe = get_recipe(recipe_name)
    if recipe is None:
        return dataclasses.replace(config, recipe=NO_RECIPE)
    return dataclasses.replace(apply_changes(config, recipe.stages[0].values()), recipe=recipe_name)


def parse_stage_changes(entries: Sequence[str], recipe: Recipe | None) -> dict[int, dict[str, Any]]:
    """`TrainConfig.stage` entries "STAGE.FIELD=VALUE" -> {stage index: {field: value}}; VALUE is
    JSON where it parses (numbers, true, null, lists), else a string."""
    stages = recipe.stages if recipe is not None else ()
    out: dict[int, dict[str, Any]] = {}
    for entry in entries:
        target, sep, text = entry.partition("=")
        name, dot, path = target.partition(".")
        if not sep or not dot or not path:
            raise ConfigError(f"{entry!r} is not STAGE.FIELD=VALUE", field="stage")
        index = next((k for k, s in enumerate(stages) if s.name == name), None)
        if index is None and name.isdigit() and 1 <= int(name) <= len(stages):
            index = int(name) - 1
        if index is None:
            known = ", ".join(f"{k + 1} ({s.name})" for k, s in enumerate(stages)) or "none"
            raise ConfigError(f"{entry!r}: no stage {name!r} (stages: {known})", field="stage")
        if index == 0:
            raise ConfigError(
                f"{entry!r}: the first stage's fields are the config's own; set --{path}",
                field="stage",
            )
        try:
            value = json.loads(text)
        except ValueError:
            value = text
        out.setdefault(index, {})[path] = value
    return out


@dataclass(frozen=True)
class StagePlan:
    index: int  # 0-based
    name: str
    summary: str
    config: Any  # the stage's TrainConfig


def stage_plans(config: Any) -> list[StagePlan]:
    """The stages `config` (a TrainConfig, already its recipe's first stage) trains, in order:
    later stages are the first stage's config with their changes, then `config.stage`'s."""
    recipe = get_recipe(config.recipe)
    if recipe is None:
        if config.stage:
            raise ConfigError("a run without a recipe has no later stages", field="stage")
        return [StagePlan(0, "base", "the given config", config)]
    extra = parse_stage_changes(config.stage, recipe)
    plans = [StagePlan(0, recipe.stages[0].name, recipe.stages[0].summary, config)]
    for index, stage in enumerate(recipe.stages[1:], start=1):
        values = stage.values() | extra.get(index, {})
        try:
            stage_config = apply_changes(config, values)
        except ConfigError as exc:
            where = f"stage {stage.name}: {exc.field}: " if exc.field else f"stage {stage.name}: "
            raise ConfigError(where + exc.problem, field="stage") from exc
        plans.append(StagePlan(index, stage.name, stage.summary, stage_config))
    return plans


__all__ = [
    "NO_RECIPE",
    "RECIPES",
    "Choice",
    "Recipe",
    "Stage",
    "StagePlan",
    "apply_changes",
    "first_stage",
    "get_recipe",
    "parse_stage_changes",
    "recipe_names",
    "stage_plans",
]
