"""Recording: open one MCAP recording, its frame index, and fetch frames by row.

`Recording.open` reads the file once (or loads the cached index), validates it against the format
(docs/recording-format.md) and raises `RecordingError` with one line naming the file and the problem.
Frames are fetched by row with a positioned read of just their JPEG bytes (uncompressed chunks) or
by inflating their one chunk (lz4/zstd, small LRU cache).
"""

from __future__ import annotations

import threading
import warnings
from array import array
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import cv2
import numpy as np
import pandas as pd
from google.protobuf.message import DecodeError

from ledpretext.errors import RecordingError
from ledpretext.recording import index as ix
from ledpretext.recording import schemas as s
from ledpretext.recording.mcapfile import (
    BULK,
    EACH,
    SKIP,
    ChannelRecord,
    Corrupt,
    IndexIncomplete,
    McapFile,
    MessageBatch,
)
from ledpretext.robots import (
    CameraIntrinsics,
    DescriptionError,
    RobotDescription,
    intrinsics_from_dict,
    intrinsics_to_dict,
)

_CHUNK_CACHE_SIZE = 4


@dataclass(frozen=True)
class TopicInfo:
    name: str
    schema: str
    message_count: int


@dataclass(frozen=True)
class FileSummary:
    """What an MCAP file holds, whether or not it is a valid recording (see `inspect_mcap`)."""

    path: Path
    topics: tuple[TopicInfo, ...]
    metadata_names: tuple[str, ...]
    indexed: bool  # read through its summary (False: scanned record by record)
    compression: tuple[str, ...]  # chunk compressions seen ("none", "lz4", "zstd")
    start_ns: int | None
    end_ns: int | None
    notes: tuple[str, ...]  # why the file was scanned or only partly read (faults)
    # What a valid file read by scanning is ("is unchunked ..."); "" for an indexed file.
    layout: str = ""

    @property
    def camera_topics(self) -> tuple[str, ...]:
        return tuple(
            t.name for t in self.topics if (s.parse_robot_topic(t.name) or ("", ""))[1] == s.IMAGE
        )


@dataclass(frozen=True)
class RecordingInfo:
    """Summary of a recording, for `ledpretext info` and the dashboard."""

    path: Path
    robots: tuple[str, ...]
    cameras: tuple[str, ...]
    led_names: tuple[str, ...]
    topics: tuple[TopicInfo, ...]
    n_frames: int  # camera images
    n_rows: int  # index rows (frames x peers)
    visible_share: float  # share of rows where the peer projects into the image
    start_ns: int
    end_ns: int
    indexed: bool
    compression: tuple[str, ...]
    metadata: dict[str, str] = field(default_factory=dict)
    layout: str = ""  # what a valid file read by scanning is (FileSummary.layout)

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) * 1e-9

    def format(self) -> str:
        width = max([len(t.name) for t in self.topics] + [5])
        lines = [
            f"recording   {self.path}",
            f"robots      {', '.join(self.robots)} (cameras: {', '.join(self.cameras) or 'none'})",
            f"LEDs        {', '.join(self.led_names)}",
            f"time        {_utc(self.start_ns)} .. {_utc(self.end_ns)} ({self.duration_s:.1f} s; "
            f"{self.start_ns} .. {self.end_ns} ns)",
            f"frames      {self.n_frames} images, {self.n_rows} index rows, "
            f"peer visible in {self.visible_share:.1%}",
            f"file        {self._how_read()}, chunks: {', '.join(self.compression) or 'none'}",
        ]
        lines += [f"meta        {k} = {v}" for k, v in sorted(self.metadata.items())]
        lines.append("topics")
        lines += [f"  {t.name:<{width}}  {t.message_count:>8}  {t.schema}" for t in self.topics]
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.format()

    def _how_read(self) -> str:
        if self.indexed:
            return "indexed"
        return (
            f"scanned (a valid MCAP file that {self.layout})"
            if self.layout
            else ("scanned (no usable index)")
        )


