"""The frame index: one row per (camera frame, peer robot) with poses, LED states and labels.

`build_index` is pure (arrays in, DataFrame out) and vectorized over frames; the cache helpers
keep the index beside the recording as `<file>.index.parquet`, keyed on the recording's size,
mtime and INDEX_VERSION. Column meanings are in docs/recording-format.md.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from ledpretext import geometry
from ledpretext.robots import CameraIntrinsics, RobotDescription

# Bump when columns or their derivation change: cached indexes of older versions are rebuilt.
INDEX_VERSION = 2
CACHE_SUFFIX = ".index.parquet"
_CACHE_KEY = b"ledpretext.index"

POSE_FIELDS = ("x", "y", "z", "qx", "qy", "qz", "qw")


@dataclass(frozen=True)
class FrameTable:
    """Where one camera's frames are in the file; arrays of equal length, sorted by time."""

    t_ns: np.ndarray  # int64 capture times
    jpeg_offset: np.ndarray  # int64 absolute file offset of the JPEG bytes, -1 if compressed
    jpeg_length: np.ndarray  # int64
    chunk_offset: np.ndarray  # int64 absolute offset of the enclosing chunk record, -1 if none
    chunk_jpeg_offset: np.ndarray  # int64 offset of the JPEG bytes in the decompressed chunk


@dataclass(frozen=True)
class PoseTrack:
    t_ns: np.ndarray  # (M,) int64, sorted
    positions: np.ndarray  # (M, 3) float64 [m], world frame
    quats_xyzw: np.ndarray  # (M, 4) float64


@dataclass(frozen=True)
class LedTrack:
    t_ns: np.ndarray  # (K,) int64, sorted
    states: np.ndarray  # (K, n) bool, in the robot description's LED order


@dataclass(frozen=True)
class LabelTable:
    """Stored image positions of one peer in one camera's frames (an importer's ground truth)."""

    t_ns: np.ndarray  # (L,) int64 frame times, sorted
    u: np.ndarray  # (L,) float64 [px]
    v: np.ndarray  # (L,) float64 [px]
    depth: np.ndarray  # (L,) float64 [m]


def index_columns(led_names: tuple[str, ...]) -> list[str]:
    """The index's columns, in order."""
    return [
        "row",
        "t_ns",
        "frame",
        "camera",
        "peer",
        "jpeg_offset",
        "jpeg_length",
        "chunk_offset",
        "chunk_jpeg_offset",
        *(f"cam_{f}" for f in POSE_FIELDS),
        *(f"peer_{f}" for f in POSE_FIELDS),
        "cam_pose_gap_s",
        "peer_pose_gap_s",
        "cam_pose_held",
        "peer_pose_held",
        *(f"led_{name}" for name in led_names),
        "led_age_s",
        "u",
        "v",
        "depth",
        "psi",
        "visible",
        *(f"facing_{name}" for name in led_names),
        "stored_label",
    ]


