"""Import the authors' HDF5 datasets (one file per split) into a recording.

The layout (docs/importing.md): `image`, `timestamp`, `robot_id`, per robot k `RM{k}_pose`,
`RM{k}_camera_pose`, `RM{k}_led_<name>`, per pair `RM{a}_proj_uvz_RM{b}` and `RM{a}_pose_rel_RM{b}`.
Their projections become the recording's stored labels, so the index's u, v, depth are theirs.
The file does not say what `RM{k}_camera_pose` means, so the importer also derives the
projections from the poses with our geometry and reports how far apart the two are.
"""

from __future__ import annotations

import math
import subprocess
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from ledpretext import geometry
from ledpretext.errors import SourceError, one_line
from ledpretext.fsio import atomic_output, check_output_folder, refuse_input_as_output
from ledpretext.robots import (
    PAPER_LEDS,
    ROBOMASTER_CAMERA,
    CameraIntrinsics,
    CameraMount,
    DescriptionError,
    RobotDescription,
    robomaster_s1,
)

CameraPoseConvention = Literal["auto", "optical", "body"]
TimeUnit = Literal["auto", "s", "ms", "us", "ns"]
_NS_PER = {"s": 1e9, "ms": 1e6, "us": 1e3, "ns": 1.0}

# Rotation from a body-style camera frame (x forward, y left, z up, as ROS camera_link) to the
# OpenCV optical frame (x right, y down, z forward): columns are the optical axes in body axes.
_BODY_TO_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
# Imported robots are RoboMaster S1s: their labels are projections of this point of the base frame.
_REFERENCE_POINT = robomaster_s1("RM").reference_point


@dataclass
class H5ImportConfig:
    """Options of `ledpretext import h5`; the defaults fit the authors' published files."""

    # LEDs to import, as RM{k}_led_<name>; the paper uses n = 4 (bl and br stay off).
    leds: tuple[str, ...] = PAPER_LEDS
    # What the axes of RM{k}_camera_pose are: "optical" (OpenCV: x right, y down, z forward),
    # "body" (x forward, y left, z up) or "auto": the one whose projections agree with the file's.
    camera_pose: CameraPoseConvention = "auto"
    # Unit of `timestamp`; "auto": float -> seconds, integers by magnitude (s, ms, us or ns).
    timestamp_unit: TimeUnit = "auto"
    # Camera intrinsics as a JSON file (fields of CameraIntrinsics); None: the reference
    # calibration of the paper's camera (REFERENCE_NOTES), scaled to the image size.
    intrinsics: Path | None = None
    jpeg_quality: int = 95  # the file holds raw RGB; frames are stored as JPEG at this quality
    limit: int = 0  # import only the first N samples in time order (0: all)
    batch: int = 256  # images read from the file at once
    progress: bool = True


@dataclass(frozen=True)
class MountFit:
    """The static camera mount fitted to a robot's per-sample base and camera poses."""

    mount: CameraMount
    translation_spread_mm: float  # 95th percentile distance of a sample's mount from the fit
    rotation_spread_deg: float  # 95th percentile angle of a sample's mount from the fit


@dataclass(frozen=True)
class PairAgreement:
    """Their projections of `peer` in `camera`'s frames against ours."""

    camera: str
    peer: str
    n_frames: int
    n_visible: int  # frames where their label is in the image
    visible_agreement: float  # share of frames where theirs and ours agree on visibility
    # Over frames visible in both: |their uv - our uv| [px] with our camera pose from the robot's
    # base pose and the fitted mount (what a recording's poses give) ...
    uv_median_px: float
    uv_p90_px: float
    du_mean_px: float  # mean of (our u - their u): a systematic offset shows here
    dv_mean_px: float
    # ... and with their camera pose as it is (tests the camera-pose convention alone).
    uv_direct_median_px: float
    # Bearing of the camera robot's base seen from the peer: their pose_rel against our poses.
    bearing_median_deg: float


