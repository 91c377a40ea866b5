"""Video export: the viewer's frame + overlays over a range of rows, as an MP4 and PNG frames.

`render_frames` and `write_video` are shared by the dashboard's export jobs and by the CLI's
`ledpretext render-video`. The MP4 uses OpenCV's FFmpeg backend with the MPEG-4 Part 2 codec
('mp4v', the one the pip OpenCV wheels can always write); the PNG frames are lossless.
"""

from __future__ import annotations

import re
import shutil
import threading
import traceback
import uuid
import zipfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from app.services.inference import FrameMaps, LoadedModel
from app.services.overlay import ViewOptions, render_view, truth_of
from ledpretext.errors import ConfigError
from ledpretext.recording import Recording

MapsFor = Callable[[Sequence[int]], Sequence[FrameMaps | None]]
JOB_ID = re.compile(r"^[0-9a-f]{12}$")


@dataclass
class VideoOutput:
    mp4: Path
    frames_dir: Path | None
    frames: int
    size: tuple[int, int]  # (width, height)


def select_rows(
    rec: Recording, camera: str | None, peer: str | None, start_row: int, end_row: int | None
) -> tuple[str, str, list[int]]:
    """Index rows of one camera (and peer) between start_row and end_row (inclusive)."""
    index = rec.index
    cameras = list(dict.fromkeys(index["camera"].astype(str)))
    if not cameras:
        raise ConfigError("the recording has no camera frames", field="camera")
    camera = camera or cameras[0]
    if camera not in cameras:
        raise ConfigError(f"unknown camera {camera!r}; cameras: {', '.join(cameras)}", "camera")
    mine = index[index["camera"] == camera]
    peers = list(dict.fromkeys(mine["peer"].astype(str)))
    peer = peer or peers[0]
    if peer not in peers:
        raise ConfigError(f"camera {camera!r} sees no peer {peer!r}; peers: {peers}", "peer")
    end = len(index) - 1 if end_row is None or end_row < 0 else end_row
    sel = mine[(mine["peer"] == peer) & (mine["row"] >= start_row) & (mine["row"] <= end)]
    rows = sel["row"].astype(int).tolist()
    if not rows:
        raise ConfigError(
            f"no frames of camera {camera!r} between rows {start_row} and {end}", field="start_row"
        )
    return camera, peer, rows


def render_frames(
    rec: Recording,
    rows: Sequence[int],
    options: ViewOptions,
    maps_for: MapsFor | None = None,
    batch: int = 16,
) -> Iterator[np.ndarray]:
    """BGR frames with overlays, one per row; maps are fetched in batches through `maps_for`."""
    names = rec.led_names
    index = rec.index
    for start in range(0, len(rows), batch):
        chunk = [int(r) for r in rows[start : start + batch]]
        maps = maps_for(chunk) if maps_for and options.needs_maps() else [None] * len(chunk)
        for row, m in zip(chunk, maps, strict=True):
            truth = truth_of(index.iloc[row], names)
            yield render_view(rec.image(row), m, truth, options, names)


def frame_names(recording: str | Path, camera: str, rows: Sequence[int]) -> list[str]:
    """Exported frames' file names: recording, camera and row, so a folder of them says what
    each is (`demo_RM1_row000040.png`)."""
    stem = Path(recording).stem
    return [f"{stem}_{camera}_row{int(r):06d}.png" for r in rows]


