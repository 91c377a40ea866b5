"""Import a ROS 2 bag (rosbag2 MCAP or sqlite3) into a recording, driven by a topic map (TOML).

Reading goes through the `rosbags` package: no ROS installation is needed. The topic map names,
per robot, the camera image, CameraInfo, motion-capture pose and LED topics (docs/importing.md).
A first pass over the bag collects everything but the images; a second streams the images into
the writer in time order, with the poses and LED states merged in between.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from ledpretext.data import jpeg_size
from ledpretext.errors import SourceError, one_line
from ledpretext.fsio import atomic_output, check_output_folder, refuse_input_as_output
from ledpretext.robots import (
    CameraIntrinsics,
    CameraMount,
    DescriptionError,
    RobotDescription,
    robomaster_s1,
)

COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
RAW_IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"

TimeSource = Literal["header", "log"]
MODELS = {"robomaster_s1": robomaster_s1}  # robot description presets a map can name
_FIELD_STEP = re.compile(r"^(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:\[(?P<index>-?\d+)\])?$")
# Raw sensor_msgs/Image encodings we convert: channels and the OpenCV conversion to BGR.
_RAW_ENCODINGS: dict[str, tuple[int, int | None]] = {
    "bgr8": (3, None),
    "rgb8": (3, cv2.COLOR_RGB2BGR),
    "bgra8": (4, cv2.COLOR_BGRA2BGR),
    "rgba8": (4, cv2.COLOR_RGBA2BGR),
    "mono8": (1, cv2.COLOR_GRAY2BGR),
}
_SKIP_LED = "_"  # in a map's `names`: an array element that is no LED of the robot


# --- the topic map ---


@dataclass(frozen=True)
class PoseSource:
    """Where a robot's motion-capture pose (of its base frame, in the world) comes from."""

    topic: str
    child_frame: str | None = None  # TFMessage only: the transform's child frame (robot base)
    parent_frame: str | None = None  # TFMessage only: its parent (default: the map's world_frame)


@dataclass(frozen=True)
class LedSource:
    """How to read a robot's LED states from any message: one field path, or one per LED."""

    topic: str
    field: str | None = None  # path to a sequence, e.g. "data" or "leds[0].states"
    names: tuple[str, ...] = ()  # LED name of each element of that sequence ("_": not an LED)
    fields: tuple[tuple[str, str], ...] = ()  # (LED name, path to a scalar) per LED


@dataclass(frozen=True)
class RobotMap:
    robot_id: str
    description: RobotDescription
    image: str
    camera_info: str
    pose: PoseSource
    leds: LedSource
    base_frame: str | None = None  # for the mount from /tf_static
    camera_frame: str | None = None  # default: CameraInfo's header.frame_id
    camera_mount: CameraMount | None = None  # given in the map: /tf_static is not used


@dataclass(frozen=True)
class TopicMap:
    robots: tuple[RobotMap, ...]
    time: TimeSource = "header"  # header stamps where a message has one, else log times
    world_frame: str = "world"
    tf_static_topic: str = "/tf_static"
    jpeg_quality: int = 95  # for raw and non-JPEG images, which are re-encoded
    types: tuple[tuple[str, Path], ...] = ()  # (message type, .msg file) the bag does not define
    path: Path | None = None

    @property
    def topics(self) -> list[str]:
        out = []
        for r in self.robots:
            out += [r.image, r.camera_info, r.pose.topic, r.leds.topic]
        return list(dict.fromkeys(out))