@dataclass(frozen=True)
class H5ImportReport:
    source: Path
    out: Path
    n_samples: int
    skipped_duplicates: int  # samples whose camera already had a frame at the same time
    robots: tuple[str, ...]
    cameras: tuple[str, ...]
    camera_pose: str  # the convention used ("optical" or "body")
    mounts: dict[str, MountFit]
    pairs: tuple[PairAgreement, ...]
    notes: tuple[str, ...] = ()

    def format(self) -> str:
        lines = [
            f"imported {self.n_samples} samples of {self.source} into {self.out}",
            f"robots {', '.join(self.robots)} (cameras: {', '.join(self.cameras)}); "
            f"camera poses read as the {self.camera_pose} frame",
        ]
        if self.skipped_duplicates:
            lines.append(f"skipped {self.skipped_duplicates} samples with a repeated frame time")
        for rid, fit in sorted(self.mounts.items()):
            t = ", ".join(f"{x:.3f}" for x in fit.mount.translation)
            lines.append(
                f"mount {rid}: camera at ({t}) m in the base frame; per-sample spread "
                f"{fit.translation_spread_mm:.1f} mm, {fit.rotation_spread_deg:.2f} deg (p95)"
            )
        lines.append("their projections (kept as the labels) against ours from the poses:")
        for p in self.pairs:
            head = (
                f"  {p.camera} sees {p.peer}: {p.n_visible}/{p.n_frames} visible, visibility "
                f"agrees in {p.visible_agreement:.1%}; "
            )
            if math.isnan(p.uv_median_px):
                position = "no frame visible in both; "
            else:
                position = (
                    f"|duv| median {p.uv_median_px:.2f} px, p90 {p.uv_p90_px:.2f} px, "
                    f"mean du {p.du_mean_px:+.2f} dv {p.dv_mean_px:+.2f} px; "
                )
            direct = (
                "with their camera pose: none visible in both; "
                if math.isnan(p.uv_direct_median_px)
                else f"with their camera pose {p.uv_direct_median_px:.2f} px; "
            )
            bearing = (
                "no pose_rel"
                if math.isnan(p.bearing_median_deg)
                else f"bearing {p.bearing_median_deg:.2f} deg"
            )
            lines.append(head + position + direct + bearing)
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


@dataclass
class _Dataset:
    """The small arrays of one file, in time order; images stay in the file."""

    robots: list[str]
    order: np.ndarray  # file index of each sample, in time order
    t_ns: np.ndarray
    camera: np.ndarray  # robot id string per sample
    positions: dict[str, np.ndarray]  # (N, 3) base positions in the world
    quats: dict[str, np.ndarray]  # (N, 4) base orientations xyzw
    camera_poses: dict[str, np.ndarray]  # (N, 7) as stored: xyz + xyzw
    leds: dict[str, np.ndarray]  # (N, n) bool
    proj: dict[tuple[str, str], np.ndarray]  # (N, 3) their u, v, z
    pose_rel: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)  # (N, 3)
    image_shape: tuple[int, int] = (360, 640)  # (H, W)


