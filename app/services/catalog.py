"""The files the dashboard serves: recordings below the data folder, checkpoints and evaluations
below the runs folder, opened on demand and kept while their files do not change.
"""

from __future__ import annotations

import contextlib
import json
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from app.paths import PathRefused, id_of, list_ids, resolve_id, within
from app.services.cache import file_key
from app.services.inference import LoadedModel, load
from ledpretext.checkpoint import Checkpoint, check_led_layout, load_checkpoint
from ledpretext.predictor import Backend
from ledpretext.recording import Recording

RECORDING_SUFFIX = ".mcap"
CHECKPOINT_SUFFIX = ".safetensors"
PER_SAMPLE = "per_sample.parquet"


@dataclass
class EvalRef:
    """One evaluation folder (`<run>/eval/<split>`) with its per-sample table."""

    id: str  # folder relative to the runs folder
    path: Path  # the folder
    summary: dict[str, Any]
    checkpoint: str | None  # checkpoint id (relative to the runs folder), when it is there

    @property
    def split(self) -> str:
        return str(self.summary.get("split", self.path.name))

    @property
    def run(self) -> str:
        return Path(self.id).parent.parent.as_posix()


class Catalog:
    def __init__(
        self,
        data_dir: Path,
        runs_dir: Path,
        device: str = "cpu",
        max_open: int = 8,
        backend: Backend = "auto",
    ):
        self.data_dir = Path(data_dir).resolve()
        self.runs_dir = Path(runs_dir).resolve()
        self.device = device
        self.backend = backend
        self.max_open = max_open
        self._lock = threading.RLock()
        self._recordings: OrderedDict[Path, tuple[str, Recording]] = OrderedDict()
        self._checkpoints: dict[Path, tuple[str, Checkpoint]] = {}
        self._models: OrderedDict[Path, tuple[str, LoadedModel]] = OrderedDict()
        self._tables: OrderedDict[Path, tuple[str, pd.DataFrame]] = OrderedDict()

    # --- recordings ---

    def recording_ids(self) -> list[str]:
        return list(list_ids(self.data_dir, RECORDING_SUFFIX))

    def recording_path(self, recording_id: str) -> Path:
        return resolve_id(self.data_dir, recording_id, RECORDING_SUFFIX, "recording")

    def recording(self, recording_id: str) -> Recording:
        path = self.recording_path(recording_id)
        key = file_key(path)
        with self._lock:
            hit = self._recordings.get(path)
            if hit is not None and hit[0] == key:
                self._recordings.move_to_end(path)
                return hit[1]
        rec = Recording.open(path)
        with self._lock:
            old = self._recordings.pop(path, None)
            if old is not None:
                old[1].close()
            self._recordings[path] = (key, rec)
            while len(self._recordings) > self.max_open:
                _, (_, evicted) = self._recordings.popitem(last=False)
                evicted.close()
        return rec

    def recording_key(self, recording_id: str) -> str:
        return file_key(self.recording_path(recording_id))

    def recording_id_for(self, name: str) -> str | None:
        """The id of a recording an evaluation names (a path as given then, maybe relative)."""
        candidate = Path(name)
        # Relative names are taken from the data folder only, never the working directory.
        for base in (self.data_dir / candidate,):
            found = id_of(self.data_dir, base)
            if found is not None and (self.data_dir / found).is_file():
                return found
        matches = [i for i in self.recording_ids() if Path(i).name == candidate.name]
        return matches[0] if len(matches) == 1 else None

    # --- checkpoints ---

    def checkpoint_ids(self) -> list[str]:
        return list(list_ids(self.runs_dir, CHECKPOINT_SUFFIX))

    def checkpoint_path(self, checkpoint_id: str) -> Path:
        return resolve_id(self.runs_dir, checkpoint_id, CHECKPOINT_SUFFIX, "checkpoint")

    def checkpoint(self, checkpoint_id: str) -> Checkpoint:
        path = self.checkpoint_path(checkpoint_id)
        key = file_key(path)
        with self._lock:
            hit = self._checkpoints.get(path)
            if hit is not None and hit[0] == key:
                return hit[1]
        ckpt = load_checkpoint(path)
        with self._lock:
            self._checkpoints[path] = (key, ckpt)
        return ckpt

    def checkpoint_key(self, checkpoint_id: str) -> str:
        return file_key(self.checkpoint_path(checkpoint_id))

    def model(self, checkpoint_id: str) -> LoadedModel:
        path = self.checkpoint_path(checkpoint_id)
        key = file_key(path)
        with self._lock:
            hit = self._models.get(path)
            if hit is not None and hit[0] == key:
                self._models.move_to_end(path)
                return hit[1]
        loaded = load(path, self.device, self.backend)
        with self._lock:
            self._models[path] = (key, loaded)
            while len(self._models) > self.max_open:
                self._models.popitem(last=False)
        return loaded

    def check_match(self, checkpoint_id: str, recording_id: str) -> None:
        """Raise CheckpointError when the checkpoint's LED layout is not the recording's."""
        ckpt = self.checkpoint(checkpoint_id)
        rec = self.recording(recording_id)
        for robot in rec.robots.values():
            check_led_layout(ckpt, robot, recording_id)

    # --- evaluations ---

    def evals(self) -> list[EvalRef]:
        out = []
        if not self.runs_dir.is_dir():
            return out
        for table_id in list_ids(self.runs_dir, PER_SAMPLE):
            folder = Path(table_id).parent
            if folder.parent.name != "eval":  # evaluations live in <run>/eval/<split>/
                continue
            out.append(self._eval_ref(folder.as_posix(), self.runs_dir / folder))
        return out

    def eval(self, eval_id: str) -> EvalRef:
        if eval_id.endswith("/"):
            eval_id = eval_id[:-1]
        table = resolve_id(self.runs_dir, f"{eval_id}/{PER_SAMPLE}", PER_SAMPLE, "evaluation")
        return self._eval_ref(eval_id, table.parent)

    def _eval_ref(self, eval_id: str, folder: Path) -> EvalRef:
        summary: dict[str, Any] = {}
        path = within(self.runs_dir, folder / "summary.json")  # a symlink out is not read
        with contextlib.suppress(OSError, ValueError):
            if path is not None:
                summary = json.loads(path.read_text())
        if not isinstance(summary, dict):
            summary = {}
        checkpoint = None
        given = summary.get("checkpoint")
        if isinstance(given, str):
            for base in (self.runs_dir / given,):  # relative: from the runs folder only
                found = id_of(self.runs_dir, base)
                if found is not None and (self.runs_dir / found).is_file():
                    checkpoint = found
                    break
        if checkpoint is None:  # evaluations live in <run>/eval/<split>: try the run's best
            best = folder.parent.parent / "best.safetensors"
            if within(self.runs_dir, best) is not None and best.is_file():
                checkpoint = id_of(self.runs_dir, best)
        return EvalRef(eval_id, folder, summary, checkpoint)

    def eval_table(self, ref: EvalRef) -> tuple[str, pd.DataFrame]:
        """(version key, table) of an evaluation's per-sample results."""
        path = ref.path / PER_SAMPLE
        key = file_key(path)
        with self._lock:
            hit = self._tables.get(path)
            if hit is not None and hit[0] == key:
                self._tables.move_to_end(path)
                return hit
        table = pd.read_parquet(path)
        with self._lock:
            self._tables[path] = (key, table)
            while len(self._tables) > 4:
                self._tables.popitem(last=False)
        return key, table

    def eval_for(
        self, checkpoint_id: str, recording_id: str
    ) -> tuple[EvalRef, pd.DataFrame] | None:
        """The evaluation of this checkpoint that covers this recording (the largest split)."""
        best: tuple[EvalRef, pd.DataFrame] | None = None
        for ref in self.evals():
            if ref.checkpoint != checkpoint_id:
                continue
            _, table = self.eval_table(ref)
            names = table["recording"].astype(str).unique() if len(table) else []
            mine = [n for n in names if self.recording_id_for(n) == recording_id]
            if not mine:
                continue
            part = table[table["recording"].astype(str).isin(mine)]
            if best is None or len(part) > len(best[1]):
                best = (ref, part)
        return best

    def close(self) -> None:
        with self._lock:
            for _, rec in self._recordings.values():
                rec.close()
            self._recordings.clear()


def finite_or_none(value: Any) -> float | None:
    try:
        f = float(value)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def clean_metrics(metrics: dict[str, Any]) -> dict[str, float | None]:
    return {
        k: finite_or_none(v) for k, v in metrics.items() if isinstance(v, int | float | np.number)
    }


__all__ = ["Catalog", "EvalRef", "PathRefused", "clean_metrics", "finite_or_none"]
