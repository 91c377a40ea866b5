"""Exclusion lists: what an audit review leaves out of training, as the file
`ledpretext train --exclude FILE` reads (`data.read_exclusions`).

    # comment lines (what made the list)
    recording,row,led
    faulty.mcap,118,
    faulty.mcap,240,tl

`recording` is the recording's file name (a path is accepted; only its name counts), `row` an
index row of it. An empty `led` leaves the whole frame out; an LED name leaves out only that
LED's label (the frame still trains P, the heading and the other LEDs). Lists of two columns
(`recording,row`, the earlier format) are whole frames.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

from ledpretext.fsio import write_text

HEADER = "recording,row,led"


def format_exclusion_list(
    entries: Iterable[tuple[str, int] | tuple[str, int, str]], comments: Sequence[str] = ()
) -> str:
    """The file's text: comments, the header, then one sorted, unique `name,row,led` per line.

    An entry is (name, row) or (name, row, led) with led "" for the whole frame; an LED entry of
    a row whose whole frame is listed is left out (the frame already is).
    """
    lines = [f"# {c}" for text in comments for c in text.splitlines()]
    lines.append(HEADER)
    unique = {(Path(e[0]).name, int(e[1]), str(e[2]) if len(e) > 2 else "") for e in entries}
    frames = {(name, row) for name, row, led in unique if not led}
    for name, row, led in sorted(unique):
        for text in (name, led):
            if "," in text or "\n" in text:
                raise ValueError(f"name {text!r} cannot be written to an exclusion list")
        if led and (name, row) in frames:
            continue
        lines.append(f"{name},{row},{led}")
    return "\n".join(lines) + "\n"


def write_exclusion_list(
    path: Path,
    entries: Iterable[tuple[str, int] | tuple[str, int, str]],
    comments: Sequence[str] = (),
) -> Path:
    """Write the list (atomically: a temp file fsynced and renamed) and return its path."""
    return write_text(path, format_exclusion_list(entries, comments))
