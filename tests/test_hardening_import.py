"""Hardening of the importers, synth and the Rerun export (issue 32, items 1, 2, 6-12).

Each bad input gives one line `ledpretext: error: ...` and exit 2; an output that is an input,
or whose folder does not exist, is refused before anything is read; a failure or a full disk
half-way leaves neither the output nor its temporary file.
"""

from __future__ import annotations

import errno
import importlib
import io
import re
from pathlib import Path
from typing import Any

import cv2
import h5py
import numpy as np
import pandas as pd
import pytest
from conftest import write_test_recording
from test_import_h5 import write_authors_h5
from test_import_ros2 import EXAMPLE_MAP, Scene, T, bag_messages, header, write_bag

from ledpretext.cli import main
from ledpretext.data import jpeg_size
from ledpretext.errors import ConfigError, SourceError
from ledpretext.fsio import OutputError
from ledpretext.io import h5 as h5_module
from ledpretext.io import ros2 as ros2_module
from ledpretext.io.h5 import H5ImportConfig, import_h5
from ledpretext.io.rerun_export import RerunExportConfig, export_rerun
from ledpretext.io.ros2 import import_ros2, load_topic_map
from ledpretext.synth import SynthConfig, generate, write_truth

rosbags = pytest.importorskip("rosbags")
from rosbags.rosbag2 import StoragePlugin  # noqa: E402

WRITER_MODULE = importlib.import_module("ledpretext.recording.writer")
GENERATE_MODULE = importlib.import_module("ledpretext.synth.generate")  # the package's
# `generate` attribute is the function of that name
scene = importlib.import_module("test_import_ros2").scene  # the synthetic scene bags come from
TINY_SYNTH = ["--minutes", "0.03", "--width", "48", "--height", "32"]


PROGRESS_BAR = re.compile(r"^[\w ]+: +\d+%\|")  # tqdm's bar, redrawn after carriage returns


def one_line_error(capsys: pytest.CaptureFixture[str], code: int) -> str:
    """The CLI's stderr, checked to be one `ledpretext: error:` line (besides a progress bar,
    closed before it) with exit 2."""
    err = capsys.readouterr().err
    assert code == 2, err
    lines = [line for line in re.split(r"[\r\n]", err) if line and not PROGRESS_BAR.match(line)]
    assert len(lines) == 1 and lines[0].startswith("ledpretext: error: "), err
    assert err.endswith(lines[0] + "\n") and "Traceback" not in err, err
    return lines[0]


def leftovers(folder: Path) -> list[str]:
    """Files the atomic writers may have left: their hidden `.partial` temporaries."""
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".partial"))


