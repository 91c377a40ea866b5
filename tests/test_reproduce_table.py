"""The Table I benchmark trains through the library's recipes and adds no training choice."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
from bench_support import load_benchmark

from ledpretext.configio import to_dict
from ledpretext.data import DataConfig
from ledpretext.recipes import first_stage, stage_plans


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("reproduce_table")


def test_each_replica_is_the_recipe_itself(bench, tmp_path: Path) -> None:
    data = DataConfig(train_recordings=(Path("a.mcap"),), val_recordings=(Path("b.mcap"),))
    for recipe in ("cpu", "cpu-upperbound"):
        config = bench.run_config(recipe, data, tmp_path / "r0", 0, 1, None)
        from ledpretext.config import TrainConfig

        expected = first_stage(recipe, TrainConfig(data=data, run_dir=tmp_path / "r0"))
        ours, theirs = to_dict(config), to_dict(expected)
        for key in ("threads", "progress"):
            ours.pop(key), theirs.pop(key)
        assert ours == theirs  # the benchmark changes no field that changes what is learned
        assert [p.name for p in stage_plans(config)] == ["base", "wide"]


def test_the_quick_setting_only_shortens_the_stages(bench, tmp_path: Path) -> None:
    data = DataConfig(train_recordings=(Path("a.mcap"),))
    config = bench.run_config("cpu", data, tmp_path / "r0", 0, 1, (1, 1))
    assert [p.config.optim.epochs for p in stage_plans(config)] == [1, 1]


def test_the_script_sets_no_training_field(bench) -> None:
    """No config section is touched in the script besides data, folders, seeds and threads."""
    source = Path(bench.__file__).read_text()
    touched = {
        node.attr
        for node in ast.walk(ast.parse(source))
        if isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store)
    }
    assert not touched & {"loss", "model", "augment", "lr", "p_blur", "clamp", "led_mil"}


def test_room_seeds_parse_and_name_their_folder(bench) -> None:
    rooms = bench.Rooms.parse("611,612,613:614:615")
    assert rooms.train == (611, 612, 613) and (rooms.val, rooms.test) == (614, 615)
    assert rooms.tag == "rooms-611-612-613-614-615"
    with pytest.raises(ValueError, match="TRAIN"):
        bench.Rooms.parse("611,612")
    args = bench.build_parser().parse_args(["--first-attempts", "4", "--room-sets", "1,2:3:4"])
    assert args.first_attempts == 4 and args.room_sets == ["1,2:3:4"]


def test_an_interrupted_replica_is_resumed_and_another_config_is_not(bench, tmp_path: Path) -> None:
    import json

    data = DataConfig(train_recordings=(Path("a.mcap"),), val_recordings=(Path("b.mcap"),))
    config = bench.run_config("cpu", data, tmp_path / "r0", 0, 1, None)
    run_dir = tmp_path / "r0"
    run_dir.mkdir()
    (run_dir / "config.json").write_text(json.dumps(to_dict(config)))
    assert not bench.resumable(config)  # no stage record, no weights: nothing to continue
    (run_dir / "stages.json").write_text("{}")
    (run_dir / "last.safetensors").write_bytes(b"")
    assert bench.resumable(config) and not bench.reusable(config)
    (run_dir / "done").write_text("best.safetensors\n")
    assert bench.reusable(config)
    other = bench.run_config("cpu", data, run_dir, 1, 1, None)  # another replica seed
    assert not bench.resumable(other) and not bench.reusable(other)


def test_presence_auc_clear_leaves_out_only_the_barely_shown_peers(bench, tmp_path: Path) -> None:
    import pandas as pd

    recording = tmp_path / "test_room.mcap"
    n = 8
    t_ns = list(range(n))
    # In view: frames 0-3 (frame 3 almost all hidden, frame 2 tiny); out of view: frames 4-7.
    truth = pd.DataFrame({"t_ns": t_ns, "camera": "rm1", "occluded_fraction": [0, 0, 0, 0.9, 0, 0, 0, 0],
                          "peer_pixels": [900, 900, 50, 900, 0, 0, 0, 0]})  # fmt: skip
    truth.to_parquet(tmp_path / "test_room.truth.parquet")
    # The model scores the two barely shown peers below every out-of-view frame.
    presence = [0.9, 0.8, 0.1, 0.05, 0.3, 0.2, 0.4, 0.35]
    table = pd.DataFrame({"recording": str(recording), "t_ns": t_ns, "camera": "rm1",
                          "visible": [True] * 4 + [False] * 4, "presence": presence})  # fmt: skip
    assert bench.presence_auc(table) == pytest.approx(0.5)
    auc, share = bench.presence_auc_clear(table)
    assert auc == pytest.approx(1.0) and share == pytest.approx(0.5)