def _utc(t_ns: int) -> str:
    """Log time as ISO 8601 UTC (recorders stamp Unix-epoch nanoseconds)."""
    import datetime

    try:
        stamp = datetime.datetime.fromtimestamp(t_ns / 1e9, tz=datetime.UTC)
    except (OverflowError, OSError, ValueError):
        return str(t_ns)
    return stamp.isoformat(timespec="milliseconds").replace("+00:00", "Z")


def inspect_mcap(path: str | Path) -> FileSummary:
    """Topics, metadata and layout of any MCAP file; RecordingError if it cannot be read."""
    mcap = McapFile(path)
    try:
        collector = _read(mcap, _Collector(mcap, decode=False))
        return collector.file_summary()
    finally:
        mcap.close()


class Recording:
    """One recording: robots, cameras, the frame index, frames by row, raw poses and LEDs."""

    def __init__(
        self,
        path: Path,
        mcap: McapFile,
        index: pd.DataFrame,
        robots: dict[str, RobotDescription],
        cameras: dict[str, CameraIntrinsics],
        summary: FileSummary,
        metadata: dict[str, str],
        streams: _Collector | None,
    ) -> None:
        self.path = path
        self.robots = robots
        self.cameras = cameras
        self.metadata = metadata
        self._mcap = mcap
        self._index = index
        self._summary = summary
        self._streams = streams
        self._jpeg_offset = index["jpeg_offset"].to_numpy()
        self._jpeg_length = index["jpeg_length"].to_numpy()
        self._chunk_offset = index["chunk_offset"].to_numpy()
        self._chunk_jpeg_offset = index["chunk_jpeg_offset"].to_numpy()
        self._chunks: OrderedDict[int, bytes] = OrderedDict()
        self._lock = threading.Lock()

    @classmethod
    def open(
        cls, path: str | Path, rebuild_index: bool = False, *, write_cache: bool = True
    ) -> Recording:
        """Open a recording, using (or writing) the cached index beside it.

        `rebuild_index=True` ignores the cache; `write_cache=False` keeps a new index in memory.
        """
        path = Path(path)
        mcap = McapFile(path)
        try:
            cached = None if rebuild_index else ix.load_cached(path)
            if cached is not None:
                try:
                    return cls._from_cache(path, mcap, *cached)
                except (KeyError, TypeError, ValueError):
                    pass  # a cache from another version of the code: rebuild it
            return cls._build(path, mcap, write_cache)
        except BaseException:
            mcap.close()
            raise

    @classmethod
    def _build(cls, path: Path, mcap: McapFile, write_cache: bool) -> Recording:
        collector = _read(mcap, _Collector(mcap, decode=True))
        summary = collector.file_summary()
        _warn_notes(path, summary.notes, summary.layout)
        robots, cameras, metadata = collector.validate()
        frames = collector.frame_tables()
        frame_times = np.concatenate([f.t_ns for f in frames.values()] + [np.zeros(0, np.int64)])
        index = ix.build_index(
            robots,
            cameras,
            frames,
            collector.pose_tracks(at=frame_times),
            collector.led_tracks(),
            _shared_led_names(path, robots),
            collector.label_tables(),
        )
        if write_cache:
            info = {
                "robots": {rid: r.to_json() for rid, r in robots.items()},
                "cameras": {rid: intrinsics_to_dict(c) for rid, c in cameras.items()},
                "metadata": metadata,
                "summary": _summary_to_dict(summary),
            }
            ix.save_cached(path, index, info)
        return cls(path, mcap, index, robots, cameras, summary, metadata, collector)

    @classmethod
    def _from_cache(
        cls, path: Path, mcap: McapFile, index: pd.DataFrame, info: dict[str, Any]
    ) -> Recording:
        robots = {rid: RobotDescription.from_json(j) for rid, j in info["robots"].items()}
        cameras = {rid: intrinsics_from_dict(c) for rid, c in info["cameras"].items()}
        summary = _summary_from_dict(path, info["summary"])
        _warn_notes(path, summary.notes, summary.layout)
        return cls(path, mcap, index, robots, cameras, summary, dict(info["metadata"]), None)

    # --- the index ---

    @property
    def index(self) -> pd.DataFrame:
        """One row per (camera frame, peer robot), in time order; row number = position."""
        return self._index

    @property
    def led_names(self) -> tuple[str, ...]:
        return _shared_led_names(self.path, self.robots)

    def __len__(self) -> int:
        return len(self._index)

    # --- frames ---

    def jpeg(self, row: int) -> bytes:
        """The JPEG bytes of the frame at index row `row`, read without touching the rest."""
        if not 0 <= row < len(self._jpeg_offset):
            raise IndexError(f"row {row} is out of range for {len(self._jpeg_offset)} rows")
        length = int(self._jpeg_length[row])
        offset = int(self._jpeg_offset[row])
        if offset >= 0:
            return self._mcap.pread(offset, length)
        records = self._chunk(int(self._chunk_offset[row]))
        start = int(self._chunk_jpeg_offset[row])
        return records[start : start + length]

    def image(self, row: int) -> np.ndarray:
        """The frame at index row `row` as an HxWx3 uint8 RGB array."""
        data = np.frombuffer(self.jpeg(row), dtype=np.uint8)
        try:
            bgr = cv2.imdecode(data, cv2.IMREAD_COLOR)
        except cv2.error:  # e.g. a damaged header claiming a huge image
            bgr = None
        if bgr is None:
            raise RecordingError(f"the image at index row {row} does not decode", self.path)
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def _chunk(self, chunk_offset: int) -> bytes:
        with self._lock:
            records = self._chunks.get(chunk_offset)
            if records is not None:
                self._chunks.move_to_end(chunk_offset)
                return records
        records = self._mcap.chunk_records(chunk_offset)
        with self._lock:
            self._chunks[chunk_offset] = records
            while len(self._chunks) > _CHUNK_CACHE_SIZE:
                self._chunks.popitem(last=False)
        return records

    # --- raw streams ---

    def poses(self, robot_id: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Raw motion capture of a robot: t_ns (M,), positions (M,3), quats_xyzw (M,4)."""
        track = self._raw_streams().pose_tracks()[self._known(robot_id)]
        return track.t_ns, track.positions, track.quats_xyzw

    def led_events(self, robot_id: str) -> tuple[np.ndarray, np.ndarray]:
        """LED messages of a robot: t_ns (K,), states (K, n) bool in its LED order."""
        track = self._raw_streams().led_tracks().get(self._known(robot_id))
        if track is None:
            n = len(self.robots[robot_id].leds)
            return np.zeros(0, dtype=np.int64), np.zeros((0, n), dtype=bool)
        return track.t_ns, track.states

    def _known(self, robot_id: str) -> str:
        if robot_id not in self.robots:
            raise KeyError(f"unknown robot id {robot_id!r}; robots: {sorted(self.robots)}")
        return robot_id

    def _raw_streams(self) -> _Collector:
        # After a cache hit the raw streams are read from the file on first use.
        if self._streams is None:
            collector = _read(self._mcap, _Collector(self._mcap, decode=True))
            collector.validate()
            self._streams = collector
        return self._streams

    # --- summary ---

    def info(self) -> RecordingInfo:
        df = self._index
        summary = self._summary
        return RecordingInfo(
            path=self.path,
            robots=tuple(sorted(self.robots)),
            cameras=tuple(sorted(self.cameras)),
            led_names=self.led_names,
            topics=summary.topics,
            n_frames=int(df["frame"].nunique()),
            n_rows=len(df),
            visible_share=float(df["visible"].mean()) if len(df) else 0.0,
            start_ns=summary.start_ns or 0,
            end_ns=summary.end_ns or 0,
            indexed=summary.indexed,
            compression=summary.compression,
            metadata=dict(self.metadata),
            layout=summary.layout,
        )

    # --- life cycle ---

    def close(self) -> None:
        self._mcap.close()
        self._chunks.clear()

    def __enter__(self) -> Recording:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Recording({str(self.path)!r}, robots={sorted(self.robots)}, rows={len(self)})"


# --- reading the file once ---


def _read(mcap: McapFile, collector: _Collector) -> _Collector:
    """Feed every message to the collector; fall back to a linear scan if the index lies."""
    try:
        collector.consume()
    except IndexIncomplete as exc:
        mcap.linear()
        collector = collector.fresh()
        collector.consume()
        mcap.notes.append(str(exc))
    return collector


class _Collector:
    """Sorts the messages of one pass by topic and decodes the ones the index needs."""

    def __init__(self, mcap: McapFile, decode: bool) -> None:
        self.mcap = mcap
        self.decode = decode
        self.problems: list[str] = []  # schema mismatches, reported in validate() order
        self.images: dict[str, array[int]] = {}  # 5 int64 per frame, see _image_location
        self.poses: dict[str, _PoseStore] = {}
        self.leds: dict[str, list[tuple[int, tuple[str, ...], tuple[bool, ...]]]] = {}
        self.calibrations: dict[str, list[tuple[int, Any]]] = {}
        # per camera: (t, peer, u, v, depth) of stored labels (topic /<rid>/camera/labels)
        self.labels: dict[str, list[tuple[int, str, float, float, float]]] = {}
        self._handlers: dict[int, Any] = {}

    def fresh(self) -> _Collector:
        return _Collector(self.mcap, self.decode)

    def consume(self) -> None:
        """One pass over the file, each selected message to its topic's handler."""
        handlers = self._handlers
        for view in self.mcap.messages(self._selects):
            handlers[view.channel_id](view)

    def _selects(self, channel: ChannelRecord) -> int:
        mode, self._handlers[channel.id] = self._handler(channel)
        return mode

    def _handler(self, channel: ChannelRecord) -> tuple[int, Any]:
        """How to read a channel (SKIP, EACH, BULK) and the function that takes its messages."""
        parsed = s.parse_robot_topic(channel.topic)
        if parsed is None or not self.decode:
            return SKIP, None
        robot_id, kind = parsed
        expected = s.SCHEMA_NAMES[kind]
        schema = self._schema_name(channel)
        if channel.message_encoding != "protobuf" or schema != expected:
            self.problems.append(
                f"topic {channel.topic} has schema {schema or 'none'!r} in "
                f"{channel.message_encoding!r} encoding, expected {expected!r} in protobuf"
            )
            return SKIP, None
        topic = channel.topic
        if kind == s.IMAGE:
            frames = self.images.setdefault(robot_id, array("q"))
            return EACH, lambda view: frames.extend(_image_location(view, topic, self.mcap))
        if kind == s.POSE:
            store = self.poses.get(robot_id)
            if store is None:
                store = self.poses[robot_id] = _PoseStore(self.mcap, topic)
            return BULK, store.add  # located in bulk, decoded when needed
        parse = s.MESSAGE_CLASSES[expected].FromString
        if kind == s.LEDS:
            events = self.leds.setdefault(robot_id, [])

            def on_leds(view: Any) -> None:
                msg = _decode(parse, view, topic, self.mcap)
                events.append((view.log_time, tuple(msg.names), tuple(msg.on)))

            return EACH, on_leds
        if kind == s.LABELS:
            stored = self.labels.setdefault(robot_id, [])

            def on_label(view: Any) -> None:
                msg = _decode(parse, view, topic, self.mcap)
                stored.append((view.log_time, msg.peer_id, msg.u, msg.v, msg.depth))

            return EACH, on_label
        calibrations = self.calibrations.setdefault(robot_id, [])
        return EACH, lambda view: calibrations.append(
            (view.log_time, _decode(parse, view, topic, self.mcap))
        )

    def _schema_name(self, channel: ChannelRecord) -> str:
        schema = self.mcap.schemas.get(channel.schema_id)
        return "" if schema is None else schema.name

    # --- results ---

    def topics(self) -> tuple[TopicInfo, ...]:
        by_topic: dict[str, TopicInfo] = {}
        for cid, channel in self.mcap.channels.items():
            count = self.mcap.counts.get(cid, 0)
            schema = self._schema_name(channel) or f"({channel.message_encoding or 'no schema'})"
            known = by_topic.get(channel.topic)
            if known is not None:  # several channels on one topic: add their counts
                count += known.message_count
            by_topic[channel.topic] = TopicInfo(channel.topic, schema, count)
        return tuple(sorted(by_topic.values(), key=lambda t: t.name))

    def file_summary(self) -> FileSummary:
        return FileSummary(
            path=self.mcap.path,
            topics=self.topics(),
            metadata_names=tuple(name for name, _ in self.mcap.metadata),
            indexed=self.mcap.indexed,
            compression=tuple(sorted(self.mcap.compressions)),
            start_ns=self.mcap.start_ns,
            end_ns=self.mcap.end_ns,
            notes=tuple(self.mcap.notes),
            layout=self.mcap.layout,
        )

    def validate(
        self,
    ) -> tuple[dict[str, RobotDescription], dict[str, CameraIntrinsics], dict[str, str]]:
        """Robots, cameras and recording metadata; RecordingError for the first problem found."""
        path = self.mcap.path

        def fail(problem: str) -> RecordingError:
            return RecordingError(problem, path)

        topics = [t.name for t in self.topics()]
        if not any((s.parse_robot_topic(t) or ("", ""))[1] == s.IMAGE for t in topics):
            raise fail("no camera topics (no channel named /<robot>/camera/image)")
        metadata = self._recording_metadata(fail)
        robots = self._robots(fail)
        if not robots:
            raise fail(f"no robot descriptions (no {s.ROBOT_METADATA!r} metadata records)")
        for topic in topics:
            parsed = s.parse_robot_topic(topic)
            if parsed is not None and parsed[0] not in robots:
                raise fail(
                    f"topic {topic} is from unknown robot {parsed[0]!r}; robots described: "
                    f"{', '.join(sorted(robots))}"
                )
        if self.problems:
            raise fail(self.problems[0])
        for rid in sorted(robots):
            if rid not in self.poses or not len(self.poses[rid].times):
                raise fail(
                    f"robot {rid!r} has no pose messages (topic {s.robot_topic(rid, s.POSE)})"
                )
        cameras = self._cameras(robots, fail)
        if not any(len(frames) for frames in self.images.values()):
            raise fail("no camera frames: the camera topics hold no messages")
        if len(robots) < 2:
            raise fail(f"only one robot ({next(iter(robots))!r}): frames need a peer robot")
        _shared_led_names(path, robots)  # raises on mismatched layouts
        for rid, events in self.leds.items():
            expected = robots[rid].led_names
            for t, msg_names, on in events:
                if len(on) != len(expected) or (msg_names and len(msg_names) != len(on)):
                    raise fail(
                        f"mismatched LED counts: a LedState of robot {rid!r} at t={t} has "
                        f"{len(on)} states, its description has {len(expected)} LEDs"
                    )
                if msg_names and set(msg_names) != set(expected):
                    raise fail(
                        f"a LedState of robot {rid!r} at t={t} names LEDs {list(msg_names)}, "
                        f"its description has {list(expected)}"
                    )
        for cam_id, stored in self.labels.items():
            for t, peer, *_ in stored:
                if peer not in robots or peer == cam_id:
                    raise fail(
                        f"a label on topic {s.robot_topic(cam_id, s.LABELS)} at t={t} is for "
                        f"peer {peer!r}, which is not another robot of this recording"
                    )
        return robots, cameras, metadata

    def _recording_metadata(self, fail: Any) -> dict[str, str]:
        records = [m for name, m in self.mcap.metadata if name == s.RECORDING_METADATA]
        metadata = dict(records[0]) if records else {}
        version = metadata.get("format_version", s.FORMAT_VERSION)
        try:
            major = int(version.split(".")[0])
        except ValueError:
            raise fail(f"format_version {version!r} is not a version number") from None
        if major > s.FORMAT_MAJOR:
            raise fail(
                f"written in recording format {version}; this ledpretext reads up to "
                f"{s.FORMAT_VERSION}"
            )
        return metadata

    def _robots(self, fail: Any) -> dict[str, RobotDescription]:
        robots: dict[str, RobotDescription] = {}
        for name, record in self.mcap.metadata:
            if name != s.ROBOT_METADATA:
                continue
            rid = record.get("robot_id", "")
            try:
                robot = RobotDescription.from_json(record["description"])
            except KeyError:
                raise fail(f"robot metadata for {rid!r} has no 'description' key") from None
            except DescriptionError as exc:
                raise fail(f"bad description of robot {rid!r}: {exc}") from None
            if rid and rid != robot.robot_id:
                raise fail(
                    f"robot metadata key robot_id={rid!r} but its description says {robot.robot_id!r}"
                )
            if robot.robot_id in robots:
                raise fail(f"robot {robot.robot_id!r} is described twice")
            robots[robot.robot_id] = robot
        return robots

    def _cameras(
        self, robots: dict[str, RobotDescription], fail: Any
    ) -> dict[str, CameraIntrinsics]:
        cameras: dict[str, CameraIntrinsics] = {}
        for rid in sorted(self.images):
            if robots[rid].camera_mount is None:
                raise fail(f"robot {rid!r} has images but its description has no camera_mount")
            calibrations = self.calibrations.get(rid)
            if not calibrations:
                raise fail(
                    f"camera robot {rid!r} has no calibration "
                    f"(topic {s.robot_topic(rid, s.CALIBRATION)})"
                )
            try:
                cameras[rid] = s.intrinsics_from_calibration(min(calibrations, key=_first)[1])
            except ValueError as exc:
                raise fail(f"calibration of camera {rid!r}: {exc}") from None
        for rid, calibrations in self.calibrations.items():
            if rid not in cameras and calibrations:
                try:
                    cameras[rid] = s.intrinsics_from_calibration(min(calibrations, key=_first)[1])
                except ValueError as exc:
                    raise fail(f"calibration of camera {rid!r}: {exc}") from None
        return cameras

    def frame_tables(self) -> dict[str, ix.FrameTable]:
        out = {}
        for rid, rows in self.images.items():
            a = np.frombuffer(rows, dtype=np.int64).reshape(-1, 5)
            a = a[np.argsort(a[:, 0], kind="stable")]
            out[rid] = ix.FrameTable(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4])
        return out

    def pose_tracks(self, at: np.ndarray | None = None) -> dict[str, ix.PoseTrack]:
        """Every robot's poses; with `at`, only the samples that bracket those times."""
        return {rid: store.track(at) for rid, store in self.poses.items()}

    def led_tracks(self) -> dict[str, ix.LedTrack]:
        """LED events in each robot's description order (validate() checked the names)."""
        out = {}
        robots = self._robots(lambda p: RecordingError(p, self.mcap.path))
        for rid, events in self.leds.items():
            names = robots[rid].led_names if rid in robots else ()
            t = np.array([e[0] for e in events], dtype=np.int64)
            states = np.zeros((len(events), len(names)), dtype=bool)
            for k, (_, msg_names, on) in enumerate(events):
                if msg_names and tuple(msg_names) != names:
                    position = dict(zip(msg_names, on, strict=True))
                    on = tuple(position[n] for n in names)
                states[k] = on
            order = np.argsort(t, kind="stable")
            out[rid] = ix.LedTrack(t[order], states[order])
        return out

    def label_tables(self) -> dict[tuple[str, str], ix.LabelTable]:
        """Stored labels per (camera, peer), sorted by time (validate() checked the peers)."""
        out = {}
        for cam_id, stored in self.labels.items():
            for peer in sorted({peer for _, peer, *_ in stored}):
                rows = sorted((e for e in stored if e[1] == peer), key=lambda e: e[0])
                t = np.array([e[0] for e in rows], dtype=np.int64)
                values = np.array([e[2:] for e in rows], dtype=np.float64).reshape(-1, 3)
                out[(cam_id, peer)] = ix.LabelTable(t, values[:, 0], values[:, 1], values[:, 2])
        return out


