"""The Table I benchmark's second stage: what each run is fine-tuned with (no training here)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from bench_support import load_benchmark

from ledpretext.train import OptimConfig, TrainConfig, recipe_loss


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("reproduce_table")


def first_stage(kind: str, run_dir: Path) -> TrainConfig:
    return TrainConfig(
        loss=dataclasses.replace(recipe_loss(), kind=kind),  # type: ignore[arg-type]
        optim=OptimConfig(epochs=20, lr=2e-3),
        run_dir=run_dir,
    )


def test_wide_stage_switches_the_pretext_clamp_only(bench, tmp_path: Path) -> None:
    wide = bench.SETTINGS["cpu"]["wide"]
    assert wide["clamp"] == "shifted"  # the recipe (docs/method.md, "The clamp of W")

    pretext = bench.wide_stage(first_stage("pretext", tmp_path / "pretext_r0"), wide)
    assert pretext.loss.clamp == "shifted"
    assert pretext.model.input_width == 160
    assert pretext.optim.epochs == wide["epochs"] and pretext.optim.lr == pytest.approx(5e-4)
    assert pretext.init_from == tmp_path / "pretext_r0" / "best.safetensors"
    # Another clamp is another run: it must not reuse (or overwrite) the relu stage's folder.
    assert pretext.run_dir == tmp_path / "pretext_r0_w160_shifted"
    relu = bench.wide_stage(
        first_stage("pretext", tmp_path / "pretext_r0"), wide | {"clamp": "relu"}
    )
    assert relu.loss.clamp == "relu" and relu.run_dir == tmp_path / "pretext_r0_w160"

    # The Upperbound's loss has no W: its stage is the same whatever the clamp.
    ub = bench.wide_stage(first_stage("upperbound", tmp_path / "upperbound_r0"), wide)
    assert ub.loss.clamp == recipe_loss().clamp
    assert ub.optim.epochs == wide["ub_epochs"]
    assert ub.run_dir == tmp_path / "upperbound_r0_w160"
    assert (
        bench.wide_stage(
            first_stage("upperbound", tmp_path / "upperbound_r0"), wide | {"clamp": "relu"}
        )
        == ub
    )


def test_the_second_stage_keeps_the_first_stages_smoothing_and_each_option_has_its_folder(
    bench, tmp_path: Path
) -> None:
    assert bench.SETTINGS["cpu"]["p_blur"] == 3  # the recipe (docs/method.md, "Smoothing P_n")
    first = first_stage("pretext", tmp_path / "pretext_r0")
    first = dataclasses.replace(first, loss=dataclasses.replace(first.loss, p_blur=3))
    second = bench.wide_stage(first, bench.SETTINGS["cpu"]["wide"])
    assert second.loss.p_blur == 3
    assert bench.first_stage_suffix(2, 3) == "_sf2_pb3"
    assert bench.first_stage_suffix(2, 1) == "_sf2"  # the runs made before the option existed
    assert bench.first_stage_suffix(0, 1) == ""


def test_the_command_without_options_smooths_as_the_setting_says(bench) -> None:
    args = bench.build_parser().parse_args([])
    assert args.p_blur is None  # None: the setting's value (3 on the CPU), which Table I used
    assert bench.build_parser().parse_args(["--p-blur", "1"]).p_blur == 1
