"""Writing outputs so that a failure never leaves a file that looks complete.

Every command that writes a file (recordings, checkpoints, evaluation results, exports, audit
stores) goes through `atomic_output`: the data goes to a hidden temporary file in the same folder,
is flushed to disk, and only then renamed over the target. A crash, a full disk or an exception
leaves the target as it was (absent or the previous version) and removes the temporary file.
"""

from __future__ import annotations

import contextlib
import errno
import os
from collections.abc import Iterable, Iterator
from pathlib import Path

from ledpretext.errors import ConfigError, LedpretextError


class OutputError(LedpretextError):
    """An output cannot be written: no space, no permission, a missing folder, or one of the
    command's own inputs."""


def temp_path(path: Path) -> Path:
    """The hidden temporary sibling that `atomic_output` writes `path` through."""
    return path.with_name(f".{path.name}.{os.getpid()}.partial")


@contextlib.contextmanager
def atomic_output(
    path: str | Path, *, make_parents: bool = True, cache: bool = False
) -> Iterator[Path]:
    """Yield a temporary path to write; on success it is fsynced and renamed to `path`.

    On any exception the temporary file is removed and `path` is left untouched; an OSError is
    re-raised as `OutputError` naming `path` (ENOSPC as "no space left on device"). A `cache`
    file (regenerable, written often) is renamed without the fsync and without the sweep of
    killed writers' files, which its owner clears at start.
    """
    path = Path(path)
    if make_parents:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise output_error(exc, path) from exc
    elif not path.parent.is_dir():
        raise OutputError(f"the folder {path.parent} does not exist", path)
    tmp = temp_path(path)
    if not cache:
        _remove_stale(path)
    try:
        yield tmp
        if not cache:
            _fsync(tmp)
        os.replace(tmp, path)
    except OSError as exc:
        _remove(tmp)
        raise output_error(exc, path) from exc
    except BaseException:
        _remove(tmp)
        raise


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Write `data` to `path` atomically."""
    with atomic_output(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path: str | Path, text: str) -> Path:
    """Write `text` (UTF-8) to `path` atomically."""
    return write_bytes(path, text.encode("utf-8"))


def output_error(exc: OSError, path: Path) -> OutputError:
    """One line for an OSError met while writing `path`."""
    if exc.errno == errno.ENOSPC:
        return OutputError("no space left on device writing it", path)
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return OutputError("not allowed to write it (permission denied or read-only)", path)
    return OutputError(f"cannot write it: {exc.strerror or exc}", path)


def refuse_input_as_output(inputs: Iterable[str | Path], output: str | Path, field: str) -> None:
    """ConfigError naming `field` when `output` is (or resolves to) one of the command's inputs,
    before anything is read: writing it would destroy the input."""
    out = _resolve(output, field)
    for source in inputs:
        src = _resolve(source, field)
        if out == src or (src.is_dir() and src in out.parents):
            raise ConfigError(f"the output {output} would overwrite the input {source}", field)
        with contextlib.suppress(OSError):
            if out.exists() and os.path.samefile(out, src):
                raise ConfigError(f"the output {output} is the input {source}", field)


def check_output_folder(output: str | Path, field: str) -> None:
    """ConfigError naming `field` when the folder `output` goes into does not exist (checked up
    front, so a long first pass is not wasted)."""
    folder = Path(output).parent
    if not folder.is_dir():
        raise ConfigError(f"the folder {folder} does not exist", field)


def _remove_stale(path: Path) -> None:
    """Remove temporary siblings of `path` left by writers that were killed (their process is
    gone); a live writer's file stays."""
    for old in path.parent.glob(f".{_glob_escape(path.name)}.*.partial"):
        pid = old.name[len(path.name) + 2 : -len(".partial")]
        if pid.isdigit() and not _alive(int(pid)):
            _remove(old)


def _glob_escape(name: str) -> str:
    return "".join(f"[{c}]" if c in "*?[" else c for c in name)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _resolve(path: str | Path, field: str) -> Path:
    try:
        return Path(path).resolve()
    except RuntimeError as exc:  # Python 3.11 raises this for a symlink loop
        raise ConfigError(f"{path}: a symlink loop", field) from exc


def _fsync(path: Path) -> None:
    if not path.exists():  # the writer produced nothing: let the rename's error say so
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _remove(path: Path) -> None:
    with contextlib.suppress(OSError):
        path.unlink()
