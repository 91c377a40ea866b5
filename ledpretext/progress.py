"""Where a running training stands, in files its watchers read (the dashboard's jobs page)."""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any


class ProgressLog:
    """`progress.json` holds the latest state (phase, stage, epoch, step, running loss), replaced
    atomically; `steps.jsonl` gets the mean training loss of the steps since its previous line.
    Both are written at most every `interval_s` while training (phase changes at once), so a slow
    disk or a tiny batch never makes the loop wait on them. Epochs count over all stages.
    """

    def __init__(self, run_dir: Path, epochs: int, interval_s: float = 1.0) -> None:
        self.run_dir = Path(run_dir)
        self.epochs = epochs
        self.interval_s = interval_s
        self.started = time.time()
        self._last = -math.inf
        self._state: dict[str, Any] = {"phase": "loading", "epoch": 0, "step": 0, "steps": 0}
        self._epoch_loss = (0.0, 0)  # (sum, steps) of the current epoch
        self._pending = (0.0, 0)  # (sum, steps) since the last steps.jsonl line

    def phase(self, phase: str, **fields: Any) -> None:
        self._state |= {"phase": phase, **fields}
        self._write()

    def step(self, epoch: int, step: int, steps: int, loss: float) -> None:
        if self._state.get("epoch") != epoch:
            self._epoch_loss = (0.0, 0)
        total, count = self._epoch_loss
        self._epoch_loss = (total + loss, count + 1)
        pending, n = self._pending
        self._pending = (pending + loss, n + 1)
        self._state |= {"phase": "training", "epoch": epoch, "step": step, "steps": steps}
        self._state["loss"] = self._epoch_loss[0] / self._epoch_loss[1]
        if time.monotonic() - self._last >= self.interval_s or step == steps:
            self._append_steps()
            self._write()

    def _append_steps(self) -> None:
        pending, n = self._pending
        if not n:
            return
        line = {k: self._state[k] for k in ("epoch", "step", "steps")}
        line |= {"loss": pending / n, "time": time.time()}
        with open(self.run_dir / "steps.jsonl", "a") as f:
            f.write(json.dumps(line) + "\n")
        self._pending = (0.0, 0)

    def _write(self) -> None:
        self._last = time.monotonic()
        data = self._state | {"epochs": self.epochs, "started": self.started, "time": time.time()}
        tmp = self.run_dir / "progress.json.tmp"
        tmp.write_text(json.dumps(data))
        os.replace(tmp, self.run_dir / "progress.json")