def load_topic_map(path: Path) -> TopicMap:
    """Parse and check a topic map; SourceError names the file and the key at fault."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise SourceError(f"cannot read the topic map: {exc.strerror}", path) from None
    except UnicodeDecodeError:
        raise SourceError("not a text file (a topic map is UTF-8 TOML)", path) from None
    except tomllib.TOMLDecodeError as exc:
        raise SourceError(f"not valid TOML: {one_line(exc)}", path) from None
    return parse_topic_map(data, path)


def parse_topic_map(data: Mapping[str, Any], path: Path | None = None) -> TopicMap:
    def fail(problem: str) -> SourceError:
        return SourceError(f"topic map: {problem}", path)

    known = {"robots", "time", "world_frame", "tf_static_topic", "jpeg_quality", "types"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise fail(f"unknown key {unknown[0]!r}; top-level keys are {', '.join(sorted(known))}")
    robots_table = data.get("robots")
    if not isinstance(robots_table, Mapping) or len(robots_table) < 2:
        raise fail("needs a [robots.<id>] table for each of two or more robots")
    time = data.get("time", "header")
    if not isinstance(time, str) or time not in ("header", "log"):
        raise fail(f"time must be 'header' or 'log', got {time!r}")
    base = path.parent if path else Path()
    types_table = data.get("types", {})
    if not isinstance(types_table, Mapping):
        raise fail("types must be a table of message type = path to its .msg file")
    types = tuple((str(k), base / _text(v, f"types.{k}", fail)) for k, v in types_table.items())
    robots = tuple(_robot_map(str(rid), entry, base, fail) for rid, entry in robots_table.items())
    quality = data.get("jpeg_quality", 95)
    # bool is an int subclass: `jpeg_quality = true` must not pass as 1
    if isinstance(quality, bool) or not isinstance(quality, int) or not 1 <= quality <= 100:
        raise fail(f"jpeg_quality must be an integer 1..100, got {quality!r}")
    return TopicMap(
        robots=robots,
        time=time,
        world_frame=_text(data.get("world_frame", "world"), "world_frame", fail),
        tf_static_topic=_text(data.get("tf_static_topic", "/tf_static"), "tf_static_topic", fail),
        jpeg_quality=quality,
        types=types,
        path=path,
    )


def _text(value: Any, key: str, fail: Any) -> str:
    """A topic, frame or file name of the map: a non-empty string without NUL characters."""
    if not isinstance(value, str) or not value or "\0" in value:
        raise fail(f"{key} must be a non-empty string, got {value!r}")
    return value


def _optional_text(value: Any, key: str, fail: Any) -> str | None:
    return None if value is None else _text(value, key, fail)


def _robot_map(rid: str, entry: Any, base: Path, fail: Any) -> RobotMap:
    where = f"[robots.{rid}]"
    if "/" in rid or rid.strip() != rid or not rid:
        raise fail(f"robot id {rid!r} must not contain '/' or blanks")
    if not isinstance(entry, Mapping):
        raise fail(f"{where} must be a table")
    allowed = {
        "model",
        "description",
        "leds",
        "image",
        "camera_info",
        "pose",
        "led",
        "base_frame",
        "camera_frame",
        "camera_mount",
    }
    unknown = sorted(set(entry) - allowed)
    if unknown:
        raise fail(f"{where} has unknown key {unknown[0]!r}; keys: {', '.join(sorted(allowed))}")
    for key in ("image", "camera_info", "pose", "led"):
        if key not in entry:
            raise fail(f"{where} has no {key!r} (every robot needs image, camera_info, pose, led)")
    description = _description(rid, entry, base, where, fail)
    pose = entry["pose"]
    if isinstance(pose, str):
        pose_source = PoseSource(_text(pose, f"{where} pose", fail))
    elif isinstance(pose, Mapping) and "topic" in pose:
        pose_source = PoseSource(
            _text(pose["topic"], f"{where} pose.topic", fail),
            child_frame=_optional_text(pose.get("child_frame"), f"{where} pose.child_frame", fail),
            parent_frame=_optional_text(
                pose.get("parent_frame"), f"{where} pose.parent_frame", fail
            ),
        )
    else:
        raise fail(f"{where} pose must be a topic or {{ topic = ..., child_frame = ... }}")
    mount = entry.get("camera_mount")
    camera_mount = None
    if mount is not None:
        try:
            camera_mount = CameraMount(
                translation=tuple(float(x) for x in mount["translation"]),  # type: ignore[arg-type]
                rotation_xyzw=tuple(float(x) for x in mount["rotation_xyzw"]),  # type: ignore[arg-type]
            )
        except (KeyError, TypeError, ValueError):
            raise fail(
                f"{where} camera_mount needs translation = [x, y, z] and rotation_xyzw = "
                "[x, y, z, w] (the optical frame in the base frame)"
            ) from None
        if len(camera_mount.translation) != 3 or len(camera_mount.rotation_xyzw) != 4:
            raise fail(f"{where} camera_mount needs 3 translation and 4 rotation numbers")
    elif "base_frame" not in entry:
        raise fail(f"{where} needs camera_mount, or base_frame for the mount from /tf_static")
    return RobotMap(
        robot_id=rid,
        description=description,
        image=_text(entry["image"], f"{where} image", fail),
        camera_info=_text(entry["camera_info"], f"{where} camera_info", fail),
        pose=pose_source,
        leds=_led_source(entry["led"], description, where, fail),
        base_frame=_optional_text(entry.get("base_frame"), f"{where} base_frame", fail),
        camera_frame=_optional_text(entry.get("camera_frame"), f"{where} camera_frame", fail),
        camera_mount=camera_mount,
    )


def _description(
    rid: str, entry: Mapping[str, Any], base: Path, where: str, fail: Any
) -> RobotDescription:
    if "description" in entry:
        file = base / _text(entry["description"], f"{where} description", fail)
        try:
            robot = RobotDescription.from_json(file.read_text(encoding="utf-8"))
        except OSError as exc:
            raise fail(f"{where} description {file}: {exc.strerror}") from None
        except UnicodeDecodeError:
            raise fail(f"{where} description {file}: not a text file (JSON expected)") from None
        except (DescriptionError, KeyError, TypeError, ValueError) as exc:
            # from_dict reads the JSON's fields as they come: a wrong type is a bad description
            raise fail(f"{where} description {file}: {one_line(exc)}") from None
        return replace(robot, robot_id=rid)
    model = entry.get("model", "robomaster_s1")
    if not isinstance(model, str) or model not in MODELS:
        raise fail(f"{where} model {model!r} is not one of {', '.join(MODELS)}")
    leds = entry.get("leds")
    if leds is not None and (
        not isinstance(leds, list) or not all(isinstance(x, str) for x in leds)
    ):
        raise fail(f"{where} leds must be a list of LED names, got {leds!r}")
    try:
        return MODELS[model](rid) if leds is None else MODELS[model](rid, leds=tuple(leds))
    except DescriptionError as exc:
        raise fail(f"{where} {exc}") from None


def _led_source(value: Any, robot: RobotDescription, where: str, fail: Any) -> LedSource:
    if not isinstance(value, Mapping) or "topic" not in value:
        raise fail(f"{where} led must be {{ topic = ..., field = ..., names = [...] }}")
    names = robot.led_names
    topic = _text(value["topic"], f"{where} led.topic", fail)
    if "fields" in value:
        if not isinstance(value["fields"], Mapping):
            raise fail(f"{where} led.fields must be a table of LED name = field path")
        fields = tuple(
            (str(k), _text(v, f"{where} led.fields.{k}", fail)) for k, v in value["fields"].items()
        )
        given = [k for k, _ in fields]
        if sorted(given) != sorted(names):
            raise fail(f"{where} led.fields must name each LED {list(names)} once, got {given}")
        for _, path in fields:
            _parse_field_path(path, where, fail)
        return LedSource(topic, fields=fields)
    if "field" not in value:
        raise fail(f"{where} led needs field (a path to a sequence) or fields (one per LED)")
    given = value.get("names", list(names))
    if not isinstance(given, list | tuple):
        raise fail(f"{where} led.names must be a list of LED names, got {given!r}")
    order = tuple(str(x) for x in given)
    wrong = [n for n in order if n != _SKIP_LED and n not in names]
    if wrong:
        raise fail(f"{where} led.names has {wrong[0]!r}, not an LED of the robot {list(names)}")
    if sorted(n for n in order if n != _SKIP_LED) != sorted(names):
        raise fail(f"{where} led.names must list each LED {list(names)} once, got {list(order)}")
    field_path = _text(value["field"], f"{where} led.field", fail)
    _parse_field_path(field_path, where, fail)
    return LedSource(topic, field=field_path, names=order)


def _parse_field_path(path: str, where: str, fail: Any) -> list[tuple[str, int | None]]:
    steps = []
    for part in path.split("."):
        match = _FIELD_STEP.match(part)
        if match is None:
            raise fail(f"{where} led field path {path!r}: {part!r} is not name or name[index]")
        index = match["index"]
        steps.append((match["name"], None if index is None else int(index)))
    return steps


def read_field(message: Any, path: str) -> Any:
    """The value at a field path such as "data" or "leds[2].on" (ValueError names the step)."""
    value = message
    for name, index in _parse_field_path(path, "", lambda p: ValueError(p)):
        if not hasattr(value, name):
            have = [f for f in getattr(value, "__dataclass_fields__", {}) if f != "__msgtype__"]
            raise ValueError(
                f"{type(value).__name__} has no field {name!r} (fields: {', '.join(have)})"
            )
        value = getattr(value, name)
        if index is not None:
            try:
                value = value[index]
            except (IndexError, TypeError):
                raise ValueError(f"{name}[{index}] is out of range or not a sequence") from None
    return value


# --- the import ---


@dataclass
class Ros2ImportReport:
    source: Path
    out: Path
    frames: dict[str, int]
    poses: dict[str, int]
    led_messages: dict[str, int]
    mounts: dict[str, str]  # robot id -> where its camera mount came from
    time: str
    reencoded: dict[str, int] = field(default_factory=dict)  # frames re-encoded as JPEG

    def format(self) -> str:
        lines = [f"imported {self.source} into {self.out} ({self.time} times)"]
        for rid in sorted(self.frames):
            extra = f", {self.reencoded[rid]} re-encoded as JPEG" if self.reencoded.get(rid) else ""
            lines.append(
                f"  {rid}: {self.frames[rid]} frames{extra}, {self.poses[rid]} poses, "
                f"{self.led_messages[rid]} LED messages; camera mount from {self.mounts[rid]}"
            )
        return "\n".join(lines)


@dataclass
class _Collected:
    """Pass one: everything but the images, per robot."""

    poses: dict[str, list[tuple[int, tuple[float, ...], tuple[float, ...]]]]
    leds: dict[str, list[tuple[int, tuple[bool, ...]]]]
    camera_info: dict[str, Any]  # the first CameraInfo message per robot
    static: list[Any]  # geometry_msgs/TransformStamped of /tf_static


def import_ros2(bag: Path, topic_map: TopicMap | Path, out: Path) -> Ros2ImportReport:
    """Write the recording `out` from a rosbag2 bag (directory, .mcap or .db3).

    `out` appears only when the import succeeds (written through a temporary file); an `out`
    that is the bag, the map or one of its files, or whose folder does not exist, is refused
    before the bag is read.
    """
    from rosbags.highlevel import AnyReader

    bag, out = Path(bag), Path(out)
    map_path = topic_map.path if isinstance(topic_map, TopicMap) else Path(topic_map)
    inputs = [bag, *([map_path] if map_path else [])]
    refuse_input_as_output(inputs, out, "out")
    check_output_folder(out, "out")
    tmap = topic_map if isinstance(topic_map, TopicMap) else load_topic_map(topic_map)
    refuse_input_as_output([file for _, file in tmap.types], out, "out")
    if not bag.exists():
        raise SourceError("no such bag (a rosbag2 directory, .mcap or .db3 file)", bag)
    store = _typestore(tmap)
    try:
        reader = AnyReader([bag], default_typestore=store)
        reader.open()
    except Exception as exc:  # rosbags and its YAML, MCAP and SQLite parsers raise their own
        raise SourceError(f"not a readable rosbag2 bag: {one_line(exc)}", bag) from None
    try:
        _check_topics(reader, tmap, bag)
        collected = _first_pass(reader, tmap, bag)
        cameras = {r.robot_id: _intrinsics(r, collected.camera_info, bag) for r in tmap.robots}
        robots, mount_sources = [], {}
        for r in tmap.robots:
            mount, where = _camera_mount(r, collected, tmap, bag)
            robots.append(replace(r.description, camera_mount=mount))
            mount_sources[r.robot_id] = where
        frames, reencoded = _write(reader, tmap, collected, robots, cameras, bag, out)
    finally:
        reader.close()
    return Ros2ImportReport(
        source=bag,
        out=out,
        frames=frames,
        poses={rid: len(p) for rid, p in collected.poses.items()},
        led_messages={rid: len(e) for rid, e in collected.leds.items()},
        mounts=mount_sources,
        time=tmap.time,
        reencoded=reencoded,
    )


def _typestore(tmap: TopicMap) -> Any:
    """Standard ROS 2 types plus the map's .msg files, for bags that carry no definitions."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    for name, file in tmap.types:
        try:
            store.register(get_types_from_msg(file.read_text(), name))
        except OSError as exc:
            raise SourceError(f"topic map: message definition {file}: {exc.strerror}") from None
        except Exception as exc:  # rosbags raises its own parser errors
            raise SourceError(f"topic map: message definition {file} for {name}: {exc}") from None
    return store