_NAN7 = (float("nan"),) * 7


class _PoseStore:
    """One robot's pose messages: times and where each one is, decoded when first needed.

    Messages in uncompressed chunks are decoded later by a positioned read (the index needs only
    the samples around frame times); those in compressed chunks are decoded as they pass by.
    """

    def __init__(self, mcap: McapFile, topic: str) -> None:
        self.mcap = mcap
        self.topic = topic
        self.times = array("q")
        self.offsets = array("q")  # payload file offset, -1 once decoded
        self.lengths = array("q")
        self.values = array("d")  # x y z qx qy qz qw per message, NaN until decoded
        self._parse = s.MESSAGE_CLASSES[s.SCHEMA_NAMES[s.POSE]].FromString
        self._full: ix.PoseTrack | None = None

    def add(self, view: Any) -> None:
        if isinstance(view, MessageBatch):
            self._add_batch(view)
            return
        self.times.append(view.log_time)
        if view.file_offset >= 0:
            self.offsets.append(view.file_offset)
            self.lengths.append(view.end - view.start)
            self.values.extend(_NAN7)
        else:
            self.offsets.append(-1)
            self.lengths.append(0)
            self.values.extend(self._decode(view.buf[view.start : view.end], view.log_time))

    def _add_batch(self, batch: MessageBatch) -> None:
        k = len(batch.log_times)
        self.times.frombytes(batch.log_times.astype(np.int64).tobytes())
        if batch.file_offsets[0] >= 0:
            self.offsets.frombytes(batch.file_offsets.astype(np.int64).tobytes())
            self.lengths.frombytes((batch.ends - batch.starts).astype(np.int64).tobytes())
            self.values.frombytes(np.full(7 * k, np.nan).tobytes())
            return
        buf = batch.buf
        for t, start, end in zip(
            batch.log_times.tolist(), batch.starts.tolist(), batch.ends.tolist(), strict=True
        ):
            self.offsets.append(-1)
            self.lengths.append(0)
            self.values.extend(self._decode(buf[start:end], t))

    def _decode(self, payload: bytes, t: int) -> tuple[float, ...]:
        try:
            pose = self._parse(payload).pose
        except DecodeError:
            raise RecordingError(
                f"corrupt message on topic {self.topic} at t={t}", self.mcap.path
            ) from None
        p, q = pose.position, pose.orientation
        return (p.x, p.y, p.z, q.x, q.y, q.z, q.w)

    def track(self, at: np.ndarray | None) -> ix.PoseTrack:
        if self._full is not None:
            return self._full
        t = np.frombuffer(self.times, dtype=np.int64)
        order = np.argsort(t, kind="stable")
        if at is None:
            pick = order
        else:  # samples bracketing each query, first of equal times (as interpolate_poses)
            ts = t[order]
            first = np.concatenate([[True], np.diff(ts) > 0])
            unique = order[first]
            right = np.searchsorted(ts[first], at)
            near = np.unique(np.clip(np.concatenate([right - 1, right]), 0, len(unique) - 1))
            pick = unique[near]
        values = np.frombuffer(self.values, dtype=np.float64).reshape(-1, 7)
        offsets = np.frombuffer(self.offsets, dtype=np.int64)
        for k in pick[offsets[pick] >= 0].tolist():
            values[k] = self._decode(
                self.mcap.pread(self.offsets[k], self.lengths[k]), self.times[k]
            )
            self.offsets[k] = -1
        picked = values[pick]
        with np.errstate(over="ignore", invalid="ignore"):
            norm = np.linalg.norm(picked[:, 3:], axis=1)
            bad = ~(np.abs(picked[:, :3]) < 1e9).all(axis=1) | ~((norm > 1e-6) & (norm < 1e6))
        if bad.any():
            raise RecordingError(
                f"a pose on topic {self.topic} at t={int(t[pick][bad][0])} has a position that is "
                "not finite or a quaternion that is not near unit length",
                self.mcap.path,
            )
        quats = picked[:, 3:] / norm[:, None]
        track = ix.PoseTrack(t[pick], picked[:, :3].copy(), quats)
        if at is None:
            self._full = track
        return track


