"""The recording format's vocabulary: topic names, metadata names and protobuf schemas.

Everything a writer and a reader must agree on lives here (docs/recording-format.md explains it).
Foxglove's protobuf schemas come from `foxglove-schemas-protobuf`; the one message of our own,
`ledpretext.LedState`, is built from a FileDescriptorProto in code, so no protoc step is needed.
"""

from __future__ import annotations

import math
import re
from typing import Any

from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2
from google.protobuf.descriptor import FileDescriptor
from google.protobuf.message import Message

from ledpretext.robots import CameraIntrinsics

# Version of the layout described in docs/recording-format.md. A reader refuses a newer major.
FORMAT_VERSION = "1.0"
FORMAT_MAJOR = 1

# MCAP metadata record names.
ROBOT_METADATA = "ledpretext.robot"  # keys: robot_id, description (RobotDescription.to_json())
RECORDING_METADATA = "ledpretext.recording"  # keys: format_version, generator, caller's keys
RESERVED_RECORDING_KEYS = ("format_version", "generator")

WORLD_FRAME = "world"  # frame_id of motion-capture poses
STATIC_TF_TOPIC = "/tf_static"  # base -> camera mounts
TF_TOPIC = "/tf"  # world -> base, mirrored from the poses for 3D panels

# Per-robot topics; `{rid}` is the robot id (no slashes).
IMAGE = "camera/image"
CALIBRATION = "camera/calibration"
POSE = "pose"
LEDS = "leds"
# Optional: image positions of peers measured or computed elsewhere (an importer's ground truth);
# on the camera robot's topic, one message per (frame, peer). The index prefers them to its own.
LABELS = "camera/labels"
ROBOT_TOPIC_KINDS = (IMAGE, CALIBRATION, POSE, LEDS, LABELS)
_ROBOT_TOPIC = re.compile(
    r"^/(?P<rid>[^/]+)/(?P<kind>camera/image|camera/calibration|camera/labels|pose|leds)$"
)

SUPPORTED_IMAGE_FORMATS = ("jpeg", "jpg", "png", "webp")
SUPPORTED_DISTORTION_MODELS = ("plumb_bob", "rational_polynomial", "")


def robot_topic(robot_id: str, kind: str) -> str:
    """`/{robot_id}/{kind}`, e.g. robot_topic("RM2", IMAGE) == "/RM2/camera/image"."""
    return f"/{robot_id}/{kind}"


def parse_robot_topic(topic: str) -> tuple[str, str] | None:
    """(robot_id, kind) for one of our per-robot topics, None for any other topic."""
    match = _ROBOT_TOPIC.match(topic)
    return None if match is None else (match["rid"], match["kind"])


def base_frame(robot_id: str) -> str:
    return f"{robot_id}/base"


def camera_frame(robot_id: str) -> str:
    return f"{robot_id}/camera"


# --- ledpretext.LedState and ledpretext.PeerLabel, built without protoc ---


def _led_state_file() -> descriptor_pb2.FileDescriptorProto:
    proto = descriptor_pb2.FileDescriptorProto(
        name="ledpretext/LedState.proto",
        package="ledpretext",
        syntax="proto3",
        dependency=["google/protobuf/timestamp.proto"],
    )
    message = proto.message_type.add(name="LedState")
    field = descriptor_pb2.FieldDescriptorProto
    message.field.add(name="robot_id", number=1, type=field.TYPE_STRING, label=field.LABEL_OPTIONAL)
    message.field.add(name="names", number=2, type=field.TYPE_STRING, label=field.LABEL_REPEATED)
    message.field.add(name="on", number=3, type=field.TYPE_BOOL, label=field.LABEL_REPEATED)
    message.field.add(
        name="timestamp",
        number=4,
        type=field.TYPE_MESSAGE,
        type_name=".google.protobuf.Timestamp",
        label=field.LABEL_OPTIONAL,
    )
    return proto


def _peer_label_file() -> descriptor_pb2.FileDescriptorProto:
    proto = descriptor_pb2.FileDescriptorProto(
        name="ledpretext/PeerLabel.proto",
        package="ledpretext",
        syntax="proto3",
        dependency=["google/protobuf/timestamp.proto"],
    )
    message = proto.message_type.add(name="PeerLabel")
    field = descriptor_pb2.FieldDescriptorProto
    message.field.add(name="peer_id", number=1, type=field.TYPE_STRING, label=field.LABEL_OPTIONAL)
    for number, name in enumerate(("u", "v", "depth"), start=2):
        message.field.add(
            name=name, number=number, type=field.TYPE_DOUBLE, label=field.LABEL_OPTIONAL
        )
    message.field.add(
        name="timestamp",
        number=5,
        type=field.TYPE_MESSAGE,
        type_name=".google.protobuf.Timestamp",
        label=field.LABEL_OPTIONAL,
    )
    message.field.add(name="source", number=6, type=field.TYPE_STRING, label=field.LABEL_OPTIONAL)
    return proto