def _bag_topics(reader: Any) -> str:
    items = sorted((name, info.msgtype or "?") for name, info in reader.topics.items())
    return ", ".join(f"{name} ({msgtype})" for name, msgtype in items) or "none"


def _check_topics(reader: Any, tmap: TopicMap, bag: Path) -> None:
    """Every mapped topic exists with a type we can read; else list what the bag has."""
    topics = {name: info.msgtype for name, info in reader.topics.items()}
    expected: list[tuple[str, str, tuple[str, ...]]] = []
    for r in tmap.robots:
        expected += [
            (r.image, f"{r.robot_id} image", (COMPRESSED_IMAGE, RAW_IMAGE)),
            (r.camera_info, f"{r.robot_id} camera_info", (CAMERA_INFO,)),
            (r.pose.topic, f"{r.robot_id} pose", (POSE_STAMPED, TF_MESSAGE)),
            (r.leds.topic, f"{r.robot_id} led", ()),
        ]
        if r.camera_mount is None:
            expected.append((tmap.tf_static_topic, f"{r.robot_id} camera mount", (TF_MESSAGE,)))
    for topic, role, types in expected:
        if topic not in topics:
            raise SourceError(
                f"the topic map's {role} topic {topic} is not in the bag; the bag has: "
                f"{_bag_topics(reader)}",
                bag,
            )
        if types and topics[topic] not in types:
            raise SourceError(
                f"topic {topic} ({role}) has type {topics[topic]}, expected "
                f"{' or '.join(types)}; the bag has: {_bag_topics(reader)}",
                bag,
            )
    for r in tmap.robots:
        if topics[r.pose.topic] == TF_MESSAGE and not r.pose.child_frame:
            raise SourceError(
                f"topic map: [robots.{r.robot_id}] pose {r.pose.topic} is a TFMessage; give "
                "pose = { topic = ..., child_frame = <the robot's base frame> }",
                tmap.path,
            )


