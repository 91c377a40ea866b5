"""Motion-capture audits: dropouts, physically impossible jumps, and poses held at the span's ends
(pure: the index and the raw pose streams in, findings out).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from ledpretext.audit.findings import (
    MOCAP_GAP,
    MOCAP_HELD,
    MOCAP_JUMP,
    Finding,
    records,
    row_finding,
)

Poses = Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]]  # robot -> (t, pos, quat_xyzw)


@dataclass(frozen=True)
class MocapOptions:
    # Bounds of a RoboMaster S1 with margin (3.5 m/s forward, 600 deg/s chassis rotation).
    max_speed_m_s: float = 4.0
    max_yaw_rate_deg_s: float = 720.0


@dataclass(frozen=True)
class Span:
    """A stretch of one robot's mocap stream between two samples."""

    robot: str
    start_ns: int  # the sample before
    end_ns: int  # the sample after


def gaps(t_ns: np.ndarray, longer_than_s: float) -> list[tuple[int, int]]:
    """(start, end) of the intervals between consecutive samples longer than `longer_than_s`."""
    t = np.sort(np.asarray(t_ns, np.int64))
    dt = np.diff(t)
    at = np.flatnonzero(dt > longer_than_s * 1e9)
    return [(int(t[k]), int(t[k + 1])) for k in at]


def jumps(
    t_ns: np.ndarray, positions: np.ndarray, quats_xyzw: np.ndarray, options: MocapOptions
) -> list[tuple[int, int, float, float]]:
    """(start, end, speed [m/s], yaw rate [deg/s]) of consecutive samples beyond the bounds."""
    order = np.argsort(t_ns, kind="stable")
    t, pos, quat = t_ns[order], positions[order], quats_xyzw[order]
    dt = np.diff(t).astype(np.float64) * 1e-9
    ok = dt > 0  # duplicated timestamps are the data audit's
    if len(t) < 2 or not ok.any():
        return []
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=1) / np.where(ok, dt, 1.0)
    rotations = Rotation.from_quat(quat)
    angle = (rotations[:-1].inv() * rotations[1:]).magnitude()
    rate = np.degrees(angle) / np.where(ok, dt, 1.0)
    bad = ok & ((speed > options.max_speed_m_s) | (rate > options.max_yaw_rate_deg_s))
    return [
        (int(t[k]), int(t[k + 1]), float(speed[k]), float(rate[k])) for k in np.flatnonzero(bad)
    ]


def _rows_of(index: pd.DataFrame, robot: str) -> pd.DataFrame:
    return index[(index["camera"] == robot) | (index["peer"] == robot)]


def mocap_findings(
    index: pd.DataFrame,
    poses: Poses,
    frame_period_s: float,
    options: MocapOptions = MocapOptions(),
) -> list[Finding]:
    """Gaps longer than a frame period, jumps beyond the bounds, frames with a held pose."""
    if not len(index):
        return []
    t0 = int(index["t_ns"].min())
    out: list[Finding] = []
    period = frame_period_s if math.isfinite(frame_period_s) else 0.0
    for robot in sorted(poses):
        t, pos, quat = poses[robot]
        rows = _rows_of(index, robot)
        times = rows["t_ns"].to_numpy(np.int64)
        for start, end in gaps(t, period):
            gap = (end - start) * 1e-9
            inside = rows[(times > start) & (times < end)]
            for r in records(inside):
                out.append(
                    row_finding(
                        r,
                        MOCAP_GAP,
                        1.0 - period / gap,
                        f"{robot}'s motion capture has no sample for {gap:.2f} s "
                        f"({(start - t0) / 1e9:.2f} .. {(end - t0) / 1e9:.2f} s): this frame's "
                        "pose is interpolated across the gap",
                        subject=robot,
                        gap_s=gap,
                        start_ns=start,
                        end_ns=end,
                    )
                )
        half = int(period * 0.5e9)
        for start, end, speed, rate in jumps(t, pos, quat, options):
            ratio = max(speed / options.max_speed_m_s, rate / options.max_yaw_rate_deg_s)
            near = rows[(times >= start - half) & (times <= end + half)]
            for r in records(near):
                out.append(
                    row_finding(
                        r,
                        MOCAP_JUMP,
                        1.0 - 1.0 / ratio,
                        f"{robot}'s motion capture jumps at {(start - t0) / 1e9:.2f} s: "
                        f"{speed:.1f} m/s and {rate:.0f} deg/s between two samples "
                        f"{(end - start) / 1e6:.0f} ms apart (bounds {options.max_speed_m_s:g} m/s,"
                        f" {options.max_yaw_rate_deg_s:g} deg/s)",
                        subject=robot,
                        speed_m_s=speed,
                        yaw_rate_deg_s=rate,
                        start_ns=start,
                        end_ns=end,
                    )
                )
        out += _held(index, robot, t, period, t0)
    return out


def _held(index: pd.DataFrame, robot: str, t: np.ndarray, period: float, t0: int) -> list[Finding]:
    out = []
    first, last = int(np.min(t)), int(np.max(t))
    for role, column in (("camera", "cam_pose_held"), ("peer", "peer_pose_held")):
        held = index[(index[role] == robot) & index[column].to_numpy(bool)]
        for r in records(held):
            t_row = int(r["t_ns"])
            before = t_row < first
            distance = max(0.0, (first - t_row if before else t_row - last) * 1e-9)
            out.append(
                row_finding(
                    r,
                    MOCAP_HELD,
                    1.0 - math.exp(-distance / period) if period > 0 else 1.0,
                    f"the frame ({(t_row - t0) / 1e9:.2f} s) is {distance:.2f} s "
                    f"{'before the first' if before else 'after the last'} mocap sample of "
                    f"{robot}: its pose is that sample, held",
                    subject=robot,
                    distance_s=distance,
                )
            )
    return out
