"""Training and evaluation end to end on a tiny synthetic recording; checkpoints and bad input."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from ledpretext.checkpoint import load_checkpoint, save_checkpoint
from ledpretext.config import LossConfig, OptimConfig, TrainConfig
from ledpretext.data import DataConfig, SplitConfig
from ledpretext.errors import CheckpointError, ConfigError, RecordingError
from ledpretext.evaluate import EvalConfig, evaluate, flip_permutation
from ledpretext.model import ModelConfig, build_model
from ledpretext.predictor import load_model
from ledpretext.robots import robomaster_s1
from ledpretext.synth import SynthConfig, generate
from ledpretext.train import (
    BatchSampler,
    eligible,
    learning_rate,
    preflight,
    restart_epoch,
    train,
)


@pytest.fixture(scope="module")
def tiny_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rec") / "tiny.mcap"
    generate(
        SynthConfig(minutes=1.5, seed=3, width=160, height=90, peer_bias=0.8, led_period_s=1.0),
        path,
        progress=False,
    )
    return path


def tiny_config(recording: Path, run_dir: Path, **loss) -> TrainConfig:
    """One stage (no recipe) of two epochs on the tiny recording."""
    return TrainConfig(
        recipe="none",
        data=DataConfig(
            recordings=(recording,),
            split=SplitConfig(block_s=15, val_share=0.2, test_share=0.2, guard_s=1),
        ),
        model=ModelConfig(builder="cpu_128x72"),
        loss=LossConfig(**loss),
        optim=OptimConfig(epochs=2, batch_size=16, lr=3e-3, warmup_epochs=0.2, restart_steps=0),
        run_dir=run_dir,
        progress=False,
    )


@pytest.fixture
def every_epoch_eligible(monkeypatch: pytest.MonkeyPatch) -> None:
    """Two epochs on a tiny recording do not leave chance; tests of other things select anyway."""
    monkeypatch.setattr("ledpretext.train.eligible", lambda config, loss: True)


@pytest.fixture(scope="module")
def trained_run(tiny_recording: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    run_dir = tmp_path_factory.mktemp("run")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("ledpretext.train.eligible", lambda config, loss: True)
        train(tiny_config(tiny_recording, run_dir))
    return run_dir


def read_metrics(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_smoke_training_writes_metrics_and_the_loss_decreases(trained_run: Path) -> None:
    metrics = read_metrics(trained_run)
    assert [m["epoch"] for m in metrics] == [1, 2]
    assert metrics[1]["train_loss"] < metrics[0]["train_loss"]
    assert {"val_loss", "train_pretext", "train_led_mil", "lr", "seconds"} <= set(metrics[0])
    for name in ("best.safetensors", "last.safetensors", "checkpoints/epoch_002.safetensors"):
        assert (trained_run / name).is_file()
    assert json.loads((trained_run / "config.json").read_text())["loss"]["kind"] == "pretext"
    # No pose metric in a Pretext run's log: it never sees a pose label.
    assert not any(k.startswith("val_E_") for k in metrics[0])


def test_checkpoint_round_trip_gives_identical_outputs(trained_run: Path, tmp_path: Path) -> None:
    ckpt = load_checkpoint(trained_run / "last.safetensors")
    model = load_model(ckpt)
    image = torch.rand(2, 3, 72, 128)
    again = save_checkpoint(
        tmp_path / "copy.safetensors", model, ckpt.config, ckpt.robot, ckpt.epoch
    )
    model2 = load_model(load_checkpoint(again))
    a, b = model(image), model2(image)
    for key in ("p", "sin", "cos", "led"):
        assert torch.equal(a[key], b[key])
    assert ckpt.robot.led_names == ("bf", "bb", "tl", "tr")
    assert ckpt.config["model"]["builder"] == "cpu_128x72"
    assert ckpt.provenance == {"recipe": "none", "stage": "base", "stage_index": 1, "stages": 1}


def test_evaluate_writes_per_sample_table_and_summary(
    trained_run: Path, tiny_recording: Path
) -> None:
    summary = evaluate(
        EvalConfig(checkpoint=trained_run / "best.safetensors", progress=False, bootstrap=200)
    )
    table = pd.read_parquet(trained_run / "eval" / "test" / "per_sample.parquet")
    assert len(table) > 0 and table["visible"].any()
    assert summary["inference"].startswith("backend ")  # what auto chose, and why
    for column in ("row", "u_true", "u_pred", "psi_true", "psi_pred", "E_uv", "E_psi",
                   "led_bf_prob", "presence"):  # fmt: skip
        assert column in table
    assert summary["E_uv_median_lo"] <= summary["E_uv_median"] <= summary["E_uv_median_hi"]
    assert table.loc[~table["visible"], "E_uv"].isna().all()
    assert table["presence"].between(0, 1).all() and 0 <= summary["presence_auc"] <= 1
    # Errors are in the recording's pixels: predictions lie inside its 160x90 image.
    assert table["u_pred"].between(0, 160).all() and table["v_pred"].between(0, 90).all()


def test_evaluate_with_the_test_time_flip(trained_run: Path, tmp_path: Path) -> None:
    ckpt = trained_run / "best.safetensors"
    evaluate(EvalConfig(checkpoint=ckpt, out_dir=tmp_path, progress=False, bootstrap=50))
    plain = pd.read_parquet(tmp_path / "per_sample.parquet")
    summary = evaluate(EvalConfig(checkpoint=ckpt, flip_tta=True, progress=False, bootstrap=50))
    assert summary["flip_tta"] is True
    table = pd.read_parquet(trained_run / "eval" / "test_flip" / "per_sample.parquet")
    assert (table["row"].to_numpy() == plain["row"].to_numpy()).all()  # same frames
    assert table["u_pred"].between(0, 160).all() and table["v_pred"].between(0, 90).all()
    # An untrained-ish model is not mirror-equivariant: the mirrored reading moves some positions.
    assert not np.allclose(table["u_pred"], plain["u_pred"])


def test_flip_needs_mirror_partners(trained_run: Path) -> None:
    ckpt = load_checkpoint(trained_run / "best.safetensors")
    # Turn tr to face the front: tl (left) has no mirror partner any more.
    leds = tuple(
        dataclasses.replace(led, azimuth=0.3) if led.name == "tr" else led
        for led in ckpt.robot.leds
    )
    ckpt.robot = dataclasses.replace(ckpt.robot, leds=leds)
    with pytest.raises(ConfigError, match="mirror") as info:
        flip_permutation(ckpt)
    assert info.value.field == "flip_tta"


def test_a_pretext_run_receives_no_pose_column(
    tiny_recording: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Neither training nor model selection of a Pretext run sees u, v, psi, distance,
    visibility, facing or any motion-capture pose: the frames it loads carry none, and no batch
    its losses read has one."""
    import ledpretext.train as training
    from ledpretext.data import LED_ONLY_COLUMNS

    loaded, batches = [], []
    real_load, real_loss = training.load_frames, training.compute_loss

    def spy_load(*args, **kwargs):
        frames = real_load(*args, **kwargs)
        loaded.append(frames)
        return frames

    def spy_loss(ctx, out, batch, epoch, training=True):
        batches.append(set(batch))
        return real_loss(ctx, out, batch, epoch, training)

    monkeypatch.setattr(training, "load_frames", spy_load)
    monkeypatch.setattr(training, "compute_loss", spy_loss)
    train(tiny_config(tiny_recording, tmp_path / "run"))
    assert len(loaded) == 2  # the training and the validation split
    for frames in loaded:
        assert not frames.has_pose
        assert frames.u is frames.v is frames.psi is frames.visible is frames.facing is None
        leds = {c for c in frames.table.columns if c.startswith("led_") and c != "led_age_s"}
        assert set(frames.table.columns) <= set(LED_ONLY_COLUMNS) | leds
        for forbidden in ("u", "v", "psi", "depth", "visible", "cam_x", "peer_x", "facing_bf"):
            assert forbidden not in frames.table.columns
    assert batches and all(keys == {"image", "leds", "led_mask"} for keys in batches)


