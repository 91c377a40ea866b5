"""Frames, maps and timelines of a (recording, checkpoint) pair: what the viewer asks for.

Maps come from the cache when they were computed before; otherwise the network runs on the one
frame (or a batch, for video export) and the result is cached.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator, Sequence

import cv2
import numpy as np
import pandas as pd

from app.errors import ApiError, bad_request, not_found
from app.services.cache import MapCache
from app.services.catalog import Catalog, finite_or_none
from app.services.inference import FrameMaps
from app.services.overlay import TruthMarks, ViewOptions, draw_view, truth_of
from ledpretext.errors import RecordingError
from ledpretext.fsio import OutputError
from ledpretext.recording import Recording

log = logging.getLogger(__name__)

Defer = Callable[..., object]  # defer(fn, *args): run fn(*args) after the response is sent

# libjpeg decodes at 1/4 or 1/2 scale in its DCT, far cheaper than decoding whole and resizing.
REDUCED_DECODES = ((cv2.IMREAD_REDUCED_COLOR_4, 4), (cv2.IMREAD_REDUCED_COLOR_2, 2))


class Stages:
    """Wall times [ms] of the named stages of one request, for its Server-Timing header."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {}

    @contextlib.contextmanager
    def time(self, name: str) -> Iterator[None]:
        started = time.perf_counter()
        try:
            yield
        finally:
            elapsed = (time.perf_counter() - started) * 1000
            self.ms[name] = self.ms.get(name, 0.0) + elapsed

    def header(self) -> str:
        return ", ".join(f"{name};dur={ms:.2f}" for name, ms in self.ms.items())


