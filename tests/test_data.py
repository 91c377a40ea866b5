"""Time-block splits, exclusion lists and config (de)serialization."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from ledpretext.configio import from_dict, to_dict
from ledpretext.data import DataConfig, SplitConfig, assign_blocks, read_exclusions
from ledpretext.errors import ConfigError

FPS = 3.0


def frame_times(minutes: float) -> np.ndarray:
    return (np.arange(int(minutes * 60 * FPS)) / FPS * 1e9).astype(np.int64)


def test_blocks_go_wholesale_to_one_split_with_shares() -> None:
    t = frame_times(60)
    split = SplitConfig(block_s=60, val_share=0.1, test_share=0.2, guard_s=0)
    labels = assign_blocks(t, split)
    block = (t * 1e-9 // 60).astype(int)
    for b in np.unique(block):
        assert len(set(labels[block == b])) == 1
    shares = {name: float(np.mean(labels == name)) for name in ("train", "val", "test")}
    assert shares["val"] == pytest.approx(0.1, abs=0.02)
    assert shares["test"] == pytest.approx(0.2, abs=0.02)


def test_guard_band_keeps_other_splits_away_from_test_frames() -> None:
    t = frame_times(60)
    split = SplitConfig(block_s=30, val_share=0.15, test_share=0.15, guard_s=5)
    labels = assign_blocks(t, split)
    seconds = t * 1e-9
    test_times = seconds[labels == "test"]
    for other in ("train", "val"):
        other_times = seconds[labels == other]
        gap = np.min(np.abs(test_times[:, None] - other_times[None, :]))
        assert gap >= 2 * 5 - 1 / FPS  # both sides drop guard_s
    assert np.any(labels == "")


def test_assignment_is_deterministic_and_seeded() -> None:
    t = frame_times(30)
    a = assign_blocks(t, SplitConfig(seed=1))
    assert np.array_equal(a, assign_blocks(t, SplitConfig(seed=1)))
    assert not np.array_equal(a, assign_blocks(t, SplitConfig(seed=2)))


def test_only_some_splits_allowed() -> None:
    t = frame_times(20)
    labels = assign_blocks(t, SplitConfig(guard_s=0), allowed=("train",))
    assert set(labels) == {"train"}


def test_exclusion_list_parsing(tmp_path: Path) -> None:
    path = tmp_path / "exclude.csv"
    path.write_text("recording,row\n# reviewed bad\n/data/a.mcap,3\nb.mcap,10\n")
    assert read_exclusions(path) == {("a.mcap", 3, ""), ("b.mcap", 10, "")}
    path.write_text("recording,row,led\na.mcap,3,\na.mcap,4,tl\n")
    assert read_exclusions(path) == {("a.mcap", 3, ""), ("a.mcap", 4, "tl")}
    for bad in ("a.mcap,three\n", "a.mcap,x,tl\n", ",4,tl\n"):
        path.write_text(bad)
        with pytest.raises(ConfigError, match="line 1"):
            read_exclusions(path)


def _blocked_recording(recording_factory):
    """A 12-s recording opened, with a data config of 3-s blocks in all three splits."""
    from ledpretext.recording import Recording

    written = recording_factory(duration_s=12.0)
    config = DataConfig(
        recordings=(written.path,),
        split=SplitConfig(block_s=3.0, val_share=0.25, test_share=0.25, guard_s=0.0),
        only_visible=False,
    )
    return written, Recording.open(written.path), config


def test_an_led_entry_hides_that_label_and_keeps_the_frame(recording_factory) -> None:
    from ledpretext.data import load_frames

    written, rec, config = _blocked_recording(recording_factory)
    before = {s: load_frames([rec], config, s, (32, 18), progress=False) for s in ("train", "test")}
    names = rec.led_names
    train_rows = before["train"].table["row"].to_numpy()
    test_row = int(before["test"].table["row"].iloc[0])
    hidden = {(int(train_rows[0]), names[0]), (int(train_rows[1]), names[-1]), (test_row, names[0])}
    path = written.path.parent / "labels.csv"
    path.write_text(
        "recording,row,led\n" + "".join(f"{written.path.name},{r},{k}\n" for r, k in hidden)
    )
    config.exclude = path
    for split, old in before.items():
        new = load_frames([rec], config, split, (32, 18), progress=False)
        assert new.table["row"].tolist() == old.table["row"].tolist(), split  # frames kept
        expected = old.led_mask.clone()
        if split == "train":
            expected[0, 0] = expected[1, len(names) - 1] = False
        assert (new.led_mask == expected).all(), split  # the test split keeps its labels
        assert (new.leds == old.leds)[new.led_mask].all()
    rec.close()


def test_config_round_trip_and_named_errors(tmp_path: Path) -> None:
    config = DataConfig(recordings=(tmp_path / "a.mcap",), split=SplitConfig(block_s=30.0))
    data = to_dict(config)
    assert data["recordings"] == [str(tmp_path / "a.mcap")]
    assert from_dict(DataConfig, data) == config
    with pytest.raises(ConfigError, match="data.split.block_s"):
        from_dict(DataConfig, {"split": {"block_s": "long"}}, prefix="data.")
    with pytest.raises(ConfigError, match="data.nonsense"):
        from_dict(DataConfig, {"nonsense": 1}, prefix="data.")


def test_data_config_validation_names_the_field(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="data.recordings"):
        DataConfig().validate()
    with pytest.raises(ConfigError, match="no such recording"):
        DataConfig(recordings=(tmp_path / "missing.mcap",)).validate()
    with pytest.raises(ConfigError, match="val_share"):
        DataConfig(recordings=(tmp_path,), split=SplitConfig(val_share=1.5)).validate()


def test_an_exclusion_list_leaves_rows_out_of_train_and_val_only(recording_factory) -> None:
    from ledpretext.data import load_frames

    written, rec, config = _blocked_recording(recording_factory)
    whole = {
        s: load_frames([rec], config, s, (32, 18), progress=False) for s in ("train", "val", "test")
    }
    rows = {s: set(f.table["row"]) for s, f in whole.items()}
    dropped = sorted(rows["train"])[:3] + sorted(rows["val"])[:2] + sorted(rows["test"])[:2]
    path = written.path.parent / "exclude.csv"
    path.write_text(
        "# test\nrecording,row\n" + "".join(f"{written.path.name},{r}\n" for r in dropped)
    )
    config.exclude = path
    for split, kept in rows.items():
        frames = load_frames([rec], config, split, (32, 18), progress=False)
        left = set(frames.table["row"])
        expected = kept if split == "test" else kept - set(dropped)
        assert left == expected, split
        assert len(frames.images) == len(left)
    path.write_text(f"{written.path.name},1,nope\n")
    with pytest.raises(ConfigError, match="names LED nope"):
        load_frames([rec], config, "train", (32, 18), progress=False)
    path.write_text("other.mcap,1\n")
    with pytest.raises(ConfigError, match="none of the recordings"):
        load_frames([rec], config, "train", (32, 18), progress=False)
    path.write_text(f"{written.path.name},{len(rec.index)}\n")
    with pytest.raises(ConfigError, match="which has rows 0-"):
        load_frames([rec], config, "train", (32, 18), progress=False)
    rec.close()


def test_contrast_partners_pick_the_most_different_labels_nearby() -> None:
    import pandas as pd

    from ledpretext.data import contrast_partners

    t = np.array([0.0, 0.3, 0.6, 1.0, 5.0, 0.0, 0.3]) * 1e9
    table = pd.DataFrame(
        {
            "recording": ["a"] * 5 + ["b"] * 2,
            "camera": ["RM1"] * 7,
            "peer": ["RM2"] * 7,
            "t_ns": t.astype(np.int64),
            "led_x": [0, 0, 1, 1, 1, 0, 0],
            "led_y": [0, 1, 1, 1, 1, 0, 0],
        }
    )
    partners = contrast_partners(table, ["x", "y"], window_s=1.5)
    # Row 0 (0, 0): rows 2 and 3 differ in both LEDs; row 2 is nearer.
    assert partners[0] == 2
    # Row 4 is 4 s from any other: nothing in its window. Recording b's labels never change.
    assert partners[4] == -1 and partners[5] == partners[6] == -1
    # Pairs stay within one stream: nothing of recording a is paired with b.
    assert set(partners[:4]) <= {0, 1, 2, 3}
    assert (contrast_partners(table, ["x", "y"], 0.0) == -1).all()
    # An unknown label (-1) is not counted as differing.
    table.loc[2, "led_y"] = -1
    assert contrast_partners(table, ["x", "y"], window_s=1.5)[0] == 3


def test_led_period_is_read_from_the_label_changes() -> None:
    import pandas as pd

    from ledpretext.data import led_period_s

    t = np.arange(30) / 3.0  # 3 fps for 10 s
    states = (np.floor(t / 2.0) % 2).astype(int)  # changes every 2 s
    table = pd.DataFrame({"t_ns": (t * 1e9).astype(np.int64), "led_x": states})
    assert led_period_s(table, ["x"]) == pytest.approx(2.0, abs=0.34)
    assert led_period_s(table.assign(led_x=1), ["x"]) is None


def test_frames_without_pose_carry_no_motion_capture_column(written_recording) -> None:
    from ledpretext.data import LED_ONLY_COLUMNS, DataConfig, load_frames
    from ledpretext.errors import ConfigError
    from ledpretext.recording import Recording

    config = DataConfig(test_recordings=(written_recording.path,))
    with Recording.open(written_recording.path) as rec:
        frames = load_frames([rec], config, "test", (32, 18), pose=False, progress=False)
        with_pose = load_frames([rec], config, "test", (32, 18), progress=False)
        with pytest.raises(ConfigError, match="visibility"):
            load_frames([rec], config, "test", (32, 18), pose=False, only_visible=True,
                        progress=False)  # fmt: skip
    assert not frames.has_pose and with_pose.has_pose
    assert torch.equal(frames.images, with_pose.images) and torch.equal(frames.leds, with_pose.leds)
    leds = {c for c in frames.table.columns if c.startswith("led_")}
    assert set(frames.table.columns) <= set(LED_ONLY_COLUMNS) | leds
    assert "u" in with_pose.table.columns and "visible" in with_pose.table.columns