def build_index(
    robots: Mapping[str, RobotDescription],
    cameras: Mapping[str, CameraIntrinsics],
    frames: Mapping[str, FrameTable],
    poses: Mapping[str, PoseTrack],
    leds: Mapping[str, LedTrack],
    led_names: tuple[str, ...],
    labels: Mapping[tuple[str, str], LabelTable] | None = None,
) -> pd.DataFrame:
    """One row per (frame of camera robot c, robot p != c), rows sorted by (t_ns, camera, peer).

    Every camera in `frames` needs intrinsics, a camera mount and poses; every peer needs poses.
    `labels[(camera, peer)]` are stored image positions: a frame with one at its exact time takes
    u, v, depth from it (and visible, facing follow from them) instead of from the poses.
    """
    labels = labels or {}
    camera_ids = sorted(rid for rid in frames if len(frames[rid].t_ns))
    frame_numbers = _frame_numbers(camera_ids, frames)
    blocks = []
    for cam_id in camera_ids:
        table, cam, robot = frames[cam_id], cameras[cam_id], robots[cam_id]
        assert robot.camera_mount is not None
        t = table.t_ns
        cam_pos, cam_quat, cam_gap, cam_held = _pose_at(poses[cam_id], t)
        T_world_camera = geometry.camera_poses(
            geometry.pose_matrix(cam_pos, cam_quat), robot.camera_mount
        )
        for peer_id in sorted(robots):
            if peer_id == cam_id:
                continue
            peer = robots[peer_id]
            peer_pos, peer_quat, peer_gap, peer_held = _pose_at(poses[peer_id], t)
            T_world_peer = geometry.pose_matrix(peer_pos, peer_quat)
            u, v, depth, trusted = geometry.project_robot(
                T_world_camera, T_world_peer, peer.reference_point, cam
            )
            psi = geometry.viewing_heading(T_world_peer, T_world_camera)
            visible = geometry.robot_visible(u, v, trusted, cam)
            stored = np.zeros(len(t), dtype=bool)
            if (cam_id, peer_id) in labels:
                u, v, depth, visible, stored = _stored_labels(
                    labels[(cam_id, peer_id)], t, u, v, depth, visible, cam
                )
            facing = geometry.leds_facing_camera(psi, peer.leds) & visible[:, None]
            led_state, led_age = _led_state_at(leds.get(peer_id), t, len(peer.leds))

            block: dict[str, Any] = {
                "t_ns": t,
                "frame": frame_numbers[cam_id],
                "camera": np.full(len(t), cam_id, dtype=object),
                "peer": np.full(len(t), peer_id, dtype=object),
                "jpeg_offset": table.jpeg_offset,
                "jpeg_length": table.jpeg_length,
                "chunk_offset": table.chunk_offset,
                "chunk_jpeg_offset": table.chunk_jpeg_offset,
            }
            for prefix, pos, quat in (("cam", cam_pos, cam_quat), ("peer", peer_pos, peer_quat)):
                for k, name in enumerate(POSE_FIELDS):
                    block[f"{prefix}_{name}"] = pos[:, k] if k < 3 else quat[:, k - 3]
            block.update(
                cam_pose_gap_s=cam_gap,
                peer_pose_gap_s=peer_gap,
                cam_pose_held=cam_held,
                peer_pose_held=peer_held,
            )
            for k, name in enumerate(led_names):
                block[f"led_{name}"] = led_state[:, k]
            block.update(led_age_s=led_age, u=u, v=v, depth=depth, psi=psi, visible=visible)
            for k, name in enumerate(led_names):
                block[f"facing_{name}"] = facing[:, k]
            block["stored_label"] = stored
            blocks.append(block)

    columns = index_columns(led_names)
    if not blocks:
        return _empty_index(columns)
    merged = {key: np.concatenate([b[key] for b in blocks]) for key in blocks[0]}
    camera_rank = {c: i for i, c in enumerate(sorted(robots))}
    order = np.lexsort(
        (
            np.array([camera_rank[p] for p in merged["peer"]]),
            np.array([camera_rank[c] for c in merged["camera"]]),
            merged["t_ns"],
        )
    )
    merged = {key: value[order] for key, value in merged.items()}
    merged["row"] = np.arange(len(order), dtype=np.int64)
    df = pd.DataFrame({key: merged[key] for key in columns})
    return _with_dtypes(df, led_names)


