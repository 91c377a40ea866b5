"""Errors the user can act on. The CLI prints them as one line and exits with code 2."""

from __future__ import annotations

from pathlib import Path


class LedpretextError(Exception):
    """Base class: an input problem with a message that names the file and what is wrong."""

    def __init__(self, problem: str, path: str | Path | None = None) -> None:
        self.problem = problem
        self.path = None if path is None else Path(path)
        super().__init__(f"{self.path}: {problem}" if self.path else problem)


class RecordingError(LedpretextError):
    """A recording cannot be read: corrupt, truncated, missing topics, unknown robots."""


class CheckpointError(LedpretextError):
    """A checkpoint is corrupt or does not match the recording or the model it is loaded into."""


class ConfigError(LedpretextError):
    """A configuration value is invalid; `field` names the offending field."""

    def __init__(self, problem: str, field: str | None = None, path: str | Path | None = None):
        self.field = field
        super().__init__(f"{field}: {problem}" if field else problem, path)


class SourceError(LedpretextError):
    """Data from another tool cannot be imported: a ROS bag, an HDF5 dataset or a topic map."""


def one_line(exc: BaseException) -> str:
    """An exception's message on one line: rosbags, YAML and HDF5 messages span several."""
    return " ".join(str(exc).split()) or type(exc).__name__
