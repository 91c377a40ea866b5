"""RecordingWriter: writes one recording as an indexed, chunked MCAP file (protobuf encoding).

The caller writes messages in time order; each call becomes one MCAP message whose log_time is the
capture/measurement time. Static data (robot descriptions, camera calibration, camera mounts) is
written by the writer itself; see docs/recording-format.md for the layout.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, IndexType, Writer

from ledpretext import __version__
from ledpretext.recording import schemas as s
from ledpretext.robots import CameraIntrinsics, RobotDescription

GENERATOR = f"ledpretext/{__version__}"
_COMPRESSION = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4}


class RecordingWriter:
    """Write robots' camera frames, motion-capture poses and LED states to one MCAP file.

    `robots` describe every robot in the recording (stored as metadata); `cameras` maps the id of
    each robot that carries a camera to its intrinsics (stored as a calibration message). With
    `tf=True` every pose is mirrored as a world -> base FrameTransform on /tf, so that 3D panels
    (Foxglove, Rerun) can place robots and cameras.
    """

    def __init__(
        self,
        path: str | Path,
        robots: Sequence[RobotDescription],
        cameras: Mapping[str, CameraIntrinsics],
        *,
        compression: Literal["none", "lz4"] = "none",
        chunk_size: int = 1 << 20,
        metadata: Mapping[str, str] | None = None,
        tf: bool = True,
    ) -> None:
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be 'none' or 'lz4', got {compression!r}")
        self._robots = _check_robots(robots)
        self._cameras = _check_cameras(cameras, self._robots)
        extra = dict(metadata or {})
        for key in s.RESERVED_RECORDING_KEYS:
            if key in extra:
                raise ValueError(f"metadata key {key!r} is reserved for the writer")
        for key, value in extra.items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise ValueError(f"metadata must map str to str, got {key!r}: {value!r}")

        self.path = Path(path)
        self._tf = tf
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._mcap = Writer(
            self._file,
            chunk_size=chunk_size,
            compression=_COMPRESSION[compression],
            index_types=IndexType.ALL,
            enable_crcs=True,
        )
        self._mcap.start(profile="", library=GENERATOR)
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self._started = False  # static messages go out just before the first data message
        self._closed = False

        self._mcap.add_metadata(
            s.RECORDING_METADATA,
            {"format_version": s.FORMAT_VERSION, "generator": GENERATOR, **extra},
        )
        for robot in self._robots.values():
            self._mcap.add_metadata(
                s.ROBOT_METADATA, {"robot_id": robot.robot_id, "description": robot.to_json()}
            )

    # --- data ---

    def write_image(self, robot_id: str, t_ns: int, jpeg: bytes) -> None:
        """One camera frame (JPEG bytes) captured at t_ns."""
        self._check_open(robot_id)
        if robot_id not in self._cameras:
            raise ValueError(
                f"robot {robot_id!r} has no camera intrinsics; cameras given: {sorted(self._cameras)}"
            )
        if not bytes(jpeg[:2]) == b"\xff\xd8":
            raise ValueError(f"image for robot {robot_id!r} at t={t_ns} is not JPEG data")
        t_ns = _check_time(t_ns)
        self._static(t_ns)
        msg = CompressedImage(
            timestamp=s.timestamp(t_ns),
            frame_id=s.camera_frame(robot_id),
            data=bytes(jpeg),
            format="jpeg",
        )
        self._write(s.robot_topic(robot_id, s.IMAGE), msg, t_ns)

    def write_pose(
        self,
        robot_id: str,
        t_ns: int,
        position: Sequence[float],
        quat_xyzw: Sequence[float],
    ) -> None:
        """Motion-capture pose of the robot's base in the world frame at t_ns."""
        self._check_open(robot_id)
        t_ns = _check_time(t_ns)
        x, y, z = _floats(position, 3, f"position of robot {robot_id!r}")
        qx, qy, qz, qw = _floats(quat_xyzw, 4, f"quaternion of robot {robot_id!r}")
        norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        if not 0.5 < norm < 2.0:
            raise ValueError(f"quaternion of robot {robot_id!r} at t={t_ns} has norm {norm:.3g}")
        self._static(t_ns)
        msg = PoseInFrame(timestamp=s.timestamp(t_ns), frame_id=s.WORLD_FRAME)
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = x, y, z
        o = msg.pose.orientation
        o.x, o.y, o.z, o.w = qx / norm, qy / norm, qz / norm, qw / norm
        self._write(s.robot_topic(robot_id, s.POSE), msg, t_ns)
        if self._tf:
            tf = FrameTransform(
                timestamp=s.timestamp(t_ns),
                parent_frame_id=s.WORLD_FRAME,
                child_frame_id=s.base_frame(robot_id),
            )
            tf.translation.CopyFrom(msg.pose.position)
            tf.rotation.CopyFrom(msg.pose.orientation)
            self._write(s.TF_TOPIC, tf, t_ns)

    def write_leds(self, robot_id: str, t_ns: int, states: Sequence[bool]) -> None:
        """The robot's LED states (in its description's LED order) from t_ns on."""
        self._check_open(robot_id)
        t_ns = _check_time(t_ns)
        robot = self._robots[robot_id]
        states = list(states)
        if len(states) != len(robot.leds):
            raise ValueError(
                f"robot {robot_id!r} has {len(robot.leds)} LEDs {list(robot.led_names)}, "
                f"got {len(states)} states"
            )
        self._static(t_ns)
        msg = s.LedState(
            robot_id=robot_id,
            names=list(robot.led_names),
            on=[bool(x) for x in states],
            timestamp=s.timestamp(t_ns),
        )
        self._write(s.robot_topic(robot_id, s.LEDS), msg, t_ns)

    def write_label(
        self,
        camera_id: str,
        t_ns: int,
        peer_id: str,
        u: float,
        v: float,
        depth: float,
        source: str = "",
    ) -> None:
        """A stored image position of `peer_id` in the frame camera `camera_id` took at t_ns.

        The index uses it instead of the position it derives from the poses (for imported data
        whose own labels are the ground truth); `source` says where it came from. u, v may be NaN
        (the peer is not projectable, e.g. behind the camera).
        """
        self._check_open(camera_id)
        self._check_open(peer_id)
        if camera_id not in self._cameras:
            raise ValueError(f"robot {camera_id!r} has no camera; a label needs a camera robot")
        if peer_id == camera_id:
            raise ValueError(f"robot {camera_id!r} cannot be its own peer")
        t_ns = _check_time(t_ns)
        self._static(t_ns)
        msg = s.PeerLabel(
            peer_id=peer_id,
            u=float(u),
            v=float(v),
            depth=float(depth),
            timestamp=s.timestamp(t_ns),
            source=source,
        )
        self._write(s.robot_topic(camera_id, s.LABELS), msg, t_ns)

    # --- life cycle ---

    def close(self) -> None:
        """Finish the file (summary, indexes, footer). Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        try:
            self._mcap.finish()
        finally:
            self._file.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()  # even on an exception: what was written stays readable

    # --- helpers ---

    def _check_open(self, robot_id: str) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: the writer is closed")
        if robot_id not in self._robots:
            raise ValueError(
                f"unknown robot id {robot_id!r}; robots described: {sorted(self._robots)}"
            )

    def _static(self, t_ns: int) -> None:
        """Camera mounts and calibrations, stamped with the first data message's time."""
        if self._started:
            return
        self._started = True
        for robot_id, cam in self._cameras.items():
            mount = self._robots[robot_id].camera_mount
            assert mount is not None  # checked in __init__
            tf = FrameTransform(
                timestamp=s.timestamp(t_ns),
                parent_frame_id=s.base_frame(robot_id),
                child_frame_id=s.camera_frame(robot_id),
            )
            tf.translation.x, tf.translation.y, tf.translation.z = mount.translation
            r = tf.rotation
            r.x, r.y, r.z, r.w = mount.rotation_xyzw
            self._write(s.STATIC_TF_TOPIC, tf, t_ns)
            self._write(
                s.robot_topic(robot_id, s.CALIBRATION),
                s.calibration_message(robot_id, cam, t_ns),
                t_ns,
            )

    def _write(self, topic: str, msg: Any, t_ns: int) -> None:
        channel_id = self._channel_ids.get(topic)
        if channel_id is None:
            name = type(msg).DESCRIPTOR.full_name
            schema_id = self._schema_ids.get(name)
            if schema_id is None:
                schema_id = self._mcap.register_schema(
                    name=name,
                    encoding=SchemaEncoding.Protobuf,
                    data=s.file_descriptor_set(type(msg)),
                )
                self._schema_ids[name] = schema_id
            channel_id = self._mcap.register_channel(
                topic=topic, message_encoding=MessageEncoding.Protobuf, schema_id=schema_id
            )
            self._channel_ids[topic] = channel_id
        sequence = self._sequence.get(channel_id, 0)
        self._sequence[channel_id] = sequence + 1
        self._mcap.add_message(
            channel_id=channel_id,
            log_time=t_ns,
            publish_time=t_ns,
            data=msg.SerializeToString(),
            sequence=sequence,
        )


