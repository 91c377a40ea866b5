"""Recipes as data: the defaults are the cpu recipe, stages chain, per-stage changes parse."""

from __future__ import annotations

import dataclasses

import pytest

from ledpretext.config import TrainConfig
from ledpretext.configio import flatten, to_dict
from ledpretext.errors import ConfigError
from ledpretext.recipes import (
    RECIPES,
    apply_changes,
    first_stage,
    parse_stage_changes,
    stage_plans,
)


def test_the_defaults_are_the_cpu_recipes_first_stage_field_by_field() -> None:
    defaults = flatten(to_dict(TrainConfig()))
    assert defaults["recipe"] == "cpu"
    for path, choice in RECIPES["cpu"].stages[0].changes.items():
        assert defaults[path] == to_dict(choice.value), path
    assert flatten(to_dict(first_stage("cpu", TrainConfig()))) == defaults


def test_every_choice_says_why_and_names_a_real_field() -> None:
    for recipe in RECIPES.values():
        names = [s.name for s in recipe.stages]
        assert len(set(names)) == len(names)
        for stage in recipe.stages:
            for path, choice in stage.changes.items():
                assert len(choice.why) > 10, path
                apply_changes(TrainConfig(), {path: choice.value})  # a real field, a good value


def test_later_stages_change_the_first_and_the_user_changes_them() -> None:
    config = dataclasses.replace(TrainConfig(), seed=7, stage=("wide.optim.epochs=6",))
    config.optim.lr = 1e-3
    base, wide = stage_plans(config)
    assert base.config is config and wide.name == "wide" and wide.index == 1
    assert wide.config.optim.epochs == 6  # the user's change
    assert wide.config.optim.lr == pytest.approx(5e-4)  # the recipe's (its own choice)
    assert wide.config.model.input_width == 160 and wide.config.seed == 7  # the first's
    assert (
        stage_plans(dataclasses.replace(config, stage=("2.optim.epochs=3",)))[1].config.optim.epochs
        == 3
    )


def test_a_recipe_gives_the_first_stage_and_flags_stay_above_it() -> None:
    paper = first_stage("paper", TrainConfig())
    assert paper.recipe == "paper" and paper.model.builder == "paper"
    assert [p.name for p in stage_plans(paper)] == ["base"]
    ub = first_stage("cpu-upperbound", TrainConfig())
    assert ub.loss.kind == "upperbound" and ub.data.only_visible
    none = first_stage("none", TrainConfig())
    assert none.recipe == "none" and len(stage_plans(none)) == 1


@pytest.mark.parametrize(
    ("entries", "match"),
    [
        (("wide.optim.epochs",), "STAGE.FIELD=VALUE"),
        (("fast.optim.epochs=2",), "no stage 'fast'"),
        (("3.optim.epochs=2",), "no stage '3'"),
        (("base.optim.epochs=2",), "first stage's fields are the config's own"),
    ],
)
def test_bad_stage_changes_are_refused(entries: tuple[str, ...], match: str) -> None:
    with pytest.raises(ConfigError, match=match) as err:
        parse_stage_changes(entries, RECIPES["cpu"])
    assert err.value.field == "stage"


def test_a_bad_field_or_value_in_a_stage_names_it() -> None:
    with pytest.raises(ConfigError, match="stage wide: optim.nope") as err:
        stage_plans(dataclasses.replace(TrainConfig(), stage=("wide.optim.nope=1",)))
    assert err.value.field == "stage"
    with pytest.raises(ConfigError, match="recipe"):
        first_stage("fast", TrainConfig())
    values = parse_stage_changes(
        ("wide.model.input_width=null", "wide.loss.clamp=relu"), RECIPES["cpu"]
    )
    assert values == {1: {"model.input_width": None, "loss.clamp": "relu"}}
