"""The reader against the MCAP format's variations.

1. The MCAP project's conformance files in ../shared/data/mcap-conformance (read in place): each
   opens and reports no camera topics, or fails with one clear RecordingError; none hangs.
2. Our own recordings rewritten in the format's variations (chunked or not, with or without
   chunk/message/metadata indexes, statistics, repeated schemas and channels, lz4): each gives
   the same frame index.
3. Our files read back with the official `mcap` reader (CRCs checked) and protobuf decoder.
"""

from __future__ import annotations

import concurrent.futures
import itertools
import warnings
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
from conftest import WrittenRecording, write_test_recording
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer
from mcap_protobuf.decoder import DecoderFactory

from ledpretext.errors import RecordingError
from ledpretext.recording import Recording, inspect_mcap

CONFORMANCE = Path(__file__).resolve().parents[2] / "shared" / "data" / "mcap-conformance"
CONFORMANCE_FILES = sorted(CONFORMANCE.glob("*.mcap")) if CONFORMANCE.is_dir() else []
TIMEOUT_S = 10.0
LOCATION_COLUMNS = ["jpeg_offset", "jpeg_length", "chunk_offset", "chunk_jpeg_offset"]

_pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)


def within_timeout(fn: Any, *args: Any) -> Any:
    """fn(*args) in a worker thread; a call that runs past TIMEOUT_S fails the test (a hang)."""
    future = _pool.submit(fn, *args)
    try:
        return future.result(timeout=TIMEOUT_S)
    except concurrent.futures.TimeoutError:
        pytest.fail(f"reading {args[0]} took over {TIMEOUT_S:.0f} s (a hang?)")