def _stored_labels(
    table: LabelTable,
    t: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    depth: np.ndarray,
    visible: np.ndarray,
    cam: CameraIntrinsics,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """u, v, depth, visible with the stored labels put in at frames that have one (same time)."""
    k = np.clip(np.searchsorted(table.t_ns, t), 0, max(len(table.t_ns) - 1, 0))
    stored = (table.t_ns[k] == t) if len(table.t_ns) else np.zeros(len(t), dtype=bool)
    u, v, depth = (
        np.where(stored, a[k], b) for a, b in ((table.u, u), (table.v, v), (table.depth, depth))
    )
    with np.errstate(invalid="ignore"):
        # The stored label's own rule: in front of the camera and inside the image.
        inside = (depth > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    return u, v, depth, np.where(stored, inside, visible), stored


def _frame_numbers(
    camera_ids: list[str], frames: Mapping[str, FrameTable]
) -> dict[str, np.ndarray]:
    """Frame number of every image over all cameras, in (time, camera) order."""
    if not camera_ids:
        return {}
    t = np.concatenate([frames[c].t_ns for c in camera_ids])
    cam = np.concatenate([np.full(len(frames[c].t_ns), i) for i, c in enumerate(camera_ids)])
    order = np.lexsort((cam, t))
    numbers = np.empty(len(t), dtype=np.int64)
    numbers[order] = np.arange(len(t))
    out, start = {}, 0
    for c in camera_ids:
        n = len(frames[c].t_ns)
        out[c] = numbers[start : start + n]
        start += n
    return out


def _pose_at(
    track: PoseTrack, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """geometry.interpolate_poses, fed only the samples that bracket a query (same poses)."""
    ts = track.t_ns
    unique = np.concatenate([[True], np.diff(ts) > 0])  # as interpolate_poses: first of equal times
    ts, positions, quats = ts[unique], track.positions[unique], track.quats_xyzw[unique]
    right = np.searchsorted(ts, t)
    near = np.unique(np.clip(np.concatenate([right - 1, right]), 0, len(ts) - 1))
    pos, quat, gap, held = geometry.interpolate_poses(t, ts[near], positions[near], quats[near])
    return pos, canonical_quaternions(quat), gap, held


def canonical_quaternions(quat_xyzw: np.ndarray) -> np.ndarray:
    """q and -q are one rotation: the index stores the one with qw >= 0."""
    return np.where(quat_xyzw[:, 3:4] < 0, -quat_xyzw, quat_xyzw)


def _led_state_at(track: LedTrack | None, t: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """State of each LED at t: the last message at or before t (-1 before the first)."""
    if track is None or len(track.t_ns) == 0:
        return np.full((len(t), n), -1, dtype=np.int8), np.full(len(t), np.nan)
    last = np.searchsorted(track.t_ns, t, side="right") - 1
    known = last >= 0
    state = np.where(known[:, None], track.states[np.maximum(last, 0)], -1).astype(np.int8)
    age = np.where(known, (t - track.t_ns[np.maximum(last, 0)]).astype(np.float64) * 1e-9, np.nan)
    return state, age


def _with_dtypes(df: pd.DataFrame, led_names: tuple[str, ...]) -> pd.DataFrame:
    ints = [
        "row",
        "t_ns",
        "frame",
        "jpeg_offset",
        "jpeg_length",
        "chunk_offset",
        "chunk_jpeg_offset",
    ]
    bools = [
        "cam_pose_held",
        "peer_pose_held",
        "visible",
        *(f"facing_{n}" for n in led_names),
        "stored_label",
    ]
    dtypes: dict[str, Any] = {c: np.int64 for c in ints}
    dtypes.update({c: bool for c in bools})
    dtypes.update({f"led_{n}": np.int8 for n in led_names})
    dtypes.update({"camera": str, "peer": str})
    floats = [c for c in df.columns if c not in dtypes]
    dtypes.update({c: np.float64 for c in floats})
    return df.astype(dtypes)


def _empty_index(columns: list[str]) -> pd.DataFrame:
    names = tuple(c[4:] for c in columns if c.startswith("led_") and c != "led_age_s")
    return _with_dtypes(pd.DataFrame({c: np.zeros(0) for c in columns}), names)


# --- the cache beside the recording ---


def cache_path(recording: Path) -> Path:
    return recording.with_name(recording.name + CACHE_SUFFIX)


def cache_key(recording: Path) -> dict[str, int]:
    st = os.stat(recording)
    return {"version": INDEX_VERSION, "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def load_cached(recording: Path) -> tuple[pd.DataFrame, dict[str, Any]] | None:
    """(index, stored info) when a cache for this exact file version exists, else None."""
    path = cache_path(recording)
    try:
        schema = pq.read_schema(path)
        meta = json.loads((schema.metadata or {})[_CACHE_KEY])
        if meta.get("key") != cache_key(recording):
            return None
        df = pq.read_table(path).to_pandas()
    except (OSError, KeyError, ValueError, pa.ArrowException):
        return None  # missing, stale or unreadable: rebuild
    return df, meta["info"]


def save_cached(recording: Path, df: pd.DataFrame, info: Mapping[str, Any]) -> bool:
    """Write the cache atomically beside the recording; False where the folder is read-only."""
    folder = recording.parent
    if not _writable(folder):
        return False
    meta = json.dumps({"key": cache_key(recording), "info": dict(info)})
    table = pa.Table.from_pandas(df, preserve_index=False)
    table = table.replace_schema_metadata({**(table.schema.metadata or {}), _CACHE_KEY: meta})
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{recording.name}.", suffix=".tmp", dir=folder)
        os.close(fd)
        pq.write_table(table, tmp)
        os.replace(tmp, cache_path(recording))
        return True
    except OSError:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
        return False


def _writable(folder: Path) -> bool:
    # Root passes os.access everywhere; a folder without any write bit counts as read-only too.
    try:
        mode = os.stat(folder).st_mode
    except OSError:
        return False
    return bool(mode & 0o222) and os.access(folder, os.W_OK)