def write_video(
    frames: Iterable[np.ndarray],
    out_dir: Path,
    fps: float,
    png: bool = True,
    progress: Callable[[int], None] | None = None,
    names: Sequence[str] | None = None,
) -> VideoOutput:
    """Write `out_dir/video.mp4` (and with `png` one PNG per frame in `out_dir/frames/`, named
    by `names`, else `frame_NNNNNN.png`)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    mp4 = out_dir / "video.mp4"
    frames_dir = out_dir / "frames" if png else None
    if frames_dir is not None:
        shutil.rmtree(frames_dir, ignore_errors=True)
        frames_dir.mkdir()
    writer = None
    size = (0, 0)
    count = 0
    try:
        for frame in frames:
            if writer is None:
                h, w = frame.shape[:2]
                size = (w + w % 2, h + h % 2)  # MPEG-4 wants even sizes
                writer = cv2.VideoWriter(str(mp4), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
                if not writer.isOpened():
                    raise ConfigError(f"OpenCV cannot write MP4 video to {mp4}", field="video")
            if (frame.shape[1], frame.shape[0]) != size:
                frame = cv2.copyMakeBorder(
                    frame, 0, size[1] - frame.shape[0], 0, size[0] - frame.shape[1],
                    cv2.BORDER_REPLICATE,
                )  # fmt: skip
            writer.write(frame)
            if frames_dir is not None:
                name = names[count] if names is not None else f"frame_{count:06d}.png"
                cv2.imwrite(str(frames_dir / name), frame)
            count += 1
            if progress is not None:
                progress(count)
    finally:
        if writer is not None:
            writer.release()
    return VideoOutput(mp4, frames_dir, count, size)


def model_maps_for(model: LoadedModel, rec: Recording) -> MapsFor:
    """Maps straight from a model, no cache (the CLI's path)."""

    def maps_for(rows: Sequence[int]) -> list[FrameMaps]:
        return model.maps([rec.jpeg(int(r)) for r in rows])

    return maps_for


# --- jobs for the dashboard ---


@dataclass
class Job:
    id: str
    status: str  # queued | running | done | failed
    frames_total: int
    out_dir: Path
    frames_done: int = 0
    error: str | None = None


class VideoJobs:
    """Export jobs run one at a time on a worker thread; results stay under `root/<id>/`."""

    def __init__(self, root: Path, keep: int = 20) -> None:
        self.root = Path(root)
        self.keep = keep
        self._jobs: dict[str, Job] = {}
        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="video")

    def submit(self, frames_total: int, work: Callable[[Job], VideoOutput]) -> Job:
        job = Job(uuid.uuid4().hex[:12], "queued", frames_total, self.root / "")
        job.out_dir = self.root / job.id
        with self._lock:
            self._jobs[job.id] = job
            self._prune()
        self._pool.submit(self._run, job, work)
        return job

    def _run(self, job: Job, work: Callable[[Job], VideoOutput]) -> None:
        job.status = "running"
        try:
            result = work(job)
            if result.frames_dir is not None:
                with zipfile.ZipFile(job.out_dir / "frames.zip", "w", zipfile.ZIP_STORED) as z:
                    for png in sorted(result.frames_dir.glob("*.png")):
                        z.write(png, f"frames/{png.name}")
            job.status = "done"
        except Exception as exc:  # a job's failure is reported to the client, not raised
            job.error = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            job.status = "failed"
            traceback.print_exc()
            # A full disk leaves a half-written MP4 or zip: nothing of a failed export stays.
            shutil.rmtree(job.out_dir, ignore_errors=True)

    def get(self, job_id: str) -> Job | None:
        if not JOB_ID.match(job_id):
            return None
        with self._lock:
            return self._jobs.get(job_id)

    def _prune(self) -> None:
        finished = [j for j in self._jobs.values() if j.status in ("done", "failed")]
        for job in finished[: max(0, len(self._jobs) - self.keep)]:
            self._jobs.pop(job.id, None)
            shutil.rmtree(job.out_dir, ignore_errors=True)

    def wait(self, timeout: float = 60.0) -> None:
        """Block until the queued jobs are done (for tests and the CLI)."""
        self._pool.submit(lambda: None).result(timeout=timeout)

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


# --- the CLI's entry (ledpretext render-video) ---


def render_video_files(
    recording: Path,
    out_dir: Path,
    *,
    checkpoint: Path | None = None,
    camera: str | None = None,
    peer: str | None = None,
    start_row: int = 0,
    end_row: int | None = None,
    overlays: Sequence[str] = ("p", "gt", "pred"),
    opacity: float = 0.5,
    led: str | None = None,
    fps: float = 3.0,
    width: int | None = None,
    png: bool = True,
    device: str = "cpu",
    progress: bool = True,
) -> VideoOutput:
    """Render a recording's rows with overlays straight from files (no server, no cache)."""
    from tqdm import tqdm

    from app.schemas import OVERLAYS
    from app.services.inference import load
    from ledpretext.checkpoint import check_led_layout

    unknown = [o for o in overlays if o not in OVERLAYS]
    if unknown:
        raise ConfigError(f"unknown overlays {unknown}; known: {', '.join(OVERLAYS)}", "overlays")
    if fps <= 0:
        raise ConfigError(f"must be > 0, got {fps}", field="fps")
    layers = set(overlays)
    if checkpoint is None and layers - {"gt"}:
        raise ConfigError(
            f"overlays {', '.join(sorted(layers - {'gt'}))} need --checkpoint", "overlays"
        )
    with Recording.open(recording) as rec:
        maps_for = None
        if checkpoint is not None:
            model = load(checkpoint, device)
            for robot in rec.robots.values():
                check_led_layout(model.checkpoint, robot, recording)
            maps_for = model_maps_for(model, rec)
        names = rec.led_names
        if led is not None and led not in names:
            raise ConfigError(f"unknown LED {led!r}; LEDs: {', '.join(names)}", field="led")
        options = ViewOptions(frozenset(layers), opacity, names.index(led) if led else 0, width)
        camera, _, rows = select_rows(rec, camera, peer, start_row, end_row)
        bar = tqdm(total=len(rows), desc="render", unit="frame", disable=not progress)
        frames = render_frames(rec, rows, options, maps_for)
        result = write_video(frames, out_dir, fps, png=png, progress=lambda _: bar.update(),
                             names=frame_names(recording, camera, rows))  # fmt: skip
        bar.close()
    return result