def _stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _message_time(msg: Any, log_ns: int, tmap: TopicMap) -> int:
    """Header stamp where configured and present (non-zero), else the bag's log time."""
    header = getattr(msg, "header", None)
    if tmap.time == "header" and header is not None:
        t = _stamp_ns(header.stamp)
        if t > 0:
            return t
    return log_ns


def _messages(reader: Any, connections: Sequence[Any], bag: Path) -> Iterator[tuple[Any, int, Any]]:
    """(connection, log time, deserialized message) in log-time order; a damaged chunk or
    message is a SourceError naming the bag (rosbags raises its parsers' own errors)."""
    messages = reader.messages(connections=connections)
    while True:
        try:
            connection, log_ns, raw = next(messages)
            msg = reader.deserialize(raw, connection.msgtype)
        except StopIteration:
            return
        except Exception as exc:  # struct, zstd, lz4, CDR or SQLite errors of a damaged bag
            raise SourceError(f"the bag is damaged: {one_line(exc)}", bag) from None
        yield connection, log_ns, msg


def _first_pass(reader: Any, tmap: TopicMap, bag: Path) -> _Collected:
    collected = _Collected(
        poses={r.robot_id: [] for r in tmap.robots},
        leds={r.robot_id: [] for r in tmap.robots},
        camera_info={},
        static=[],
    )
    by_topic: dict[str, list[tuple[str, RobotMap]]] = {}
    for r in tmap.robots:
        by_topic.setdefault(r.camera_info, []).append(("camera_info", r))
        by_topic.setdefault(r.pose.topic, []).append(("pose", r))
        by_topic.setdefault(r.leds.topic, []).append(("leds", r))
    if any(r.camera_mount is None for r in tmap.robots):
        by_topic.setdefault(tmap.tf_static_topic, []).append(("static", tmap.robots[0]))
    connections = [c for c in reader.connections if c.topic in by_topic]
    pose_frames: dict[str, set[str]] = {}
    for connection, log_ns, msg in _messages(reader, connections, bag):
        for role, r in by_topic[connection.topic]:
            rid = r.robot_id
            if role == "camera_info":
                collected.camera_info.setdefault(rid, msg)
            elif role == "static":
                collected.static.extend(msg.transforms)
            elif role == "leds":
                states = _led_states(msg, r, connection.topic, bag)
                collected.leds[rid].append((_message_time(msg, log_ns, tmap), states))
            elif connection.msgtype == POSE_STAMPED:
                pose_frames.setdefault(msg.header.frame_id, set()).add(rid)
                p, q = msg.pose.position, msg.pose.orientation
                t = _message_time(msg, log_ns, tmap)
                collected.poses[rid].append((t, (p.x, p.y, p.z), (q.x, q.y, q.z, q.w)))
            else:
                parent = r.pose.parent_frame or tmap.world_frame
                for tf in msg.transforms:
                    if tf.child_frame_id == r.pose.child_frame and tf.header.frame_id == parent:
                        t = _message_time(tf, log_ns, tmap)
                        tr, q = tf.transform.translation, tf.transform.rotation
                        collected.poses[rid].append((t, (tr.x, tr.y, tr.z), (q.x, q.y, q.z, q.w)))
    if len(pose_frames) > 1:
        detail = "; ".join(f"{f!r}: {', '.join(sorted(r))}" for f, r in sorted(pose_frames.items()))
        raise SourceError(f"the PoseStamped poses are in different frames ({detail})", bag)
    for r in tmap.robots:
        if not collected.poses[r.robot_id]:
            what = (
                f"no transform {r.pose.parent_frame or tmap.world_frame} -> {r.pose.child_frame}"
                if r.pose.child_frame
                else "no messages"
            )
            raise SourceError(f"pose topic {r.pose.topic} of {r.robot_id}: {what}", bag)
        if r.robot_id not in collected.camera_info:
            raise SourceError(
                f"CameraInfo topic {r.camera_info} of {r.robot_id} has no messages: a camera "
                "needs its calibration",
                bag,
            )
    return collected