def _first(item: tuple[int, Any]) -> int:
    return item[0]


def _decode(parse: Any, view: Any, topic: str, mcap: McapFile) -> Any:
    try:
        return parse(memoryview(view.buf)[view.start : view.end])
    except DecodeError:
        raise RecordingError(
            f"corrupt message on topic {topic} at t={view.log_time}", mcap.path
        ) from None


def _image_location(view: Any, topic: str, mcap: McapFile) -> tuple[int, int, int, int, int]:
    """(t, jpeg_offset, jpeg_length, chunk_offset, chunk_jpeg_offset) of a CompressedImage."""
    try:
        data_start, data_end, fmt = _compressed_image_payload(view.buf, view.start, view.end)
    except Corrupt as exc:
        raise RecordingError(
            f"corrupt image message on topic {topic} at t={view.log_time}: {exc}", mcap.path
        ) from None
    if fmt.lower() not in s.SUPPORTED_IMAGE_FORMATS:
        raise RecordingError(
            f"topic {topic} has an image in format {fmt!r}; expected one of "
            f"{', '.join(s.SUPPORTED_IMAGE_FORMATS)}",
            mcap.path,
        )
    shift = data_start - view.start
    file_offset = view.file_offset + shift if view.file_offset >= 0 else -1
    chunk_offset = view.chunk_offset
    chunk_data = view.chunk_payload_offset + shift if chunk_offset >= 0 else -1
    return view.log_time, file_offset, data_end - data_start, chunk_offset, chunk_data