def _check_robots(robots: Sequence[RobotDescription]) -> dict[str, RobotDescription]:
    out: dict[str, RobotDescription] = {}
    for robot in robots:
        if not isinstance(robot, RobotDescription):
            raise ValueError(f"robots must be RobotDescription objects, got {type(robot).__name__}")
        if "/" in robot.robot_id or robot.robot_id.strip() != robot.robot_id:
            raise ValueError(
                f"robot id {robot.robot_id!r} must not contain '/' or blanks at the ends"
            )
        if robot.robot_id in out:
            raise ValueError(f"robot id {robot.robot_id!r} is described twice")
        out[robot.robot_id] = robot
    if not out:
        raise ValueError("a recording needs at least one robot description")
    return out


def _check_cameras(
    cameras: Mapping[str, CameraIntrinsics], robots: Mapping[str, RobotDescription]
) -> dict[str, CameraIntrinsics]:
    for robot_id, cam in cameras.items():
        if robot_id not in robots:
            raise ValueError(
                f"camera intrinsics for unknown robot id {robot_id!r}; robots: {sorted(robots)}"
            )
        if robots[robot_id].camera_mount is None:
            raise ValueError(f"robot {robot_id!r} has camera intrinsics but no camera_mount")
        if not isinstance(cam, CameraIntrinsics):
            raise ValueError(f"intrinsics of robot {robot_id!r} must be a CameraIntrinsics")
    return dict(cameras)


def _check_time(t_ns: int) -> int:
    t = int(t_ns)
    if t != t_ns or not 0 <= t < 1 << 63:
        raise ValueError(f"time must be a non-negative integer of nanoseconds, got {t_ns!r}")
    return t


def _floats(values: Sequence[float], n: int, what: str) -> tuple[float, ...]:
    out = tuple(float(v) for v in values)
    if len(out) != n:
        raise ValueError(f"{what} must have {n} numbers, got {len(out)}")
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"{what} has a non-finite value: {out}")
    return out
