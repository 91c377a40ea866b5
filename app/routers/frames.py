"""The frame view: a frame with overlays as an image, its raw maps for hover, its facts."""

from __future__ import annotations

import math

import cv2
import numpy as np
from fastapi import APIRouter, BackgroundTasks, Query, Response

from app.errors import bad_request
from app.routers import ServicesDep
from app.schemas import OVERLAYS, FrameInfo, MapsResponse, Readout, Truth
from app.services.frames import Stages
from app.services.overlay import TruthMarks

router = APIRouter(tags=["frames"])


def _overlays(text: str) -> list[str]:
    items = [s.strip() for s in text.split(",") if s.strip()]
    unknown = [s for s in items if s not in OVERLAYS]
    if unknown:
        raise bad_request(f"unknown overlays {unknown}; known: {', '.join(OVERLAYS)}")
    return items


def _num(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def frame_info(services, recording: str, row: int) -> FrameInfo:
    rec, r = services.frames.row(recording, row)
    truth: TruthMarks = services.frames.truth(recording, row)
    names = rec.led_names
    cam = rec.cameras.get(str(r["camera"]))
    t0 = int(rec.index["t_ns"].iloc[0])
    return FrameInfo(
        recording=recording,
        row=row,
        t_s=(int(r["t_ns"]) - t0) / 1e9,
        camera=str(r["camera"]),
        peer=str(r["peer"]),
        width=cam.width if cam else 0,
        height=cam.height if cam else 0,
        truth=Truth(
            visible=truth.visible,
            u=_num(truth.u),
            v=_num(truth.v),
            psi_deg=_num(math.degrees(truth.psi)),
            depth=_num(float(r["depth"])),
            leds={k: int(s) for k, s in zip(names, truth.leds, strict=True)},
            facing={k: bool(s) for k, s in zip(names, truth.facing, strict=True)},
        ),
    )


@router.get(
    "/frame",
    responses={200: {"content": {"image/jpeg": {}, "image/png": {}}}},
    response_class=Response,
)
def frame(
    services: ServicesDep,
    background: BackgroundTasks,
    recording: str = Query(description="recording id"),
    row: int = Query(description="index row"),
    checkpoint: str | None = Query(default=None, description="checkpoint id (for map overlays)"),
    overlays: str = Query(default="gt,pred", description=f"comma list of {', '.join(OVERLAYS)}"),
    opacity: float = Query(default=0.5, ge=0.0, le=1.0),
    led: str | None = Query(default=None, description="LED channel of the 'led' overlay"),
    width: int | None = Query(default=None, ge=64, le=1920, description="output width [px]"),
    format: str = Query(default="jpeg", pattern="^(jpeg|png)$"),  # noqa: A002
    quality: int = Query(default=88, ge=30, le=100),
) -> Response:
    """The camera frame with the chosen overlays, rendered server-side (OpenCV).

    The Server-Timing header gives the stages' times [ms]; new maps reach the disk cache after the
    response (the memory cache has them at once).
    """
    layers = _overlays(overlays)
    if not checkpoint:
        layers = [x for x in layers if x == "gt"]  # map layers need a checkpoint
    options = services.frames.options(recording, layers, opacity, led, width)
    stages = Stages()
    image, state = services.frames.render(
        recording, row, checkpoint or None, options, stages, background.add_task
    )
    with stages.time("encode"):
        if format == "png":
            ok, data = cv2.imencode(".png", image)
            media = "image/png"
        else:
            ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
            media = "image/jpeg"
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        raise bad_request("the frame could not be encoded")
    return Response(
        data.tobytes(),
        media_type=media,
        headers={
            "X-Maps-Cache": state,
            "Server-Timing": stages.header(),
            "Cache-Control": "private, max-age=60",
        },
    )


@router.get("/frame_info", response_model=FrameInfo)
def get_frame_info(services: ServicesDep, recording: str, row: int) -> FrameInfo:
    """Facts of one index row: time, camera, peer and the ground truth."""
    return frame_info(services, recording, row)


def _grid(values: np.ndarray, digits: int = 4) -> list[list[float]]:
    return np.round(values.astype(np.float64), digits).tolist()


@router.get("/maps", response_model=MapsResponse)
def maps(services: ServicesDep, recording: str, row: int, checkpoint: str) -> MapsResponse:
    """The raw maps of one frame on the output grid (for hover inspection) and the readouts."""
    info = frame_info(services, recording, row)
    m, cached = services.frames.maps(checkpoint, recording, row)
    names = services.catalog.recording(recording).led_names
    h, w = m.grid
    sy, sx = m.stride
    in_w, in_h = m.input_size
    cell_h = sy * info.height / in_h
    cell_w = sx * info.width / in_w
    return MapsResponse(
        frame=info,
        checkpoint=checkpoint,
        grid=(h, w),
        cell_px=(cell_h, cell_w),
        p=_grid(m.p),
        p_n=_grid(m.p_n, 6),
        psi_deg=_grid(np.degrees(m.psi_map()), 1),
        led={k: _grid(m.led[i]) for i, k in enumerate(names)},
        readout=Readout(
            u=float(m.uv[0] * info.width / in_w),
            v=float(m.uv[1] * info.height / in_h),
            psi_deg=math.degrees(m.psi),
            led_prob={k: float(m.led_prob[i]) for i, k in enumerate(names)},
            presence=m.presence,
            in_view=m.in_view,
        ),
        cached=cached,
    )
