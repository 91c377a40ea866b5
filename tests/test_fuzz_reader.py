"""Valid MCAP layouts read without a fault-like warning, and fuzzing of the readers a user's file
reaches first (recordings in every layout, exclusion lists): only the project's errors come out."""

from __future__ import annotations

import contextlib
import warnings
from pathlib import Path

import pytest
from conftest import write_test_recording
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import Writer

from ledpretext.config import check_exclusion_list
from ledpretext.data import read_exclusions
from ledpretext.errors import ConfigError, LedpretextError
from ledpretext.recording import Recording, inspect_mcap

LAYOUTS = {
    "unchunked": {"use_chunking": False},  # as the Foxglove SDK writes with use_chunks=False
    "nostats": {"use_statistics": False, "use_summary_offsets": False},
    "chunked": {"chunk_size": 4096},
}


def rewrite(source: Path, target: Path, **options) -> Path:
    """`source`'s records copied into `target` by the official writer with `options`."""
    with open(source, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        metadata = list(reader.iter_metadata())
        messages = list(reader.iter_messages(log_time_order=False))
    with open(target, "wb") as out:
        writer = Writer(out, **options)
        writer.start(header.profile, header.library)
        for record in metadata:
            writer.add_metadata(record.name, record.metadata)
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in messages:
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(
                    schema.name, schema.encoding, schema.data
                )
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id], channel.metadata
                )
            writer.add_message(channels[channel.id], message.log_time, message.data,
                               message.publish_time)  # fmt: skip
        writer.finish()
    return target


@pytest.fixture(scope="module")
def layouts(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("layouts")
    source = write_test_recording(folder / "source.mcap", duration_s=1.2).path
    return {name: rewrite(source, folder / f"{name}.mcap", **o) for name, o in LAYOUTS.items()}


@pytest.mark.parametrize("layout", ["unchunked", "nostats"])
def test_a_valid_layout_is_described_not_reported_as_a_fault(
    layouts: dict[str, Path], layout: str
) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with Recording.open(layouts[layout], write_cache=False) as rec:
            assert len(rec) == len(Recording.open(layouts["chunked"], write_cache=False))
            shown = rec.info().format()
    messages = [str(w.message) for w in caught if not issubclass(w.category, ResourceWarning)]
    for text in [*messages, shown]:
        assert "summary counts" not in text and "chunks hold" not in text
        assert "no usable index" not in text and "read by scanning" not in text
    assert all(m.startswith(f"{layouts[layout]}: a valid MCAP file that ") for m in messages)
    assert "a valid MCAP file that" in shown


def damage(content: bytes, data: st.DataObject) -> bytes:
    """`content` with a few byte runs overwritten, then maybe cut off."""
    out = bytearray(content)
    for _ in range(data.draw(st.integers(0, 3))):
        at = data.draw(st.integers(0, len(out) - 1))
        n = data.draw(st.integers(1, 12))
        out[at : at + n] = data.draw(st.binary(min_size=n, max_size=n))
    if data.draw(st.booleans()):
        out = out[: data.draw(st.integers(0, len(out)))]
    return bytes(out)


@settings(  # derandomized, no deadline: the same examples every run, never timed
    max_examples=250,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(data=st.data())
def test_damaged_files_of_every_layout_raise_only_recording_errors(
    layouts: dict[str, Path], tmp_path: Path, data: st.DataObject
) -> None:
    layout = data.draw(st.sampled_from(sorted(LAYOUTS)))
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(damage(layouts[layout].read_bytes(), data))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            inspect_mcap(damaged)
            rec = Recording.open(damaged, write_cache=False)
        except LedpretextError as exc:
            assert "\n" not in str(exc)
            return
        with rec:
            rec.info().format()
            for row in range(0, len(rec), 4):
                with contextlib.suppress(LedpretextError):
                    rec.image(row)


def read_exclusion_file(path: Path) -> set[tuple[str, int, str]]:
    """What `ledpretext train --exclude` and TrainConfig.validate do with the file."""
    check_exclusion_list(path)
    return read_exclusions(path)


@settings(
    max_examples=200,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(
    content=st.one_of(
        st.binary(max_size=400),
        st.text(alphabet=st.characters(codec="utf-8"), max_size=200).map(str.encode),
        st.lists(
            st.tuples(
                st.text("ab.,\x00\n é", max_size=8),
                st.text("-0123456789x", max_size=6),
                st.sampled_from(["", "tl", "x,y"]),
            ),
            max_size=6,
        ).map(lambda rows: "\n".join(",".join(r) for r in rows).encode()),
    )
)
def test_the_exclusion_reader_raises_only_config_errors(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "listed.csv"
    path.write_bytes(content)
    try:
        entries = read_exclusion_file(path)
    except ConfigError as exc:
        assert "\n" not in str(exc) and exc.field == "data.exclude"
        return
    assert all(isinstance(row, int) and isinstance(name, str) for name, row, _ in entries)


def test_a_binary_exclusion_list_is_one_config_error(tmp_path: Path) -> None:
    path = tmp_path / "photo.csv"
    path.write_bytes(b"\xff\xd8\xff\xe0\x00\x10JFIF" + bytes(range(256)))
    with pytest.raises(ConfigError) as info:
        read_exclusion_file(path)
    assert info.value.field == "data.exclude" and str(path) in str(info.value)
    assert "not a text file" in str(info.value)
