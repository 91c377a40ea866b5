"""What a job's files say while it runs: progress, curves and log, read incrementally.

A training writes `progress.json` (latest state), `steps.jsonl` (loss between progress writes)
and `metrics.jsonl` (one line per epoch) into its run folder (ledpretext.train.ProgressLog); its
process' output goes to the job's log file. Readers here never block a writer: JSON lines are
consumed up to the last complete line, and a file that is being replaced reads as absent.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

LOG_TAIL_BYTES = 256 * 1024  # the most of a log that a tail reads


@dataclass(frozen=True)
class Progress:
    """Where a training stands; `fraction` and `eta_s` are over all its epochs."""

    phase: str  # loading | training | validating | done
    epoch: int  # the epoch being trained (1-based)
    epochs: int
    step: int  # steps done in that epoch
    steps: int
    loss: float | None  # running mean training loss of that epoch
    fraction: float  # 0..1
    eta_s: float | None  # seconds left, from this process' pace; None before it is known
    elapsed_s: float | None
    updated_at: float | None  # unix seconds of the progress file


def open_own(path: Path):
    """Open a file a job wrote, for reading; a symlink there (which could lead out of the runs
    folder) is refused with OSError, never followed. The folders were checked at launch."""
    if os.path.islink(path):  # looked at first: not even an attempt to open what it names
        raise OSError(errno.ELOOP, "a symlink is not followed", str(path))
    return os.fdopen(os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0)), "rb")


def read_json(path: Path) -> dict[str, Any] | None:
    try:
        with open_own(path) as f:
            data = json.loads(f.read())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def read_jsonl(path: Path, offset: int = 0) -> tuple[list[dict[str, Any]], int]:
    """Complete JSON lines from byte `offset` on, and the offset after the last complete one."""
    try:
        with open_own(path) as f:
            f.seek(offset)
            data = f.read()
    except OSError:
        return [], offset
    end = data.rfind(b"\n") + 1  # a line still being written waits for the next read
    rows = []
    for line in data[:end].splitlines():
        with contextlib.suppress(ValueError):
            row = json.loads(line)
            if isinstance(row, dict):
                rows.append(row)
    return rows, offset + end


def epoch_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per epoch, the last written winning (a resumed run may repeat an epoch that was
    logged but not checkpointed before it stopped), in epoch order."""
    by_epoch: dict[int, dict[str, Any]] = {}
    for row in rows:
        epoch = row.get("epoch")
        if isinstance(epoch, int):
            by_epoch[epoch] = {k: _finite(v) for k, v in row.items()}
    return [by_epoch[e] for e in sorted(by_epoch)]


def clean_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: _finite(v) for k, v in row.items()} for row in rows]


def _finite(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None  # JSON has no NaN; a diverged loss shows as a gap
    return value


def read_new_text(path: Path, offset: int) -> tuple[list[str], int]:
    """Complete log lines written after byte `offset`, and the new offset."""
    try:
        size = Path(path).stat().st_size
        if size < offset:  # truncated or replaced: start over
            offset = 0
        with open_own(path) as f:
            f.seek(max(offset, size - LOG_TAIL_BYTES))
            data = f.read()
    except OSError:
        return [], offset
    end = data.rfind(b"\n") + 1
    start = max(offset, size - LOG_TAIL_BYTES)
    return _lines(data[:end]), start + end


def log_tail(path: Path, lines: int = 200) -> tuple[list[str], int]:
    """The last `lines` lines of a log (with a partial last line), and its size."""
    try:
        size = Path(path).stat().st_size
        with open_own(path) as f:
            f.seek(max(0, size - LOG_TAIL_BYTES))
            data = f.read()
    except OSError:
        return [], 0
    return _lines(data)[-lines:], size


def _lines(data: bytes) -> list[str]:
    text = data.decode("utf-8", errors="replace").replace("\r\n", "\n")
    # A progress bar redraws its line with carriage returns: keep what it showed last (and split
    # on newlines only: str.splitlines would split at every carriage return as well).
    lines = [line.rsplit("\r", 1)[-1] for line in text.split("\n")]
    if lines and lines[-1] == "":
        lines.pop()  # after the final newline
    return [line for line in lines if line]


def training_progress(state: dict[str, Any] | None, now: float) -> Progress | None:
    """Progress from a training's progress.json (`ledpretext.train.ProgressLog`)."""
    if not state:
        return None
    epochs = max(1, int(state.get("epochs") or 1))
    phase = str(state.get("phase", "loading"))
    epoch = int(state.get("epoch") or 0)
    step, steps = int(state.get("step") or 0), int(state.get("steps") or 0)
    start_epoch = int(state.get("start_epoch") or 0)
    if phase == "done":
        done = float(epochs)
    elif phase == "validating":
        done = float(epoch)  # its steps are all done; validation is the rest of the epoch
    elif phase == "training" and epoch >= 1:
        done = epoch - 1 + (step / steps if steps else 0.0)
    else:
        done = float(start_epoch)
    done = min(done, float(epochs))
    fraction = done / epochs
    eta = None
    elapsed = None
    started, written = state.get("train_started"), state.get("time")
    if isinstance(started, int | float):
        # A finished run took until its last progress write, however long ago that was.
        end = float(written) if phase == "done" and isinstance(written, int | float) else now
        elapsed = max(0.0, end - float(started))
        work = done - start_epoch  # epochs this process has done (a resumed run starts later)
        if phase == "done":
            eta = 0.0
        elif work > 0.02 and elapsed > 0:
            eta = (epochs - done) * elapsed / work
    loss = state.get("loss")
    return Progress(
        phase=phase,
        epoch=epoch,
        epochs=epochs,
        step=step,
        steps=steps,
        loss=float(loss) if isinstance(loss, int | float) and math.isfinite(loss) else None,
        fraction=fraction,
        eta_s=eta,
        elapsed_s=elapsed,
        updated_at=state.get("time") if isinstance(state.get("time"), int | float) else None,
    )
