"""Recordings and checkpoints: what can be opened, and each one's facts."""

from __future__ import annotations

import math

from fastapi import APIRouter, Query

from app.routers import ServicesDep
from app.schemas import (
    CameraInfo,
    CheckpointSummary,
    LedInfo,
    RecordingSummary,
    RobotInfo,
    TimelineResponse,
)
from app.services.catalog import clean_metrics
from app.state import Services
from ledpretext.errors import LedpretextError
from ledpretext.model import ModelConfig, build_model

router = APIRouter(tags=["recordings"])
RecordingQ = Query(description="recording id: path relative to the data folder")
CheckpointQ = Query(description="checkpoint id: path relative to the runs folder")


def recording_summary(services: Services, recording_id: str) -> RecordingSummary:
    catalog = services.catalog
    rec = catalog.recording(recording_id)
    index = rec.index
    cams = services.frames.cameras(recording_id)
    cameras = []
    for cam, peers in cams.items():
        part = index[index["camera"] == cam]
        intr = rec.cameras.get(cam)
        t = part.drop_duplicates("frame")["t_ns"].to_numpy()
        fps = 0.0
        if len(t) > 1:
            dt = float((t.max() - t.min()) / 1e9 / (len(t) - 1))
            fps = 1.0 / dt if dt > 0 else 0.0
        cameras.append(
            CameraInfo(
                camera=cam,
                width=intr.width if intr else 0,
                height=intr.height if intr else 0,
                rows=len(part),
                peers=peers,
                fps=round(fps, 3),
            )
        )
    robots = [
        RobotInfo(
            robot_id=rid,
            leds=[
                LedInfo(name=led.name, position=led.position, azimuth_deg=math.degrees(led.azimuth))
                for led in robot.leds
            ],
            has_camera=robot.camera_mount is not None,
        )
        for rid, robot in sorted(rec.robots.items())
    ]
    t_ns = index["t_ns"].to_numpy()
    return RecordingSummary(
        id=recording_id,
        name=recording_id.rsplit("/", 1)[-1],
        size_bytes=catalog.recording_path(recording_id).stat().st_size,
        rows=len(index),
        frames=int(index["frame"].nunique()) if len(index) else 0,
        duration_s=float((t_ns.max() - t_ns.min()) / 1e9) if len(t_ns) else 0.0,
        visible_share=float(index["visible"].mean()) if len(index) else 0.0,
        led_names=list(rec.led_names),
        cameras=cameras,
        robots=robots,
        source=rec.metadata.get("source"),
    )


@router.get("/recordings", response_model=list[RecordingSummary])
def list_recordings(services: ServicesDep) -> list[RecordingSummary]:
    """Recordings (*.mcap) below the data folder; unreadable files are left out."""
    out = []
    for recording_id in services.catalog.recording_ids():
        try:
            out.append(recording_summary(services, recording_id))
        except LedpretextError:
            continue
    return out


@router.get("/recording", response_model=RecordingSummary)
def get_recording(services: ServicesDep, recording: str = RecordingQ) -> RecordingSummary:
    return recording_summary(services, recording)


@router.get("/timeline", response_model=TimelineResponse)
def timeline(
    services: ServicesDep,
    recording: str = RecordingQ,
    camera: str | None = None,
    peer: str | None = None,
    checkpoint: str | None = Query(default=None, description="adds errors from its evaluation"),
) -> TimelineResponse:
    """Per-row series of one camera: times, visibility, LED states, errors (when evaluated)."""
    data = services.frames.timeline(recording, camera, peer, checkpoint or None)
    return TimelineResponse(**data)


_arch_cache: dict[tuple[str, int | None], tuple[int, int]] = {}


def _input_size(builder: str, input_width: int | None) -> tuple[int, int]:
    key = (builder, input_width)
    if key not in _arch_cache:
        config = ModelConfig(builder=builder, input_width=input_width)
        _arch_cache[key] = tuple(build_model(config).input_size)
    return _arch_cache[key]


@router.get("/checkpoints", response_model=list[CheckpointSummary])
def list_checkpoints(services: ServicesDep) -> list[CheckpointSummary]:
    """Checkpoints (*.safetensors) below the runs folder, with the evaluations made with each."""
    catalog = services.catalog
    evals_by_ckpt: dict[str, list[str]] = {}
    for ref in catalog.evals():
        if ref.checkpoint:
            evals_by_ckpt.setdefault(ref.checkpoint, []).append(ref.id)
    out = []
    for checkpoint_id in catalog.checkpoint_ids():
        try:
            ckpt = catalog.checkpoint(checkpoint_id)
            model = ckpt.config.get("model", {})
            builder = str(model.get("builder", "?"))
            width = None if model.get("input_width") is None else int(model["input_width"])
            size = _input_size(builder, width)
        except (LedpretextError, KeyError, ValueError, TypeError):
            continue
        parts = checkpoint_id.split("/")
        out.append(
            CheckpointSummary(
                id=checkpoint_id,
                run="/".join(p for p in parts[:-1] if p != "checkpoints") or ".",
                name=parts[-1],
                epoch=ckpt.epoch,
                builder=builder,
                input_size=size,
                input_width=width,
                loss=str(ckpt.config.get("loss", {}).get("kind", "?")),
                led_names=list(ckpt.robot.led_names),
                metrics=clean_metrics(ckpt.metrics),
                evals=evals_by_ckpt.get(checkpoint_id, []),
            )
        )
    return out