def import_h5(source: Path, out: Path, config: H5ImportConfig | None = None) -> H5ImportReport:
    """Write the recording `out` from one HDF5 file of the authors' layout; report agreement.

    `out` appears only when the import succeeds (written through a temporary file); an `out`
    that is one of the inputs, or whose folder does not exist, is refused before reading.
    """
    import h5py

    config = config or H5ImportConfig()
    source, out = Path(source), Path(out)
    if not 1 <= config.jpeg_quality <= 100:
        raise SourceError(f"jpeg_quality must be 1..100, got {config.jpeg_quality}")
    if not source.is_file():
        what = "a folder" if source.is_dir() else "no such file"
        raise SourceError(f"{what}, not an HDF5 file of the authors' layout", source)
    inputs = [source, *([config.intrinsics] if config.intrinsics else [])]
    refuse_input_as_output(inputs, out, "out")
    check_output_folder(out, "out")
    check_metadata_returns(source)
    try:
        file = h5py.File(source, "r")
    except (OSError, ValueError) as exc:
        raise SourceError(f"not a readable HDF5 file ({one_line(exc)})", source) from None
    with file:
        try:
            data = _read_dataset(file, source, config)
        except _H5_ERRORS as exc:
            raise SourceError(f"damaged HDF5 content: {one_line(exc)}", source) from None
        cam = _intrinsics(config, data.image_shape, source)
        convention, T_cam = _camera_world_poses(data, cam, config.camera_pose, source)
        mounts = {rid: _fit_mount(data, rid, T_cam[rid]) for rid in data.robots}
        robots = [_description(rid, config.leds, mounts[rid].mount, source) for rid in data.robots]
        pairs = tuple(_agreement(data, robots, cam, T_cam))
        skipped = _write(file, data, robots, cam, out, config)
    notes = []
    if data.image_shape != (ROBOMASTER_CAMERA.height, ROBOMASTER_CAMERA.width):
        h, w = data.image_shape
        notes.append(f"images are {w}x{h}; the intrinsics were scaled to that size")
    return H5ImportReport(
        source=source,
        out=out,
        n_samples=len(data.t_ns) - skipped,
        skipped_duplicates=skipped,
        robots=tuple(data.robots),
        cameras=tuple(sorted(set(data.camera))),
        camera_pose=convention,
        mounts=mounts,
        pairs=pairs,
        notes=tuple(notes),
    )


# --- reading and checking the layout ---


# What h5py raises on a damaged file (bad B-tree, symbol table or heap): the HDF5 library's
# errors as OSError, RuntimeError, KeyError or ValueError, depending on where it noticed.
_H5_ERRORS = (OSError, RuntimeError, KeyError, ValueError, TypeError)


def _dataset(file: Any, key: str, source: Path) -> Any:
    """The dataset `key`, checked to be numeric with a sample axis (a group or a string array
    in its place is a malformed file, not a crash)."""
    import h5py

    item = file[key]
    if not isinstance(item, h5py.Dataset):
        raise SourceError(f"{key!r} is a {type(item).__name__}, not a dataset", source)
    if item.ndim < 1 or item.dtype.kind not in "biuf":
        raise SourceError(
            f"{key!r} must be a numeric array of samples, got shape {item.shape} of {item.dtype}",
            source,
        )
    return item


def _numbers(file: Any, key: str, source: Path) -> np.ndarray:
    """All of dataset `key` as an array (of its own dtype); h5py's read errors name the key."""
    dataset = _dataset(file, key, source)
    try:
        return np.asarray(dataset[()])
    except _H5_ERRORS as exc:  # a damaged or unreadable block
        raise SourceError(f"cannot read {key!r}: {one_line(exc)}", source) from None


