"""The 3D scene follows the viewer: each page tells it which row its own viewer shows."""

from __future__ import annotations

from fastapi import APIRouter, Query
from pydantic import Field

from app.errors import ApiError
from app.routers import ServicesDep
from app.schemas import SceneRequest, SceneState

router = APIRouter(tags=["scene"])
TAB_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"  # what app.scene.TAB_PATH accepts in a socket path
TAB_HELP = (
    "the page's tab id, the one in its viewer's websocket path (/tab/<id>): only that tab's "
    "scene moves; without it every connected viewer moves"
)


class SceneTabRequest(SceneRequest):
    tab: str | None = Field(default=None, pattern=TAB_PATTERN, description=TAB_HELP)


class SceneTabState(SceneState):
    tab: str | None = Field(default=None, description="the tab asked about")
    client: int | None = Field(
        default=None, description="the viser client id of the tab's viewer (None: not connected)"
    )


def _state(services, tab: str | None = None) -> SceneTabState:
    scene = services.scene
    if scene is None:
        return SceneTabState(enabled=False, port=None, clients=0, recording=None, row=None)
    if tab is None:
        return SceneTabState(
            enabled=True, port=scene.port, clients=scene.clients(), recording=scene.recording,
            row=scene.row,
        )  # fmt: skip
    client, wanted = scene.tab_state(tab)
    return SceneTabState(
        enabled=True, port=scene.port, clients=scene.clients(), tab=tab, client=client,
        recording=None if wanted is None else wanted.recording_id,
        row=None if wanted is None else wanted.row,
    )  # fmt: skip


@router.get("/scene", response_model=SceneTabState)
def get_scene(
    services: ServicesDep,
    tab: str | None = Query(default=None, pattern=TAB_PATTERN, description=TAB_HELP),
) -> SceneTabState:
    """Whether the 3D scene runs, on which port, how many viewers are connected, and what the
    last request showed (with `tab`: what that tab's viewer shows, and its viser client id)."""
    return _state(services, tab)


@router.put("/scene", response_model=SceneTabState)
def put_scene(services: ServicesDep, request: SceneTabRequest) -> SceneTabState:
    """Move a tab's 3D scene (or every one) to a row: robots, LEDs, camera frustum with the
    frame. A viewer still busy with an earlier row gets only the latest."""
    if services.scene is None:
        raise ApiError(409, "the 3D scene is disabled (started without a viser port)")
    rec, _ = services.frames.row(request.recording, request.row)
    key = services.catalog.recording_key(request.recording)
    services.scene.show(request.recording, key, rec, request.row, tab=request.tab)
    return _state(services, request.tab)
