"""HTTP errors with one-line messages: every refusal names what was asked and what is expected."""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from app.jobs.store import JobNotFound, JobStateError
from app.paths import NotListed, PathRefused
from ledpretext.errors import CheckpointError, ConfigError, LedpretextError, RecordingError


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


def install(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def _api(_: Request, exc: ApiError) -> JSONResponse:
        return JSONResponse({"detail": exc.detail}, status_code=exc.status)

    for kind, status in STATUS:
        app.add_exception_handler(kind, _handler(status))


def _handler(status: int):
    async def handle(_: Request, exc: Exception) -> JSONResponse:
        body: dict[str, str] = {"detail": (str(exc).splitlines() or [type(exc).__name__])[0]}
        if isinstance(exc, ConfigError) and exc.field:
            body["field"] = exc.field  # a form shows the message next to this field
        return JSONResponse(body, status_code=status)

    return handle
