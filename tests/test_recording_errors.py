"""Bad input: every problem is one RecordingError line naming the file, never a traceback or hang."""

from __future__ import annotations

import contextlib
import struct
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from conftest import RECORDING_CAMERA, RECORDING_T0, WrittenRecording, recording_jpeg
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.writer import CompressionType, Writer

from ledpretext.errors import RecordingError
from ledpretext.recording import Recording, RecordingWriter, inspect_mcap
from ledpretext.recording import schemas as s
from ledpretext.recording.mcapfile import McapFile
from ledpretext.robots import LedSpec, RobotDescription, robomaster_s1


def open_error(path: Path) -> str:
    """The one-line message of the RecordingError that opening `path` raises."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(RecordingError) as info:
            Recording.open(path, write_cache=False)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: ")
    return info.value.problem


class RawRecording:
    """Writes MCAP files by hand with our schemas, to build recordings our writer refuses."""

    def __init__(self, path: Path, compression: CompressionType = CompressionType.NONE) -> None:
        self.file = open(path, "wb")  # noqa: SIM115
        self.mcap = Writer(self.file, compression=compression)
        self.mcap.start()
        self.channels: dict[str, int] = {}

    def robot(self, robot: RobotDescription) -> None:
        self.mcap.add_metadata(
            s.ROBOT_METADATA, {"robot_id": robot.robot_id, "description": robot.to_json()}
        )

    def message(self, topic: str, msg, t: int) -> None:
        if topic not in self.channels:
            schema = self.mcap.register_schema(
                type(msg).DESCRIPTOR.full_name, "protobuf", s.file_descriptor_set(type(msg))
            )
            self.channels[topic] = self.mcap.register_channel(topic, "protobuf", schema)
        self.mcap.add_message(self.channels[topic], t, msg.SerializeToString(), t)

    def pose(self, rid: str, t: int, x: float = 0.0) -> None:
        msg = PoseInFrame(frame_id="world")
        msg.pose.position.x = x
        msg.pose.orientation.w = 1.0
        self.message(f"/{rid}/pose", msg, t)

    def image(self, rid: str, t: int) -> None:
        jpeg = recording_jpeg(np.random.default_rng(t))
        self.message(f"/{rid}/camera/image", CompressedImage(data=jpeg, format="jpeg"), t)

    def calibration(self, rid: str, t: int) -> None:
        self.message(
            f"/{rid}/camera/calibration", s.calibration_message(rid, RECORDING_CAMERA, t), t
        )

    def leds(self, rid: str, t: int, on: list[bool], names: list[str] | None = None) -> None:
        msg = s.LedState(robot_id=rid, names=names or [], on=on)
        self.message(f"/{rid}/leds", msg, t)

    def close(self) -> None:
        self.mcap.finish()
        self.file.close()


def valid_raw(path: Path, skip: str = "") -> RawRecording:
    """A minimal valid two-robot recording, less the part named by `skip`."""
    raw = RawRecording(path)
    for rid in ("A", "B"):
        raw.robot(robomaster_s1(rid))
    if skip != "calibration":
        raw.calibration("A", 1)
    for k in range(3):
        raw.pose("A", 10 + k)
        if skip != "pose B":
            raw.pose("B", 10 + k, x=2.0)
        raw.image("A", 11 + k)
    return raw


def test_raw_helper_makes_a_valid_recording(tmp_path: Path):
    path = tmp_path / "ok.mcap"
    valid_raw(path).close()
    with Recording.open(path) as rec:
        assert len(rec) == 3


# --- not an MCAP, truncated, corrupt ---


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        (b"", "bad magic"),
        (b"hello world, this is no mcap file at all", "bad magic"),
        (b"\x89PNG\r\n\x1a\n" + bytes(100), "bad magic"),
        (b"version https://git-lfs.github.com/spec/v1\noid sha256:00\nsize 1\n", "Git LFS"),
        (b"\x89MCAP0\r\n", "truncated"),
        (b"\x89MCAP0\r\n\x01\xff\xff\xff\xff\x00\x00\x00\x00", "truncated"),
    ],
)
def test_not_an_mcap_or_cut_short(tmp_path: Path, content: bytes, problem: str):
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    assert problem in open_error(path)


def test_missing_file(tmp_path: Path):
    assert "cannot open" in open_error(tmp_path / "nope.mcap")


def test_a_folder(tmp_path: Path):
    assert "not a regular file" in open_error(tmp_path)


def first_chunk(path: Path) -> tuple[int, int]:
    mcap = McapFile(path)
    try:
        assert mcap._summary is not None
        ref = mcap._summary.chunks[0]
        return ref.offset, ref.length
    finally:
        mcap.close()


def test_corrupt_chunk_fails_its_crc(written_recording: WrittenRecording):
    path = written_recording.path
    offset, length = first_chunk(path)
    data = bytearray(path.read_bytes())
    data[offset + length // 2 : offset + length // 2 + 8] = b"\xde\xad\xbe\xef" * 2
    path.write_bytes(bytes(data))
    problem = open_error(path)
    assert "corrupt chunk" in problem and "CRC" in problem and str(offset) in problem


def test_corrupt_chunk_without_crc(written_recording: WrittenRecording):
    path = written_recording.path
    offset, _ = first_chunk(path)
    data = bytearray(path.read_bytes())
    crc_at = offset + 9 + 8 + 8 + 8
    data[crc_at : crc_at + 4] = bytes(4)  # CRC 0: not checked
    (compression_length,) = struct.unpack_from("<I", data, crc_at + 4)
    pos = crc_at + 4 + 4 + compression_length + 8  # the chunk's first record
    (records_length,) = struct.unpack_from("<Q", data, pos - 8)
    messages = []
    while pos < crc_at + 4 + 4 + compression_length + 8 + records_length:
        if data[pos] == 0x05:
            messages.append(pos)
        pos += 9 + struct.unpack_from("<Q", data, pos + 1)[0]
    for pos in messages:  # every message's length now points far past the chunk
        data[pos + 1 : pos + 9] = struct.pack("<Q", 1 << 40)
    path.write_bytes(bytes(data))
    assert "corrupt" in open_error(path)


def test_garbage_over_a_chunk_header(written_recording: WrittenRecording):
    path = written_recording.path
    offset, _ = first_chunk(path)
    data = bytearray(path.read_bytes())
    data[offset : offset + 40] = b"\xff" * 40
    path.write_bytes(bytes(data))
    assert "corrupt" in open_error(path)


def test_corrupt_lz4_chunk(recording_factory):
    w = recording_factory(compression="lz4")
    offset, length = first_chunk(w.path)
    data = bytearray(w.path.read_bytes())
    data[offset + 60 : offset + 200] = bytes(140)
    w.path.write_bytes(bytes(data))
    assert "corrupt chunk" in open_error(w.path)


def test_summary_garbage_falls_back_to_a_scan(written_recording: WrittenRecording):
    path = written_recording.path
    data = bytearray(path.read_bytes())
    footer_at = len(data) - 8 - 29
    (summary_start,) = struct.unpack_from("<Q", data, footer_at + 9)
    data[summary_start : summary_start + 30] = b"\x07" * 30
    path.write_bytes(bytes(data))
    with pytest.warns(UserWarning, match="summary"), Recording.open(path) as rec:
        assert len(rec) == 40


# --- unfinished files: read by scanning, with a warning ---


def unfinished_copy(tmp_path: Path, frames: int = 30) -> Path:
    """A recording whose writer stopped before the summary and footer, as a recorder killed
    mid-run leaves it (chunks on disk, no end)."""
    robots = [robomaster_s1("A"), robomaster_s1("B")]
    path = tmp_path / "whole.mcap"
    writer = RecordingWriter(path, robots, {"A": RECORDING_CAMERA}, chunk_size=2048)
    for k in range(frames):
        for rid in "AB":
            writer.write_pose(rid, RECORDING_T0 + k * 1000, (k * 0.01, 0, 0), (0, 0, 0, 1))
        writer.write_image(
            "A",
            RECORDING_T0 + k * 1000 + 1,
            recording_jpeg(np.random.default_rng(k)),
        )
    writer._mcap.flush()
    writer._file.flush()
    crashed = tmp_path / "crashed.mcap"
    crashed.write_bytes(path.read_bytes())
    writer.close()
    return crashed


def test_unfinished_file_without_footer_is_scanned(tmp_path: Path):
    crashed = unfinished_copy(tmp_path)
    with (
        pytest.warns(UserWarning, match=f"{crashed}.*(footer|magic)"),
        Recording.open(crashed) as rec,
    ):
        assert len(rec) == 30
        assert not rec.info().indexed


def test_truncated_mid_chunk_keeps_complete_messages(recording_factory):
    w = recording_factory(chunk_size=1 << 22)  # one big chunk
    data = w.path.read_bytes()
    offset, length = first_chunk(w.path)
    cut = w.path.with_name("cut.mcap")
    cut.write_bytes(data[: offset + int(length * 0.7)])
    with pytest.warns(UserWarning, match="truncated inside the chunk"), Recording.open(cut) as rec:
        n = len(rec)
        assert 0 < n < 40
        whole = Recording.open(w.path)
        # every kept row equals the same row of the complete file
        assert rec.index["t_ns"].tolist() == whole.index["t_ns"].iloc[:n].tolist()
        assert rec.jpeg(n - 1) == whole.jpeg(n - 1)
        whole.close()


def test_truncated_lz4_mid_chunk_keeps_complete_messages(recording_factory):
    w = recording_factory(compression="lz4", chunk_size=1 << 22)
    data = w.path.read_bytes()
    offset, length = first_chunk(w.path)
    cut = w.path.with_name("cut.mcap")
    cut.write_bytes(data[: offset + int(length * 0.8)])
    with pytest.warns(UserWarning, match="truncated"), Recording.open(cut) as rec:
        assert 0 < len(rec) < 40
        assert rec.image(len(rec) - 1).shape == (90, 160, 3)


@pytest.mark.parametrize("fraction", [0.0, 0.02, 0.3, 0.95, 0.999])
def test_any_truncation_is_a_warning_or_one_error(written_recording: WrittenRecording, fraction):
    data = written_recording.path.read_bytes()
    cut = written_recording.path.with_name("cut.mcap")
    cut.write_bytes(data[: max(9, int(len(data) * fraction))])
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        try:
            Recording.open(cut, write_cache=False).close()
        except RecordingError as exc:
            assert "\n" not in str(exc) and str(cut) in str(exc)


# --- a well-formed MCAP that is not a valid recording ---


def test_no_camera_topics(tmp_path: Path):
    path = tmp_path / "poses.mcap"
    raw = RawRecording(path)
    raw.robot(robomaster_s1("A"))
    raw.pose("A", 1)
    raw.close()
    assert "no camera topics" in open_error(path)
    assert inspect_mcap(path).camera_topics == ()


def test_camera_topic_without_frames(tmp_path: Path):
    path = tmp_path / "empty.mcap"
    raw = RawRecording(path)
    for rid in ("A", "B"):
        raw.robot(robomaster_s1(rid))
    raw.calibration("A", 1)
    raw.pose("A", 2)
    raw.pose("B", 2)
    raw.mcap.register_channel("/A/camera/image", "protobuf", 0)  # declared, never used
    raw.close()
    assert "no camera frames" in open_error(path)


def test_no_robot_descriptions(tmp_path: Path):
    path = tmp_path / "anon.mcap"
    raw = RawRecording(path)
    raw.image("A", 1)
    raw.close()
    assert "no robot descriptions" in open_error(path)


def test_robot_without_pose_topic(tmp_path: Path):
    path = tmp_path / "nopose.mcap"
    valid_raw(path, skip="pose B").close()
    problem = open_error(path)
    assert "'B' has no pose messages" in problem and "/B/pose" in problem


def test_camera_without_calibration(tmp_path: Path):
    path = tmp_path / "nocal.mcap"
    valid_raw(path, skip="calibration").close()
    problem = open_error(path)
    assert "'A' has no calibration" in problem and "/A/camera/calibration" in problem


def test_message_from_unknown_robot(tmp_path: Path):
    path = tmp_path / "stranger.mcap"
    raw = valid_raw(path)
    raw.pose("C", 20)
    raw.close()
    problem = open_error(path)
    assert "unknown robot 'C'" in problem and "/C/pose" in problem


def test_mismatched_led_count(tmp_path: Path):
    path = tmp_path / "leds.mcap"
    raw = valid_raw(path)
    raw.leds("B", 12, [True, False, True])
    raw.close()
    problem = open_error(path)
    assert "mismatched LED counts" in problem and "'B'" in problem and "4 LEDs" in problem


def test_led_message_with_other_names(tmp_path: Path):
    path = tmp_path / "names.mcap"
    raw = valid_raw(path)
    raw.leds("B", 12, [True] * 4, names=["a", "b", "c", "d"])
    raw.close()
    assert "names LEDs" in open_error(path)


def test_led_names_in_another_order_are_reordered(tmp_path: Path):
    path = tmp_path / "order.mcap"
    raw = valid_raw(path)
    raw.leds("B", 12, [True, False, False, False], names=["tr", "tl", "bb", "bf"])
    raw.close()
    with Recording.open(path) as rec:
        t, states = rec.led_events("B")
        assert states.tolist() == [[False, False, False, True]]  # bf, bb, tl, tr


def test_mismatched_led_layouts(tmp_path: Path):
    a = robomaster_s1("A")
    b = RobotDescription("B", (LedSpec("front", (0.1, 0, 0.1), 0.0),), camera_mount=a.camera_mount)
    path = tmp_path / "layouts.mcap"
    with RecordingWriter(path, [a, b], {"A": RECORDING_CAMERA}) as w:
        for rid in "AB":
            w.write_pose(rid, 1, (0, 0, 0), (0, 0, 0, 1))
        w.write_image("A", 2, recording_jpeg(np.random.default_rng(0)))
    assert "mismatched LED layouts" in open_error(path)


def test_wrong_schema_on_a_topic(tmp_path: Path):
    path = tmp_path / "schema.mcap"
    raw = valid_raw(path)
    raw.message("/B/leds", PoseInFrame(), 12)
    raw.close()
    problem = open_error(path)
    assert "/B/leds" in problem and "foxglove.PoseInFrame" in problem and "LedState" in problem


def test_only_one_robot(tmp_path: Path):
    path = tmp_path / "alone.mcap"
    raw = RawRecording(path)
    raw.robot(robomaster_s1("A"))
    raw.calibration("A", 1)
    raw.pose("A", 2)
    raw.image("A", 3)
    raw.close()
    assert "peer robot" in open_error(path)


def test_bad_robot_description(tmp_path: Path):
    path = tmp_path / "desc.mcap"
    raw = valid_raw(path)
    raw.mcap.add_metadata(s.ROBOT_METADATA, {"robot_id": "C", "description": "{not json"})
    raw.close()
    assert "bad description of robot 'C'" in open_error(path)


def test_newer_format_version(tmp_path: Path):
    path = tmp_path / "future.mcap"
    raw = valid_raw(path)
    raw.mcap.add_metadata(s.RECORDING_METADATA, {"format_version": "7.0"})
    raw.close()
    assert "format 7.0" in open_error(path)


def test_corrupt_pose_message(tmp_path: Path):
    path = tmp_path / "pose.mcap"
    raw = valid_raw(path)
    raw.mcap.add_message(raw.channels["/B/pose"], 30, b"\xff\xff\xff\xff", 30)
    raw.close()
    assert "corrupt message on topic /B/pose" in open_error(path)


def test_undecodable_image_at_fetch(tmp_path: Path):
    path = tmp_path / "img.mcap"
    raw = valid_raw(path)
    raw.message("/A/camera/image", CompressedImage(data=b"\xff\xd8 not really", format="jpeg"), 20)
    raw.close()
    with Recording.open(path) as rec, pytest.raises(RecordingError, match="does not decode"):
        rec.image(len(rec) - 1)


def test_unsupported_image_format(tmp_path: Path):
    path = tmp_path / "h264.mcap"
    raw = valid_raw(path)
    raw.message("/A/camera/image", CompressedImage(data=b"\x00\x00\x01", format="h264"), 20)
    raw.close()
    assert "format 'h264'" in open_error(path)


def test_unsupported_chunk_compression(recording_factory):
    w = recording_factory(compression="lz4")
    data = w.path.read_bytes()
    assert data.count(b"\x03\x00\x00\x00lz4") > 1  # the compression string of each chunk
    w.path.write_bytes(data.replace(b"\x03\x00\x00\x00lz4", b"\x03\x00\x00\x00xz9"))
    assert "unsupported compression 'xz9'" in open_error(w.path)


def test_zstd_chunks_are_read(tmp_path: Path, monkeypatch):
    pytest.importorskip("zstandard", reason="the mcap writer needs zstandard to write zstd")
    path = tmp_path / "zstd.mcap"
    raw = RawRecording(path, compression=CompressionType.ZSTD)
    for rid in ("A", "B"):
        raw.robot(robomaster_s1(rid))
    raw.calibration("A", 1)
    raw.pose("A", 2)
    raw.pose("B", 2)
    raw.image("A", 3)
    raw.close()
    with Recording.open(path, write_cache=False) as rec:
        assert rec.info().compression == ("zstd",)
        assert rec.image(0).shape == (90, 160, 3)
    monkeypatch.setitem(sys.modules, "zstandard", None)  # as where it is not installed
    assert "install the 'zstandard' package" in open_error(path)


# --- fuzzing: damage anywhere never escapes as another exception, never hangs ---


@settings(  # derandomized, no deadline: the same examples every run, never timed
    max_examples=150,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(data=st.data())
def test_random_damage(tmp_path: Path, data):
    compression = data.draw(st.sampled_from(["none", "lz4"]))
    source = tmp_path / f"source-{compression}.mcap"
    if not source.exists():
        from conftest import write_test_recording

        write_test_recording(source, duration_s=1.2, chunk_size=4096, compression=compression)
    content = bytearray(source.read_bytes())
    if data.draw(st.booleans()):  # chunk CRCs off: the damage reaches the record parsers
        mcap = McapFile(source)
        assert mcap._summary is not None
        for ref in mcap._summary.chunks:
            content[ref.offset + 33 : ref.offset + 37] = bytes(4)
        mcap.close()
    for _ in range(data.draw(st.integers(1, 4))):
        at = data.draw(st.integers(0, len(content) - 1))
        n = data.draw(st.integers(1, 16))
        content[at : at + n] = data.draw(st.binary(min_size=n, max_size=n))
    if data.draw(st.booleans()):
        content = content[: data.draw(st.integers(0, len(content)))]
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(content))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            rec = Recording.open(damaged, write_cache=False)
        except RecordingError as exc:
            assert "\n" not in str(exc)
            return
        with rec:
            if len(rec):
                for row in range(0, len(rec), 3):
                    with contextlib.suppress(RecordingError):
                        rec.image(row)
                with contextlib.suppress(RecordingError):  # poses decode lazily
                    rec.poses(rec.index["camera"].iloc[0])


def test_the_cli_prints_a_scan_warning_as_one_line(tmp_path: Path, capsys) -> None:
    from ledpretext.cli import main

    crashed = unfinished_copy(tmp_path, frames=10)
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        assert main(["info", str(crashed)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"warning: {crashed}: read by scanning: ")
