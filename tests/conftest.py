"""Shared pytest fixtures. Each section belongs to one part of the package; append, don't rewrite."""

from __future__ import annotations

# ============================================================================================
# Recording fixtures (ledpretext.recording): tiny synthetic recordings written on the fly.
# ============================================================================================
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from ledpretext.recording import RecordingWriter
from ledpretext.robots import ROBOMASTER_CAMERA, CameraIntrinsics, RobotDescription, robomaster_s1

RECORDING_T0 = 1_700_000_000_000_000_000  # ns; an epoch-like start, as a real recorder writes
RECORDING_CAMERA = ROBOMASTER_CAMERA.scaled(160, 90)  # small frames keep the tests fast


@dataclass
class WrittenRecording:
    """What a test recording holds, as written (for comparing with what the reader returns)."""

    path: Path
    robots: list[RobotDescription]
    cameras: dict[str, CameraIntrinsics]
    images: dict[str, list[tuple[int, bytes]]] = field(default_factory=dict)  # (t_ns, jpeg)
    poses: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)
    leds: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)


def recording_jpeg(rng: np.random.Generator, cam: CameraIntrinsics = RECORDING_CAMERA) -> bytes:
    """A random-colour gradient frame as JPEG bytes."""
    colour = rng.integers(0, 256, 3).astype(np.float32)
    ramp = np.linspace(0.0, 1.0, cam.width, dtype=np.float32)[None, :, None]
    img = np.clip(colour * (0.5 + 0.5 * ramp) + np.zeros((cam.height, 1, 3)), 0, 255)
    ok, data = cv2.imencode(".jpg", img.astype(np.uint8)[:, :, ::-1])
    assert ok
    return data.tobytes()


def write_test_recording(
    path: Path,
    *,
    compression: str = "none",
    duration_s: float = 4.0,
    fps: float = 5.0,
    mocap_hz: float = 20.0,
    led_period_s: float = 1.0,
    seed: int = 0,
    tf: bool = True,
    chunk_size: int = 1 << 20,
    robots: list[RobotDescription] | None = None,
    metadata: dict[str, str] | None = None,
) -> WrittenRecording:
    """Two robots facing each other across a 2 m gap, the peer turning on the spot.

    Camera frames fall between mocap samples (interpolation); the first frame comes before the
    first pose and the last after the last pose (held poses), the first frame also before the
    first LED message, and one frame of each robot shares its time with an LED change.
    """
    rng = np.random.default_rng(seed)
    robots = robots or [robomaster_s1("RM1"), robomaster_s1("RM2")]
    cameras = {r.robot_id: RECORDING_CAMERA for r in robots if r.camera_mount is not None}
    written = WrittenRecording(path, robots, cameras)
    events: list[tuple[int, int, str, Any]] = []  # (t_ns, kind, robot id, payload)
    for i, robot in enumerate(robots):
        rid = robot.robot_id
        n = int(duration_s * mocap_hz) + 1
        t = RECORDING_T0 + 50_000_000 + (np.arange(n) * 1e9 / mocap_hz).astype(np.int64) + i
        x = np.where(i % 2 == 0, 0.0, 2.0) + 0.05 * np.sin(np.arange(n) / 7.0)
        y = 0.3 * np.sin(np.arange(n) / 11.0 + i)
        yaw = (0.0 if i % 2 == 0 else math.pi) + np.arange(n) * (0.4 if i % 2 else 0.05)
        pos = np.stack([x, y, np.zeros(n)], axis=1)
        quat = np.stack([np.zeros(n), np.zeros(n), np.sin(yaw / 2), np.cos(yaw / 2)], axis=1)
        written.poses[rid] = (t, pos, quat)
        events += [(int(t[k]), 0, rid, (pos[k], quat[k])) for k in range(n)]

        n_led = int(duration_s / led_period_s) + 1
        t_led = (
            RECORDING_T0 + 100_000_000 + (np.arange(n_led) * led_period_s * 1e9).astype(np.int64)
        )
        states = rng.random((n_led, len(robot.leds))) < 0.5
        written.leds[rid] = (t_led, states)
        events += [(int(t_led[k]), 1, rid, states[k]) for k in range(n_led)]

        if rid in cameras:
            n_img = int(duration_s * fps)
            t_img = RECORDING_T0 + (np.arange(n_img) * 1e9 / fps).astype(np.int64) + 7 * i
            t_img[5] = t_led[1]  # a frame exactly at an LED change
            t_img[-1] = t[-1] + 30_000_000  # a frame after the last pose (held)
            frames = [(int(t), recording_jpeg(rng)) for t in t_img]
            written.images[rid] = frames
            events += [(t, 2, rid, jpeg) for t, jpeg in frames]
    events.sort(key=lambda e: (e[0], e[1], e[2]))
    with RecordingWriter(
        path,
        robots,
        cameras,
        compression=compression,  # type: ignore[arg-type]
        chunk_size=chunk_size,
        metadata=metadata,
        tf=tf,
    ) as writer:
        for t, kind, rid, payload in events:
            if kind == 0:
                writer.write_pose(rid, t, payload[0], payload[1])
            elif kind == 1:
                writer.write_leds(rid, t, payload)
            else:
                writer.write_image(rid, t, payload)
    return written


@pytest.fixture
def recording_factory(tmp_path: Path) -> Callable[..., WrittenRecording]:
    """write(name="rec.mcap", **options) -> WrittenRecording; see write_test_recording."""

    def write(name: str = "rec.mcap", **options: Any) -> WrittenRecording:
        return write_test_recording(tmp_path / name, **options)

    return write


@pytest.fixture
def written_recording(recording_factory: Callable[..., WrittenRecording]) -> WrittenRecording:
    """A small uncompressed two-robot recording."""
    return recording_factory()


# ============================================================================================
# End of recording fixtures.
# ============================================================================================


# ============================================================================================
# Audit fixtures (ledpretext.audit, ledpretext.synth.faults): a faulty synthetic recording and
# its clean twin (same seed, so the same frames), written once per session.
# ============================================================================================


def faulty_pair_config(faults: Any) -> Any:
    """A 12 s, 160x90 synthetic recording with the given FaultConfig."""
    from ledpretext.synth import SynthConfig

    return SynthConfig(
        minutes=0.2, seed=5, width=160, height=90, peer_bias=0.8, led_period_s=2.0, faults=faults
    )


@pytest.fixture(scope="session")
def faulty_pair(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any, Path, Any]:
    """(faulty path, its truth, clean path, its truth): 30% of LED message states flipped, LED
    messages 0.3 s late, RM2's mocap missing from 4 to 6 s, the principal point off by (5, -3) px."""
    from ledpretext.synth import FaultConfig, generate

    faults = FaultConfig(
        flip_led_share=0.3,
        led_delay_s=0.3,
        mocap_dropouts=((4.0, 6.0),),
        mocap_dropout_robots=("RM2",),
        calibration_shift_px=(5.0, -3.0),
    )
    folder = tmp_path_factory.mktemp("faulty_pair")
    faulty, clean = folder / "faulty.mcap", folder / "clean.mcap"
    truth = generate(faulty_pair_config(faults), faulty, progress=False)
    clean_truth = generate(faulty_pair_config(FaultConfig()), clean, progress=False)
    return faulty, truth, clean, clean_truth


# ============================================================================================
# End of audit fixtures.
# ============================================================================================
