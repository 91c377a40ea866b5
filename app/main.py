"""The dashboard's FastAPI app: `create_app(settings)` wires services, routers and static files;
`serve(settings)` runs it with uvicorn (and the 3D scene on its own port).
"""

from __future__ import annotations

from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from app import errors
from app.routers import audits, compare, evals, frames, jobs, meta, recordings, scene, videos
from app.security import AccessMiddleware
from app.settings import Settings
from app.state import build_services

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"
VERSION = "0.1.0"


def create_app(settings: Settings | None = None, *, start_scene: bool = True) -> FastAPI:
    """The dashboard app. `settings` are resolved here (absolute folders, token rule)."""
    settings = (settings or Settings()).resolved()
    services = build_services(settings, start_scene=start_scene)

    @asynccontextmanager
    async def lifespan(_: FastAPI):
        yield
        services.close()

    app = FastAPI(
        title="ledpretext dashboard",
        version=VERSION,
        description="Belief maps, 3D scene and per-sample errors of LED-pretext models.",
        lifespan=lifespan,
        docs_url=None,  # Swagger UI and ReDoc load from a CDN; the page must work offline
        redoc_url=None,
    )
    app.state.services = services
    errors.install(app)
    for module in (meta, recordings, frames, evals, scene, videos, jobs, compare, audits):
        app.include_router(module.router, prefix="/api")

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-cache"})

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    app.add_middleware(AccessMiddleware, settings=settings)
    return app


def serve(settings: Settings) -> None:
    """Run the dashboard until interrupted; prints the URL (with the token when one is needed)."""
    import torch
    import uvicorn

    from app.scene import check_port_free

    if settings.torch_threads:  # process-wide, so only here and not in create_app
        torch.set_num_threads(settings.torch_threads)
    # Before anything starts (the 3D scene, jobs): a taken port fails in one line naming it.
    check_port_free(settings.host, settings.port, "the dashboard", "port")
    app = create_app(settings)
    resolved: Settings = app.state.services.settings
    shown = "127.0.0.1" if resolved.host in ("0.0.0.0", "::") else resolved.host
    url = f"http://{shown}:{resolved.port}/"
    if resolved.token:
        url += f"?token={resolved.token}"
    scene_service = app.state.services.scene
    print(f"ledpretext dashboard: {url}")
    print(f"  data: {resolved.data_dir}   runs: {resolved.runs_dir}")
    if scene_service is not None:
        print(f"  3D scene (viser) on port {scene_service.port}")
    if resolved.exposed:
        print(f"  bound to {resolved.host}: every request needs the token above")
    uvicorn.run(app, host=resolved.host, port=resolved.port, log_level="warning")
    job_service = app.state.services.jobs
    running = job_service.runner.running_pids() if job_service is not None else {}
    if running:
        listed = ", ".join(f"{job} (pid {pid})" for job, pid in running.items())
        print(f"jobs still running: {listed}; the next `ledpretext serve` on {resolved.runs_dir} "
              "watches them again")  # fmt: skip
