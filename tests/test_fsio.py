"""Atomic outputs: a failure leaves the target as it was and no temporary file."""

from __future__ import annotations

import errno
from pathlib import Path

import pytest

from ledpretext.errors import ConfigError
from ledpretext.fsio import (
    OutputError,
    atomic_output,
    check_output_folder,
    refuse_input_as_output,
    temp_path,
    write_text,
)


def test_a_written_output_replaces_the_old_one_whole(tmp_path: Path) -> None:
    target = tmp_path / "sub" / "out.json"
    write_text(target, "old")
    with atomic_output(target) as tmp:
        tmp.write_text("new")
        assert target.read_text() == "old"  # readers see the old file until the rename
    assert target.read_text() == "new" and list(target.parent.iterdir()) == [target]


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "out.json"
    write_text(target, "old")
    with pytest.raises(RuntimeError), atomic_output(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("the writer failed")
    assert target.read_text() == "old" and not temp_path(target).exists()


def test_a_full_disk_is_one_line_naming_the_file(tmp_path: Path) -> None:
    target = tmp_path / "out.bin"
    with pytest.raises(OutputError) as info, atomic_output(target) as tmp:
        tmp.write_bytes(b"x")
        raise OSError(errno.ENOSPC, "No space left on device")
    assert str(info.value) == f"{target}: no space left on device writing it"
    assert not target.exists() and not temp_path(target).exists()


def test_an_output_that_is_an_input_is_refused(tmp_path: Path) -> None:
    source = tmp_path / "in.mcap"
    source.write_bytes(b"data")
    with pytest.raises(ConfigError, match="would overwrite the input"):
        refuse_input_as_output([source], tmp_path / "." / "in.mcap", "output")
    (tmp_path / "link.mcap").symlink_to(source)
    with pytest.raises(ConfigError, match="output"):
        refuse_input_as_output([source], tmp_path / "link.mcap", "output")
    refuse_input_as_output([source], tmp_path / "out.mcap", "output")
    with pytest.raises(ConfigError, match="does not exist"):
        check_output_folder(tmp_path / "missing" / "out.mcap", "output")
    check_output_folder(tmp_path / "out.mcap", "output")


def test_a_killed_writers_temporary_file_is_removed_by_the_next_write(tmp_path: Path) -> None:
    target = tmp_path / "rec.mcap"
    dead = tmp_path / ".rec.mcap.999999999.partial"  # no such process
    dead.write_bytes(b"half")
    live = temp_path(target).with_name(".rec.mcap.1.partial")  # pid 1 is always alive
    live.write_bytes(b"writing")
    write_text(target, "done")
    assert not dead.exists() and live.exists() and target.read_text() == "done"
