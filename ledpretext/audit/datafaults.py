"""Data audits: duplicated or out-of-order timestamps, images that do not decode.

Timestamps come from the index (file positions of the frames tell the order they were written
in) and from the raw pose and LED streams; images are read through a `read_jpeg(row)` callable so
the audit stays testable without a recording.
"""

from __future__ import annotations

import bisect
from collections.abc import Callable, Mapping

import cv2
import numpy as np
import pandas as pd

from ledpretext.audit.findings import (
    BAD_IMAGE,
    DUPLICATE_TIMESTAMP,
    OUT_OF_ORDER,
    Finding,
    records,
    row_finding,
)
from ledpretext.errors import LedpretextError
from ledpretext.robots import CameraIntrinsics

_EOI = b"\xff\xd9"


def longest_increasing(values: np.ndarray) -> np.ndarray:
    """Mask of one longest non-decreasing subsequence (patience sorting, O(n log n))."""
    tails: list[float] = []
    tail_at: list[int] = []
    parent = np.full(len(values), -1)
    for i, value in enumerate(values.tolist()):
        k = bisect.bisect_right(tails, value)
        if k == len(tails):
            tails.append(value)
            tail_at.append(i)
        else:
            tails[k] = value
            tail_at[k] = i
        parent[i] = tail_at[k - 1] if k else -1
    keep = np.zeros(len(values), bool)
    i = tail_at[-1] if tail_at else -1
    while i >= 0:
        keep[i] = True
        i = parent[i]
    return keep


def file_position(frames: pd.DataFrame) -> np.ndarray:
    """A sort key of each frame's place in the file: its JPEG offset, or its chunk's offset plus
    its place in the decompressed chunk (compressed chunks hold no file offsets)."""
    direct = frames["jpeg_offset"].to_numpy(np.int64)
    chunk = frames["chunk_offset"].to_numpy(np.int64)
    inside = frames["chunk_jpeg_offset"].to_numpy(np.int64)
    # Chunks are far larger than the in-chunk offsets' fraction below, so order is kept.
    return np.where(direct >= 0, direct.astype(np.float64), chunk + inside / (inside.max() + 2.0))


def timestamp_findings(index: pd.DataFrame) -> list[Finding]:
    """Camera frames stamped like an earlier frame, and frames written out of time order."""
    out: list[Finding] = []
    if not len(index):
        return out
    t0 = int(index["t_ns"].min())
    for camera, rows in index.groupby("camera", sort=True):
        frames = rows.drop_duplicates("frame").sort_values(["t_ns", "frame"])
        t = frames["t_ns"].to_numpy(np.int64)
        repeated = np.concatenate([[False], np.diff(t) == 0])
        for frame in frames["frame"].to_numpy()[repeated]:
            for r in records(rows[rows["frame"] == frame]):
                out.append(
                    row_finding(
                        r,
                        DUPLICATE_TIMESTAMP,
                        1.0,
                        f"{camera}'s frame {frame} has the same timestamp as the frame before "
                        f"it ({(int(r['t_ns']) - t0) / 1e9:.3f} s)",
                        subject=f"image {camera}",
                    )
                )
        in_file = frames.iloc[np.argsort(file_position(frames), kind="stable")]
        written = in_file["t_ns"].to_numpy(np.int64)
        misplaced = ~longest_increasing(written.astype(np.float64))
        for k in np.flatnonzero(misplaced):
            frame = int(in_file["frame"].iloc[k])
            before = written[k - 1] if k > 0 else written[k]
            for r in records(rows[rows["frame"] == frame]):
                out.append(
                    row_finding(
                        r,
                        OUT_OF_ORDER,
                        1.0,
                        f"{camera}'s frame {frame} ({(int(r['t_ns']) - t0) / 1e9:.3f} s) is "
                        f"written after a frame stamped {(before - t0) / 1e9:.3f} s: the "
                        "timestamps go back in time in the file",
                        subject=f"image {camera}",
                    )
                )
    return out


def stream_timestamp_findings(
    poses: Mapping[str, np.ndarray], leds: Mapping[str, np.ndarray]
) -> list[Finding]:
    """One finding per pose or LED stream with repeated timestamps (robot -> sorted t_ns)."""
    out = []
    for topic, streams in (("pose", poses), ("leds", leds)):
        for robot in sorted(streams):
            t = np.sort(np.asarray(streams[robot], np.int64))
            repeats = int((np.diff(t) == 0).sum())
            if repeats:
                out.append(
                    Finding(
                        kind=DUPLICATE_TIMESTAMP,
                        score=1.0,
                        explanation=(
                            f"{repeats} {topic} messages of {robot} repeat the timestamp of the "
                            f"message before (of {len(t)}); the index uses the first of each"
                        ),
                        subject=f"{topic} {robot}",
                        data={"repeats": repeats, "messages": len(t)},
                    )
                )
    return out


def image_problem(jpeg: bytes, camera: CameraIntrinsics | None) -> str | None:
    """Why a frame's JPEG is bad, or None when it decodes whole at the calibrated size."""
    data = np.frombuffer(jpeg, np.uint8)
    if len(data) < 4 or bytes(jpeg[:2]) != b"\xff\xd8":
        return "it is not JPEG data"
    # libjpeg fills a cut-off image with grey and only warns; a missing end marker tells.
    if _EOI not in bytes(jpeg[-32:]):
        return "it is cut off (no JPEG end marker)"
    try:
        image = cv2.imdecode(data, cv2.IMREAD_REDUCED_GRAYSCALE_4)
    except cv2.error:
        image = None
    if image is None:
        return "it does not decode"
    if camera is not None:
        expected = (-(-camera.height // 4), -(-camera.width // 4))
        if image.shape[:2] != expected:
            h, w = image.shape[0] * 4, image.shape[1] * 4
            return f"it is about {w}x{h} px, the calibration says {camera.width}x{camera.height}"
    return None


def image_findings(
    index: pd.DataFrame,
    read_jpeg: Callable[[int], bytes],
    cameras: Mapping[str, CameraIntrinsics],
    progress: Callable[[int], None] | None = None,
) -> list[Finding]:
    """Frames whose image is not a whole JPEG of the calibrated size (each frame read once)."""
    out: list[Finding] = []
    for _, group in index.groupby("frame", sort=True):
        first = group.iloc[0]
        camera = str(first["camera"])
        try:
            problem = image_problem(read_jpeg(int(first["row"])), cameras.get(camera))
        except (LedpretextError, OSError, IndexError, ValueError) as exc:
            problem = f"it cannot be read ({str(exc).splitlines()[0]})"
        if progress is not None:
            progress(len(group))
        if problem is None:
            continue
        for r in records(group):
            out.append(
                row_finding(
                    r,
                    BAD_IMAGE,
                    1.0,
                    f"{camera}'s frame {int(r['frame'])}: {problem}",
                    subject=f"image {camera}",
                )
            )
    return out
