"""docs/own-robot.md works: its commands, run in order on a bag written here with rosbags."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pandas as pd
import pytest

pytest.importorskip("rosbags")
from rosbags.rosbag2 import StoragePlugin  # noqa: E402
from test_import_ros2 import Scene, bag_messages, write_bag  # noqa: E402

from app.cli import main  # noqa: E402
from ledpretext.synth import SynthConfig, prepare, render_frame  # noqa: E402

PAGE = Path(__file__).parents[1] / "docs" / "own-robot.md"
QUICK = ["--optim.epochs", "1", "--stage", "wide.optim.epochs=1"]  # as the page says


def page_commands() -> list[list[str]]:
    """The `ledpretext` commands of the page's bash blocks, in order, but the server."""
    blocks = re.findall(r"```bash\n(.*?)```", PAGE.read_text(), flags=re.S)
    lines = [line.strip() for block in blocks for line in block.splitlines()]
    commands = [shlex.split(line.split("#")[0]) for line in lines if line.startswith("ledpretext ")]
    return [c[1:] for c in commands if c[1] != "serve"]


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four one-minute blocks of the synthetic lab, as the topic map's ROS 2 topics."""
    config = SynthConfig(minutes=3.2, width=160, height=90, seed=21, peer_bias=0.8,
                         led_period_s=1.0)  # fmt: skip
    synth = prepare(config)
    frames = {
        rid: [(int(t), render_frame(synth, rid, int(t), k)[0]) for k, t in enumerate(times)]
        for rid, times in synth.frame_times.items()
    }
    folder = tmp_path_factory.mktemp("own")
    scene = Scene(synth, frames, pd.DataFrame())
    return write_bag(folder / "my_bag", bag_messages(scene), StoragePlugin.MCAP)


def test_the_own_robot_page_runs_end_to_end(
    bag: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    commands = page_commands()
    assert [c[0] for c in commands] == ["import", "info", "train", "eval", "audit"]
    monkeypatch.chdir(tmp_path)
    (tmp_path / "docs" / "examples").mkdir(parents=True)
    example = PAGE.parent / "examples" / "robomaster_topics.toml"
    (tmp_path / "docs" / "examples" / example.name).write_text(example.read_text())
    (tmp_path / "data").mkdir()
    for command in commands:
        args = [str(bag) if a == "my_bag" else a for a in command]
        if args[0] == "train":
            args += QUICK + ["--optim.restart-steps", "0"]
        assert main(args) == 0, (args, capsys.readouterr().err)
    out = capsys.readouterr().out
    assert "best checkpoint: runs/lab/best.safetensors" in out
    assert "visible frames: median E_uv" in out  # eval's summary line
    assert (tmp_path / "runs" / "lab" / "eval" / "test" / "per_sample.parquet").is_file()
    assert (tmp_path / "runs" / "ledpretext.sqlite").is_file()  # the audit's findings
