"""Export a recording (and optionally a checkpoint's predictions) as a Rerun .rrd file.

Per camera frame: the JPEG, the ground truth of every peer (point and heading arrow), and with a
checkpoint the P, Psi and LED maps as colour-mapped images, the predicted point and arrow, the
LED probabilities and the per-frame errors E_uv [px] and E_psi [deg] as scalars. Everything is
on two timelines: `frame` (the index's frame number) and `time` (capture time).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from ledpretext.errors import ConfigError
from ledpretext.fsio import check_output_folder, refuse_input_as_output, write_bytes
from ledpretext.recording import Recording

if TYPE_CHECKING:  # torch loads only when a checkpoint is exported
    from ledpretext.predictor import FrameMaps, Predictor

TRUTH_RGB = (60, 220, 90)  # the dashboard's colours: green truth, magenta prediction
PRED_RGB = (235, 60, 200)
ARROW_SHARE = 0.12  # heading arrow length as a share of the image width


@dataclass
class RerunExportConfig:
    """Options of `ledpretext export rerun`."""

    checkpoint: Path | None = None  # a .safetensors checkpoint: adds maps, predictions, errors
    start: int = 0  # first frame number to export
    end: int = -1  # last frame number, inclusive (-1: the last)
    every: int = 1  # export every k-th frame
    batch: int = 16  # frames per forward pass
    device: str = "cpu"
    progress: bool = True


@dataclass(frozen=True)
class RerunExportSummary:
    out: Path
    frames: int
    with_predictions: bool

    def format(self) -> str:
        extra = (
            " with the checkpoint's maps, predictions and errors" if self.with_predictions else ""
        )
        return f"wrote {self.out}: {self.frames} frames{extra} (open it with `rerun {self.out}`)"


def arrow_direction(psi: float) -> tuple[float, float]:
    """Image-plane unit vector of the heading arrow, as the dashboard draws it.

    psi = 0 (the camera sees the robot's front) points down, towards the viewer; +90 deg (the
    camera is on the robot's left) points left: a bird's-eye view of the robot's forward axis.
    """
    return -math.sin(psi), math.cos(psi)


def export_rerun(
    recording: Path, out: Path, config: RerunExportConfig | None = None
) -> RerunExportSummary:
    """Write `out` (.rrd) from `recording`; RecordingError/CheckpointError for bad inputs.

    `out` appears only when the export succeeds (written through a temporary file); an `out`
    that is one of the inputs, or whose folder does not exist, is refused before reading.
    """
    config = config or RerunExportConfig()
    if config.every < 1:
        raise ConfigError(f"must be >= 1, got {config.every}", field="every")
    if config.batch < 1:
        raise ConfigError(f"must be >= 1, got {config.batch}", field="batch")
    inputs = [recording, *([config.checkpoint] if config.checkpoint else [])]
    refuse_input_as_output(inputs, out, "out")
    check_output_folder(out, "out")
    with Recording.open(recording) as rec:
        predictor = None if config.checkpoint is None else _predictor(config, rec)
        n, rrd = _export_frames(rec, config, predictor)
    write_bytes(out, rrd)  # through a temporary file: a full disk leaves no .rrd behind
    return RerunExportSummary(Path(out), n, predictor is not None)


def _export_frames(
    rec: Recording, config: RerunExportConfig, predictor: Predictor | None
) -> tuple[int, bytes]:
    """The selected frames as RRD bytes, and how many.

    The bytes come back to Python and are written by the caller rather than by rerun's own file
    sink, whose writer thread reports a full disk only as log lines and a RuntimeError. They are
    read once, at the end: each read of rerun's binary stream ends with its own RRD footer, and
    a file of several is refused by `rerun rrd verify`. The export is held in memory until then.
    """
    import rerun as rr
    from tqdm import tqdm

    stream = rr.RecordingStream("ledpretext", recording_id=f"ledpretext:{rec.path.name}")
    sink = stream.binary_stream()
    frames = _selected_frames(rec.index, config)
    n = 0
    bar = tqdm(total=len(frames), desc="export rerun", unit="frame", disable=not config.progress)
    try:
        for batch in _chunks(frames, config.batch):
            jpegs = [rec.jpeg(int(rows.iloc[0]["row"])) for rows in batch]
            maps = predictor.maps(jpegs) if predictor else [None] * len(batch)
            for rows, jpeg, frame_maps in zip(batch, jpegs, maps, strict=True):
                _log_frame(stream, rec, rows, jpeg, frame_maps, predictor)
                n += 1
                bar.update()
        stream.flush()
        rrd = sink.read() or b""
    finally:
        bar.close()
        stream.disconnect()
    return n, rrd


def _selected_frames(index: pd.DataFrame, config: RerunExportConfig) -> list[pd.DataFrame]:
    """The index rows of each exported frame (one row per peer), in frame order."""
    numbers = np.sort(index["frame"].unique())
    last = numbers[-1] if config.end < 0 and len(numbers) else config.end
    numbers = numbers[(numbers >= config.start) & (numbers <= last)][:: config.every]
    groups = dict(tuple(index.groupby("frame", sort=True)))
    return [groups[k] for k in numbers]


def _chunks(items: Sequence[Any], size: int) -> Iterator[Sequence[Any]]:
    for start in range(0, len(items), size):
        yield items[start : start + size]


# --- the model side ---


def _predictor(config: RerunExportConfig, rec: Recording) -> Predictor:
    """The checkpoint's Predictor, its LED layout checked against the recording's robots."""
    from ledpretext.checkpoint import check_led_layout
    from ledpretext.predictor import Predictor

    assert config.checkpoint is not None
    predictor = Predictor.from_checkpoint(config.checkpoint, device=config.device)
    assert predictor.checkpoint is not None
    for robot in rec.robots.values():
        check_led_layout(predictor.checkpoint, robot, rec.path)
    return predictor


# --- logging one frame ---


def _log_frame(
    stream: Any,
    rec: Recording,
    rows: pd.DataFrame,
    jpeg: bytes,
    maps: FrameMaps | None,
    predictor: Predictor | None,
) -> None:
    import rerun as rr

    first = rows.iloc[0]
    cam_id = str(first["camera"])
    cam = rec.cameras[cam_id]
    stream.set_time("frame", sequence=int(first["frame"]))
    stream.set_time("time", timestamp=np.datetime64(int(first["t_ns"]), "ns"))
    base = f"camera/{cam_id}"
    stream.log(f"{base}/image", rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))
    arrow = ARROW_SHARE * cam.width
    for _, row in rows.iterrows():
        peer = str(row["peer"])
        truth = f"{base}/truth/{peer}"
        if bool(row["visible"]):
            point = [[float(row["u"]), float(row["v"])]]
            stream.log(truth, rr.Points2D(point, radii=3.0, colors=[TRUTH_RGB], labels=[peer]))
            dx, dy = arrow_direction(float(row["psi"]))
            stream.log(
                f"{truth}/heading",
                rr.Arrows2D(origins=point, vectors=[[dx * arrow, dy * arrow]], colors=[TRUTH_RGB]),
            )
        else:  # a frame without the peer: nothing of an earlier frame may linger
            stream.log(truth, rr.Clear(recursive=False))  # rerun deprecates recursive clears
            stream.log(f"{truth}/heading", rr.Clear(recursive=False))
        for name in rec.led_names:
            if row[f"led_{name}"] >= 0:  # -1: no LED message yet
                stream.log(f"leds/{cam_id}/{peer}/{name}", rr.Scalars(float(row[f"led_{name}"])))
    if maps is None or predictor is None:
        return
    width, height = maps.input_size
    uv = maps.uv * (cam.width / width, cam.height / height)
    stream.log(f"{base}/prediction", rr.Points2D([uv], radii=3.0, colors=[PRED_RGB]))
    dx, dy = arrow_direction(maps.psi)
    stream.log(
        f"{base}/prediction/heading",
        rr.Arrows2D(origins=[uv], vectors=[[dx * arrow, dy * arrow]], colors=[PRED_RGB]),
    )
    stream.log(f"maps/{cam_id}/p", rr.Image(colormap(maps.p)))
    stream.log(f"maps/{cam_id}/psi", rr.Image(heading_colours(maps.psi_map(), maps.p)))
    for k, name in enumerate(predictor.led_names):
        stream.log(f"maps/{cam_id}/led/{name}", rr.Image(colormap(maps.led[k])))
        stream.log(f"leds/{cam_id}/predicted/{name}", rr.Scalars(float(maps.led_prob[k])))
    for _, row in rows.iterrows():
        if not bool(row["visible"]):
            continue
        errors = f"errors/{cam_id}/{row['peer']}"
        e_uv = float(np.hypot(uv[0] - row["u"], uv[1] - row["v"]))
        e_psi = math.degrees(abs((maps.psi - row["psi"] + math.pi) % (2 * math.pi) - math.pi))
        stream.log(f"{errors}/E_uv", rr.Scalars(e_uv))
        stream.log(f"{errors}/E_psi", rr.Scalars(e_psi))


def colormap(values: np.ndarray, name: str = "viridis") -> np.ndarray:
    """(h, w) values in [0, 1] -> (h, w, 3) uint8 RGB through a matplotlib colour map."""
    from matplotlib import colormaps

    rgba = colormaps[name](np.clip(values, 0.0, 1.0))
    return (rgba[..., :3] * 255).round().astype(np.uint8)


def heading_colours(psi: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Per-cell heading as hue (the dashboard's hue wheel), brightness from the presence map."""
    from matplotlib.colors import hsv_to_rgb

    hue = (np.degrees(psi) % 360.0) / 360.0
    value = np.clip(p / max(float(p.max()), 1e-6), 0.0, 1.0)
    hsv = np.stack([hue, np.ones_like(hue), value], axis=-1)
    return (hsv_to_rgb(hsv) * 255).round().astype(np.uint8)
