"""The `ledpretext` command: the library's sub-commands (ledpretext.cli) plus the dashboard's.

`serve` and `render-video` draw with the dashboard's services, so they live here: the library
never imports the app, and `python -m ledpretext.cli` works without it.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from ledpretext.cli import COMMANDS as LIBRARY_COMMANDS
from ledpretext.cli import main as run_commands


def serve(
    data: Path = Path("data"),
    runs: Path = Path("runs"),
    host: str = "127.0.0.1",
    port: int = 8000,
    viser_port: int = 8081,
    scene: bool = True,
    demo: bool = False,
    cache_mb: float = 512.0,
    jobs: bool = True,
    max_jobs: int = 1,
    backend: Literal["auto", "torch", "compiled", "onnxruntime"] = "auto",
) -> None:
    """Serve the dashboard: belief maps, 3D scene and per-sample errors in the browser.

    Args:
        data: Folder with the recordings (*.mcap) to list.
        runs: Folder with the checkpoints (*.safetensors) and evaluations to list.
        host: Interface to bind. Anything but loopback requires the access token (printed, or
            from LEDPRETEXT_TOKEN) on every request and 3D-scene connection.
        port: HTTP port of the dashboard.
        viser_port: Port of the 3D scene (viser).
        scene: Start the 3D scene (viser) on VISER_PORT.
        demo: First make the demo recording and checkpoint in DATA and RUNS (once).
        cache_mb: Bound of the on-disk cache of computed maps (RUNS/.cache/maps) [MiB].
        jobs: Launch training and evaluation jobs from the page (RUNS/ledpretext.sqlite).
        max_jobs: Jobs that run at once, each its own process.
        backend: Inference backend; "auto" takes the fastest that agrees with eager PyTorch.
    """
    from app.main import serve as run_server
    from app.settings import Settings

    if demo:
        from ledpretext.demo import ensure_demo

        ensure_demo(data, runs)
    run_server(
        Settings(
            data_dir=data,
            runs_dir=runs,
            host=host,
            port=port,
            viser_port=viser_port if scene else None,
            cache_max_mb=cache_mb,
            jobs=jobs,
            max_jobs=max_jobs,
            inference_backend=backend,
        )
    )


def render_video(
    recording: Annotated[Path, tyro.conf.Positional],
    out: Path = Path("video"),
    checkpoint: Path | None = None,
    camera: str | None = None,
    peer: str | None = None,
    start: int = 0,
    end: int = -1,
    overlays: tuple[str, ...] = ("p", "gt", "pred"),
    opacity: float = 0.5,
    led: str | None = None,
    fps: float = 3.0,
    width: int | None = None,
    png: bool = True,
) -> None:
    """Render the dashboard's view over a range of rows as OUT/video.mp4 and OUT/frames/*.png.

    Args:
        recording: The recording (*.mcap).
        out: Output folder.
        checkpoint: Checkpoint for the map overlays and the prediction.
        camera: Whose camera (default: the first).
        peer: Which peer's truth to draw (default: the first).
        start: First index row.
        end: Last index row, inclusive (-1: the last).
        overlays: Layers: p (P heatmap), psi (hue wheel), led (one LED map), gt, pred.
        opacity: Opacity of the map layers.
        led: LED channel of the led layer (default: the first LED).
        fps: Frame rate of the MP4.
        width: Output width [px] (default: the recording's).
        png: Also write every frame as a PNG.
    """
    from app.services.video import render_video_files

    result = render_video_files(
        recording,
        out,
        checkpoint=checkpoint,
        camera=camera,
        peer=peer,
        start_row=start,
        end_row=None if end < 0 else end,
        overlays=overlays,
        opacity=opacity,
        led=led,
        fps=fps,
        width=width,
        png=png,
    )
    print(f"wrote {result.mp4} ({result.frames} frames, {result.size[0]}x{result.size[1]})")


COMMANDS: dict[str, Callable[..., Any]] = LIBRARY_COMMANDS | {
    "serve": serve,
    "render-video": render_video,
}


def main(argv: list[str] | None = None) -> int:
    return run_commands(argv, COMMANDS)


if __name__ == "__main__":
    sys.exit(main())