def outcome(path: Path) -> tuple[str, Any]:
    """("summary", FileSummary) and the open error, or ("error", RecordingError)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unindexed files warn; that is allowed here
        try:
            summary = inspect_mcap(path)
        except RecordingError as exc:
            return "error", exc
        try:
            Recording.open(path, write_cache=False).close()
        except RecordingError as exc:
            return "summary", (summary, exc)
    return "opened", summary


def is_lfs_pointer(path: Path) -> bool:
    with open(path, "rb") as f:
        return f.read(64).startswith(b"version https://git-lfs")


@pytest.mark.skipif(not CONFORMANCE_FILES, reason=f"no conformance files in {CONFORMANCE}")
@pytest.mark.parametrize("path", CONFORMANCE_FILES, ids=[p.name for p in CONFORMANCE_FILES])
def test_conformance_file(path: Path):
    kind, value = within_timeout(outcome, path)
    if kind == "error":
        message = str(value)
        assert "\n" not in message and message.startswith(f"{path}: "), message
        return
    assert kind == "summary", "a conformance file has no camera data, it cannot open"
    summary, error = value
    assert summary.camera_topics == ()
    assert "no camera topics" in error.problem


@pytest.mark.skipif(not CONFORMANCE_FILES, reason=f"no conformance files in {CONFORMANCE}")
def test_conformance_files_have_content():
    pointers = [p.name for p in CONFORMANCE_FILES if is_lfs_pointer(p)]
    if pointers:
        pytest.skip(
            f"{len(pointers)} of {len(CONFORMANCE_FILES)} conformance files are Git LFS pointers, "
            "not MCAP data; the generated variants below cover the format's variations"
        )


# --- our recordings in the format's variations ---


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[WrittenRecording, pd.DataFrame]:
    folder = tmp_path_factory.mktemp("variants")
    written = write_test_recording(folder / "reference.mcap", chunk_size=8192)
    with Recording.open(written.path, write_cache=False) as rec:
        return written, rec.index.drop(columns=LOCATION_COLUMNS)


INDEXES = {
    "all-indexes": IndexType.ALL,
    "chunk-index-only": IndexType.CHUNK,
    "no-indexes": IndexType.NONE,
}
VARIANTS = [
    dict(chunked=c, indexes=i, repeat=r, statistics=st, compression=z)
    for c, i, r, st, z in itertools.product(
        (True, False),
        INDEXES,
        ("repeat", "channels-only", "norepeat"),
        (True, False),
        ("none", "lz4"),
    )
    if c or z == "none"  # compression needs chunks
]


def rewrite(source: Path, target: Path, *, chunked, indexes, repeat, statistics, compression):
    """Copy every record of `source` into `target`, written with other writer options."""
    with open(source, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        metadata = list(reader.iter_metadata())
        messages = list(reader.iter_messages(log_time_order=False))
    with open(target, "wb") as out:
        writer = Writer(
            out,
            chunk_size=8192,
            compression=CompressionType.LZ4 if compression == "lz4" else CompressionType.NONE,
            index_types=INDEXES[indexes],
            repeat_channels=repeat != "norepeat",
            repeat_schemas=repeat == "repeat",
            use_chunking=chunked,
            use_statistics=statistics,
            use_summary_offsets=statistics,
        )
        writer.start()
        for record in metadata:
            writer.add_metadata(record.name, record.metadata)
        schema_ids = {
            sid: writer.register_schema(sc.name, sc.encoding, sc.data)
            for sid, sc in summary.schemas.items()
        }
        channel_ids = {
            cid: writer.register_channel(ch.topic, ch.message_encoding, schema_ids[ch.schema_id])
            for cid, ch in summary.channels.items()
        }
        for _, channel, message in messages:
            writer.add_message(
                channel_ids[channel.id], message.log_time, message.data, message.publish_time
            )
        writer.finish()


@pytest.mark.parametrize(
    "variant",
    VARIANTS,
    ids=[
        "-".join(
            [
                "chunked" if v["chunked"] else "unchunked",
                str(v["indexes"]),
                str(v["repeat"]),
                "stats" if v["statistics"] else "nostats",
                str(v["compression"]),
            ]
        )
        for v in VARIANTS
    ],
)
def test_format_variant_gives_the_same_index(reference, tmp_path: Path, variant):
    written, expected = reference
    path = tmp_path / "variant.mcap"
    rewrite(written.path, path, **variant)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rec = within_timeout(lambda p: Recording.open(p, write_cache=False), path)
    with rec:
        pd.testing.assert_frame_equal(rec.index.drop(columns=LOCATION_COLUMNS), expected)
        row = len(rec) // 2
        t, camera = int(rec.index["t_ns"].iloc[row]), rec.index["camera"].iloc[row]
        assert rec.jpeg(row) == dict(written.images[camera])[t]
        assert len(rec.poses("RM2")[0]) == len(written.poses["RM2"][0])
        scanned = not rec.info().indexed
    # The garbage collector may finalize another test's objects meanwhile ("subprocess N is still
    # running" from a dropped Popen): a ResourceWarning is never the reader's.
    caught = [w for w in caught if not issubclass(w.category, ResourceWarning)]
    assert bool(caught) == scanned
    for warning in caught:
        assert str(path) in str(warning.message)


# --- our files, read by the official reader ---


@pytest.mark.parametrize("compression", ["none", "lz4"])
def test_official_reader_decodes_every_message(tmp_path: Path, compression: str):
    written = write_test_recording(tmp_path / "ours.mcap", compression=compression, chunk_size=8192)
    counts: dict[str, int] = {}
    with open(written.path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        for schema, channel, _, decoded in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/RM1/leds":
                assert schema is not None and schema.name == "ledpretext.LedState"
                assert list(decoded.names) == ["bf", "bb", "tl", "tr"]
            if channel.topic == "/RM1/camera/calibration":
                assert decoded.distortion_model == "plumb_bob" and len(decoded.P) == 12
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert len(summary.chunk_indexes) == summary.statistics.chunk_count > 0
        names = sorted(m.name for m in reader.iter_metadata())
    assert names == ["ledpretext.recording", "ledpretext.robot", "ledpretext.robot"]
    assert counts["/RM1/camera/image"] == len(written.images["RM1"])
    assert counts["/RM2/pose"] == len(written.poses["RM2"][0])
    assert counts["/tf_static"] == 2 and counts["/RM2/leds"] == len(written.leds["RM2"][0])
