"""Client-given file ids -> files inside the data or runs folder, refusing anything else unread.

An id is a relative POSIX path below its root (`sub/rec.mcap`). Absolute paths, `..` segments,
backslashes, NUL bytes, hidden segments and symlinks that leave the root are refused before any
file is opened; only files with the expected suffix are accepted.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator, Mapping
from pathlib import Path, PurePosixPath


class PathRefused(ValueError):
    """A client-given path points outside its root or is malformed (HTTP 400)."""


class NotListed(LookupError):
    """A well-formed id names no file of the expected kind (HTTP 404)."""


def resolve_id(root: Path, file_id: str, suffix: str, what: str) -> Path:
    """The file `file_id` names below `root` (resolved, symlinks followed, still inside)."""
    if not file_id or len(file_id) > 1024:
        raise PathRefused(f"{what} id must be a non-empty relative path")
    if "\x00" in file_id or "\\" in file_id or ":" in file_id:
        raise PathRefused(f"{what} id {file_id!r} contains a forbidden character")
    pure = PurePosixPath(file_id)
    if pure.is_absolute() or file_id.startswith("~"):
        raise PathRefused(f"{what} id {file_id!r} must be relative to the {what} folder")
    parts = pure.parts
    if any(part in ("..", ".") for part in file_id.split("/")) or not parts:
        raise PathRefused(f"{what} id {file_id!r} must not contain '.' or '..' segments")
    if any(part.startswith(".") for part in parts):
        raise PathRefused(f"{what} id {file_id!r} names a hidden file or folder")
    if not file_id.endswith(suffix):
        raise PathRefused(f"{what} id {file_id!r} must end with {suffix}")
    root = root.resolve()
    # resolve() follows symlinks without opening the target: a link out of the root is seen here.
    path = (root / pure).resolve()
    if not path.is_relative_to(root):
        raise PathRefused(f"{what} id {file_id!r} leaves the {what} folder")
    if not path.is_file():
        raise NotListed(f"unknown {what} {file_id!r}: no such file in the {what} folder")
    return path


def list_ids(root: Path, suffix: str, limit: int = 10_000) -> Iterator[str]:
    """Ids of the files whose names end with `suffix` below `root`, in sorted order.

    Hidden folders (such as the map cache `.cache`) are not walked, symlinked folders are not
    followed, and files that resolve outside the root are left out.
    """
    root = root.resolve()
    if not root.is_dir():
        return
    found = []
    for folder, dirs, files in os.walk(root):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for name in files:
            if name.endswith(suffix) and not name.startswith("."):
                path = Path(folder) / name
                try:
                    if path.resolve().is_relative_to(root) and path.is_file():
                        found.append(path.relative_to(root).as_posix())
                except OSError:
                    continue
        if len(found) >= limit:
            break
    yield from sorted(found)[:limit]


def within(root: Path, path: Path) -> Path | None:
    """`path` resolved (symlinks followed, nothing opened) when it stays below `root`, else None:
    for files the server builds the path of itself, such as an evaluation's summary.json."""
    resolved = Path(path).resolve()
    return resolved if resolved.is_relative_to(Path(root).resolve()) else None


def id_of(root: Path, path: Path) -> str | None:
    """The id of `path` below `root`, or None when it is outside."""
    try:
        rel = Path(path).resolve().relative_to(root.resolve())
    except ValueError:
        return None
    return rel.as_posix()


# An absolute POSIX path of two or more segments, not part of a URL or a relative path.
_ABSOLUTE = re.compile(r"(?<![\w.:/~-])/(?:[^\s'\"`,;:()\[\]{}<>/]+/)+[^\s'\"`,;:()\[\]{}<>/]*")


def redact_paths(text: str, roots: Mapping[Path, str]) -> str:
    """`text` with no absolute server path: below a root (root -> its label, e.g. runs folder ->
    "runs") as `label/relative`, any other path as its file name only."""
    ordered = sorted(((Path(r).resolve(), label) for r, label in roots.items()),
                     key=lambda item: -len(str(item[0])))  # fmt: skip

    def public(match: re.Match[str]) -> str:
        found = match.group(0)
        for root, label in ordered:
            rel = _relative(found, root)
            if rel is not None:
                return f"{label}/{rel}" if rel else label
        return PurePosixPath(found.rstrip("/")).name or "/"

    return _ABSOLUTE.sub(public, text)


def _relative(found: str, root: Path) -> str | None:
    text = str(root)
    if found == text or found == f"{text}/":
        return ""
    if found.startswith(f"{text}/"):
        return found[len(text) + 1 :]
    return None