def _led_states(msg: Any, r: RobotMap, topic: str, bag: Path) -> tuple[bool, ...]:
    """The robot's LED states in its description's order, from one message."""
    source = r.leds
    try:
        if source.fields:
            by_name = {name: read_field(msg, path) for name, path in source.fields}
        else:
            assert source.field is not None
            values = list(read_field(msg, source.field))
            if len(values) != len(source.names):
                raise ValueError(
                    f"{source.field} has {len(values)} values, the map's names list "
                    f"{len(source.names)} ({', '.join(source.names)})"
                )
            by_name = {n: v for n, v in zip(source.names, values, strict=True) if n != _SKIP_LED}
        return tuple(bool(by_name[name]) for name in r.description.led_names)
    except (ValueError, TypeError) as exc:
        raise SourceError(f"LED topic {topic} of {r.robot_id}: {exc}", bag) from None


def _intrinsics(r: RobotMap, infos: Mapping[str, Any], bag: Path) -> CameraIntrinsics:
    info = infos[r.robot_id]
    k = [float(x) for x in info.k]
    model = info.distortion_model
    if model not in ("plumb_bob", "rational_polynomial", ""):
        raise SourceError(
            f"CameraInfo {r.camera_info}: distortion model {model!r} is not supported "
            "(plumb_bob or rational_polynomial)",
            bag,
        )
    finite = all(math.isfinite(x) for x in k) and all(math.isfinite(float(x)) for x in info.d)
    if not finite or len(k) != 9 or k[0] <= 0 or k[4] <= 0 or info.width <= 0 or info.height <= 0:
        raise SourceError(
            f"CameraInfo {r.camera_info}: no calibration (K = {k}, {info.width}x{info.height})",
            bag,
        )
    d = tuple(float(x) for x in info.d) or (0.0,) * 5
    if len(d) not in (4, 5, 8, 12, 14):
        raise SourceError(f"CameraInfo {r.camera_info}: D has {len(d)} coefficients", bag)
    return CameraIntrinsics(int(info.width), int(info.height), k[0], k[4], k[2], k[5], d)


