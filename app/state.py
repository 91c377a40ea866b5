"""The services one app holds (created once in `create_app`, closed at shutdown)."""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass
from typing import TYPE_CHECKING

from app.jobs.service import Jobs
from app.services.cache import MapCache
from app.services.catalog import Catalog
from app.services.frames import FrameService
from app.services.video import VideoJobs
from app.settings import Settings

if TYPE_CHECKING:
    from app.scene import Scene


@dataclass
class Services:
    settings: Settings
    catalog: Catalog
    cache: MapCache
    frames: FrameService
    videos: VideoJobs
    scene: Scene | None  # None when the 3D scene is disabled
    jobs: Jobs | None  # None when jobs are off (settings.jobs, or an unwritable runs folder)
    jobs_off_reason: str | None = None

    def close(self) -> None:
        if self.jobs is not None:
            self.jobs.close()  # running jobs go on; the next server adopts them
        self.videos.close()
        if self.scene is not None:
            self.scene.close()
        self.catalog.close()


def build_services(settings: Settings, start_scene: bool = True) -> Services:
    catalog = Catalog(
        settings.data_dir,
        settings.runs_dir,
        device=settings.device,
        backend=settings.inference_backend,
    )
    cache = MapCache(
        settings.maps_cache_dir,
        max_bytes=int(settings.cache_max_mb * 1024 * 1024),
        memory_items=settings.memory_cache_items,
    )
    scene = None
    if start_scene and settings.viser_port is not None:
        from app.scene import Scene

        scene = Scene(settings.host, settings.viser_port, settings.token)
    jobs, reason = _jobs(settings)
    return Services(
        settings=settings,
        catalog=catalog,
        cache=cache,
        frames=FrameService(catalog, cache),
        videos=VideoJobs(settings.exports_dir),
        scene=scene,
        jobs=jobs,
        jobs_off_reason=reason,
    )


def _jobs(settings: Settings) -> tuple[Jobs | None, str | None]:
    """The job runner, started (reconciling what an earlier server left), or why there is none."""
    if not settings.jobs:
        return None, "jobs are off (started with --no-jobs)"
    try:
        jobs = Jobs(
            settings.data_dir,
            settings.runs_dir,
            max_parallel=settings.max_jobs,
            cancel_grace_s=settings.job_cancel_grace_s,
        )
    except (OSError, sqlite3.Error) as exc:  # a read-only runs folder still serves the viewer
        return None, f"jobs need a writable runs folder ({settings.runs_dir}): {exc}"
    return jobs, None