def _varint(buf: bytes, pos: int, end: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= end or shift > 63:
            raise Corrupt("a protobuf varint is cut off")
        byte = buf[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if byte < 0x80:
            return result, pos
        shift += 7


def _compressed_image_payload(buf: bytes, pos: int, end: int) -> tuple[int, int, str]:
    """Offsets of foxglove.CompressedImage's `data` field (2) and its `format` (3), from the wire."""
    data: tuple[int, int] | None = None
    fmt = ""
    while pos < end:
        key, pos = _varint(buf, pos, end)
        number, wire = key >> 3, key & 7
        if wire == 0:
            _, pos = _varint(buf, pos, end)
        elif wire == 1:
            pos += 8
        elif wire == 5:
            pos += 4
        elif wire == 2:
            length, pos = _varint(buf, pos, end)
            if pos + length > end:
                raise Corrupt("a protobuf field runs past the message's end")
            if number == 2:
                data = (pos, pos + length)
            elif number == 3:
                fmt = bytes(buf[pos : pos + length]).decode("utf-8", "replace")
            pos += length
        else:
            raise Corrupt(f"protobuf wire type {wire} is not valid here")
    if pos != end:
        raise Corrupt("a protobuf field runs past the message's end")
    if data is None or data[0] == data[1]:
        raise Corrupt("the image has no data")
    return data[0], data[1], fmt


def _shared_led_names(path: Path, robots: dict[str, RobotDescription]) -> tuple[str, ...]:
    layouts = {rid: r.led_names for rid, r in robots.items()}
    distinct = set(layouts.values())
    if len(distinct) > 1:
        detail = "; ".join(f"{rid}: {', '.join(n)}" for rid, n in sorted(layouts.items()))
        raise RecordingError(f"mismatched LED layouts between robots ({detail})", path)
    return next(iter(distinct)) if distinct else ()


def _warn_notes(path: Path, notes: tuple[str, ...], layout: str = "") -> None:
    """Faults as "read by scanning: ..."; a valid file's layout as what it is, not a fault."""
    if notes:
        warnings.warn(f"{path}: read by scanning: {'; '.join(notes)}", stacklevel=4)
    elif layout:
        warnings.warn(
            f"{path}: a valid MCAP file that {layout}: read record by record, without an index",
            stacklevel=4,
        )


def _summary_to_dict(summary: FileSummary) -> dict[str, Any]:
    return {
        "topics": [[t.name, t.schema, t.message_count] for t in summary.topics],
        "metadata_names": list(summary.metadata_names),
        "indexed": summary.indexed,
        "compression": list(summary.compression),
        "start_ns": summary.start_ns,
        "end_ns": summary.end_ns,
        "notes": list(summary.notes),
        "layout": summary.layout,
    }


def _summary_from_dict(path: Path, data: dict[str, Any]) -> FileSummary:
    return FileSummary(
        path=path,
        topics=tuple(TopicInfo(str(n), str(sc), int(c)) for n, sc, c in data["topics"]),
        metadata_names=tuple(data["metadata_names"]),
        indexed=bool(data["indexed"]),
        compression=tuple(data["compression"]),
        start_ns=data["start_ns"],
        end_ns=data["end_ns"],
        notes=tuple(data["notes"]),
        layout=str(data["layout"]),  # a KeyError: a cache from before layouts, rebuilt
    )