def _register(full_name: str, build: Any) -> type[Message]:
    """The message class of one of our own schemas, added to the default pool once."""
    pool = descriptor_pool.Default()
    # Importing timestamp_pb2 puts google/protobuf/timestamp.proto into the default pool.
    assert timestamp_pb2.Timestamp.DESCRIPTOR.file.name == "google/protobuf/timestamp.proto"
    try:
        descriptor = pool.FindMessageTypeByName(full_name)
    except KeyError:
        pool.Add(build())
        descriptor = pool.FindMessageTypeByName(full_name)
    return message_factory.GetMessageClass(descriptor)


LedState: Any = _register("ledpretext.LedState", _led_state_file)
PeerLabel: Any = _register("ledpretext.PeerLabel", _peer_label_file)

SCHEMA_NAMES = {
    IMAGE: "foxglove.CompressedImage",
    CALIBRATION: "foxglove.CameraCalibration",
    POSE: "foxglove.PoseInFrame",
    LEDS: "ledpretext.LedState",
    LABELS: "ledpretext.PeerLabel",
}
MESSAGE_CLASSES: dict[str, Any] = {
    "foxglove.CompressedImage": CompressedImage,
    "foxglove.CameraCalibration": CameraCalibration,
    "foxglove.PoseInFrame": PoseInFrame,
    "foxglove.FrameTransform": FrameTransform,
    "ledpretext.LedState": LedState,
    "ledpretext.PeerLabel": PeerLabel,
}


def file_descriptor_set(message_class: Any) -> bytes:
    """Serialized FileDescriptorSet of a message type and all its imports (MCAP's protobuf schema)."""
    out = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(file: FileDescriptor) -> None:
        if file.name in seen:
            return
        seen.add(file.name)
        for dependency in file.dependencies:
            add(dependency)
        file.CopyToProto(out.file.add())

    add(message_class.DESCRIPTOR.file)
    return out.SerializeToString()


# --- conversions between our types and the messages ---


def timestamp(t_ns: int) -> timestamp_pb2.Timestamp:
    stamp = timestamp_pb2.Timestamp()
    stamp.FromNanoseconds(int(t_ns))
    return stamp


def calibration_message(robot_id: str, cam: CameraIntrinsics, t_ns: int) -> CameraCalibration:
    """foxglove.CameraCalibration of an (unrectified, monocular) plumb-bob camera."""
    K = [cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0]
    P = [cam.fx, 0.0, cam.cx, 0.0, 0.0, cam.fy, cam.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    D = list(cam.distortion) + [0.0] * max(0, 5 - len(cam.distortion))
    return CameraCalibration(
        timestamp=timestamp(t_ns),
        frame_id=camera_frame(robot_id),
        width=cam.width,
        height=cam.height,
        distortion_model="plumb_bob" if len(D) == 5 else "rational_polynomial",
        D=D,
        K=K,
        R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        P=P,
    )


def intrinsics_from_calibration(msg: CameraCalibration) -> CameraIntrinsics:
    """CameraIntrinsics from a CameraCalibration; ValueError names what is wrong."""
    if len(msg.K) != 9:
        raise ValueError(f"K has {len(msg.K)} numbers, expected 9")
    if msg.width <= 0 or msg.height <= 0:
        raise ValueError(f"image size {msg.width}x{msg.height} is not positive")
    if not all(math.isfinite(x) for x in (*msg.K, *msg.D)):
        raise ValueError("K or D has a non-finite number")
    if msg.K[0] <= 0 or msg.K[4] <= 0:
        raise ValueError("K has no focal length (uncalibrated camera)")
    if msg.distortion_model not in SUPPORTED_DISTORTION_MODELS:
        raise ValueError(
            f"distortion model {msg.distortion_model!r} is not one of "
            f"{', '.join(m for m in SUPPORTED_DISTORTION_MODELS if m)}"
        )
    distortion = tuple(float(d) for d in msg.D) or (0.0,) * 5
    if len(distortion) not in (4, 5, 8, 12, 14):
        raise ValueError(f"D has {len(distortion)} coefficients; OpenCV takes 4, 5, 8, 12 or 14")
    return CameraIntrinsics(
        width=int(msg.width),
        height=int(msg.height),
        fx=float(msg.K[0]),
        fy=float(msg.K[4]),
        cx=float(msg.K[2]),
        cy=float(msg.K[5]),
        distortion=distortion,
    )