def decode_view_frame(
    jpeg: bytes, camera_size: tuple[int, int] | None, out_width: int | None
) -> tuple[np.ndarray, tuple[int, int]] | None:
    """(BGR frame, the frame's full (W, H)) of a camera JPEG, or None when it does not decode.

    When the output is at most a quarter or half as wide as the camera's frames, the JPEG is
    decoded at that scale; a frame whose scaled size does not match the camera's is decoded whole.
    """
    buf = np.frombuffer(jpeg, np.uint8)
    if camera_size is not None and out_width is not None:
        width, height = camera_size
        for flag, factor in REDUCED_DECODES:
            if out_width * factor <= width:
                image = _imdecode(buf, flag)
                scaled = (-(-height // factor), -(-width // factor))  # libjpeg rounds up
                if image is not None and image.shape[:2] == scaled:
                    return image, camera_size
                break
    image = _imdecode(buf, cv2.IMREAD_COLOR)
    if image is None:
        return None
    return image, (image.shape[1], image.shape[0])


def _imdecode(buf: np.ndarray, flag: int) -> np.ndarray | None:
    try:
        return cv2.imdecode(buf, flag)
    except cv2.error:  # e.g. a damaged header claiming a huge image
        return None


class FrameService:
    def __init__(self, catalog: Catalog, cache: MapCache) -> None:
        self.catalog = catalog
        self.cache = cache
        self.inferences = 0  # frames the network ran on (cache misses), for tests and stats
        self._lock = threading.Lock()

    # --- rows ---

    def row(self, recording_id: str, row: int) -> tuple[Recording, pd.Series]:
        rec = self.catalog.recording(recording_id)
        n = len(rec.index)
        if not 0 <= row < n:
            raise not_found(
                f"row {row} is out of range: recording {recording_id!r} has {n} rows (0-{n - 1})"
            )
        return rec, rec.index.iloc[row]

    def truth(self, recording_id: str, row: int) -> TruthMarks:
        rec, index_row = self.row(recording_id, row)
        return truth_of(index_row, rec.led_names)

    # --- maps ---

    def _key(self, checkpoint_id: str, recording_id: str, row: int) -> str:
        ckpt = self.catalog.checkpoint_key(checkpoint_id)
        rec = self.catalog.recording_key(recording_id)
        return f"{ckpt}-{rec}/{row}"

    def maps(
        self,
        checkpoint_id: str,
        recording_id: str,
        row: int,
        stages: Stages | None = None,
        defer: Defer | None = None,
    ) -> tuple[FrameMaps, bool]:
        """(maps, cached) of one frame; raises CheckpointError when the LED layouts differ.

        With `defer`, computed maps go to the memory cache at once and to disk after the response.
        """
        rec, _ = self.row(recording_id, row)
        return self._maps(rec, checkpoint_id, recording_id, row, stages or Stages(), defer)

    def _maps(
        self,
        rec: Recording,
        checkpoint_id: str,
        recording_id: str,
        row: int,
        stages: Stages,
        defer: Defer | None,
    ) -> tuple[FrameMaps, bool]:
        self.catalog.check_match(checkpoint_id, recording_id)
        key = self._key(checkpoint_id, recording_id, row)
        with stages.time("cache_read"):
            hit = self.cache.get(key)
        if hit is not None:
            return hit, True
        model = self.catalog.model(checkpoint_id)
        with stages.time("inference"):
            maps = model.maps([rec.jpeg(row)])[0]
        with self._lock:
            self.inferences += 1
        with stages.time("cache_write"):
            if defer is None:
                self.cache.put(key, maps)
            else:
                self.cache.remember(key, maps)
                defer(self._write_quietly, key, maps)
        return maps, False

    def _write_quietly(self, key: str, maps: FrameMaps) -> None:
        """A deferred disk write: after the response, a failure can only be logged."""
        try:
            self.cache.write(key, maps)
        except (OSError, OutputError) as exc:
            log.warning("map cache: could not write %s: %s", key, exc)

    def maps_many(
        self, checkpoint_id: str, recording_id: str, rows: Sequence[int], batch: int = 16
    ) -> list[FrameMaps]:
        """Maps of many rows, running the network in batches on the ones not cached."""
        rec = self.catalog.recording(recording_id)
        self.catalog.check_match(checkpoint_id, recording_id)
        keys = [self._key(checkpoint_id, recording_id, r) for r in rows]
        found: list[FrameMaps | None] = [self.cache.get(k) for k in keys]
        missing = [i for i, m in enumerate(found) if m is None]
        if missing:
            model = self.catalog.model(checkpoint_id)
            for start in range(0, len(missing), batch):
                part = missing[start : start + batch]
                computed = model.maps([rec.jpeg(int(rows[i])) for i in part])
                for i, maps in zip(part, computed, strict=True):
                    found[i] = maps
                    self.cache.put(keys[i], maps)
                with self._lock:
                    self.inferences += len(part)
        return found  # type: ignore[return-value]

    # --- rendering ---

    def options(
        self, recording_id: str, overlays: Sequence[str], opacity: float, led: str | None,
        width: int | None,
    ) -> ViewOptions:  # fmt: skip
        names = self.catalog.recording(recording_id).led_names
        if led is None or led == "":
            led_index = 0
        elif led in names:
            led_index = names.index(led)
        else:
            raise bad_request(f"unknown LED {led!r}; this recording's LEDs: {', '.join(names)}")
        return ViewOptions(frozenset(overlays), float(opacity), led_index, width)

    def render(
        self,
        recording_id: str,
        row: int,
        checkpoint_id: str | None,
        options: ViewOptions,
        stages: Stages | None = None,
        defer: Defer | None = None,
    ) -> tuple[np.ndarray, str]:
        """(BGR image, cache state "hit" | "miss" | "none") of one frame with its overlays."""
        stages = stages or Stages()
        rec, index_row = self.row(recording_id, row)
        maps, state = None, "none"
        if options.needs_maps():
            if not checkpoint_id:
                wanted = sorted(options.overlays & {"p", "psi", "led", "pred"})
                raise bad_request(f"overlays {', '.join(wanted)} need a checkpoint")
            maps, cached = self._maps(rec, checkpoint_id, recording_id, row, stages, defer)
            state = "hit" if cached else "miss"
        cam = rec.cameras.get(str(index_row["camera"]))
        with stages.time("decode"):
            decoded = decode_view_frame(
                rec.jpeg(row), (cam.width, cam.height) if cam else None, options.width
            )
        if decoded is None:
            raise RecordingError(f"the image at index row {row} does not decode", rec.path)
        truth = truth_of(index_row, rec.led_names)
        with stages.time("overlay"):
            image = draw_view(*decoded, maps, truth, options, rec.led_names)
        return image, state

    # --- timeline ---

    def cameras(self, recording_id: str) -> dict[str, list[str]]:
        """camera id -> peers, in index order."""
        index = self.catalog.recording(recording_id).index
        out: dict[str, list[str]] = {}
        for cam, peer in index[["camera", "peer"]].drop_duplicates().itertuples(index=False):
            out.setdefault(str(cam), []).append(str(peer))
        return out

    def camera_rows(
        self, recording_id: str, camera: str | None, peer: str | None
    ) -> tuple[str, str, pd.DataFrame]:
        cams = self.cameras(recording_id)
        if not cams:
            raise ApiError(422, f"recording {recording_id!r} has no camera frames")
        camera = camera or next(iter(cams))
        if camera not in cams:
            raise bad_request(
                f"unknown camera {camera!r} in {recording_id!r}; cameras: {', '.join(cams)}"
            )
        peer = peer or cams[camera][0]
        if peer not in cams[camera]:
            raise bad_request(
                f"camera {camera!r} sees no peer {peer!r}; peers: {', '.join(cams[camera])}"
            )
        index = self.catalog.recording(recording_id).index
        part = index[(index["camera"] == camera) & (index["peer"] == peer)]
        return camera, peer, part

    def timeline(
        self,
        recording_id: str,
        camera: str | None,
        peer: str | None,
        checkpoint_id: str | None,
    ) -> dict:
        rec = self.catalog.recording(recording_id)
        camera, peer, part = self.camera_rows(recording_id, camera, peer)
        t0 = int(rec.index["t_ns"].min()) if len(rec.index) else 0
        t_s = (part["t_ns"].to_numpy() - t0) / 1e9
        names = rec.led_names
        n = len(part)
        errors: dict[str, list] = {"E_uv": [None] * n, "E_psi": [None] * n}
        led_prob: dict[str, list] = {k: [None] * n for k in names}
        source = None
        if checkpoint_id:
            self.catalog.check_match(checkpoint_id, recording_id)
            found = self.catalog.eval_for(checkpoint_id, recording_id)
            if found is not None:
                ref, table = found
                source = ref.id
                by_row = table.drop_duplicates("row").set_index("row")
                rows = part["row"].to_numpy()
                present = np.isin(rows, by_row.index.to_numpy())
                for column in ("E_uv", "E_psi"):
                    if column in by_row:
                        values = by_row[column].reindex(rows).to_numpy(np.float64)
                        errors[column] = _nullable(values, present)
                for k in names:
                    column = f"led_{k}_prob"
                    if column in by_row:
                        values = by_row[column].reindex(rows).to_numpy(np.float64)
                        led_prob[k] = _nullable(values, present)
        return {
            "recording": recording_id,
            "camera": camera,
            "peer": peer,
            "rows": part["row"].astype(int).tolist(),
            "t_s": np.round(t_s, 4).tolist(),
            "fps": _fps(part["t_ns"].to_numpy()),
            "visible": part["visible"].astype(bool).tolist(),
            "depth": _nullable(part["depth"].to_numpy(np.float64)),
            "psi_true_deg": _nullable(np.degrees(part["psi"].to_numpy(np.float64))),
            "leds": {k: part[f"led_{k}"].astype(int).tolist() for k in names},
            "facing": {k: part[f"facing_{k}"].astype(bool).tolist() for k in names},
            "errors_source": source,
            **errors,
            "led_prob": led_prob,
        }


def _fps(t_ns: np.ndarray) -> float:
    if len(t_ns) < 2:
        return 3.0
    dt = np.median(np.diff(np.sort(t_ns))) / 1e9
    return float(1.0 / dt) if dt > 0 else 3.0


def _nullable(values: np.ndarray, present: np.ndarray | None = None) -> list[float | None]:
    out = [round(float(v), 4) if math.isfinite(v) else None for v in np.asarray(values, np.float64)]
    if present is not None:
        out = [v if p else None for v, p in zip(out, present, strict=True)]
    return out


__all__ = ["FrameService", "finite_or_none"]
