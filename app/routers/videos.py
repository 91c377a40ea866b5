"""Video export of the current view over a range of rows: an MP4 and PNG frames."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import FileResponse

from app.errors import not_found
from app.paths import redact_paths
from app.routers import ServicesDep
from app.schemas import VideoJob, VideoRequest
from app.services.video import (
    Job,
    VideoOutput,
    frame_names,
    render_frames,
    select_rows,
    write_video,
)
from app.state import Services

router = APIRouter(tags=["videos"])


def _job(services: Services, job: Job) -> VideoJob:
    done = job.status == "done"
    settings = services.settings
    roots = {settings.data_dir: "data", settings.runs_dir: "runs", services.videos.root: "exports"}
    return VideoJob(
        id=job.id,
        status=job.status,  # type: ignore[arg-type]
        frames_done=job.frames_done,
        frames_total=job.frames_total,
        error=None if job.error is None else redact_paths(job.error, roots),
        mp4_url=f"/api/videos/{job.id}/video.mp4" if done else None,
        frames_url=f"/api/videos/{job.id}/frames.zip" if done else None,
    )


@router.post("/videos", response_model=VideoJob, status_code=202)
def start_video(services: ServicesDep, request: VideoRequest) -> VideoJob:
    """Start rendering a video of rows [start_row, end_row] of one camera; poll the job."""
    frames = services.frames
    rec = services.catalog.recording(request.recording)
    if request.checkpoint:
        services.catalog.check_match(request.checkpoint, request.recording)
    layers = [x for x in request.overlays if request.checkpoint or x == "gt"]
    options = frames.options(request.recording, layers, request.opacity, request.led, request.width)
    camera, _, rows = select_rows(
        rec, request.camera, request.peer, request.start_row, request.end_row
    )
    rows = rows[: request.max_frames]
    names = frame_names(request.recording, camera, rows)

    def maps_for(chunk):
        return frames.maps_many(request.checkpoint, request.recording, chunk)  # type: ignore[arg-type]

    def work(job: Job) -> VideoOutput:
        def progress(count: int) -> None:
            job.frames_done = count

        images = render_frames(rec, rows, options, maps_for if request.checkpoint else None)
        return write_video(
            images, job.out_dir, request.fps, png=True, progress=progress, names=names
        )

    return _job(services, services.videos.submit(len(rows), work))


@router.get("/videos/{job_id}", response_model=VideoJob)
def get_video(services: ServicesDep, job_id: str) -> VideoJob:
    job = services.videos.get(job_id)
    if job is None:
        raise not_found(f"no video job {job_id!r}")
    return _job(services, job)


def _file(services, job_id: str, name: str, media: str) -> FileResponse:
    job = services.videos.get(job_id)
    if job is None or job.status != "done":
        raise not_found(f"video job {job_id!r} has no finished {name}")
    return FileResponse(job.out_dir / name, media_type=media, filename=f"{job_id}-{name}")


@router.get("/videos/{job_id}/video.mp4", response_class=FileResponse)
def video_file(services: ServicesDep, job_id: str) -> FileResponse:
    return _file(services, job_id, "video.mp4", "video/mp4")


@router.get("/videos/{job_id}/frames.zip", response_class=FileResponse)
def frames_file(services: ServicesDep, job_id: str) -> FileResponse:
    return _file(services, job_id, "frames.zip", "application/zip")