def test_selection_never_picks_an_epoch_at_chance(tiny_recording: Path, tmp_path: Path) -> None:
    config = tiny_config(tiny_recording, tmp_path / "run")
    chance = math.log(2) / 4
    assert eligible(config, 0.9 * chance) and not eligible(config, 0.99 * chance)
    assert eligible(dataclasses.replace(config, loss=LossConfig(kind="upperbound")), 5.0)
    # Two epochs on 1.5 minutes do not leave chance: best.safetensors is then the last epoch,
    # said so in the log and the stage record.
    config.optim.chance_ratio = 0.05
    train(config)
    assert load_checkpoint(tmp_path / "run" / "best.safetensors").epoch == 2
    stages = json.loads((tmp_path / "run" / "stages.json").read_text())["stages"]
    assert stages[0]["never_left_chance"] is True and stages[0]["best_epoch"] == 2


def test_resume_continues_from_the_last_epoch(tiny_recording: Path, tmp_path: Path) -> None:
    config = tiny_config(tiny_recording, tmp_path / "run")
    config.optim.epochs = 1
    train(config)
    config.optim.epochs = 2
    config.resume = True
    train(config)
    assert [m["epoch"] for m in read_metrics(tmp_path / "run")] == [1, 2]


def test_a_cancel_while_saving_waits_until_the_epoch_is_saved(
    tiny_recording: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    run_dir = tmp_path / "run"
    seen: list[tuple[int, bool]] = []

    def on_term(signum: int, _frame: object) -> None:
        optim = run_dir / "last.optim.pt"
        stages = json.loads((run_dir / "stages.json").read_text())["stages"]
        saved = optim.is_file() and torch.load(optim, weights_only=True)["epoch"] == 1
        seen.append((signum, saved and stages[0]["done"] == 1))

    def save_then_cancel(path: Path, *args, **kwargs) -> None:
        save_checkpoint(path, *args, **kwargs)
        if path.name == "last.safetensors":  # the moment that left a run without optimizer state
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr("ledpretext.train.save_checkpoint", save_then_cancel)
    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        config = tiny_config(tiny_recording, run_dir)
        config.optim.epochs = 1
        train(config)
        # Delivered once, after the optimizer state and the stage record of the epoch were written.
        assert seen == [(signal.SIGTERM, True)]
        assert signal.getsignal(signal.SIGTERM) is on_term  # and the handler is back
    finally:
        signal.signal(signal.SIGTERM, previous)


def test_resume_refuses_weights_and_optimizer_state_of_different_epochs(
    tiny_recording: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import ledpretext.train as training

    run_dir = tmp_path / "run"
    config = tiny_config(tiny_recording, run_dir)
    config.optim.epochs = 3

    def stop_after_two(*args, **kwargs):
        real_save(*args, **kwargs)
        if args[5] == 2:  # global epoch
            raise KeyboardInterrupt

    real_save = training._save
    monkeypatch.setattr(training, "_save", stop_after_two)
    with pytest.raises(KeyboardInterrupt):
        train(config)
    monkeypatch.setattr(training, "_save", real_save)
    state = torch.load(run_dir / "last.optim.pt", weights_only=True)
    torch.save({**state, "epoch": 1}, run_dir / "last.optim.pt")  # a save cut by SIGKILL
    config.resume = True
    with pytest.raises(CheckpointError, match="epoch 2 but last.optim.pt is epoch 1"):
        train(config)
    (run_dir / "last.optim.pt").unlink()
    with pytest.raises(CheckpointError, match="optimizer state is missing"):
        train(config)
    assert [m["epoch"] for m in read_metrics(run_dir)] == [1, 2]  # nothing trained on a mix
    torch.save(state, run_dir / "last.optim.pt")
    train(config)  # the right state: it goes on
    assert [m["epoch"] for m in read_metrics(run_dir)] == [1, 2, 3]


def test_a_run_still_at_chance_restarts_from_fresh_weights(
    tiny_recording: Path, tmp_path: Path
) -> None:
    config = tiny_config(tiny_recording, tmp_path / "run")
    # Every loss counts as chance here: the run restarts once after its first epoch, then goes on.
    config.optim = OptimConfig(
        epochs=2, batch_size=16, lr=3e-3, restart_steps=1, restarts=1, chance_ratio=0.01
    )
    train(config)
    rows = read_metrics(tmp_path / "run")
    assert [(m["attempt"], m["epoch"]) for m in rows] == [(0, 1), (1, 1), (1, 2)]
    assert rows[0]["train_loss"] != rows[1]["train_loss"]  # other weights, other batches
    assert json.loads((tmp_path / "run" / "stages.json").read_text())["attempt"] == 1
    assert json.loads((tmp_path / "run" / "progress.json").read_text())["attempt"] == 1
    saved = sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir())
    assert saved == ["epoch_001.safetensors", "epoch_002.safetensors"]
    assert load_checkpoint(tmp_path / "run" / "last.safetensors").epoch == 2
    # Resuming the finished run keeps its attempt and trains nothing more.
    config.resume = True
    train(config)
    assert len(read_metrics(tmp_path / "run")) == 3


def test_the_restart_test_reads_the_first_epoch_past_restart_steps() -> None:
    o = OptimConfig(epochs=10, restart_steps=500)
    assert restart_epoch(o, 273) == 2 and restart_epoch(o, 40) == 13 and restart_epoch(o, 600) == 1


def test_upperbound_trains_on_pose_labels(tiny_recording: Path, tmp_path: Path) -> None:
    config = tiny_config(tiny_recording, tmp_path / "ub", kind="upperbound")
    config.optim.epochs = 1
    config.data.only_visible = True
    train(config)
    metrics = read_metrics(tmp_path / "ub")
    assert "train_position" in metrics[0] and "val_E_uv_px640" in metrics[0]


def test_invalid_configs_name_the_field(tiny_recording: Path, tmp_path: Path) -> None:
    for change, field in [
        ({"optim": OptimConfig(epochs=-1)}, "optim.epochs"),
        ({"optim": OptimConfig(batch_size=15)}, "optim.batch_size"),  # pairs need an even batch
        (
            {"data": DataConfig(recordings=(tiny_recording,), only_visible=True)},
            "data.only_visible",
        ),
        ({"recipe": "fast"}, "recipe"),
        ({"seed": -1}, "seed"),
        ({"threads": -5}, "threads"),
        ({"device": "x"}, "device"),
    ]:
        config = dataclasses.replace(tiny_config(tiny_recording, tmp_path / "bad"), **change)
        with pytest.raises(ConfigError) as err:
            train(config)
        assert err.value.field == field
    config = tiny_config(tmp_path / "missing.mcap", tmp_path / "bad")
    with pytest.raises(ConfigError, match="no such recording"):
        train(config)
    assert not (tmp_path / "bad" / "metrics.jsonl").exists()


def test_checkpoint_errors_are_clear(
    trained_run: Path, tiny_recording: Path, tmp_path: Path
) -> None:
    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(b"\x00" * 64)
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(corrupt)
    # Same weights, another LED layout: the recording's 4 LEDs do not fit a 2-LED checkpoint.
    ckpt = load_checkpoint(trained_run / "last.safetensors")
    robot = robomaster_s1("RM1")
    two_leds = dataclasses.replace(robot, leds=robot.leds[:2])
    two_config = dict(ckpt.config, model=dict(ckpt.config["model"], n_leds=2))
    small = build_model(ModelConfig(builder="cpu_128x72", n_leds=2))
    path = save_checkpoint(tmp_path / "two.safetensors", small, two_config, two_leds, 1)
    with pytest.raises(CheckpointError, match="LED layout mismatch"):
        evaluate(EvalConfig(checkpoint=path, recordings=(tiny_recording,), progress=False))
    # The architecture recorded in the config does not fit the weights.
    model = load_model(ckpt)
    wrong = dict(ckpt.config, model=dict(ckpt.config["model"], builder="cpu_320x180"))
    path = save_checkpoint(tmp_path / "arch.safetensors", model, wrong, ckpt.robot, 1)
    with pytest.raises(CheckpointError, match="do not fit architecture"):
        load_model(load_checkpoint(path))


def test_no_visible_frames_in_the_test_split_is_an_error(
    trained_run: Path, recording_factory, tmp_path: Path
) -> None:
    # Robots whose reference point floats 50 m up never project into the other's image.
    robots = [
        dataclasses.replace(robomaster_s1(rid), reference_point=(0.0, 0.0, 50.0))
        for rid in ("RM1", "RM2")
    ]
    lonely = recording_factory("lonely.mcap", robots=robots).path
    with pytest.raises(RecordingError, match="no frame with a visible peer"):
        evaluate(
            EvalConfig(
                checkpoint=trained_run / "best.safetensors", recordings=(lonely,), progress=False
            )
        )


def test_learning_rate_schedule_warms_up_then_decays() -> None:
    o = OptimConfig(epochs=10, lr=1e-3, warmup_epochs=1, min_lr_ratio=0.1)
    lrs = [learning_rate(o, step, 100) for step in range(1000)]
    assert lrs[0] < lrs[50] < lrs[99] == pytest.approx(1e-3)
    assert lrs[-1] == pytest.approx(1e-4, rel=0.01)
    assert all(a >= b for a, b in zip(lrs[100:], lrs[101:], strict=False))


def test_pretext_batches_are_pairs_of_frames_with_other_led_states() -> None:
    partners = np.array([3, -1, 0, 0, 2, 1])
    sampler = BatchSampler(6, 4, partners)
    assert sampler.pairs == 2 and sampler.steps == 1
    (idx,) = list(sampler.epoch(torch.Generator().manual_seed(0)))
    first, second = idx[:2], idx[2:]
    assert (partners[first.numpy()] >= 0).all() and (
        second == torch.as_tensor(partners)[first]
    ).all()
    lone = BatchSampler(6, 4, np.full(6, -1))  # no frame has a partner: frames one by one
    assert lone.pairs == 0 and len(next(lone.epoch(torch.Generator())).unique()) == 4


# --- recipes: several stages in one run folder ---


def test_a_recipe_trains_its_stages_in_one_run_folder(
    tiny_recording: Path, tmp_path: Path, every_epoch_eligible: None
) -> None:
    from ledpretext.recipes import first_stage

    run_dir = tmp_path / "cpu"
    config = first_stage("cpu", tiny_config(tiny_recording, run_dir))
    config.optim = dataclasses.replace(config.optim, epochs=1, batch_size=16, restart_steps=0)
    config.stage = ("wide.optim.epochs=1", "2.model.input_width=96")
    best = train(config)
    rows = read_metrics(run_dir)
    assert [(m["epoch"], m["stage"]) for m in rows] == [(1, "base"), (2, "wide")]
    wide = load_checkpoint(best)
    assert wide.epoch == 2 and wide.provenance["stage"] == "wide"
    assert wide.config["model"]["input_width"] == 96 and wide.config["loss"]["clamp"] == "shifted"
    assert load_model(wide).input_size == (96, 54)
    base = load_checkpoint(run_dir / "checkpoints" / "epoch_001.safetensors")
    assert base.provenance == {"recipe": "cpu", "stage": "base", "stage_index": 1, "stages": 2}
    assert json.loads((run_dir / "progress.json").read_text())["epochs"] == 2
    # The second stage started from the first's best weights (a fresh network differs far more).
    assert float(rows[1]["train_loss"]) < float(rows[0]["train_loss"]) + 0.05
    # Resuming the finished run trains nothing more.
    config.resume = True
    train(config)
    assert len(read_metrics(run_dir)) == 2


def test_a_resumed_recipe_run_goes_on_with_the_next_stage(
    tiny_recording: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    every_epoch_eligible: None,
) -> None:
    import ledpretext.train as training
    from ledpretext.recipes import first_stage

    run_dir = tmp_path / "cpu"
    config = first_stage("cpu", tiny_config(tiny_recording, run_dir))
    config.optim = dataclasses.replace(config.optim, epochs=1, batch_size=16, restart_steps=0)
    config.stage = ("wide.optim.epochs=1",)
    real = training._train_stage

    def first_only(plan, *args, **kwargs):
        if plan.index == 1:
            raise KeyboardInterrupt  # killed between the stages
        return real(plan, *args, **kwargs)

    monkeypatch.setattr(training, "_train_stage", first_only)
    with pytest.raises(KeyboardInterrupt):
        train(config)
    monkeypatch.setattr(training, "_train_stage", real)
    config.resume = True
    train(config)
    assert [(m["epoch"], m["stage"]) for m in read_metrics(run_dir)] == [(1, "base"), (2, "wide")]


# --- what launchers use: the CLI with a config file, preflight checks, progress ---


def test_cli_train_takes_a_config_file_and_flags_override_it(
    tiny_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from ledpretext.cli import main
    from ledpretext.configio import to_dict

    config = tiny_config(tiny_recording, tmp_path / "cli")
    config.optim.epochs = 5
    path = tmp_path / "config.json"
    path.write_text(json.dumps(to_dict(config)))
    assert main(["train", "--config-file", str(path), "--optim.epochs", "1"]) == 0
    assert [m["epoch"] for m in read_metrics(tmp_path / "cli")] == [1]
    out = capsys.readouterr().out
    assert "stage 1/1 base: pretext, 1 epochs" in out
    assert "epoch 1/1 [base]: train_loss" in out  # one line per epoch on stdout
    assert main(["train", "--config-file", str(tmp_path / "missing.json")]) == 2
    assert "--config-file: cannot read" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:  # the flags tyro makes for nested configs
        main(["train", "--help"])
    assert exit_.value.code == 0
    shown = capsys.readouterr().out
    assert "--data.recordings" in shown and "--optim.epochs" in shown and "--recipe" in shown


def test_cli_recipe_sets_the_first_stages_defaults_and_flags_still_win(
    tiny_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from ledpretext.cli import main

    args = ["train", "--recipe", "paper", "--data.recordings", str(tiny_recording),
            "--optim.epochs", "0", "--run-dir", str(tmp_path / "p")]  # fmt: skip
    assert main(args) == 2  # refused before any frame: the epochs flag won over the recipe's 40
    assert "optim.epochs" in capsys.readouterr().err
    assert main([*args[:-4], "--stage", "wide.optim.epochs=1"]) == 2
    assert "no stage 'wide'" in capsys.readouterr().err  # the paper recipe has one stage


def test_preflight_refuses_what_train_would_refuse_before_decoding(tiny_recording: Path) -> None:
    config = tiny_config(tiny_recording, Path("unused"))
    assert preflight(config).led_names == ("bf", "bb", "tl", "tr")
    config.optim.batch_size = 100_000
    with pytest.raises(ConfigError, match="fewer than one batch") as err:
        preflight(config)
    assert err.value.field == "optim.batch_size"
    config.optim.batch_size = 16
    config.data.recordings = (tiny_recording.with_name("missing.mcap"),)
    with pytest.raises(ConfigError) as err:
        preflight(config)
    assert err.value.field == "data.recordings"
    config = dataclasses.replace(
        tiny_config(tiny_recording, Path("unused")), recipe="cpu", stage=("wide.optim.lr=-1",)
    )
    with pytest.raises(ConfigError, match="stage wide: optim.lr") as err:
        preflight(config)
    assert err.value.field == "stage"


def test_training_reports_its_progress(trained_run: Path, tmp_path: Path) -> None:
    from ledpretext.progress import ProgressLog

    progress = json.loads((trained_run / "progress.json").read_text())
    assert progress["phase"] == "done" and progress["epochs"] == 2
    assert progress["stage"] == "base" and progress["stages"] == 1
    steps = [json.loads(x) for x in (trained_run / "steps.jsonl").read_text().splitlines()]
    assert steps and steps[-1]["epoch"] == 2 and steps[-1]["step"] == steps[-1]["steps"]
    log = ProgressLog(tmp_path, epochs=3, interval_s=3600)  # writes at phase changes, epoch ends
    log.phase("training", epoch=1, step=0)
    log.step(1, 1, 2, 0.5)  # throttled: not written
    assert json.loads((tmp_path / "progress.json").read_text())["step"] == 0
    log.step(1, 2, 2, 0.3)  # the last step of an epoch is always written
    state = json.loads((tmp_path / "progress.json").read_text())
    assert (state["epoch"], state["step"], state["loss"]) == (1, 2, pytest.approx(0.4))
    lines = (tmp_path / "steps.jsonl").read_text().splitlines()
    assert len(lines) == 1 and json.loads(lines[0])["loss"] == pytest.approx(0.4)


def test_eval_preflight_and_checkpoint_epoch(trained_run: Path, tiny_recording: Path) -> None:
    import io

    from ledpretext.checkpoint import checkpoint_epoch
    from ledpretext.evaluate import point_plot, table_one
    from ledpretext.evaluate import preflight as eval_preflight

    assert checkpoint_epoch(trained_run / "last.safetensors") == 2
    with pytest.raises(CheckpointError):
        checkpoint_epoch(trained_run / "metrics.jsonl")
    ckpt = eval_preflight(EvalConfig(checkpoint=trained_run / "best.safetensors"))
    assert ckpt.robot.led_names == ("bf", "bb", "tl", "tr")
    for config, field in [
        (EvalConfig(checkpoint=trained_run / "best.safetensors", bootstrap=0), "bootstrap"),
        (EvalConfig(checkpoint=trained_run / "nope.safetensors"), "checkpoint"),
        (
            EvalConfig(
                checkpoint=trained_run / "best.safetensors",
                recordings=(tiny_recording.with_name("x.mcap"),),
            ),
            "recordings",
        ),  # fmt: skip
    ]:
        with pytest.raises(ConfigError) as err:
            eval_preflight(config)
        assert err.value.field == field
    rng = np.random.default_rng(0)
    table = pd.DataFrame(
        {"visible": [True] * 40, "E_uv": rng.uniform(0, 50, 40), "E_psi": rng.uniform(0, 90, 40)}
    )
    buf = io.BytesIO()
    point_plot(table_one({"Pretext": [table]}, n_bootstrap=20), buf)
    assert buf.getvalue().startswith(b"\x89PNG")


def test_fine_tuning_starts_from_the_checkpoints_weights(
    trained_run: Path, tiny_recording: Path, tmp_path: Path
) -> None:
    best = trained_run / "best.safetensors"
    config = dataclasses.replace(
        tiny_config(tiny_recording, tmp_path / "tuned"),
        init_from=best,
        optim=OptimConfig(epochs=1, batch_size=16, lr=1e-9, warmup_epochs=0.0),
    )
    train(config)
    before = load_checkpoint(best).state_dict
    after = load_checkpoint(tmp_path / "tuned" / "last.safetensors")
    # A learning rate of 1e-9 moves no weight visibly: the run began at the checkpoint's weights
    # (a fresh network differs by far more), and it records where it started. BatchNorm's running
    # statistics are not weights: they follow the new batches.
    for name, tensor in before.items():
        if not name.endswith(("running_mean", "running_var", "num_batches_tracked")):
            assert torch.allclose(after.state_dict[name], tensor, atol=1e-4), name
    assert after.config["init_from"] == str(best)


def test_fine_tuning_at_another_input_width_reads_frames_at_that_size(
    trained_run: Path, tiny_recording: Path, tmp_path: Path, every_epoch_eligible: None
) -> None:
    config = dataclasses.replace(
        tiny_config(tiny_recording, tmp_path / "wide"),
        init_from=trained_run / "best.safetensors",
        model=ModelConfig(builder="cpu_128x72", input_width=96),
        optim=OptimConfig(epochs=1, batch_size=16, lr=1e-4, warmup_epochs=0.0),
    )
    train(config)
    ckpt = load_checkpoint(tmp_path / "wide" / "best.safetensors")
    model = load_model(ckpt)
    assert model.input_size == (96, 54)  # evaluation and the dashboard decode at this size
    summary = evaluate(EvalConfig(checkpoint=ckpt.path, progress=False, bootstrap=10))
    assert summary["n_visible"] > 0


def test_fine_tuning_refuses_a_checkpoint_that_does_not_fit(
    trained_run: Path, tiny_recording: Path, tmp_path: Path
) -> None:
    base = tiny_config(tiny_recording, tmp_path / "run")
    ckpt = load_checkpoint(trained_run / "last.safetensors")
    model = load_model(ckpt)
    # Another network: the error names the differing field, before any frame is decoded.
    wider = dict(ckpt.config, model=dict(ckpt.config["model"], builder="cpu_160x90"))
    other = save_checkpoint(tmp_path / "other.safetensors", model, wider, ckpt.robot, 1)
    with pytest.raises(ConfigError, match="model.builder is 'cpu_160x90' there") as err:
        preflight(dataclasses.replace(base, init_from=other))
    assert err.value.field == "init_from"
    # Another input width is the same network: fine-tuning at a larger input is allowed.
    preflight(
        dataclasses.replace(
            base,
            init_from=trained_run / "last.safetensors",
            model=ModelConfig(builder="cpu_128x72", input_width=160),
        )
    )
    # Another LED layout.
    robot = robomaster_s1("RM1")
    two = save_checkpoint(
        tmp_path / "two.safetensors",
        build_model(ModelConfig(builder="cpu_128x72", n_leds=2)),
        dict(ckpt.config, model=dict(ckpt.config["model"], n_leds=2)),
        dataclasses.replace(robot, leds=robot.leds[:2]),
        1,
    )
    with pytest.raises(ConfigError, match="LED layout mismatch"):
        preflight(dataclasses.replace(base, init_from=two))
    # Not a checkpoint at all, and no file.
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00" * 64)
    for path in (junk, tmp_path / "missing.safetensors"):
        with pytest.raises(ConfigError, match=path.name) as err:
            preflight(dataclasses.replace(base, init_from=path))
        assert err.value.field == "init_from"


def test_the_clamp_switches_to_shifted_and_selection_starts_over(
    tiny_recording: Path, tmp_path: Path, every_epoch_eligible: None
) -> None:
    from ledpretext.train import clamp_at

    switching = LossConfig(shifted_from_epoch=1)
    assert [clamp_at(switching, e) for e in (0, 1, 7)] == ["relu", "shifted", "shifted"]
    assert clamp_at(LossConfig(shifted_from_epoch=0), 7) == "relu"
    config = tiny_config(tiny_recording, tmp_path / "run", shifted_from_epoch=1)
    train(config)
    metrics = read_metrics(tmp_path / "run")
    # Model selection starts over at the switch: the best checkpoint is the shifted epoch's,
    # whatever the relu epoch's loss was (the two losses differ in value).
    assert load_checkpoint(tmp_path / "run" / "best.safetensors").epoch == 2
    assert metrics[1]["val_loss"] != metrics[0]["val_loss"]
    bad = tiny_config(tiny_recording, tmp_path / "bad", shifted_from_epoch=-1)
    with pytest.raises(ConfigError, match="shifted_from_epoch"):
        train(bad)


@pytest.mark.parametrize("p_blur", [0, 2])
def test_an_even_or_empty_p_blur_is_refused_before_any_frame_is_read(
    tiny_recording: Path, tmp_path: Path, p_blur: int
) -> None:
    with pytest.raises(ConfigError, match="loss.p_blur"):
        train(tiny_config(tiny_recording, tmp_path / "run", p_blur=p_blur))
    assert not (tmp_path / "run" / "metrics.jsonl").exists()


def test_train_closes_its_recordings_however_it_ends(
    tiny_recording: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from ledpretext import train as train_module
    from ledpretext.recording import Recording

    closed: list[Path] = []
    close = Recording.close
    monkeypatch.setattr(Recording, "close", lambda rec: (closed.append(rec.path), close(rec)))
    monkeypatch.setattr(train_module, "_run", lambda *args: tmp_path / "best.safetensors")
    train_module.train(tiny_config(tiny_recording, tmp_path / "run"))
    assert closed == [tiny_recording]
    # The second recording does not open: the first is closed all the same.
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(b"\x89MCAP0\r\n")
    config = tiny_config(tiny_recording, tmp_path / "run")
    config.data.val_recordings = (damaged,)
    with pytest.raises(RecordingError):
        train_module.train(config)
    assert closed == [tiny_recording, tiny_recording]
