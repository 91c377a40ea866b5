"""Per-sample error tables: filter, sort and paginate server-side (numpy, fast for 100k+ rows).

Derived columns: `t_s` (seconds since the recording's first sample in the table), `led_err_<x>`
(|p - truth| of LED x where its state is known, else NaN) and `led_err` (their maximum).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import pandas as pd

FILTERABLE = ("t_s", "depth", "E_uv", "E_psi", "led_err")  # plus led_err_<x> and row


@dataclass
class Page:
    total: int
    indices: np.ndarray  # positions in the table, in page order


class SampleTable:
    def __init__(self, table: pd.DataFrame) -> None:
        self.table = table.reset_index(drop=True)
        t = self.table
        n = len(t)
        self.led_names = sorted(
            {c[4:-5] for c in t.columns if c.startswith("led_") and c.endswith("_prob")},
            key=lambda name: list(t.columns).index(f"led_{name}_prob"),
        )
        recording = t["recording"].astype(str).to_numpy() if n else np.zeros(0, str)
        t_ns = t["t_ns"].to_numpy(np.int64) if n else np.zeros(0, np.int64)
        t_s = np.zeros(n)
        for name in np.unique(recording):
            sel = recording == name
            t_s[sel] = (t_ns[sel] - t_ns[sel].min()) / 1e9
        self.columns: dict[str, np.ndarray] = {
            "row": t["row"].to_numpy(np.float64) if n else np.zeros(0),
            "t_s": t_s,
            "depth": t["depth"].to_numpy(np.float64) if n else np.zeros(0),
            "E_uv": t["E_uv"].to_numpy(np.float64) if n else np.zeros(0),
            "E_psi": t["E_psi"].to_numpy(np.float64) if n else np.zeros(0),
        }
        errs = []
        for name in self.led_names:
            prob = t[f"led_{name}_prob"].to_numpy(np.float64)
            truth = t[f"led_{name}_true"].to_numpy(np.float64)
            known = (
                t[f"led_{name}_known"].to_numpy(bool)
                if f"led_{name}_known" in t
                else np.ones(n, bool)
            )
            err = np.where(known, np.abs(prob - truth), np.nan)
            self.columns[f"led_err_{name}"] = err
            errs.append(err)
        if errs:
            stacked = np.stack(errs, 1)
            all_nan = np.isnan(stacked).all(1)
            self.columns["led_err"] = np.where(
                all_nan, np.nan, np.nanmax(np.where(np.isnan(stacked), -1, stacked), 1)
            )
        else:
            self.columns["led_err"] = np.full(n, np.nan)
        self.visible = t["visible"].to_numpy(bool) if n else np.zeros(0, bool)
        self.recording = recording
        self._orders: dict[tuple[str, bool], np.ndarray] = {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.table)

    @property
    def sortable(self) -> tuple[str, ...]:
        return tuple(self.columns)

    def order(self, sort: str, descending: bool) -> np.ndarray:
        """Row positions sorted by `sort` (NaN last either way), cached per (column, direction)."""
        key = (sort, descending)
        with self._lock:
            hit = self._orders.get(key)
        if hit is not None:
            return hit
        values = self.columns[sort]
        keyed = np.where(np.isnan(values), np.inf, -values if descending else values)
        order = np.argsort(keyed, kind="stable")
        with self._lock:
            self._orders[key] = order
        return order

    def page(
        self,
        sort: str = "row",
        descending: bool = False,
        offset: int = 0,
        limit: int = 50,
        visible_only: bool = False,
        recording: str | None = None,
        ranges: Mapping[str, tuple[float | None, float | None]] | None = None,
        keep: np.ndarray | None = None,
    ) -> Page:
        """Rows that pass every filter (`keep`: a boolean mask of its own, e.g. by tag), sorted,
        from `offset` on."""
        mask = np.ones(len(self), bool) if keep is None else keep.copy()
        if visible_only:
            mask &= self.visible
        if recording is not None:
            mask &= self.recording == recording
        for column, (low, high) in (ranges or {}).items():
            values = self.columns[column]
            if low is not None:
                mask &= values >= low  # NaN compares False: rows without a value drop out
            if high is not None:
                mask &= values <= high
        order = self.order(sort, descending)
        kept = order[mask[order]]
        return Page(total=int(len(kept)), indices=kept[offset : offset + limit])

    def row_keys(self, recording_id: Callable[[str], str | None]) -> list[tuple[str | None, int]]:
        """(recording id, index row) of every table row: how tags name a sample."""
        ids = {name: recording_id(name) for name in np.unique(self.recording)}
        rows = self.columns["row"].astype(np.int64)
        return [(ids[name], int(row)) for name, row in zip(self.recording, rows, strict=True)]

    def tag_mask(
        self, keys: list[tuple[str | None, int]], tags: Mapping, wanted: str
    ) -> np.ndarray:
        """Rows whose tag matches `wanted`: "tagged", "untagged" or a tag's name ("any": all)."""
        if wanted == "any":
            return np.ones(len(self), bool)
        found = np.array([(tags[k].tag if k in tags else None) or "" for k in keys], dtype=object)
        if wanted == "tagged":
            return found != ""
        if wanted == "untagged":
            return found == ""
        return found == wanted

    def record(self, i: int, recording_id: Callable[[str], str | None]) -> dict:
        t = self.table
        r = t.iloc[int(i)]
        name = str(r["recording"])
        return {
            "recording": recording_id(name),
            "recording_name": name.rsplit("/", 1)[-1],
            "row": int(r["row"]),
            "t_s": round(float(self.columns["t_s"][i]), 3),
            "camera": str(r["camera"]),
            "peer": str(r["peer"]),
            "visible": bool(r["visible"]),
            "depth": _num(self.columns["depth"][i]),
            "E_uv": _num(self.columns["E_uv"][i]),
            "E_psi": _num(self.columns["E_psi"][i]),
            "led_err": _num(self.columns["led_err"][i]),
            "led_errs": {k: _num(self.columns[f"led_err_{k}"][i]) for k in self.led_names},
        }


def parse_range(
    text: str, allowed: tuple[str, ...]
) -> tuple[str, tuple[float | None, float | None]]:
    """'E_uv:10:' -> ('E_uv', (10.0, None)); raises ValueError with the expected form."""
    parts = text.split(":")
    if len(parts) != 3 or parts[0] not in allowed:
        raise ValueError(
            f"range {text!r} must be COLUMN:MIN:MAX (either bound may be empty) with COLUMN "
            f"one of {', '.join(allowed)}"
        )
    bounds = []
    for part in parts[1:]:
        if part.strip() == "":
            bounds.append(None)
            continue
        try:
            value = float(part)
        except ValueError:
            raise ValueError(f"range {text!r}: {part!r} is not a number") from None
        if not math.isfinite(value):
            raise ValueError(f"range {text!r}: bounds must be finite")
        bounds.append(value)
    return parts[0], (bounds[0], bounds[1])


def _num(value: float) -> float | None:
    value = float(value)
    return round(value, 4) if math.isfinite(value) else None