def _read_dataset(file: Any, source: Path, config: H5ImportConfig) -> _Dataset:
    robots = _robot_ids(file, source)
    _check_keys(file, source, robots, config.leds)
    n = int(_dataset(file, "robot_id", source).shape[0])
    if n == 0:
        raise SourceError("the file holds no samples ('robot_id' is empty)", source)
    for key in ("image", "timestamp"):
        if _dataset(file, key, source).shape[0] != n:
            raise SourceError(
                f"{key!r} has {file[key].shape[0]} samples but 'robot_id' has {n}", source
            )
    if file["timestamp"].size != n:
        raise SourceError(
            f"'timestamp' must hold one time per sample, got shape {file['timestamp'].shape}",
            source,
        )
    image_shape = tuple(file["image"].shape[1:])
    if len(image_shape) != 3 or image_shape[2] != 3 or min(image_shape) < 1:
        raise SourceError(
            f"'image' must be (N, H, W, 3) RGB, got shape {file['image'].shape}", source
        )
    t_all = _times_ns(_numbers(file, "timestamp", source), config.timestamp_unit, source)
    order = np.argsort(t_all, kind="stable")
    if config.limit > 0:
        order = order[: config.limit]
    ids = _numbers(file, "robot_id", source).reshape(n, -1)
    if ids.shape[1] != 1:
        raise SourceError(f"'robot_id' must hold one id per sample, got shape {ids.shape}", source)
    camera = np.array([_robot_name(x, robots, source) for x in ids[:, 0]])

    def rows(key: str, width: int | None = None, finite: bool = False) -> np.ndarray:
        values = _numbers(file, key, source).astype(np.float64)
        values = values.reshape(n, -1) if len(values) == n else values
        if len(values) != n or (width is not None and values.shape[1] != width):
            want = f"({n}, {width})" if width else f"({n}, ...)"
            raise SourceError(f"{key!r} has shape {file[key].shape}, expected {want}", source)
        values = values[order]
        if finite and not np.all(np.isfinite(values)):
            bad = int(order[np.nonzero(~np.all(np.isfinite(values), axis=1))[0][0]])
            raise SourceError(f"{key!r} sample {bad} has a value that is not finite", source)
        return values

    positions, quats, camera_poses, leds = {}, {}, {}, {}
    for rid in robots:
        # a pose that is NaN or inf has no mount, projection or interpolation: refuse it here
        key = f"{rid}_pose"
        positions[rid], quats[rid] = _base_poses(rows(key, finite=True), key, source)
        camera_poses[rid] = rows(f"{rid}_camera_pose", 7, finite=True)
        leds[rid] = np.concatenate([rows(f"{rid}_led_{name}", 1) for name in config.leds], 1) > 0.5
    proj, pose_rel = {}, {}
    for a in robots:
        for b in robots:
            if a != b and f"{a}_proj_uvz_{b}" in file:
                proj[(a, b)] = rows(f"{a}_proj_uvz_{b}", 3)
            if a != b and f"{a}_pose_rel_{b}" in file:
                pose_rel[(a, b)] = rows(f"{a}_pose_rel_{b}", 3)
    return _Dataset(
        robots=robots,
        order=order,
        t_ns=t_all[order],
        camera=camera[order],
        positions=positions,
        quats=quats,
        camera_poses=camera_poses,
        leds=leds,
        proj=proj,
        pose_rel=pose_rel,
        image_shape=(int(image_shape[0]), int(image_shape[1])),
    )


# Reads every attribute and dataset header, not the data: what libhdf5 can loop on forever when
# the file's metadata is damaged (an attribute read never returns), so it runs in a child process.
_METADATA_WALK = """
import sys, h5py
def walk(name, obj):
    dict(obj.attrs)
    getattr(obj, "shape", None)
with h5py.File(sys.argv[1], "r") as f:
    dict(f.attrs)
    f.visititems(walk)
"""
METADATA_TIMEOUT_S = 60.0  # the walk takes well under a second on the authors' largest file


def check_metadata_returns(source: Path, timeout_s: float | None = None) -> None:
    """SourceError when libhdf5 does not finish reading `source`'s metadata within `timeout_s`.

    Any other failure of the walk is left to the import itself, whose messages name the key.
    """
    timeout_s = METADATA_TIMEOUT_S if timeout_s is None else timeout_s
    try:
        subprocess.run(
            [sys.executable, "-c", _METADATA_WALK, str(source)],
            capture_output=True,
            timeout=timeout_s,
            check=False,
        )
    except subprocess.TimeoutExpired:
        raise SourceError(
            f"damaged HDF5 metadata: reading its attributes did not finish in {timeout_s:.0f} s",
            source,
        ) from None


