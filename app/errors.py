"""HTTP errors with one-line messages: every refusal names what was asked and what is expected.

No message names an absolute server path: paths below the data, runs or cache folder are shown
relative to it (`runs/tiny/best.safetensors`), any other path by its file name only.
"""

from __future__ import annotations

import errno
import logging
import shutil
import sqlite3
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from app.jobs.store import JobNotFound, JobStateError
from app.paths import NotListed, PathRefused, redact_paths
from ledpretext.errors import CheckpointError, ConfigError, LedpretextError, RecordingError
from ledpretext.fsio import OutputError

log = logging.getLogger(__name__)
INSUFFICIENT_STORAGE = 507  # WebDAV's "the server cannot store what it needs to": a full disk
FULL_BELOW_BYTES = 1 << 20  # free space under which an I/O error is taken for a full disk


class ApiError(Exception):
    def __init__(self, status: int, detail: str) -> None:
        self.status = status
        self.detail = detail
        super().__init__(detail)


def not_found(detail: str) -> ApiError:
    return ApiError(404, detail)


def bad_request(detail: str) -> ApiError:
    return ApiError(400, detail)


# Which status each library error maps to.
STATUS = (
    (PathRefused, 400),
    (NotListed, 404),
    (JobNotFound, 404),
    (JobStateError, 409),  # the job's state does not allow it (cancel a finished job, ...)
    (CheckpointError, 409),  # the checkpoint does not fit the recording, or is unreadable
    (RecordingError, 422),
    (ConfigError, 422),
    (LedpretextError, 422),
)


def public_detail(request: Request, text: str) -> str:
    """The first line of `text`, with the server's folders relative and other paths as names."""
    line = (text.splitlines() or [""])[0]
    settings = getattr(getattr(request.app.state, "services", None), "settings", None)
    roots: dict[Path, str] = {}
    if settings is not None:
        roots = {settings.data_dir: "data", settings.runs_dir: "runs"}
        if settings.cache_dir is not None:
            roots[settings.cache_dir] = "cache"
    return redact_paths(line, roots)


def install(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def _api(request: Request, exc: ApiError) -> JSONResponse:
        return JSONResponse({"detail": public_detail(request, exc.detail)}, status_code=exc.status)

    for kind, status in STATUS:
        app.add_exception_handler(kind, _handler(status))
    app.add_exception_handler(OutputError, _output_error)
    app.add_exception_handler(OSError, _os_error)
    app.add_exception_handler(sqlite3.Error, _sqlite_error)


def _handler(status: int):
    async def handle(request: Request, exc: Exception) -> JSONResponse:
        body: dict[str, str] = {"detail": public_detail(request, str(exc) or type(exc).__name__)}
        if isinstance(exc, ConfigError) and exc.field:
            body["field"] = exc.field  # a form shows the message next to this field
        return JSONResponse(body, status_code=status)

    return handle


def _full(exc: BaseException | None) -> bool:
    return isinstance(exc, OSError) and exc.errno == errno.ENOSPC


async def _output_error(request: Request, exc: Exception) -> JSONResponse:
    """An output the server writes failed: 507 for a full disk, else 500, with the file named."""
    status = INSUFFICIENT_STORAGE if _full(exc.__cause__) else 500
    return JSONResponse({"detail": public_detail(request, str(exc))}, status_code=status)


async def _os_error(request: Request, exc: Exception) -> JSONResponse:
    """A file the server needed could not be read or written (a full disk: 507)."""
    assert isinstance(exc, OSError)
    name = f" ({Path(exc.filename).name})" if exc.filename else ""
    if exc.errno == errno.ENOSPC:
        detail, status = f"no space left on device on the server{name}", INSUFFICIENT_STORAGE
    elif exc.errno == errno.ENOENT:  # removed between listing and reading
        detail, status = f"a file is gone from the server{name}", 404
    else:
        log.warning("file error: %s", exc)
        reason = exc.strerror or type(exc).__name__
        detail, status = f"the server cannot read or write a file{name}: {reason}", 500
    return JSONResponse({"detail": public_detail(request, detail)}, status_code=status)


def _io_error_on_full_disk(request: Request, code: int | None) -> bool:
    """SQLite reports a full disk as an I/O error when it cannot grow its shared-memory file."""
    settings = getattr(getattr(request.app.state, "services", None), "settings", None)
    if code is None or code & 0xFF != sqlite3.SQLITE_IOERR or settings is None:
        return False
    try:
        return shutil.disk_usage(settings.runs_dir).free < FULL_BELOW_BYTES
    except OSError:
        return False


async def _sqlite_error(request: Request, exc: Exception) -> JSONResponse:
    """The runs folder's database: full (507), busy (503) or unreadable (500), in one line."""
    code = getattr(exc, "sqlite_errorcode", None)
    text = str(exc)
    if (
        code == sqlite3.SQLITE_FULL
        or "disk is full" in text
        or _io_error_on_full_disk(request, code)
    ):
        detail = "no space left on device for the runs folder's database"
        status = INSUFFICIENT_STORAGE
    elif code in (sqlite3.SQLITE_BUSY, sqlite3.SQLITE_LOCKED) or "locked" in text:
        detail, status = "the runs folder's database is busy; try again", 503
    else:
        log.warning("database error: %s", exc)
        detail, status = f"the runs folder's database cannot be used: {text}", 500
    return JSONResponse({"detail": public_detail(request, detail)}, status_code=status)