def _camera_mount(
    r: RobotMap, collected: _Collected, tmap: TopicMap, bag: Path
) -> tuple[CameraMount, str]:
    """The map's mount, or the chain base_frame -> camera_frame through the static transforms."""
    if r.camera_mount is not None:
        return r.camera_mount, "the topic map"
    camera_frame = r.camera_frame or collected.camera_info[r.robot_id].header.frame_id
    assert r.base_frame is not None
    try:
        T = static_chain(collected.static, r.base_frame, camera_frame)
    except ValueError as exc:  # scipy refuses a zero or non-finite quaternion
        raise SourceError(f"a transform on {tmap.tf_static_topic}: {one_line(exc)}", bag) from None
    if T is None:
        frames = sorted(
            {f for tf in collected.static for f in (tf.header.frame_id, tf.child_frame_id)}
        )
        raise SourceError(
            f"no static transform chain {r.base_frame} -> {camera_frame} for {r.robot_id} on "
            f"{tmap.tf_static_topic}; its frames: {', '.join(frames) or 'none'}",
            bag,
        )
    quat = Rotation.from_matrix(T[:3, :3]).as_quat()
    mount = CameraMount(
        translation=tuple(float(x) for x in T[:3, 3]),  # type: ignore[arg-type]
        rotation_xyzw=tuple(float(x) for x in quat),  # type: ignore[arg-type]
    )
    return mount, f"{tmap.tf_static_topic} ({r.base_frame} -> {camera_frame})"