def _robot_ids(file: Any, source: Path) -> list[str]:
    if "RIDs" not in file.attrs:
        raise SourceError(
            "no root attribute 'RIDs' (the robot ids, e.g. RM2, RM6): not the authors' layout",
            source,
        )
    try:
        values = np.ravel(file.attrs["RIDs"])
        rids = [x.decode() if isinstance(x, bytes) else str(x) for x in values]
    except (OSError, TypeError, ValueError) as exc:  # an attribute type h5py cannot read
        raise SourceError(f"cannot read the attribute 'RIDs': {one_line(exc)}", source) from None
    bad = [r for r in rids if not (r.startswith("RM") and r[2:].isascii() and r[2:].isdigit())]
    if bad or len(set(rids)) < 2:
        raise SourceError(f"attribute 'RIDs' must list two or more ids RM<k>, got {rids}", source)
    return sorted(set(rids), key=lambda r: int(r[2:]))


def _check_keys(file: Any, source: Path, robots: Sequence[str], leds: Sequence[str]) -> None:
    """One error naming every dataset the layout needs and the file lacks."""
    required = ["image", "timestamp", "robot_id"]
    for rid in robots:
        required += [f"{rid}_pose", f"{rid}_camera_pose", *(f"{rid}_led_{n}" for n in leds)]
    camera_ids = set(np.unique(_numbers(file, "robot_id", source))) if "robot_id" in file else set()
    for a in robots:
        if int(a[2:]) in camera_ids:
            required += [f"{a}_proj_uvz_{b}" for b in robots if b != a]
    missing = [key for key in required if key not in file]
    if missing:
        have = sorted(file.keys())
        shown = ", ".join(have[:20]) + (f", ... ({len(have)} in all)" if len(have) > 20 else "")
        raise SourceError(
            f"missing dataset{'s' if len(missing) > 1 else ''} {', '.join(missing[:8])}"
            f"{' ...' if len(missing) > 8 else ''} (see docs/importing.md for the layout); "
            f"the file has: {shown or 'nothing'}",
            source,
        )


def _robot_name(value: Any, robots: Sequence[str], source: Path) -> str:
    if not np.isfinite(value) or value != int(value):
        raise SourceError(f"robot_id {value!r} is not an integer robot id", source)
    name = f"RM{int(value)}"
    if name not in robots:
        raise SourceError(f"robot_id {int(value)} is not one of RIDs {list(robots)}", source)
    return name


def _times_ns(values: np.ndarray, unit: TimeUnit, source: Path) -> np.ndarray:
    """Timestamps as int64 nanoseconds; "auto" reads floats as seconds, integers by magnitude."""
    values = values.reshape(-1)
    if not np.all(np.isfinite(values.astype(np.float64))):
        raise SourceError("'timestamp' has values that are not finite", source)
    if unit == "auto":
        if values.dtype.kind == "f":
            unit = "s"
        else:
            top = float(np.max(np.abs(values))) if len(values) else 0.0
            unit = "ns" if top > 1e17 else "us" if top > 1e14 else "ms" if top > 1e11 else "s"
    scaled = values.astype(np.float64) * _NS_PER[unit]
    if len(scaled) and scaled.min() < 0:
        raise SourceError("'timestamp' has negative times; a recording needs times >= 0", source)
    if len(scaled) and scaled.max() >= 2.0**63:  # past int64 nanoseconds: the cast would wrap
        raise SourceError(f"'timestamp' has times too large for {unit} ({values.max()})", source)
    if values.dtype.kind in "iu" and unit == "ns":
        return values.astype(np.int64)
    return np.round(scaled).astype(np.int64)


def _base_poses(values: np.ndarray, key: str, source: Path) -> tuple[np.ndarray, np.ndarray]:
    """RM{k}_pose as positions and quaternions: (x, y, theta), (x, y, z, theta) or xyz + xyzw."""
    n, width = values.shape
    if width == 3:
        xyz = np.column_stack([values[:, :2], np.zeros(n)])
        yaw = values[:, 2]
    elif width == 4:
        xyz, yaw = values[:, :3], values[:, 3]
    elif width == 7:
        return values[:, :3].copy(), _unit_quaternions(values[:, 3:], key, source)
    else:
        raise SourceError(
            f"{key!r} has {width} numbers per sample; expected x, y, theta (3), x, y, z, theta "
            "(4) or x, y, z + quaternion x, y, z, w (7)",
            source,
        )
    return xyz, Rotation.from_euler("z", yaw[:, None]).as_quat()


