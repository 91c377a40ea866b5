"""Checkpoints: weights as safetensors, with the full training config and robot description inside.

Nothing is unpickled: weights are raw tensors and everything else is JSON in the safetensors
header. The optimizer state for resuming sits beside it in a `*.optim.pt` file that is loaded with
`torch.load(weights_only=True)`.
"""

from __future__ import annotations

import contextlib
import errno
import json
import signal
import threading
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from ledpretext.errors import CheckpointError
from ledpretext.fsio import atomic_output
from ledpretext.robots import DescriptionError, RobotDescription

FORMAT = "ledpretext.checkpoint/1"


@dataclass
class Checkpoint:
    path: Path
    state_dict: dict[str, torch.Tensor]
    config: dict[str, Any]  # the TrainConfig as a dict (configio.to_dict)
    robot: RobotDescription  # the LED layout the model was trained for
    epoch: int
    metrics: dict[str, Any]
    # Where the weights come from: the recipe and stage of their run; for a shipped model also
    # the command that made it and the git commit (`ledpretext.train.provenance`).
    provenance: dict[str, Any] = field(default_factory=dict)


def save_checkpoint(
    path: Path,
    model: torch.nn.Module,
    config: dict[str, Any],
    robot: RobotDescription,
    epoch: int,
    metrics: dict[str, Any] | None = None,
    provenance: dict[str, Any] | None = None,
) -> Path:
    """Write atomically (temp file, fsync, rename), so a crash or a full disk never leaves a
    half-written checkpoint; a write failure is one OutputError line naming `path`."""
    path = Path(path)
    header = {
        "format": FORMAT,
        "config": json.dumps(config),
        "robot": robot.to_json(),
        "epoch": str(epoch),
        "metrics": json.dumps(metrics or {}, default=_json_default),
        "provenance": json.dumps(provenance or {}, default=_json_default),
    }
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    with atomic_output(path) as tmp:
        try:
            save_file(tensors, str(tmp), metadata=header)
        except OSError:
            raise
        except Exception as exc:  # safetensors reports a full disk as its own error type
            raise OSError(_errno_of(exc), str(exc).splitlines()[0] if str(exc) else "") from exc
    return path


def load_checkpoint(path: Path) -> Checkpoint:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError("no such checkpoint file", path)
    try:
        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
            state = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (not a dict)
    except Exception as exc:  # safetensors raises its own error types for corrupt files
        raise CheckpointError(
            f"not a readable checkpoint (corrupt or not safetensors): {exc}", path
        ) from exc
    if header.get("format") != FORMAT:
        raise CheckpointError(
            f"not a ledpretext checkpoint (format {header.get('format')!r}, expected {FORMAT!r})",
            path,
        )
    try:
        return Checkpoint(
            path=path,
            state_dict=state,
            config=json.loads(header["config"]),
            robot=RobotDescription.from_json(header["robot"]),
            epoch=int(header["epoch"]),
            metrics=json.loads(header.get("metrics", "{}")),
            provenance=json.loads(header.get("provenance", "{}")),
        )
    except (KeyError, ValueError, DescriptionError) as exc:
        raise CheckpointError(f"checkpoint header is incomplete or malformed: {exc}", path) from exc


def checkpoint_epoch(path: Path) -> int:
    """The epoch a checkpoint was saved at, from its header alone (no tensor is read)."""
    try:
        with safe_open(str(path), framework="pt") as f:
            return int((f.metadata() or {})["epoch"])
    except Exception as exc:  # missing, corrupt, or not one of ours
        raise CheckpointError(f"cannot read the checkpoint's epoch: {exc}", path) from exc


def check_led_layout(ckpt: Checkpoint, robot: RobotDescription, recording: Path | str) -> None:
    """A model only reads LEDs it was trained for: names and facing azimuths must match."""
    if ckpt.robot.led_names != robot.led_names:
        raise CheckpointError(
            f"LED layout mismatch: checkpoint has {len(ckpt.robot.led_names)} LEDs "
            f"({', '.join(ckpt.robot.led_names)}), recording {recording} has "
            f"{len(robot.led_names)} ({', '.join(robot.led_names)})",
            ckpt.path,
        )
    if not np.allclose(ckpt.robot.led_azimuths, robot.led_azimuths, atol=1e-3):
        raise CheckpointError(
            f"LED azimuths differ between the checkpoint and recording {recording}", ckpt.path
        )


def save_optimizer(path: Path, optimizer: torch.optim.Optimizer, extra: dict[str, Any]) -> None:
    """Write the optimizer state (and `extra`) atomically, as `save_checkpoint` writes weights."""
    with atomic_output(path) as tmp:
        try:
            torch.save({"optimizer": optimizer.state_dict(), **extra}, tmp)
        except RuntimeError as exc:  # torch's zip writer reports a full disk as RuntimeError
            raise OSError(_errno_of(exc), str(exc).splitlines()[0] if str(exc) else "") from exc


def _errno_of(exc: Exception) -> int:
    """ENOSPC when a library's own error text says the disk is full, else EIO."""
    text = str(exc).lower()
    full = "no space" in text or "disk full" in text or "enospc" in text or "errno 28" in text
    return errno.ENOSPC if full else errno.EIO


@contextlib.contextmanager
def deferred_termination(
    signals: tuple[signal.Signals, ...] = (signal.SIGTERM, signal.SIGINT),
) -> Iterator[None]:
    """Hold SIGTERM and SIGINT until the block ends, then act on them as before.

    An epoch's state is several files (last weights, optimizer, best); a cancelled job
    (SIGTERM) or Ctrl-C between two of them left weights of one epoch beside the optimizer
    state of another, or none. Signals are only handled by Python in the main thread, so
    elsewhere (and for a handler installed from C, which Python cannot restore) this holds
    nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous: dict[signal.Signals, Any] = {}
    for sig in signals:
        handler = signal.getsignal(sig)
        if handler is not None:
            previous[sig] = handler
            signal.signal(sig, lambda signum, _frame: caught.append(signum))
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for signum in dict.fromkeys(caught):  # each once, in the order they came
            signal.raise_signal(signum)


def load_optimizer(path: Path) -> dict[str, Any]:
    """The state `save_optimizer` wrote. Loaded with `weights_only=True`, so a pickle that would
    run code (or any other object) is refused, not executed; every failure is one line."""
    if not Path(path).is_file():
        raise CheckpointError("cannot resume: the optimizer state is missing", path)
    try:
        with warnings.catch_warnings():  # torch warns about pickle protocols of foreign files
            warnings.simplefilter("ignore")
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for foreign files
        raise CheckpointError(
            "cannot resume: not an optimizer state written by `ledpretext train` (a pickle of "
            "other objects or a corrupt file; it is never unpickled as code)",
            path,
        ) from exc
    if not (
        isinstance(state, dict)
        and isinstance(state.get("optimizer"), dict)
        and isinstance(state.get("generator"), torch.Tensor)
        and isinstance(state.get("epoch"), int)
    ):
        raise CheckpointError(
            "cannot resume: not an optimizer state written by `ledpretext train` (expected "
            "optimizer, generator and epoch entries)",
            path,
        )
    return state


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serializable: {type(value).__name__}")