def static_chain(transforms: Sequence[Any], parent: str, child: str) -> np.ndarray | None:
    """T_parent_child (4,4) through a tree of TransformStamped (either direction), or None."""
    edges: dict[str, list[tuple[str, np.ndarray]]] = {}
    for tf in transforms:
        tr, q = tf.transform.translation, tf.transform.rotation
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
        T[:3, 3] = (tr.x, tr.y, tr.z)
        a, b = tf.header.frame_id, tf.child_frame_id
        edges.setdefault(a, []).append((b, T))
        edges.setdefault(b, []).append((a, np.linalg.inv(T)))
    found = {parent: np.eye(4)}
    queue = [parent]
    while queue:  # breadth first: the tree has one path between two frames
        frame = queue.pop(0)
        for nxt, T in edges.get(frame, []):
            if nxt not in found:
                found[nxt] = found[frame] @ T
                queue.append(nxt)
    return found.get(child)


# --- pass two: images, merged with poses and LEDs, into the writer ---


def _write(
    reader: Any,
    tmap: TopicMap,
    collected: _Collected,
    robots: Sequence[RobotDescription],
    cameras: Mapping[str, CameraIntrinsics],
    bag: Path,
    out: Path,
) -> tuple[dict[str, int], dict[str, int]]:
    from ledpretext.recording import RecordingWriter

    events = sorted(_pose_and_led_events(collected), key=lambda e: e[0])
    image_robots: dict[str, list[RobotMap]] = {}
    for r in tmap.robots:
        image_robots.setdefault(r.image, []).append(r)
    connections = [c for c in reader.connections if c.topic in image_robots]
    frames = {r.robot_id: 0 for r in tmap.robots}
    reencoded = {r.robot_id: 0 for r in tmap.robots}
    metadata = {"source": "ledpretext.io.ros2", "source_bag": bag.name, "time": tmap.time}
    pending = 0
    # a temporary file until the last message: a failure leaves no recording that looks whole
    with (
        atomic_output(out, make_parents=False) as partial,
        RecordingWriter(partial, robots, cameras, metadata=metadata) as writer,
    ):
        for connection, log_ns, msg in _messages(reader, connections, bag):
            t = _message_time(msg, log_ns, tmap)
            while pending < len(events) and events[pending][0] <= t:
                _write_event(writer, events[pending], bag)
                pending += 1
            for r in image_robots[connection.topic]:
                jpeg, converted = _jpeg(msg, connection.msgtype, cameras[r.robot_id], tmap, bag)
                writer.write_image(r.robot_id, t, jpeg)
                frames[r.robot_id] += 1
                reencoded[r.robot_id] += converted
        for event in events[pending:]:
            _write_event(writer, event, bag)
        empty = [rid for rid, n in frames.items() if n == 0]
        if empty:
            raise SourceError(f"image topic of {', '.join(empty)} has no messages", bag)
    return frames, reencoded