def _unit_quaternions(q: np.ndarray, key: str, source: Path) -> np.ndarray:
    norm = np.linalg.norm(q, axis=1)
    if not np.all(np.isfinite(q)) or np.any(np.abs(norm - 1) > 0.1):
        bad = int(np.nonzero(~np.isfinite(norm) | (np.abs(norm - 1) > 0.1))[0][0])
        raise SourceError(
            f"{key!r} sample {bad} has a quaternion of norm {norm[bad]:.3g} (x, y, z, w expected)",
            source,
        )
    return q / norm[:, None]


def _intrinsics(config: H5ImportConfig, shape: tuple[int, int], source: Path) -> CameraIntrinsics:
    h, w = shape
    if config.intrinsics is None:
        cam = ROBOMASTER_CAMERA
    else:
        import json

        from ledpretext.robots import intrinsics_from_dict

        try:
            cam = intrinsics_from_dict(json.loads(Path(config.intrinsics).read_text()))
        except (OSError, ValueError, DescriptionError) as exc:
            raise SourceError(f"cannot read intrinsics: {exc}", config.intrinsics) from None
    return cam if (cam.width, cam.height) == (w, h) else cam.scaled(w, h)


# --- geometry: camera poses, mounts, our projections ---


def _camera_matrices(stored: np.ndarray, convention: str, key: str, source: Path) -> np.ndarray:
    """T_world_camera (N,4,4) of the OpenCV optical frame, from xyz + xyzw in a convention."""
    T = geometry.pose_matrix(stored[:, :3], _unit_quaternions(stored[:, 3:], key, source))
    if convention == "body":
        T[:, :3, :3] = T[:, :3, :3] @ _BODY_TO_OPTICAL
    return T


def _camera_world_poses(
    data: _Dataset, cam: CameraIntrinsics, convention: CameraPoseConvention, source: Path
) -> tuple[str, dict[str, np.ndarray]]:
    """The convention to read camera poses in and the resulting optical-frame world poses."""
    candidates = ("optical", "body") if convention == "auto" else (convention,)
    best: tuple[float, str, dict[str, np.ndarray]] | None = None
    for name in candidates:
        T = {
            rid: _camera_matrices(data.camera_poses[rid], name, f"{rid}_camera_pose", source)
            for rid in data.robots
        }
        errors = []
        for (a, b), proj in data.proj.items():
            rows = data.camera == a
            u, v, _, visible = _project(T[a][rows], _base_matrices(data, b)[rows], cam)
            theirs = _their_visible(proj[rows], cam)
            both = visible & theirs
            errors.append(np.hypot(u[both] - proj[rows][both, 0], v[both] - proj[rows][both, 1]))
        joined = np.concatenate(errors) if errors else np.zeros(0)
        score = float(np.median(joined)) if len(joined) else math.inf
        if best is None or score < best[0]:
            best = (score, name, T)
    assert best is not None
    return best[1], best[2]


def _base_matrices(data: _Dataset, rid: str) -> np.ndarray:
    return geometry.pose_matrix(data.positions[rid], data.quats[rid])