@pytest.fixture(scope="module")
def mcap_bag(scene: Scene, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_bag(
        tmp_path_factory.mktemp("bag") / "bag", bag_messages(scene), StoragePlugin.MCAP
    )


@pytest.fixture
def h5_file(tmp_path: Path) -> Path:
    write_authors_h5(tmp_path / "data.h5", n=8)
    return tmp_path / "data.h5"


# --- a full disk, simulated without root: writes fail after a byte budget ---


class FullDisk(io.FileIO):
    """A file on a disk with `budget` bytes left: writes past it fail with ENOSPC."""

    budget = 20_000

    def write(self, data: Any) -> int:
        if self.tell() + len(data) > self.budget:
            raise OSError(errno.ENOSPC, "No space left on device")
        return super().write(data)


def full_disk_open(path: Any, mode: str = "r", *args: Any, **kwargs: Any) -> Any:
    assert mode == "wb"
    return io.BufferedWriter(FullDisk(path, "wb"))


@pytest.fixture
def recording_disk_full(monkeypatch: pytest.MonkeyPatch) -> None:
    """RecordingWriter's file fills the disk after 20 kB (the temporary file really exists)."""
    monkeypatch.setattr(WRITER_MODULE, "open", full_disk_open, raising=False)


# --- item 1, 2, 6: damaged bags and maps, HDF5 folders ---


def test_an_mcap_of_only_the_magic_is_one_line(tmp_path: Path, capsys):
    bag = tmp_path / "magic.mcap"
    bag.write_bytes(b"\x89MCAP0\r\n")
    with pytest.raises(SourceError, match="not a readable rosbag2 bag"):
        import_ros2(bag, EXAMPLE_MAP, tmp_path / "out.mcap")
    code = main(["import", "ros2", str(bag), "--map", str(EXAMPLE_MAP), "-o", str(tmp_path / "o")])
    assert str(bag) in one_line_error(capsys, code)
    assert not (tmp_path / "o").exists() and not leftovers(tmp_path)


def test_a_binary_topic_map_is_one_line(mcap_bag: Path, tmp_path: Path, capsys):
    binary = tmp_path / "map.toml"
    binary.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(SourceError, match="not a text file"):
        load_topic_map(binary)
    out = tmp_path / "out.mcap"
    code = main(["import", "ros2", str(mcap_bag), "--map", str(binary), "-o", str(out)])
    assert "map.toml: not a text file" in one_line_error(capsys, code)


def test_a_bag_with_a_broken_metadata_yaml_is_one_line(tmp_path: Path, capsys):
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: [\n")
    code = main(["import", "ros2", str(bag), "--map", str(EXAMPLE_MAP), "-o", str(tmp_path / "o")])
    err = one_line_error(capsys, code)
    assert "not a readable rosbag2 bag" in err and "metadata.yaml" in err


def test_import_h5_of_a_folder_is_one_line(tmp_path: Path, capsys):
    code = main(["import", "h5", str(tmp_path), "-o", str(tmp_path / "out.mcap")])
    assert "a folder, not an HDF5 file" in one_line_error(capsys, code)


def test_an_hdf5_error_is_one_line(tmp_path: Path, capsys):
    (tmp_path / "text.h5").write_text("not hdf5\n" * 10)
    code = main(["import", "h5", str(tmp_path / "text.h5"), "-o", str(tmp_path / "out.mcap")])
    assert "not a readable HDF5 file" in one_line_error(capsys, code)


# --- item 7: an output that is an input is refused and the input kept ---


def test_ros2_output_that_is_an_input_is_refused(mcap_bag: Path, tmp_path: Path, capsys):
    mcap_file = next(mcap_bag.glob("*.mcap"))
    topic_map = tmp_path / "map.toml"
    topic_map.write_bytes(EXAMPLE_MAP.read_bytes())
    before = {p: p.read_bytes() for p in (mcap_file, topic_map)}
    for bag, out in ((mcap_file, mcap_file), (mcap_bag, mcap_file), (mcap_bag, topic_map)):
        with pytest.raises(ConfigError, match="out: the output .* would overwrite the input"):
            import_ros2(bag, topic_map, out)
    code = main(["import", "ros2", str(mcap_file), "--map", str(topic_map), "-o", str(mcap_file)])
    one_line_error(capsys, code)
    assert {p: p.read_bytes() for p in before} == before


def test_h5_output_that_is_the_input_is_refused(h5_file: Path, capsys):
    before = h5_file.read_bytes()
    with pytest.raises(ConfigError, match="would overwrite the input"):
        import_h5(h5_file, h5_file, H5ImportConfig(progress=False))
    code = main(["import", "h5", str(h5_file), "-o", str(h5_file), "--no-progress"])
    one_line_error(capsys, code)
    assert h5_file.read_bytes() == before


def test_rerun_output_that_is_the_recording_is_refused(tmp_path: Path):
    written = write_test_recording(tmp_path / "rec.mcap", duration_s=2.0)
    before = written.path.read_bytes()
    with pytest.raises(ConfigError, match="would overwrite the input"):
        export_rerun(written.path, written.path, RerunExportConfig(progress=False))
    assert written.path.read_bytes() == before


# --- item 8: -o in a missing folder is refused before the first pass ---


def never_called(*args: Any, **kwargs: Any) -> Any:
    raise AssertionError("the input was read before the output folder was checked")


def test_missing_output_folder_is_refused_before_reading(
    mcap_bag: Path, h5_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
):
    monkeypatch.setattr(ros2_module, "_first_pass", never_called)
    monkeypatch.setattr(h5_module, "_read_dataset", never_called)
    monkeypatch.setattr(GENERATE_MODULE, "prepare", never_called)
    out = tmp_path / "no" / "such" / "out.mcap"
    with pytest.raises(ConfigError, match=r"out: the folder .*/no/such does not exist"):
        import_ros2(mcap_bag, EXAMPLE_MAP, out)
    with pytest.raises(ConfigError, match="does not exist"):
        import_h5(h5_file, out, H5ImportConfig(progress=False))
    with pytest.raises(ConfigError, match="does not exist"):
        generate(SynthConfig(minutes=0.03, width=48, height=32), out, progress=False)
    written = write_test_recording(tmp_path / "rec.mcap", duration_s=2.0)
    with pytest.raises(ConfigError, match="does not exist"):
        export_rerun(written.path, tmp_path / "no" / "x.rrd", RerunExportConfig(progress=False))
    code = main(["import", "h5", str(h5_file), "-o", str(out), "--no-progress"])
    assert "does not exist" in one_line_error(capsys, code)
    assert not (tmp_path / "no").exists()


# --- item 9: a NaN pose in HDF5 ---


@pytest.mark.parametrize("key", ["RM2_pose", "RM6_camera_pose"])
def test_a_nan_pose_in_hdf5_is_one_line(h5_file: Path, key: str, capsys):
    with h5py.File(h5_file, "r+") as f:
        values = f[key][:]
        values[3, 0] = np.nan
        f[key][...] = values
    out = h5_file.with_name("out.mcap")
    with pytest.raises(SourceError, match=f"'{key}' sample 3 has a value that is not finite"):
        import_h5(h5_file, out, H5ImportConfig(progress=False))
    code = main(["import", "h5", str(h5_file), "-o", str(out), "--no-progress"])
    one_line_error(capsys, code)
    assert not out.exists()


# --- item 10: a JPEG whose size differs from its CameraInfo ---


def test_jpeg_size_reads_the_frame_header():
    for w, h in ((160, 90), (641, 359)):
        for flags in ([], [cv2.IMWRITE_JPEG_PROGRESSIVE, 1]):
            ok, data = cv2.imencode(".jpg", np.zeros((h, w, 3), np.uint8), flags)
            assert ok and jpeg_size(data.tobytes()) == (w, h)
    assert jpeg_size(b"\xff\xd8") is None and jpeg_size(b"\xff\xd8\xff\xda\x00\x08") is None


def test_a_jpeg_of_another_size_than_its_camera_info_is_refused(
    scene: Scene, tmp_path: Path, capsys
):
    messages = []
    for t, topic, msgtype, msg in bag_messages(scene):
        if topic == "/rm1/camera/image_raw/compressed":
            bgr = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
            ok, jpeg = cv2.imencode(".jpg", cv2.resize(bgr, (120, 68)))
            assert ok
            msg = T["sensor_msgs/msg/CompressedImage"](
                header=msg.header, format="jpeg", data=np.frombuffer(jpeg.tobytes(), np.uint8)
            )
        messages.append((t, topic, msgtype, msg))
    bag = write_bag(tmp_path / "resized", messages, StoragePlugin.MCAP)
    out = tmp_path / "out.mcap"
    cam = scene.synth.cam
    with pytest.raises(SourceError, match=f"120x68 but its CameraInfo says {cam.width}x"):
        import_ros2(bag, EXAMPLE_MAP, out)
    assert not out.exists() and not leftovers(tmp_path)


# --- item 11: a failed import leaves no recording that `info` could open ---


def test_a_ros2_import_failing_half_way_leaves_no_recording(scene: Scene, tmp_path: Path, capsys):
    """The last raw frame of RM2 has the wrong size: pass two fails after writing most frames."""
    messages = bag_messages(scene)
    last = max(k for k, m in enumerate(messages) if m[1] == "/rm2/camera/image_raw")
    t, topic, msgtype, msg = messages[last]
    small = np.zeros((10, 12, 3), np.uint8)
    messages[last] = (
        t,
        topic,
        msgtype,
        T["sensor_msgs/msg/Image"](
            header=header(t, "rm2/camera_optical_frame"),
            height=10,
            width=12,
            encoding="rgb8",
            is_bigendian=0,
            step=36,
            data=small.reshape(-1),
        ),
    )
    bag = write_bag(tmp_path / "late_fault", messages, StoragePlugin.MCAP)
    out = tmp_path / "out.mcap"
    code = main(["import", "ros2", str(bag), "--map", str(EXAMPLE_MAP), "-o", str(out)])
    assert "12x10 but its CameraInfo says" in one_line_error(capsys, code)
    assert not out.exists() and not leftovers(tmp_path)
    assert main(["info", str(out)]) == 2  # nothing that looks like a recording is left


def test_an_h5_import_failing_half_way_leaves_no_recording(
    h5_file: Path, monkeypatch: pytest.MonkeyPatch
):
    real_jpeg = h5_module._jpeg
    calls = []

    def fails_on_the_sixth(rgb: np.ndarray, quality: int) -> bytes:
        calls.append(1)
        if len(calls) == 6:
            raise SourceError("an image could not be encoded as JPEG")
        return real_jpeg(rgb, quality)

    monkeypatch.setattr(h5_module, "_jpeg", fails_on_the_sixth)
    out = h5_file.with_name("out.mcap")
    with pytest.raises(SourceError, match="could not be encoded"):
        import_h5(h5_file, out, H5ImportConfig(progress=False))
    assert len(calls) == 6 and not out.exists() and not leftovers(h5_file.parent)


def test_an_interrupted_synth_leaves_no_recording(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    real_render = GENERATE_MODULE.render_frame
    calls = []

    def interrupted(*args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real_render(*args, **kwargs)

    monkeypatch.setattr(GENERATE_MODULE, "render_frame", interrupted)
    out = tmp_path / "synth.mcap"
    with pytest.raises(KeyboardInterrupt):
        generate(SynthConfig(minutes=0.03, width=48, height=32), out, progress=False)
    assert not out.exists() and not leftovers(tmp_path)


# --- item 12: a full disk ---


def test_disk_full_during_synth(tmp_path: Path, recording_disk_full: None, capsys):
    out = tmp_path / "synth.mcap"
    code = main(["synth", str(out), *TINY_SYNTH])
    err = one_line_error(capsys, code)
    assert f"{out}: no space left on device writing it" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_disk_full_writing_the_synth_truth(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    def fills_the_disk(self: pd.DataFrame, path: Any, **kwargs: Any) -> None:
        Path(path).write_bytes(b"PAR1" + b"\0" * 100)  # what a writer gets out before ENOSPC
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(pd.DataFrame, "to_parquet", fills_the_disk)
    with pytest.raises(OutputError, match="no space left on device"):
        write_truth(pd.DataFrame({"t_ns": [1, 2]}), tmp_path / "synth.mcap")
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_disk_full_during_an_h5_import(h5_file: Path, recording_disk_full: None, capsys):
    out = h5_file.with_name("out.mcap")
    code = main(["import", "h5", str(h5_file), "-o", str(out), "--no-progress"])
    assert "out.mcap: no space left on device writing it" in one_line_error(capsys, code)
    assert not out.exists() and not leftovers(h5_file.parent)


def test_disk_full_during_a_ros2_import(
    mcap_bag: Path, tmp_path: Path, recording_disk_full: None, capsys
):
    out = tmp_path / "out.mcap"
    code = main(["import", "ros2", str(mcap_bag), "--map", str(EXAMPLE_MAP), "-o", str(out)])
    assert "out.mcap: no space left on device writing it" in one_line_error(capsys, code)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_disk_full_during_the_rerun_export(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys):
    written = write_test_recording(tmp_path / "rec.mcap", duration_s=2.0)
    out = tmp_path / "rec.rrd"
    real_write_bytes = Path.write_bytes

    def fills_the_disk(self: Path, data: bytes) -> int:
        if not self.name.startswith(f".{out.name}."):
            return real_write_bytes(self, data)
        real_write_bytes(self, data[:1000])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Path, "write_bytes", fills_the_disk)
    code = main(["export", "rerun", str(written.path), "-o", str(out), "--no-progress"])
    assert "rec.rrd: no space left on device writing it" in one_line_error(capsys, code)
    assert not out.exists() and not leftovers(tmp_path)


# --- HDF5 metadata that libhdf5 never finishes reading ---


def test_a_metadata_walk_that_does_not_return_is_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    source = tmp_path / "stuck.h5"
    write_authors_h5(source, n=2)
    monkeypatch.setattr(h5_module, "_METADATA_WALK", "import time; time.sleep(600)")
    monkeypatch.setattr(h5_module, "METADATA_TIMEOUT_S", 1.0)
    out = tmp_path / "out.mcap"
    with pytest.raises(SourceError, match="damaged HDF5 metadata"):
        import_h5(source, out, H5ImportConfig(progress=False))
    assert not out.exists()


# One byte of the small file below that makes libhdf5 loop forever reading the 'RIDs' attribute
# (found by fuzzing); the offset holds for the file h5py writes today, pinned by its hash.
STUCK_FILE_SHA256 = "79040cea5bb6bb6b"
STUCK_OFFSET = 2121


def test_a_file_whose_attributes_libhdf5_never_finishes_is_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import hashlib

    from test_fuzz_import import write_mutated

    data = write_authors_h5(tmp_path / "base.h5", n=6)
    data["image"] = np.ascontiguousarray(data["image"][:, ::40, ::40])
    source = tmp_path / "damaged.h5"
    write_mutated(source, data, [])
    content = bytearray(source.read_bytes())
    if hashlib.sha256(content).hexdigest()[:16] != STUCK_FILE_SHA256:
        pytest.skip("this h5py writes other bytes than the ones the damaged offset was found in")
    content[STUCK_OFFSET] = 1
    source.write_bytes(bytes(content))
    monkeypatch.setattr(h5_module, "METADATA_TIMEOUT_S", 10.0)  # the sound walk takes < 1 s
    out = tmp_path / "out.mcap"
    with pytest.raises(SourceError, match="did not finish"):
        import_h5(source, out, H5ImportConfig(progress=False))
    assert not out.exists()
