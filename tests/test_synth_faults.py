"""Fault injection in the synthetic generator: the recording carries the faulty label streams, the
truth table what was injected, and the frames stay those of the clean twin."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import faulty_pair_config

from ledpretext.errors import ConfigError
from ledpretext.recording import Recording
from ledpretext.robots import ROBOMASTER_CAMERA
from ledpretext.synth import FaultConfig, SynthConfig, truth_path
from ledpretext.synth import faults as f
from ledpretext.synth.policy import LedStream, MocapStream, led_stream

LEDS = ("bf", "bb", "tl", "tr")


def tiny(faults: FaultConfig | None = None) -> SynthConfig:
    return faulty_pair_config(faults or FaultConfig())


# --- the pure functions ---


def test_flip_inverts_about_the_share_and_reports_it() -> None:
    stream = LedStream(np.arange(2000, dtype=np.int64), np.zeros((2000, 4), bool))
    flipped_stream, mask = f.flip_led_states(stream, 0.1, np.random.default_rng(0))
    assert np.array_equal(flipped_stream.states, mask)
    assert 0.08 < mask.mean() < 0.12
    same, none = f.flip_led_states(stream, 0.0, np.random.default_rng(0))
    assert not none.any() and np.array_equal(same.states, stream.states)


def test_delay_shifts_every_message_and_state_at_reads_the_delayed_stream() -> None:
    stream = LedStream(np.array([0, 1_000_000_000]), np.array([[True], [False]]))
    late = f.delay_led_stream(stream, 0.25)
    assert late.t_ns.tolist() == [250_000_000, 1_250_000_000]
    states, k = f.state_at(np.array([100_000_000, 500_000_000, 1_100_000_000]), late)
    assert states[:, 0].tolist() == [-1, 1, 1] and k.tolist() == [-1, 0, 0]


def test_drop_mocap_removes_the_spans_only() -> None:
    t = np.arange(0, 10_000_000_000, 100_000_000, dtype=np.int64)
    stream = MocapStream(t, np.zeros((len(t), 3)), np.tile([0, 0, 0, 1.0], (len(t), 1)))
    kept = f.drop_mocap(stream, [(2_000_000_000, 3_000_000_000)])
    assert len(kept.t_ns) == len(t) - 10
    assert not f.in_spans(kept.t_ns, [(2_000_000_000, 3_000_000_000)]).any()


def test_perturbed_calibration_moves_the_principal_point() -> None:
    cam = f.perturb_calibration(ROBOMASTER_CAMERA, (4.0, -2.0), 1.1)
    assert cam.cx == ROBOMASTER_CAMERA.cx + 4.0 and cam.cy == ROBOMASTER_CAMERA.cy - 2.0
    assert cam.fx == pytest.approx(ROBOMASTER_CAMERA.fx * 1.1)


def test_led_jitter_moves_changes_but_not_the_states() -> None:
    rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
    fixed = led_stream(4, 0, 60_000_000_000, 5.0, 0.0, 0.5, rng_a)
    jittered = led_stream(4, 0, 60_000_000_000, 5.0, 0.0, 0.5, rng_b, jitter_s=1.0)
    assert np.array_equal(fixed.states, jittered.states)
    moved = np.abs(jittered.t_ns - fixed.t_ns)[1:-1]  # the last change may clip at the end
    assert (moved > 0).all() and (moved <= 1_000_000_000).all()
    assert np.all(np.diff(jittered.t_ns) > 0)


@pytest.mark.parametrize(
    "faults, field",
    [
        (FaultConfig(flip_led_share=1.0), "faults.flip_led_share"),
        (FaultConfig(mocap_dropouts=((5.0, 2.0),)), "faults.mocap_dropouts"),
        (FaultConfig(mocap_dropout_robots=("RM9",)), "faults.mocap_dropout_robots"),
        (FaultConfig(calibration_scale=3.0), "faults.calibration_scale"),
        (FaultConfig(led_delay_s=100.0), "faults.led_delay_s"),
    ],
)
def test_bad_faults_name_their_field(faults: FaultConfig, field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        tiny(faults)
    with pytest.raises(ConfigError, match="led_jitter_s"):
        SynthConfig(led_period_s=2.0, led_jitter_s=1.0)


# --- a faulty recording and its clean twin ---


def test_the_index_gives_the_labels_the_truth_says_were_recorded(faulty_pair) -> None:
    faulty, truth, _, _ = faulty_pair
    with Recording.open(faulty) as rec:
        index = rec.index
        for name in LEDS:
            assert np.array_equal(index[f"led_{name}"].to_numpy(), truth[f"label_{name}"])
        flipped = np.stack([truth[f"flipped_{k}"] for k in LEDS], 1)
        wrong = np.stack([truth[f"label_{k}"] != truth[f"led_{k}"].astype(int) for k in LEDS], 1)
        known = np.stack([truth[f"label_{k}"] >= 0 for k in LEDS], 1)
        assert 0.15 < flipped.mean() < 0.45
        # Every flipped label is wrong (unless the delay made it right by chance); the rest of
        # the wrong ones come from the delay, within 0.3 s after a true change.
        assert wrong[flipped & known].mean() > 0.8
        assert (wrong & ~flipped & known).any()
        first_led = rec.led_events("RM1")[0][0]
        assert first_led == index["t_ns"].min() - 51_300_000 + 300_000_000  # START + delay


def test_mocap_dropout_is_in_the_recording_and_in_the_truth(faulty_pair) -> None:
    faulty, truth, _, _ = faulty_pair
    with Recording.open(faulty) as rec:
        t1, t2 = rec.poses("RM1")[0], rec.poses("RM2")[0]
        start = t1[0]
        span = (start + 4_000_000_000, start + 6_000_000_000)
        assert not f.in_spans(t2, [span]).any() and f.in_spans(t1, [span]).any()
        inside = truth["peer_mocap_dropped"] & (truth["peer"] == "RM2")
        assert inside.any() and not truth.loc[truth["peer"] == "RM1", "peer_mocap_dropped"].any()
        gap = rec.index.loc[inside.to_numpy(), "peer_pose_gap_s"]
        assert (gap > 0.02).all()


def test_calibration_error_shifts_the_index_projection(faulty_pair) -> None:
    faulty, truth, _, _ = faulty_pair
    with Recording.open(faulty) as rec:
        index = rec.index
        both = index["visible"].to_numpy() & truth["visible"].to_numpy()
        du = (index["u"] - truth["u"]).to_numpy()[both]
        dv = (index["v"] - truth["v"]).to_numpy()[both]
        assert np.median(du) == pytest.approx(5.0, abs=0.5)
        assert np.median(dv) == pytest.approx(-3.0, abs=0.5)


def test_faults_leave_the_frames_alone(faulty_pair) -> None:
    faulty, truth, clean, clean_truth = faulty_pair
    with Recording.open(faulty) as a, Recording.open(clean) as b:
        assert len(a.index) == len(b.index)
        for row in (0, len(a.index) // 2, len(a.index) - 1):
            assert a.jpeg(row) == b.jpeg(row)
    for name in LEDS:
        assert np.array_equal(truth[f"led_{name}"], clean_truth[f"led_{name}"])
        assert not clean_truth[f"flipped_{name}"].any()
        assert np.array_equal(clean_truth[f"label_{name}"], clean_truth[f"led_{name}"].astype(int))


def test_cli_synth_writes_the_truth_table(tmp_path: Path, monkeypatch) -> None:
    """The CLI plumbing only (the generator itself is tested above): flags reach the config,
    the truth goes beside the recording."""
    import ledpretext.synth as synth
    from ledpretext.cli import main

    seen = {}

    def fake_generate(config: SynthConfig, path: Path) -> pd.DataFrame:
        seen["config"] = config
        return pd.DataFrame({"visible": [True, False], "label_bf": [1, 0]})

    monkeypatch.setattr(synth, "generate", fake_generate)
    out = tmp_path / "cli.mcap"
    code = main(
        ["synth", str(out), "--minutes", "0.5", "--flip-led-share", "0.2", "--led-delay-s",
         "0.3", "--mocap-dropouts", "5", "7", "20", "21.5", "--calibration-shift-px", "4", "-2"]
    )  # fmt: skip
    assert code == 0
    faults = seen["config"].faults
    assert faults.flip_led_share == 0.2 and faults.led_delay_s == 0.3
    assert faults.mocap_dropouts == ((5.0, 7.0), (20.0, 21.5))
    assert faults.calibration_shift_px == (4.0, -2.0)
    assert truth_path(out) == tmp_path / "cli.truth.parquet"
    assert pd.read_parquet(truth_path(out))["label_bf"].tolist() == [1, 0]
    assert main(["synth", str(out), "--flip-led-share", "1.5"]) == 2  # named error, no traceback
