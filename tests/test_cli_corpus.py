"""The CLI's bad-input corpus (issue 32, "What it must show"): hundreds of bad inputs over the nine
sub-commands (synth, info, train, eval, audit, audit-export, import ros2, import h5, export
rerun), each run in process through `ledpretext.cli.main`.

Every case must end with exit code 0 or 2, never a traceback; on exit 2 the error is one line
(`ledpretext: error: ...`; tyro's own usage box for an argument it cannot parse is the one other
form); and no file appears or changes in the case's folder or the shared inputs except complete
outputs of a command that succeeded. The inputs are built here: zero-byte, truncated, binary and
garbage files under every suffix a command reads, directories and missing paths where files are
expected, hostile paths, out-of-range and NaN numbers, outputs that are inputs or lie in missing
folders, and the specific files of items 1-11, 16 and 21 of the issue. Nothing trains for real:
a train case fails validation before its first step (a per-case alarm bounds any that does not).
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
import os
import pickle
import re
import shutil
import signal
import sqlite3
import traceback
import types
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from test_app_site import dashboard_site

from ledpretext.cli import main

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE_MAP = ROOT / "docs" / "examples" / "robomaster_topics.toml"
CASE_SECONDS = 15  # a case still running then is a failure (it got past validation)
MCAP_MAGIC = b"\x89MCAP0\r\n"
# Caches a command may write beside a valid input (the recording index, the predictor's ONNX
# export) are not outputs, so they are left out of the "nothing new" check.
# SQLite's own -wal/-shm/-journal siblings of a store come and go with its connections.
CACHE = re.compile(r"\.index\.parquet$|\.mcap\.index\.|\.onnx$|\.sqlite-(wal|shm|journal)$")
PROGRESS = re.compile(r"\d+%\||\d+/\d+ \[|it/s|s/it")


# ============================================================================================
# The inputs: good files to start from and bad files of every kind
# ============================================================================================


def build_inputs(root: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    """Every shared input below `root` ({I} in a case's argv), from the dashboard test site's
    recording and checkpoint."""
    site = dashboard_site(tmp_path_factory)
    root.mkdir(parents=True, exist_ok=True)
    shutil.copy2(site.data / site.recording, root / "rec.mcap")
    shutil.copy2(site.runs / site.checkpoint, root / "best.safetensors")
    shutil.copytree(
        site.runs / "tiny", root / "run", ignore=shutil.ignore_patterns("eval", "*.onnx")
    )
    shutil.copy2(EXAMPLE_MAP, root / "map.toml")
    write_store(root / "store.sqlite")
    (root / "exclude.csv").write_text("recording,row,led\nrec.mcap,3,\nrec.mcap,4,bf\n")
    write_configs(root)
    write_h5_files(root)
    write_bags(root)
    write_unchunked(root / "rec.mcap", root / "unchunked.mcap")
    write_bad_files(root)


def write_store(path: Path) -> None:
    from ledpretext.audit import AuditStore

    with AuditStore(path).connect():
        pass  # the schema only: a valid store without audits


def write_configs(root: Path) -> None:
    from ledpretext.configio import to_dict
    from ledpretext.evaluate import EvalConfig

    train = json.loads((root / "run" / "config.json").read_text())
    (root / "train.json").write_text(json.dumps(train))
    evals = to_dict(EvalConfig(checkpoint=root / "best.safetensors", bootstrap=20))
    (root / "eval.json").write_text(json.dumps(evals))


def write_h5_files(root: Path) -> None:
    """A valid file in the authors' layout, one with a NaN pose (item 9) and one short a key."""
    import h5py
    from test_import_h5 import write_authors_h5

    write_authors_h5(root / "authors.h5", n=16)
    shutil.copy2(root / "authors.h5", root / "nan_pose.h5")
    with h5py.File(root / "nan_pose.h5", "r+") as f:
        pose = f["RM2_camera_pose"][...]
        pose[3, :] = np.nan
        f["RM2_camera_pose"][...] = pose
    write_authors_h5(root / "no_key.h5", n=16, drop=("timestamp",))
    with h5py.File(root / "ragged.h5", "w") as f:  # keys of different lengths
        f.attrs["RIDs"] = ["RM2", "RM6"]
        f.create_dataset("robot_id", data=np.array([2, 6, 2]))
        f.create_dataset("timestamp", data=np.arange(7.0))
        f.create_dataset("image", data=np.zeros((2, 4, 4, 3), np.uint8))
    (root / "h5_folder").mkdir()  # item 6: a folder named like a file
    shutil.copy2(root / "authors.h5", root / "h5_folder" / "inside.h5")
    (root / "intrinsics.json").write_text(json.dumps({"fx": "wide", "width": -3}))


def write_bags(root: Path) -> None:
    """A valid rosbag2 (MCAP), one whose CameraInfo disagrees with its JPEG size (item 10), and
    the broken bags of items 1 and 6."""
    from rosbags.rosbag2 import StoragePlugin
    from test_import_ros2 import Scene, bag_messages, camera_info, write_bag

    from ledpretext.synth import SynthConfig, prepare, render_frame

    synth = prepare(SynthConfig(minutes=0.1, width=160, height=90, seed=2))
    frames: dict[str, list[tuple[int, bytes]]] = {}
    for rid, times in synth.frame_times.items():
        frames[rid] = [
            (int(t), render_frame(synth, rid, int(t), k)[0]) for k, t in enumerate(times)
        ]
    messages = bag_messages(Scene(synth, frames, None))
    write_bag(root / "bag", messages, StoragePlugin.MCAP)
    cam = synth.cam
    big = types.SimpleNamespace(
        **{k: getattr(cam, k) for k in ("fx", "fy", "cx", "cy", "distortion")},
        width=cam.width * 2,
        height=cam.height * 2,
    )
    resized = [
        (t, topic, kind, camera_info(t, msg.header.frame_id, big))
        if kind == "sensor_msgs/msg/CameraInfo"
        else (t, topic, kind, msg)
        for t, topic, kind, msg in messages
    ]
    write_bag(root / "bag_size_mismatch", resized, StoragePlugin.MCAP)
    # Item 1: a bag whose .mcap is only the 8-byte magic.
    shutil.copytree(root / "bag", root / "bag_magic")
    for mcap in (root / "bag_magic").glob("*.mcap"):
        mcap.write_bytes(MCAP_MAGIC)
    # Item 6: a bag with a broken metadata.yaml, one with none, one with a foreign one.
    for name, text in [
        ("bag_bad_yaml", "rosbag2_bagfile_information: [unclosed\n  : :\n"),
        ("bag_wrong_yaml", "rosbag2_bagfile_information:\n  version: many\n  files: 5\n"),
        ("bag_list_yaml", "- 1\n- 2\n"),
        ("bag_binary_yaml", None),
    ]:
        shutil.copytree(root / "bag", root / name)
        meta = root / name / "metadata.yaml"
        if text is None:
            meta.write_bytes(np.random.default_rng(1).bytes(512))
        else:
            meta.write_text(text)
    shutil.copytree(root / "bag", root / "bag_no_yaml")
    (root / "bag_no_yaml" / "metadata.yaml").unlink()
    shutil.copytree(root / "bag", root / "bag_no_mcap")
    for mcap in (root / "bag_no_mcap").glob("*.mcap"):
        mcap.unlink()
    (root / "bag_empty").mkdir()
    (root / "garbage.db3").write_bytes(b"SQLite format 3\x00" + bytes(100))
    maps = {
        "map_syntax.toml": "[robots.RM1\nimage = \n",
        "map_types.toml": 'time = 5\n[robots]\nRM1 = "a string"\n',
        "map_empty.toml": "",
        "map_no_robots.toml": 'time = "header"\n',
        "map_bad_topic.toml": EXAMPLE_MAP.read_text().replace(
            "/rm1/camera/image_raw/compressed", "/nowhere"
        ),
        "map_bad_time.toml": EXAMPLE_MAP.read_text().replace('time = "header"', 'time = "later"'),
        "map_bad_model.toml": EXAMPLE_MAP.read_text().replace('"robomaster_s1"', '"toaster"', 1),
        "map_bad_leds.toml": EXAMPLE_MAP.read_text().replace(
            'leds = ["bf", "bb", "tl", "tr"]', 'leds = ["zz"]', 1
        ),
        "map_nan_mount.toml": EXAMPLE_MAP.read_text().replace(
            "translation = [0.075, 0.0, 0.234]", "translation = [nan, 0.0, inf]"
        ),
        "map_quality.toml": EXAMPLE_MAP.read_text().replace(
            "jpeg_quality = 95", "jpeg_quality = 1000"
        ),
    }
    for name, text in maps.items():
        (root / name).write_text(text)


def write_unchunked(source: Path, out: Path) -> None:
    """Item 21: the recording rewritten without chunks or statistics (as the Foxglove SDK writes
    with `use_chunks=False`): valid, so it must read without a warning that sounds like a fault."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(source, "rb") as f_in, open(out, "wb") as f_out:
        reader = make_reader(f_in)
        header = reader.get_header()
        writer = Writer(f_out, use_chunking=False, use_statistics=False)
        writer.start(header.profile, header.library)
        schemas, channels = {}, {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(
                    schema.name, schema.encoding, schema.data
                )
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic,
                    channel.message_encoding,
                    schemas.get(channel.schema_id, 0),
                    channel.metadata,
                )
            writer.add_message(
                channels[channel.id], message.log_time, message.data, message.publish_time
            )
        for record in reader.iter_metadata():
            writer.add_metadata(record.name, record.metadata)
        for item in reader.iter_attachments():
            writer.add_attachment(
                item.create_time, item.log_time, item.name, item.media_type, item.data
            )
        writer.finish()


# Bad file contents, by kind; "trunc" is the first 45% of the good file of that suffix.
GOOD_OF = {
    "mcap": "rec.mcap",
    "safetensors": "best.safetensors",
    "h5": "authors.h5",
    "toml": "map.toml",
    "csv": "exclude.csv",
    "sqlite": "store.sqlite",
    "json": "train.json",
}
CONTENT_KINDS = ("zero", "magic", "magic2", "trunc", "binary", "text", "utf8bad", "json",
                 "pickle", "bomb")  # fmt: skip
PATH_KINDS = ("dir", "missing", "loop", "devnull", "longname", "notdir")
BAD_KINDS = CONTENT_KINDS + PATH_KINDS


def bad_content(kind: str, good: bytes) -> bytes:
    rng = np.random.default_rng(7)
    return {
        "zero": b"",
        "magic": MCAP_MAGIC,
        "magic2": MCAP_MAGIC + MCAP_MAGIC,
        "trunc": good[: int(len(good) * 0.45)],
        "binary": rng.bytes(4096),
        "text": b"this is not the file you are looking for\n" * 40,
        "utf8bad": b"\xff\xfe\x00\x80\x81 garbage \xc3\x28\n" * 20,
        "json": b'{"not": ["what", "was", "asked"], "n": NaN}',
        "pickle": pickle.dumps({"state": {0: {"step": 3}}, "param_groups": [{"lr": 0.1}]}),
        # A length prefix that claims 2^60 bytes (a safetensors header, an MCAP record).
        "bomb": (1 << 60).to_bytes(8, "little") + b"{" * 64 + MCAP_MAGIC,
    }[kind]


def write_bad_files(root: Path) -> None:
    for suffix, good_name in GOOD_OF.items():
        good = (root / good_name).read_bytes()
        for kind in CONTENT_KINDS:
            (root / f"bad-{kind}.{suffix}").write_bytes(bad_content(kind, good))
        (root / f"bad-dir.{suffix}").mkdir()
        (root / f"bad-loop.{suffix}").symlink_to(root / f"bad-loop.{suffix}")
    (root / "json_deep.json").write_text("[" * 100_000 + "]" * 100_000)
    (root / "json_list.json").write_text("[1, 2, 3]")
    (root / "json_null.json").write_text("null")
    (root / "json_types.json").write_text(json.dumps({"optim": {"epochs": "many"}, "seed": [1]}))
    (root / "json_nan.json").write_text('{"seed": NaN, "optim": {"lr": Infinity}}')
    (root / "json_unknown.json").write_text('{"no_such_field": 1}')
    (root / "exclude_bad_rows.csv").write_text("recording,row,led\nrec.mcap,minus one,\n,,\n")
    (root / "exclude_no_header.csv").write_text("1,2,3\n4,5,6\n")


def bad_path(kind: str, suffix: str) -> str:
    """A bad input path of `kind` under `suffix`, as it goes into argv ({I}: the inputs)."""
    if kind == "missing":
        return f"{{I}}/missing.{suffix}"
    if kind == "devnull":
        return "/dev/null"
    if kind == "longname":
        return "{I}/" + "x" * 300 + f".{suffix}"
    if kind == "notdir":
        return f"{{I}}/rec.mcap/inside.{suffix}"
    return f"{{I}}/bad-{kind}.{suffix}"


# ============================================================================================
# The cases
# ============================================================================================


@dataclass(frozen=True)
class Case:
    id: str
    argv: tuple[str, ...]
    copy: tuple[tuple[str, str], ...] = ()  # (input below {I}, name in the case folder) first
    prepare: Callable[[Path, Path], None] | None = None  # (inputs, case folder) after the copies
    may_change: str | None = None  # a folder whose files a successful run may rewrite
    rc: int | None = None  # the one exit code this case must end with, where it is known
    not_in_stderr: tuple[str, ...] = ()
    in_stderr: tuple[str, ...] = ()  # one of these must be said (a sign of what is wrong)
    seconds: int = CASE_SECONDS


CASES: list[Case] = []


def case(id: str, *argv: str, **kw) -> None:  # noqa: A002
    CASES.append(Case(id, tuple(argv), **kw))


def for_bad_inputs(
    prefix: str,
    suffix: str,
    make: Callable[[str], tuple[str, ...]],
    local: bool = False,
    skip: tuple[str, ...] = (),
    **kw,
) -> None:
    """One case per bad kind for the input slot `make` fills. `local`: the bad file is the case's
    own copy, for a slot a command may write (an audit store), so the shared one stays bad."""
    for kind in BAD_KINDS:
        if kind in skip:
            continue
        path, extra = bad_path(kind, suffix), {}
        if local and kind in (*CONTENT_KINDS, "dir"):
            path = f"{{O}}/bad-{kind}.{suffix}"
            extra["copy"] = ((f"bad-{kind}.{suffix}", f"bad-{kind}.{suffix}"),)
        elif local and kind == "loop":
            path = f"{{O}}/loop.{suffix}"
            extra["prepare"] = functools.partial(symlink_loop, f"loop.{suffix}")
        elif local and kind in ("missing", "longname"):
            path = path.replace("{I}", "{O}")
        case(f"{prefix}-{kind}", *make(path), **extra, **kw)


def symlink_loop(name: str, inputs: Path, folder: Path) -> None:
    (folder / name).symlink_to(folder / name)


NP = "--no-progress"
# Splits the short recording can fill (as the dashboard's test site trains it): a bad value is
# then the only thing wrong with a case.
TRAIN = ("train", "--recipe", "none", "--data.recordings", "{I}/rec.mcap",
         "--data.split.block-s", "10", "--data.split.val-share", "0.2",
         "--data.split.test-share", "0.2", "--data.split.guard-s", "1",
         "--model.builder", "cpu_160x90", "--optim.epochs", "1", "--optim.batch-size", "16",
         "--run-dir", "{O}/run", "--threads", "1", NP)  # fmt: skip
EVAL = ("eval", "--checkpoint", "{I}/best.safetensors", "--recordings", "{I}/rec.mcap",
        "--split", "all", "--bootstrap", "20", "--out-dir", "{O}/eval", "--device", "cpu", NP)  # fmt: skip
AUDIT = ("audit", "{I}/rec.mcap", "--store", "{O}/store.sqlite", "--no-images", "--bootstrap",
         "10", "--device", "cpu", NP)  # fmt: skip
EXPORT = ("audit-export", "rec.mcap", "--out", "{O}/list.csv", "--store", "{I}/store.sqlite")
ROS2 = ("import", "ros2", "{I}/bag", "--map", "{I}/map.toml", "-o", "{O}/out.mcap")
H5 = ("import", "h5", "{I}/authors.h5", "-o", "{O}/out.mcap", NP)
RERUN = ("export", "rerun", "{I}/rec.mcap", "-o", "{O}/out.rrd", "--end", "3", NP)
SYNTH = ("synth", "{O}/out.mcap", "--minutes", "0.05", "--width", "160", "--height", "90")


def with_flag(base: tuple[str, ...], flag: str, *values: str) -> tuple[str, ...]:
    """`base` with `flag` set to `values` (replacing its value there, or appended)."""
    args = list(base)
    if flag in args:
        k = args.index(flag)
        n = 1
        while k + 1 + n < len(args) and not args[k + 1 + n].startswith("-"):
            n += 1
        args[k + 1 : k + 1 + n] = list(values)
    else:
        args += [flag, *values]
    return tuple(args)


def numbers(prefix: str, base: tuple[str, ...], flag: str, *values: str, item: int = 0) -> None:
    """One case per value of `flag` (space-separated for a flag of several numbers); `item`: the
    issue item the flag is named in."""
    tag = f"-item-{item}" if item else ""
    for value in values:
        case(f"{prefix}{flag}={value}{tag}", *with_flag(base, flag, *value.split(" ")))


HUGE = str(2**70)

# --- the CLI itself ---
case("no-arguments")
case("unknown-command", "frobnicate")
case("help-of-nothing", "--no-such-flag")
case("train-config-file-without-value", "train", "--config-file")

# --- synth: outputs and numbers ---
case("synth-out-in-missing-folder", *with_flag(SYNTH, "synth", "{O}/missing/deeper/out.mcap"))
case("synth-out-is-a-directory", *with_flag(SYNTH, "synth", "{O}"))
case(
    "synth-out-is-an-existing-folder-path",
    *with_flag(SYNTH, "synth", "{O}/dir.mcap"),
    prepare=lambda i, o: (o / "dir.mcap").mkdir(),
)
case("synth-out-under-a-file", *with_flag(SYNTH, "synth", "{I}/rec.mcap/out.mcap"))
case("synth-out-too-long", *with_flag(SYNTH, "synth", "{O}/" + "y" * 300 + ".mcap"))
numbers("synth", SYNTH, "--minutes", "0", "-1", "nan", "inf", "1e9")
numbers("synth", SYNTH, "--width", "0", "-5", "100000", "3")
numbers("synth", SYNTH, "--height", "0", "-5", "100000")
numbers("synth", SYNTH, "--fps", "0", "-1", "nan", "1e7")
numbers("synth", SYNTH, "--mocap-hz", "0", "nan", "-50")
numbers("synth", SYNTH, "--seed", "-1", HUGE)
numbers("synth", SYNTH, "--jpeg-quality", "0", "101", "-5")
numbers("synth", SYNTH, "--led-rgb", "300 0 0", "-1 0 0")
numbers("synth", SYNTH, "--peer-bias", "2", "-1", "nan")
numbers("synth", SYNTH, "--n-obstacles", "-1", "1000000")
numbers("synth", SYNTH, "--room-size-m", "0", "-4", "nan")
numbers("synth", SYNTH, "--led-period-s", "0", "-5", "nan")
numbers("synth", SYNTH, "--noise-std", "-1", "nan")
numbers("synth", SYNTH, "--exposure-s", "-1", "nan")
numbers("synth", SYNTH, "--led-on-probability", "1.5", "nan")
numbers("synth", SYNTH, "--flip-led-share", "2", "nan")
numbers("synth", SYNTH, "--mocap-dropouts", "5 1", "nan nan")
numbers("synth", SYNTH, "--calibration-shift-px", "nan nan", "inf 0")
case("synth-width-not-a-number", *with_flag(SYNTH, "--width", "wide"))
case("synth-floor-unknown", *with_flag(SYNTH, "--floor", "lava"))

# --- info ---
for_bad_inputs("info", "mcap", lambda p: ("info", p))
for_bad_inputs("info-rebuild", "mcap", lambda p: ("info", p, "--rebuild-index"))
case(
    "info-truncated-recording-item-11",
    "info",
    "{O}/partial.mcap",
    prepare=lambda i, o: (o / "partial.mcap").write_bytes((i / "rec.mcap").read_bytes()[:-4096]),
    in_stderr=("truncated", "unfinished", "incomplete"),  # exit 0 or 2, never silent
)
case(
    "info-unchunked-item-21",
    "info",
    "{I}/unchunked.mcap",
    rc=0,
    not_in_stderr=("hold 0", "corrupt", "damaged"),
)
case(
    "info-broken-index-cache",
    "info",
    "{O}/rec.mcap",
    copy=(("rec.mcap", "rec.mcap"),),
    prepare=lambda i, o: (o / "rec.mcap.index.parquet").write_bytes(b"PAR1garbage"),
)
case("info-a-bag-folder", "info", "{I}/bag")
case("info-an-h5-file", "info", "{I}/authors.h5")

# --- train: inputs ---
for_bad_inputs("train-recording", "mcap", lambda p: with_flag(TRAIN, "--data.recordings", p))
for_bad_inputs("train-exclude", "csv", lambda p: (*TRAIN, "--exclude", p))
for_bad_inputs("train-init-from", "safetensors", lambda p: (*TRAIN, "--init-from", p))
for_bad_inputs("train-config-file", "json", lambda p: ("train", "--config-file", p, NP))
for name in ("json_deep", "json_list", "json_null", "json_types", "json_nan", "json_unknown"):
    case(f"train-config-file-{name}", "train", "--config-file", f"{{I}}/{name}.json", NP)
    case(f"eval-config-file-{name}", "eval", "--config-file", f"{{I}}/{name}.json", NP)
case("train-exclude-bad-rows", *TRAIN, "--exclude", "{I}/exclude_bad_rows.csv")
case("train-exclude-no-header", *TRAIN, "--exclude", "{I}/exclude_no_header.csv")
case("train-exclude-binary-item-3", *TRAIN, "--exclude", "{I}/bad-binary.csv", rc=2)
case("train-data-exclude-binary", *TRAIN, "--data.exclude", "{I}/bad-binary.csv")
case(
    "train-split-recordings-bad",
    *with_flag(TRAIN, "--data.recordings"),
    "--data.train-recordings",
    "{I}/bad-zero.mcap",
    "--data.val-recordings",
    "{I}/rec.mcap",
)
case(
    "train-recording-twice-and-bad",
    *with_flag(TRAIN, "--data.recordings", "{I}/rec.mcap", "{I}/bad-trunc.mcap"),
)
case("train-run-dir-is-a-file", *with_flag(TRAIN, "--run-dir", "{I}/rec.mcap"))
case("train-run-dir-under-a-file", *with_flag(TRAIN, "--run-dir", "{I}/rec.mcap/run"))
case(
    "train-run-dir-is-the-input-folder",
    *with_flag(TRAIN, "--run-dir", "{O}"),
    copy=(("rec.mcap", "rec.mcap"),),
)


def pickled_optimizer(inputs: Path, folder: Path) -> None:
    """Item 6: a run whose optimizer state is a pickle (resume must refuse it in one line)."""
    (folder / "run" / "last.optim.pt").write_bytes(bad_content("pickle", b""))


def broken_run(name: str, content: bytes) -> Callable[[Path, Path], None]:
    def prepare(inputs: Path, folder: Path) -> None:
        (folder / "run" / name).write_bytes(content)

    return prepare


RESUME = (*with_flag(TRAIN, "--optim.epochs", "2"), "--resume")
RUN_COPY = (("run", "run"),)  # a successful resume rewrites the run's files
case(
    "train-resume-pickled-optimizer-item-6",
    *RESUME,
    copy=RUN_COPY,
    may_change="{O}/run",
    prepare=pickled_optimizer,
)
case(
    "train-resume-binary-optimizer",
    *RESUME,
    copy=RUN_COPY,
    may_change="{O}/run",
    prepare=broken_run("last.optim.pt", bad_content("binary", b"")),
)
case(
    "train-resume-zero-last",
    *RESUME,
    copy=RUN_COPY,
    may_change="{O}/run",
    prepare=broken_run("last.safetensors", b""),
)

# --- train: numbers and choices (items 4 and 16) ---
numbers("train", TRAIN, "--device", "x", "cuda:abc", "", "cuda:-1", "tpu", item=4)
numbers("train", TRAIN, "--seed", "-1", HUGE, item=4)
numbers("train", TRAIN, "--threads", "-5", "0", "1000000000", item=4)
numbers("train", TRAIN, "--optim.epochs", "0", "-1", "1000000000000", item=16)
numbers("train", TRAIN, "--optim.lr", "inf", "nan", "-1", "0", item=16)
numbers("train", TRAIN, "--optim.weight-decay", "-5", "nan", "inf", item=16)
numbers("train", TRAIN, "--optim.batch-size", "0", "-1", "1000000000")
numbers("train", TRAIN, "--optim.warmup-epochs", "-1", "nan")
numbers("train", TRAIN, "--optim.min-lr-ratio", "-1", "2", "nan")
numbers("train", TRAIN, "--optim.grad-clip", "nan", "-1")
numbers("train", TRAIN, "--optim.restarts", "1000000000", "-1", item=16)
numbers("train", TRAIN, "--optim.restart-steps", "-1", "1000000000000")
numbers("train", TRAIN, "--optim.chance-ratio", "nan", "-1")
numbers("train", TRAIN, "--model.width", "1000000", "0", "-1", "nan", item=16)
numbers("train", TRAIN, "--model.input-width", "10000000", "0", "-5", item=16)
numbers("train", TRAIN, "--model.n-leds", "0", "-1", "1000000")
numbers("train", TRAIN, "--model.builder", "nosuch", "")
numbers("train", TRAIN, "--model.p-gain", "nan", "inf")
numbers("train", TRAIN, "--data.self-mask", "nan nan nan nan", "0 0 2 2", "inf 0 1 1", item=16)
numbers("train", TRAIN, "--data.pair-window-s", "nan", "-1")
numbers("train", TRAIN, "--data.split.val-share", "1.5", "-0.1", "nan")
numbers("train", TRAIN, "--data.split.test-share", "2", "nan")
numbers("train", TRAIN, "--data.split.block-s", "0", "-1", "nan", "inf")
numbers("train", TRAIN, "--data.split.guard-s", "-1", "nan")
numbers("train", TRAIN, "--data.split.seed", "-1", HUGE)
numbers("train", TRAIN, "--loss.led-aux", "nan", "-1")
numbers("train", TRAIN, "--loss.p-blur", "-1", "1000000")
numbers("train", TRAIN, "--loss.disc-diameter-px", "nan", "-3")
numbers("train", TRAIN, "--loss.shifted-from-epoch", "-1")
numbers("train", TRAIN, "--augment.hflip-p", "2", "-0.5", "nan")
numbers("train", TRAIN, "--augment.max-rot-deg", "nan", "-10")
numbers("train", TRAIN, "--augment.noise-amplitude", "nan", "-1")
numbers("train", TRAIN, "--recipe", "nosuch", "")
numbers("train", TRAIN, "--stage", "nonsense", "wide.optim.epochs=abc", "base.no.such=1")
case(
    "train-recipe-with-bad-stage",
    *with_flag(TRAIN, "--recipe", "cpu"),
    "--stage",
    "base.optim.epochs=-3",
)
case("train-epochs-not-a-number", *with_flag(TRAIN, "--optim.epochs", "many"))
case("train-loss-kind-unknown", *TRAIN, "--loss.kind", "magic")
case("train-no-recordings", *with_flag(TRAIN, "--data.recordings"))

# --- eval ---
for_bad_inputs("eval-checkpoint", "safetensors", lambda p: with_flag(EVAL, "--checkpoint", p))
for_bad_inputs("eval-recording", "mcap", lambda p: with_flag(EVAL, "--recordings", p))
for_bad_inputs("eval-config-file", "json", lambda p: ("eval", "--config-file", p, NP))
case("eval-checkpoint-is-a-recording", *with_flag(EVAL, "--checkpoint", "{I}/rec.mcap"))
case("eval-recording-is-a-checkpoint", *with_flag(EVAL, "--recordings", "{I}/best.safetensors"))
case(
    "eval-checkpoint-pickle-named-pt",
    *with_flag(EVAL, "--checkpoint", "{O}/model.pt"),
    prepare=lambda i, o: (o / "model.pt").write_bytes(bad_content("pickle", b"")),
)
case("eval-out-dir-is-a-file", *with_flag(EVAL, "--out-dir", "{I}/rec.mcap"))
case("eval-out-dir-under-a-file", *with_flag(EVAL, "--out-dir", "{I}/rec.mcap/eval"))
case(
    "eval-out-dir-is-the-inputs",
    *with_flag(EVAL, "--out-dir", "{O}"),
    copy=(("rec.mcap", "rec.mcap"),),
)
numbers("eval", EVAL, "--bootstrap", "0", "-1", "10000000000", item=16)
numbers("eval", EVAL, "--device", "x", "cuda:abc", "", item=16)
numbers("eval", EVAL, "--split", "sometimes")
numbers("eval", EVAL, "--backend", "quantum")
case("eval-no-checkpoint", "eval", "--recordings", "{I}/rec.mcap", NP)

# --- audit ---
for_bad_inputs("audit-recording", "mcap", lambda p: with_flag(AUDIT, "audit", p))
# The store is written: each case has its own bad copy, which a successful audit may rewrite;
# /dev/null is left out (SQLite would put its journal into /dev).
for_bad_inputs(
    "audit-store",
    "sqlite",
    lambda p: with_flag(AUDIT, "--store", p),
    local=True,
    skip=("devnull",),
    may_change="{O}",
)
for_bad_inputs("audit-checkpoint", "safetensors", lambda p: (*AUDIT, "--checkpoint", p))
case(
    "audit-store-not-sqlite-item-5",
    *with_flag(AUDIT, "--store", "{O}/store.sqlite"),
    prepare=lambda i, o: (o / "store.sqlite").write_text("not a database\n" * 100),
)
case(
    "audit-store-is-the-recording",
    *with_flag(with_flag(AUDIT, "audit", "{O}/rec.mcap"), "--store", "{O}/rec.mcap"),
    copy=(("rec.mcap", "rec.mcap"),),
)
case("audit-store-in-missing-folder", *with_flag(AUDIT, "--store", "{O}/missing/store.sqlite"))
numbers("audit", AUDIT, "--bootstrap", "0", "-1", "10000000000")
numbers("audit", AUDIT, "--seed", "-1", HUGE)
numbers("audit", AUDIT, "--batch-size", "0", "-1")
numbers("audit", AUDIT, "--offset-step-ms", "0", "-1", "nan")
numbers("audit", AUDIT, "--offset-max-ms", "nan", "inf", "-5")
numbers("audit", AUDIT, "--min-posterior", "nan", "2")
numbers("audit", AUDIT, "--max-speed-m-s", "nan", "-1")
numbers("audit", AUDIT, "--device", "x")

# --- audit-export (item 5: a read-only command) ---
for_bad_inputs("audit-export-store", "sqlite", lambda p: with_flag(EXPORT, "--store", p))
case(
    "audit-export-zero-byte-store-item-5",
    *with_flag(EXPORT, "--store", "{O}/store.sqlite"),
    rc=2,
    prepare=lambda i, o: (o / "store.sqlite").write_bytes(b""),
)
case(
    "audit-export-text-store-item-5",
    *with_flag(EXPORT, "--store", "{O}/store.sqlite"),
    prepare=lambda i, o: (o / "store.sqlite").write_text("hello\n"),
)
case(
    "audit-export-out-is-the-store",
    *with_flag(EXPORT, "--store", "{O}/store.sqlite"),
    "--out",
    "{O}/store.sqlite",
    copy=(("store.sqlite", "store.sqlite"),),
    rc=2,
)
case(
    "audit-export-out-is-the-recording",
    *with_flag(EXPORT, "audit-export", "{O}/rec.mcap"),
    "--out",
    "{O}/rec.mcap",
    copy=(("rec.mcap", "rec.mcap"),),
    rc=2,
)
case("audit-export-out-in-missing-folder-item-8", *with_flag(EXPORT, "--out", "{O}/no/list.csv"))
case("audit-export-out-is-a-directory", *with_flag(EXPORT, "--out", "{O}"))
case("audit-export-out-under-a-file", *with_flag(EXPORT, "--out", "{I}/rec.mcap/list.csv"))
numbers("audit-export", EXPORT, "--min-score", "nan", "inf", "-1", "2")
numbers("audit-export", EXPORT, "--mode", "whatever")
numbers("audit-export", EXPORT, "--kinds", "no_such_kind")
case("audit-export-recording-empty-name", *with_flag(EXPORT, "audit-export", ""))
case("audit-export-recording-hostile-name", *with_flag(EXPORT, "audit-export", "../../etc/passwd"))

# --- import ros2 ---
for_bad_inputs("ros2-bag", "mcap", lambda p: with_flag(ROS2, "ros2", p))
for_bad_inputs("ros2-map", "toml", lambda p: with_flag(ROS2, "--map", p))
case("ros2-bag-magic-only-item-1", *with_flag(ROS2, "ros2", "{I}/bag_magic"), rc=2)
case("ros2-map-binary-item-2", *with_flag(ROS2, "--map", "{I}/bad-binary.toml"), rc=2)
for name in ("bag_bad_yaml", "bag_wrong_yaml", "bag_list_yaml", "bag_binary_yaml",
             "bag_no_yaml", "bag_no_mcap", "bag_empty", "garbage.db3"):  # fmt: skip
    case(f"ros2-{name}-item-6", *with_flag(ROS2, "ros2", f"{{I}}/{name}"))
for name in ("map_syntax", "map_types", "map_empty", "map_no_robots", "map_bad_topic",
             "map_bad_time", "map_bad_model", "map_bad_leds", "map_nan_mount", "map_quality"):  # fmt: skip
    case(f"ros2-{name}", *with_flag(ROS2, "--map", f"{{I}}/{name}.toml"))
# Item 10: imported silently with wrong labels before; the size must be checked.
case("ros2-jpeg-size-differs-item-10", *with_flag(ROS2, "ros2", "{I}/bag_size_mismatch"), rc=2)


# Item 7: `-o` names the bag (or its own .mcap: {BAGFILE}), copied into the case folder.
BAG_COPY = (("bag", "bag"),)
case(
    "ros2-out-is-the-bag-folder-item-7",
    *with_flag(ROS2, "ros2", "{O}/bag"),
    "-o",
    "{O}/bag",
    copy=BAG_COPY,
    rc=2,
)
case(
    "ros2-out-is-the-bag-file-item-7",
    *with_flag(ROS2, "ros2", "{O}/bag"),
    "-o",
    "{O}/bag/{BAGFILE}",
    copy=BAG_COPY,
    rc=2,
)
case(
    "ros2-bag-file-and-out-the-same-item-7",
    *with_flag(ROS2, "ros2", "{O}/bag/{BAGFILE}"),
    "-o",
    "{O}/bag/{BAGFILE}",
    copy=BAG_COPY,
    rc=2,
)
case(
    "ros2-out-is-the-map",
    *with_flag(ROS2, "--map", "{O}/map.toml"),
    "-o",
    "{O}/map.toml",
    copy=(("map.toml", "map.toml"),),
    rc=2,
)
case("ros2-out-in-missing-folder-item-8", *with_flag(ROS2, "-o", "{O}/missing/out.mcap"))
case("ros2-out-is-a-directory", *with_flag(ROS2, "-o", "{O}"))
case("ros2-out-under-a-file", *with_flag(ROS2, "-o", "{I}/rec.mcap/out.mcap"))

# --- import h5 ---
for_bad_inputs("h5-file", "h5", lambda p: with_flag(H5, "h5", p))
for_bad_inputs("h5-intrinsics", "json", lambda p: (*H5, "--intrinsics", p))
case("h5-folder-item-6", *with_flag(H5, "h5", "{I}/h5_folder"))
case("h5-nan-pose-item-9", *with_flag(H5, "h5", "{I}/nan_pose.h5"))
case("h5-missing-key", *with_flag(H5, "h5", "{I}/no_key.h5"))
case("h5-ragged-keys", *with_flag(H5, "h5", "{I}/ragged.h5"))
case("h5-a-recording", *with_flag(H5, "h5", "{I}/rec.mcap"))
case("h5-intrinsics-wrong-types", *H5, "--intrinsics", "{I}/intrinsics.json")
case(
    "h5-out-is-the-input-item-7",
    *with_flag(H5, "h5", "{O}/authors.h5"),
    "-o",
    "{O}/authors.h5",
    copy=(("authors.h5", "authors.h5"),),
    rc=2,
)
case(
    "h5-out-is-the-intrinsics",
    *H5,
    "--intrinsics",
    "{O}/intr.json",
    "-o",
    "{O}/intr.json",
    copy=(("intrinsics.json", "intr.json"),),
    rc=2,
)
case("h5-out-in-missing-folder-item-8", *with_flag(H5, "-o", "{O}/missing/out.mcap"))
case("h5-out-is-a-directory", *with_flag(H5, "-o", "{O}"))
numbers("h5", H5, "--limit", "-1")
numbers("h5", H5, "--batch", "0", "-1")
numbers("h5", H5, "--jpeg-quality", "0", "101", "-5")
numbers("h5", H5, "--leds", "zz", "")
numbers("h5", H5, "--camera-pose", "sideways")
numbers("h5", H5, "--timestamp-unit", "fortnights")

# --- export rerun ---
for_bad_inputs("rerun-recording", "mcap", lambda p: with_flag(RERUN, "rerun", p))
for_bad_inputs("rerun-checkpoint", "safetensors", lambda p: (*RERUN, "--checkpoint", p))
case(
    "rerun-out-is-the-recording",
    *with_flag(RERUN, "rerun", "{O}/rec.mcap"),
    "-o",
    "{O}/rec.mcap",
    copy=(("rec.mcap", "rec.mcap"),),
    rc=2,
)
case(
    "rerun-out-is-the-checkpoint",
    *RERUN,
    "--checkpoint",
    "{O}/best.safetensors",
    "-o",
    "{O}/best.safetensors",
    copy=(("best.safetensors", "best.safetensors"),),
    rc=2,
)
case("rerun-out-in-missing-folder-item-8", *with_flag(RERUN, "-o", "{O}/missing/out.rrd"))
case("rerun-out-is-a-directory", *with_flag(RERUN, "-o", "{O}"))
numbers("rerun", RERUN, "--start", "-5", "1000000000")
numbers("rerun", RERUN, "--end", "-5")
numbers("rerun", RERUN, "--every", "0", "-1")
numbers("rerun", RERUN, "--batch", "0", "-1")
numbers("rerun", RERUN, "--device", "x")
case("rerun-start-after-end", *with_flag(RERUN, "--start", "5"), "--end", "2")
case("rerun-target-unknown", "export", "foxglove", "{I}/rec.mcap", "-o", "{O}/out.rrd")


# ============================================================================================
# Running a case
# ============================================================================================


class CaseTimeout(BaseException):
    """The case ran past its alarm (a BaseException: the CLI's boundary must not swallow it)."""


@dataclass
class Outcome:
    rc: int | None
    stderr: str
    crash: str | None = None  # the traceback of an exception that escaped main()
    timed_out: bool = False
    lines: list[str] = field(default_factory=list)


def run_main(argv: list[str], cwd: Path, seconds: int) -> Outcome:
    err, out = io.StringIO(), io.StringIO()
    here, shown = os.getcwd(), warnings.showwarning

    def alarm(signum, frame) -> None:  # noqa: ANN001
        raise CaseTimeout

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(seconds)
    outcome = Outcome(None, "")
    try:
        os.chdir(cwd)  # relative defaults (runs/ledpretext.sqlite, runs/<name>) land in the case
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            try:
                outcome.rc = main(argv)
            except SystemExit as exc:  # tyro's usage errors and --help
                code = exc.code
                outcome.rc = 0 if code is None else code if isinstance(code, int) else 1
    except CaseTimeout:
        outcome.timed_out = True
    except BaseException:  # noqa: BLE001 - any escape is what the corpus reports
        outcome.crash = traceback.format_exc()
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
        os.chdir(here)
        warnings.showwarning = shown
    outcome.stderr = err.getvalue()
    return outcome


def error_lines(stderr: str) -> list[str]:
    """What stderr says besides warnings and progress bars."""
    pieces = re.split(r"[\r\n]", stderr)
    return [
        p
        for p in (piece.strip() for piece in pieces)
        if p and not p.startswith("warning:") and not PROGRESS.search(p)
    ]


def snapshot(*roots: Path) -> dict[Path, tuple[int, int]]:
    """(size, mtime_ns) of every file below `roots`, caches left out."""
    files: dict[Path, tuple[int, int]] = {}
    for root in roots:
        for folder, _, names in os.walk(root):
            for name in names:
                path = Path(folder) / name
                if CACHE.search(name):
                    continue
                with contextlib.suppress(OSError):
                    st = path.lstat()
                    files[path] = (st.st_size, st.st_mtime_ns)
    return files


def expand(text: str, inputs: Path, folder: Path) -> str:
    """An argv template filled: {I} the inputs, {O} the case folder, {BAGFILE} the bag's .mcap."""
    if "{BAGFILE}" in text:
        text = text.replace("{BAGFILE}", next((inputs / "bag").glob("*.mcap")).name)
    return text.replace("{I}", str(inputs)).replace("{O}", str(folder))


def problems(c: Case, outcome: Outcome, before: dict, after: dict, folder: Path) -> list[str]:
    """Every way the case broke the corpus's rules (empty: it held)."""
    found: list[str] = []
    if outcome.crash is not None:
        found.append(f"traceback: {outcome.crash.strip().splitlines()[-1]}")
    if outcome.timed_out:
        found.append(f"still running after {c.seconds} s (got past validation)")
    if "Traceback" in outcome.stderr:
        found.append("stderr holds a traceback: " + outcome.stderr.strip().splitlines()[-1])
    if outcome.crash is None and not outcome.timed_out and outcome.rc not in (0, 2):
        found.append(f"exit code {outcome.rc}")
    if c.rc is not None and outcome.rc != c.rc and outcome.crash is None:
        found.append(f"exit code {outcome.rc}, expected {c.rc}")
    lines = error_lines(outcome.stderr)
    usage = "For full helptext" in outcome.stderr  # tyro's box for an unparsable argument
    one_line = len(lines) == 1 and lines[0].startswith("ledpretext: error: ")
    if outcome.rc == 2 and not usage and not one_line:
        found.append(f"exit 2 with {len(lines)} error lines: {lines[:3]}")
    if c.in_stderr and not any(text in outcome.stderr for text in c.in_stderr):
        found.append(f"stderr says none of {c.in_stderr}: {outcome.stderr.strip()[-200:]}")
    for text in c.not_in_stderr:
        if text in outcome.stderr:
            found.append(f"stderr says {text!r}: {outcome.stderr.strip()[-200:]}")
    ok = outcome.rc == 0 and outcome.crash is None and not outcome.timed_out
    rewritable = Path(c.may_change.replace("{O}", str(folder))) if c.may_change else None
    for path, stat in after.items():
        if path not in before:
            if not ok:
                found.append(f"left a new file after failing: {path}")
            elif stat[0] == 0 or path.name.endswith(".partial"):
                found.append(f"left an empty or temporary file: {path}")
        elif before[path] != stat and not (ok and rewritable and rewritable in path.parents):
            found.append(f"changed an existing file: {path}")
    for path in before:
        if path not in after:
            found.append(f"removed an existing file: {path}")
    return found


# ============================================================================================
# The tests
# ============================================================================================


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    pytest.importorskip("rosbags")
    pytest.importorskip("h5py")
    root = tmp_path_factory.mktemp("cli_corpus") / "inputs"
    build_inputs(root, tmp_path_factory)
    yield root


def test_the_corpus_is_large_and_covers_the_nine_sub_commands() -> None:
    assert len(CASES) >= 250, len(CASES)
    assert len({c.id for c in CASES}) == len(CASES), "case ids must be unique"
    commands = {" ".join(c.argv[:2]) if c.argv[:1] in (("import",), ("export",)) else c.argv[0]
                for c in CASES if c.argv}  # fmt: skip
    nine = {"synth", "info", "train", "eval", "audit", "audit-export", "import ros2", "import h5",
            "export rerun"}  # fmt: skip
    assert nine <= commands, nine - commands
    items = {int(m) for c in CASES for m in re.findall(r"item-(\d+)", c.id)}
    assert {*range(1, 12), 16, 21} <= items, items


@pytest.mark.parametrize("c", CASES, ids=[c.id for c in CASES])
def test_a_bad_input_gives_one_line_and_leaves_nothing(
    c: Case, inputs: Path, tmp_path: Path
) -> None:
    folder = tmp_path / "case"
    folder.mkdir()
    for source, name in c.copy:
        src, dst = inputs / source, folder / name
        shutil.copytree(src, dst) if src.is_dir() else shutil.copy2(src, dst)
    if c.prepare is not None:
        c.prepare(inputs, folder)
    argv = [expand(a, inputs, folder) for a in c.argv]
    before = snapshot(inputs, folder)
    outcome = run_main(argv, folder, c.seconds)
    after = snapshot(inputs, folder)
    found = problems(c, outcome, before, after, folder)
    assert not found, f"{argv}\n" + "\n".join(found) + f"\nstderr: {outcome.stderr[-1500:]}"


def test_the_inputs_are_what_the_cases_say(inputs: Path) -> None:
    """The bad files are bad in the way their names say and the good ones good (a corpus of
    files that all failed to be written would pass for the wrong reason)."""
    from ledpretext.recording import Recording

    with Recording.open(inputs / "rec.mcap") as rec:
        assert len(rec.index) > 0
    with Recording.open(inputs / "unchunked.mcap") as rec:
        assert len(rec.index) > 0
    assert (inputs / "bad-zero.mcap").stat().st_size == 0
    assert (inputs / "bad-magic.mcap").read_bytes() == MCAP_MAGIC
    assert 0 < (inputs / "bad-trunc.mcap").stat().st_size < (inputs / "rec.mcap").stat().st_size
    assert (inputs / "bad-dir.h5").is_dir()
    with pytest.raises(OSError):
        (inputs / "bad-loop.mcap").read_bytes()
    with sqlite3.connect(inputs / "store.sqlite") as conn:
        assert conn.execute("SELECT count(*) FROM sqlite_master").fetchone()[0] > 0
    assert list((inputs / "bag").glob("*.mcap")) and (inputs / "bag" / "metadata.yaml").is_file()
    assert run_main(["info", str(inputs / "rec.mcap")], inputs, CASE_SECONDS).rc == 0