def _pose_and_led_events(collected: _Collected) -> Iterator[tuple[int, str, str, Any]]:
    for rid, poses in collected.poses.items():
        for t, position, quat in poses:
            yield t, "pose", rid, (position, quat)
    for rid, leds in collected.leds.items():
        for t, states in leds:
            yield t, "leds", rid, states


def _write_event(writer: Any, event: tuple[int, str, str, Any], bag: Path) -> None:
    t, kind, rid, payload = event
    try:
        if kind == "pose":
            writer.write_pose(rid, t, *payload)
        else:
            writer.write_leds(rid, t, payload)
    except ValueError as exc:  # e.g. a pose with a zero quaternion
        raise SourceError(f"{kind} of {rid} at t={t}: {exc}", bag) from None


def _jpeg(
    msg: Any, msgtype: str, cam: CameraIntrinsics, tmap: TopicMap, bag: Path
) -> tuple[bytes, int]:
    """JPEG bytes of an image message (passed through when it already is JPEG); 1 if re-encoded."""
    if msgtype == COMPRESSED_IMAGE:
        data = bytes(msg.data)
        if data[:2] == b"\xff\xd8":
            size = jpeg_size(data)
            if size is None:
                raise SourceError("a CompressedImage is JPEG data without a frame header", bag)
            _check_size(size, cam, bag)  # labels project with CameraInfo: sizes must agree
            return data, 0
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise SourceError(f"a CompressedImage in format {msg.format!r} does not decode", bag)
    else:
        bgr = _raw_to_bgr(msg, bag)
    _check_size((bgr.shape[1], bgr.shape[0]), cam, bag)
    ok, encoded = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, tmap.jpeg_quality])
    if not ok:
        raise SourceError("an image could not be encoded as JPEG", bag)
    return encoded.tobytes(), 1


def _check_size(size: tuple[int, int], cam: CameraIntrinsics, bag: Path) -> None:
    if size != (cam.width, cam.height):
        raise SourceError(
            f"an image is {size[0]}x{size[1]} but its CameraInfo says {cam.width}x{cam.height}",
            bag,
        )


def _raw_to_bgr(msg: Any, bag: Path) -> np.ndarray:
    encoding = msg.encoding.lower()
    if encoding not in _RAW_ENCODINGS:
        raise SourceError(
            f"raw image encoding {msg.encoding!r} is not supported ({', '.join(_RAW_ENCODINGS)})",
            bag,
        )
    channels, conversion = _RAW_ENCODINGS[encoding]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < w * channels or len(data) < h * step:
        raise SourceError(f"a raw image of {w}x{h} has {len(data)} bytes at step {step}", bag)
    pixels = data[: h * step].reshape(h, step)[:, : w * channels].reshape(h, w, channels)
    if conversion is None:
        return np.ascontiguousarray(pixels)
    return cv2.cvtColor(np.ascontiguousarray(pixels), conversion)
