"""Exclusion lists: the rows an audit review leaves out of training, as the file
`ledpretext train --exclude FILE` reads (`data.read_exclusions`).

    # comment lines (what made the list)
    recording,row
    faulty.mcap,118

`recording` is the recording's file name (a path is accepted; only its name counts), `row` an
index row of it.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

HEADER = "recording,row"


def format_exclusion_list(entries: Iterable[tuple[str, int]], comments: Sequence[str] = ()) -> str:
    """The file's text: comments, the header, then one sorted, unique `name,row` per line."""
    lines = [f"# {c}" for text in comments for c in text.splitlines()]
    lines.append(HEADER)
    for name, row in sorted({(Path(n).name, int(r)) for n, r in entries}):
        if "," in name or "\n" in name:
            raise ValueError(f"recording name {name!r} cannot be written to an exclusion list")
        lines.append(f"{name},{row}")
    return "\n".join(lines) + "\n"


def write_exclusion_list(
    path: Path, entries: Iterable[tuple[str, int]], comments: Sequence[str] = ()
) -> Path:
    """Write the list (atomically: a temp file renamed) and return its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(format_exclusion_list(entries, comments))
    tmp.replace(path)
    return path