def _project(
    T_world_camera: np.ndarray, T_world_peer: np.ndarray, cam: CameraIntrinsics
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Our label of a RoboMaster peer (its description's reference point) in a camera."""
    u, v, depth, trusted = geometry.project_robot(
        T_world_camera, T_world_peer, _REFERENCE_POINT, cam
    )
    return u, v, depth, geometry.robot_visible(u, v, trusted, cam)


def _their_visible(proj: np.ndarray, cam: CameraIntrinsics) -> np.ndarray:
    """The authors' rule: 0 < u < W, 0 < v < H, z > 0."""
    u, v, z = proj[:, 0], proj[:, 1], proj[:, 2]
    with np.errstate(invalid="ignore"):
        return (u > 0) & (u < cam.width) & (v > 0) & (v < cam.height) & (z > 0)


def _fit_mount(data: _Dataset, rid: str, T_world_camera: np.ndarray) -> MountFit:
    """The base -> camera transform that fits all samples best (median position, mean rotation).

    Our format has one static mount per camera; a turret that pans shows up as a spread.
    """
    T_base_camera = geometry.invert_pose(_base_matrices(data, rid)) @ T_world_camera
    translation = np.median(T_base_camera[:, :3, 3], axis=0)
    rotations = Rotation.from_matrix(T_base_camera[:, :3, :3])
    mean = rotations.mean()
    offsets = np.linalg.norm(T_base_camera[:, :3, 3] - translation, axis=1)
    angles = np.degrees((mean.inv() * rotations).magnitude())
    mount = CameraMount(
        translation=tuple(float(x) for x in translation),  # type: ignore[arg-type]
        rotation_xyzw=tuple(float(x) for x in mean.as_quat()),  # type: ignore[arg-type]
    )
    return MountFit(
        mount=mount,
        translation_spread_mm=float(np.percentile(offsets, 95) * 1000) if len(offsets) else 0.0,
        rotation_spread_deg=float(np.percentile(angles, 95)) if len(angles) else 0.0,
    )


def _description(
    rid: str, leds: Sequence[str], mount: CameraMount, source: Path
) -> RobotDescription:
    try:
        robot = robomaster_s1(rid, leds=tuple(leds))
    except DescriptionError as exc:
        raise SourceError(str(exc), source) from None
    return replace(robot, camera_mount=mount, extra={"imported_from": source.name})


def _agreement(
    data: _Dataset,
    robots: Sequence[RobotDescription],
    cam: CameraIntrinsics,
    T_cam_direct: dict[str, np.ndarray],
) -> Iterator[PairAgreement]:
    by_id = {r.robot_id: r for r in robots}
    for (a, b), proj in sorted(data.proj.items()):
        rows = data.camera == a
        if not rows.any():
            continue
        mount = by_id[a].camera_mount
        assert mount is not None
        T_peer = _base_matrices(data, b)[rows]
        T_chain = geometry.camera_poses(_base_matrices(data, a)[rows], mount)
        u, v, _, visible = _project(T_chain, T_peer, cam)
        ud, vd, _, visible_d = _project(T_cam_direct[a][rows], T_peer, cam)
        theirs = proj[rows]
        their_visible = _their_visible(theirs, cam)
        both, both_d = visible & their_visible, visible_d & their_visible
        err = np.hypot(u[both] - theirs[both, 0], v[both] - theirs[both, 1])
        err_d = np.hypot(ud[both_d] - theirs[both_d, 0], vd[both_d] - theirs[both_d, 1])
        yield PairAgreement(
            camera=a,
            peer=b,
            n_frames=int(rows.sum()),
            n_visible=int(their_visible.sum()),
            visible_agreement=float(np.mean(visible == their_visible)),
            uv_median_px=_stat(np.median, err),
            uv_p90_px=_stat(lambda x: np.percentile(x, 90), err),
            du_mean_px=_stat(np.mean, u[both] - theirs[both, 0]),
            dv_mean_px=_stat(np.mean, v[both] - theirs[both, 1]),
            uv_direct_median_px=_stat(np.median, err_d),
            bearing_median_deg=_bearing_disagreement(data, a, b, rows),
        )


def _bearing_disagreement(data: _Dataset, cam_id: str, peer: str, rows: np.ndarray) -> float:
    """Their RM{peer}_pose_rel_RM{cam} bearing against ours, both of the camera robot's base."""
    rel = data.pose_rel.get((peer, cam_id))
    if rel is None:
        return math.nan
    theirs = np.arctan2(rel[rows, 1], rel[rows, 0])
    in_peer = geometry.transform_points(
        geometry.invert_pose(_base_matrices(data, peer)[rows]), data.positions[cam_id][rows]
    )
    ours = np.arctan2(in_peer[:, 1], in_peer[:, 0])
    return _stat(np.median, np.degrees(geometry.angle_difference(ours, theirs)))


def _stat(fn: Any, values: np.ndarray) -> float:
    return float(fn(values)) if len(values) else math.nan


# --- writing ---


def _write(
    file: Any,
    data: _Dataset,
    robots: Sequence[RobotDescription],
    cam: CameraIntrinsics,
    out: Path,
    config: H5ImportConfig,
) -> int:
    """Write the recording in time order; returns the number of samples skipped as duplicates."""
    from ledpretext.recording import RecordingWriter

    cameras = {rid: cam for rid in sorted(set(data.camera))}
    last_pose = dict.fromkeys(data.robots, -1)
    last_leds: dict[str, tuple[bool, ...]] = {}
    seen_frames: set[tuple[str, int]] = set()
    skipped = 0
    metadata = {"source": "ledpretext.io.h5", "source_file": Path(str(file.filename)).name}
    bar = tqdm(total=len(data.t_ns), desc="import h5", unit="frame", disable=not config.progress)
    # a temporary file until the last frame: a failure leaves no recording that looks whole;
    # the bar closes on the way out, before the CLI prints the error as the last line
    with (
        bar,
        atomic_output(out, make_parents=False) as partial,
        RecordingWriter(partial, robots, cameras, metadata=metadata) as writer,
    ):
        for start, images in _image_batches(file, data.order, config.batch):
            for k, rgb in enumerate(images):
                i = start + k
                t, cam_id = int(data.t_ns[i]), str(data.camera[i])
                bar.update()
                if (cam_id, t) in seen_frames:
                    skipped += 1
                    continue
                seen_frames.add((cam_id, t))
                for rid in data.robots:
                    if t > last_pose[rid]:  # one pose per time: slerp needs increasing times
                        writer.write_pose(rid, t, data.positions[rid][i], data.quats[rid][i])
                        last_pose[rid] = t
                    state = tuple(bool(x) for x in data.leds[rid][i])
                    if last_leds.get(rid) != state:
                        writer.write_leds(rid, t, state)
                        last_leds[rid] = state
                writer.write_image(cam_id, t, _jpeg(rgb, config.jpeg_quality))
                for peer in data.robots:
                    if peer != cam_id:
                        u, v, z = data.proj[(cam_id, peer)][i]
                        writer.write_label(
                            cam_id, t, peer, u, v, z, source=f"h5:{cam_id}_proj_uvz_{peer}"
                        )
    return skipped


def _image_batches(
    file: Any, order: np.ndarray, batch: int
) -> Iterator[tuple[int, list[np.ndarray]]]:
    """Images in time order, read `batch` at a time (h5py reads increasing indices only)."""
    for start in range(0, len(order), max(1, batch)):
        yield start, _read_images(file, order[start : start + batch])


def _read_images(file: Any, wanted: np.ndarray) -> list[np.ndarray]:
    dataset = file["image"]
    try:
        if len(wanted) and np.all(np.diff(wanted) == 1):
            return list(dataset[int(wanted[0]) : int(wanted[-1]) + 1])
        sorted_idx = np.unique(wanted)
        block = dataset[sorted_idx.tolist()]
    except _H5_ERRORS as exc:
        # a damaged block of the source, not an output error of the recording being written
        raise SourceError(f"cannot read 'image': {one_line(exc)}", Path(file.filename)) from None
    position = {int(j): k for k, j in enumerate(sorted_idx)}
    return [block[position[int(j)]] for j in wanted]


def _jpeg(rgb: np.ndarray, quality: int) -> bytes:
    if rgb.dtype.kind == "f":  # 0..255 as floats; NaN or out of range would wrap in the cast
        rgb = np.clip(np.nan_to_num(rgb), 0, 255)
    image = np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8)[:, :, ::-1])
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise SourceError("an image could not be encoded as JPEG")
    return data.tobytes()
