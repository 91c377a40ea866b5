"""The 3D scene (viser) on its own port: the room, both robots at their mocap poses with their
LED states, and the camera frustum with the current frame, following each browser tab's timeline.

viser has no access control of its own. On loopback it binds 127.0.0.1 directly. When the
dashboard is exposed, viser stays on an internal loopback port and `TokenGate` listens on the
public one: it reads each connection's first HTTP request (page, assets or the websocket
upgrade), lets it through only with the token (cookie, `?token=` or `Authorization: Bearer`),
and answers 401 otherwise.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import math
import re
import socket
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from http.cookies import SimpleCookie
from typing import Any
from urllib.parse import parse_qs, urlsplit

import cv2
import numpy as np

from app.settings import TOKEN_COOKIE
from ledpretext import geometry
from ledpretext.errors import ConfigError
from ledpretext.recording import Recording

ROBOT_COLOURS = ((70, 130, 200), (200, 140, 60), (120, 170, 90), (160, 100, 180))
LED_ON = (255, 40, 30)
LED_OFF = (45, 45, 50)


def check_port_free(host: str, port: int, what: str, field: str) -> None:
    """ConfigError naming `port` when it cannot be bound on `host` (taken, or not allowed)."""
    if port == 0:  # any free port: the system picks one
        return
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        # As asyncio and uvicorn bind: a port in TIME_WAIT counts as free, a listener does not.
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host.strip("[]"), port))
        except OSError as exc:
            raise ConfigError(
                f"port {port} on {host} is not free for {what} ({exc.strerror or exc}); "
                "pick another port",
                field=field,
            ) from None


def token_ok(expected: str, header_block: str, target: str) -> bool:
    """Does an HTTP request (its header block and request target) carry the token?"""
    given: list[str] = []
    query = parse_qs(urlsplit(target).query)
    given += query.get("token", [])
    for line in header_block.split("\r\n")[1:]:
        name, _, value = line.partition(":")
        name, value = name.strip().lower(), value.strip()
        if name == "cookie":
            cookie = SimpleCookie()
            with contextlib.suppress(Exception):
                cookie.load(value)
            if TOKEN_COOKIE in cookie:
                given.append(cookie[TOKEN_COOKIE].value)
        elif name == "authorization" and value.lower().startswith("bearer "):
            given.append(value[7:].strip())
    return any(hmac.compare_digest(g.encode(), expected.encode()) for g in given)


class TokenGate:
    """A TCP relay that admits a connection only if its first HTTP request carries the token."""

    def __init__(self, host: str, port: int, upstream_port: int, token: str) -> None:
        self.host, self.port, self.upstream_port, self.token = host, port, upstream_port, token
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.AbstractServer | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._main, daemon=True, name="viser-gate")
        self.refused = 0

    def start(self) -> None:
        self._thread.start()
        self._ready.wait(10)
        if self._server is None:
            raise ConfigError(
                f"cannot listen on {self.host}:{self.port} for the 3D scene (port in use?)",
                field="viser_port",
            )

    def _main(self) -> None:
        self._loop = asyncio.new_event_loop()
        try:
            self._server = self._loop.run_until_complete(
                asyncio.start_server(self._handle, self.host, self.port)
            )
            self.port = self._server.sockets[0].getsockname()[1]
        except OSError:
            self._server = None
        self._ready.set()
        if self._server is not None:
            self._loop.run_forever()

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), timeout=10)
        except (asyncio.IncompleteReadError, asyncio.LimitOverrunError, TimeoutError, OSError):
            writer.close()
            return
        text = head.decode("latin-1")
        request_line = text.split("\r\n", 1)[0].split(" ")
        target = request_line[1] if len(request_line) > 1 else "/"
        if not token_ok(self.token, text, target):
            self.refused += 1
            body = b"401 Unauthorized: the 3D scene needs the dashboard's token\n"
            writer.write(
                b"HTTP/1.1 401 Unauthorized\r\nContent-Type: text/plain\r\n"
                b"Content-Length: " + str(len(body)).encode() + b"\r\nConnection: close\r\n\r\n"
                + body
            )  # fmt: skip
            with contextlib.suppress(OSError):
                await writer.drain()
            writer.close()
            return
        try:
            up_reader, up_writer = await asyncio.open_connection("127.0.0.1", self.upstream_port)
        except OSError:
            writer.close()
            return
        up_writer.write(head)
        await asyncio.gather(_pipe(reader, up_writer), _pipe(up_reader, writer))

    def stop(self) -> None:
        if self._loop is None or self._server is None:
            return

        def _close() -> None:
            assert self._server is not None
            self._server.close()
            self._loop.stop()  # type: ignore[union-attr]

        self._loop.call_soon_threadsafe(_close)


async def _pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    try:
        while data := await reader.read(65536):
            writer.write(data)
            await writer.drain()
    except (OSError, asyncio.IncompleteReadError):
        pass
    finally:
        with contextlib.suppress(OSError, RuntimeError):
            writer.close()


def wxyz(quat_xyzw) -> tuple[float, float, float, float]:
    x, y, z, w = (float(c) for c in quat_xyzw)
    return (w, x, y, z)


# The page opens its viser client with `?websocket=ws://host:port/tab/<id>`: the socket's path
# is the only thing a cross-origin iframe can tell the server about the tab it belongs to.
TAB_PATH = re.compile(r"/tab/([A-Za-z0-9_-]{1,64})")
MAX_TABS = 64  # rows remembered for tabs whose viewer is not connected (yet, or any more)
MAX_LED_CACHES = 4  # recordings whose LED switch times are kept


@dataclass(frozen=True)
class Wanted:
    """What a viewer should show: a row of a recording."""

    recording_id: str
    recording_key: str
    rec: Recording
    row: int


@dataclass
class ClientView:
    """One connected viser client's own scene: the nodes it was sent and the row it shows."""

    client: Any  # viser.ClientHandle
    tab: str | None
    status: Any  # its one-line status (a GUI markdown handle)
    recording_key: str | None = None
    robot_nodes: dict[str, dict] = field(default_factory=dict)
    sight: Any = None
    shown: Wanted | None = None
    wanted: Wanted | None = None  # the latest request not applied yet
    busy: bool = False  # a thread is applying requests to it


class Scene:
    """The viser server and what each of its clients shows.

    Every browser tab gets its own viser client (one websocket), and every client its own scene
    nodes (viser's per-client `client.scene`): `show(..., tab=)` moves only that tab's client, so
    two tabs on two rows keep two scenes. `show` without a tab moves every client (the API's
    callers that name no tab). Requests for a client that is still busy with an earlier one are
    coalesced: the latest row wins and the ones in between are never sent.
    """

    def __init__(self, host: str, port: int, token: str | None) -> None:
        import viser

        self.token = token
        internal_port = 0 if token else port
        if token:
            check_port_free(host, port, "the 3D scene", "viser_port")
        else:
            check_port_free("127.0.0.1", port, "the 3D scene", "viser_port")
        self.server = viser.ViserServer(host="127.0.0.1", port=internal_port, verbose=False)
        if internal_port and self.server.get_port() != internal_port:
            # viser moves on to the next free port by itself (maybe the dashboard's own): taken
            # between the check and its start, the asked port is refused rather than changed.
            got = self.server.get_port()
            with contextlib.suppress(Exception):
                self.server.stop()
            raise ConfigError(
                f"port {internal_port} is not free for the 3D scene (viser took {got} instead); "
                "pick another port",
                field="viser_port",
            )
        self.server.gui.configure_theme(dark_mode=True, show_logo=False, show_share_button=False)
        self.gate: TokenGate | None = None
        if token:
            self.gate = TokenGate(host, port, self.server.get_port(), token)
            self.gate.start()
        self.port = self.gate.port if self.gate else self.server.get_port()
        self._lock = threading.Lock()
        self._views: dict[int, ClientView] = {}
        self._tabs: OrderedDict[str, Wanted] = OrderedDict()
        self._everyone: Wanted | None = None  # the last request that named no tab
        self._led_events: OrderedDict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = OrderedDict()
        self.recording: str | None = None  # the last row asked for, by any tab
        self.row: int | None = None
        self.server.on_client_connect(self._connected)
        self.server.on_client_disconnect(self._disconnected)

    def clients(self) -> int:
        return len(self.server.get_clients())

    # --- clients ---

    def _tab_of(self, client_id: int) -> str | None:
        """The tab id in a client's websocket path (None: opened without one)."""
        # viser keeps the socket private; its request path is websockets' public `request.path`.
        connections = getattr(self.server._websock_server, "_live_connections", {})
        request = getattr(connections.get(client_id), "request", None)
        match = TAB_PATH.fullmatch(str(getattr(request, "path", "")).partition("?")[0])
        return match.group(1) if match else None

    def _connected(self, client) -> None:
        tab = self._tab_of(client.client_id)
        client.scene.configure_default_lights(enabled=True, cast_shadow=False)
        # No image-based lighting: each frame of a software renderer costs less.
        client.scene.configure_environment_map(None)
        status = client.gui.add_markdown("waiting for the dashboard's timeline")
        view = ClientView(client=client, tab=tab, status=status)
        self._look(client, 4.0, 0.0, 0.0)
        with self._lock:
            self._views[client.client_id] = view
            wanted = self._tabs.get(tab) if tab is not None else None
            wanted = wanted or self._everyone
        if wanted is not None:
            self._request(view, wanted)

    def _disconnected(self, client) -> None:
        with self._lock:
            self._views.pop(client.client_id, None)

    def tab_state(self, tab: str) -> tuple[int | None, Wanted | None]:
        """(viser client id, the row shown or asked for) of a tab."""
        with self._lock:
            for client_id, view in self._views.items():
                if view.tab == tab:
                    return client_id, view.wanted or view.shown
            return None, self._tabs.get(tab)

    def shown_rows(self) -> dict[int, tuple[str | None, int | None]]:
        """Each connected client's (tab, row it shows): what each viewer's scene was sent."""
        with self._lock:
            return {
                client_id: (view.tab, None if view.shown is None else view.shown.row)
                for client_id, view in self._views.items()
            }

    # --- requests ---

    def show(
        self,
        recording_id: str,
        recording_key: str,
        rec: Recording,
        row: int,
        tab: str | None = None,
    ) -> list[int]:
        """Move the scene of `tab`'s client (every client when None) to a row; the ids of the
        clients moved (none: the tab's viewer has not connected yet and will start there)."""
        wanted = Wanted(recording_id, recording_key, rec, row)
        with self._lock:
            self.recording, self.row = recording_id, row
            if tab is None:
                self._everyone = wanted
                views = list(self._views.values())
            else:
                self._tabs[tab] = wanted
                self._tabs.move_to_end(tab)
                while len(self._tabs) > MAX_TABS:
                    self._tabs.popitem(last=False)
                views = [v for v in self._views.values() if v.tab == tab]
        for view in views:
            self._request(view, wanted)
        return [v.client.client_id for v in views]

    def _request(self, view: ClientView, wanted: Wanted) -> None:
        """Apply `wanted` to a view, or leave it for the thread already applying to it."""
        with self._lock:
            view.wanted = wanted
            if view.busy:
                return
            view.busy = True
        try:
            while True:
                with self._lock:
                    todo, view.wanted = view.wanted, None
                    if todo is None or view.client.client_id not in self._views:
                        return
                self._apply(view, todo)
        finally:
            with self._lock:
                view.busy = False

    def _apply(self, view: ClientView, wanted: Wanted) -> None:
        with view.client.atomic():  # one render for the whole move, not one per node
            if wanted.recording_key != view.recording_key:
                self._build(view, wanted.rec)
                view.recording_key = wanted.recording_key
            self._update(view, wanted)
        view.shown = wanted

    # --- building the static part ---

    def _build(self, view: ClientView, rec: Recording) -> None:
        client = view.client
        scene = client.scene
        scene.reset()
        scene.set_up_direction("+z")
        view.robot_nodes = {}
        (x0, y0, x1, y1), height = _room_bounds(rec)
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        scene.add_grid(
            "/room/floor", width=x1 - x0, height=y1 - y0, position=(cx, cy, 0.0),
            cell_size=0.5, section_size=1.0, plane_color=(60, 62, 70), plane_opacity=0.6,
            cell_color=(110, 110, 120), section_color=(150, 150, 160), shadow_opacity=0.0,
        )  # fmt: skip
        scene.add_box(
            "/room/walls", color=(160, 170, 190), dimensions=(x1 - x0, y1 - y0, height),
            wireframe=True, position=(cx, cy, height / 2), cast_shadow=False,
        )  # fmt: skip
        scene.add_frame("/room/origin", axes_length=0.3, axes_radius=0.01)
        for k, (rid, robot) in enumerate(sorted(rec.robots.items())):
            view.robot_nodes[rid] = _add_robot(scene, rec, rid, robot, k)
        view.sight = scene.add_line_segments(
            "/sight", points=np.zeros((1, 2, 3), np.float32), colors=(90, 220, 90),
            thickness=0.008, visible=False,
        )  # fmt: skip
        self._look(client, max(x1 - x0, y1 - y0), cx, cy)

    @staticmethod
    def _look(client, size: float, cx: float, cy: float) -> None:
        """Point a viewer's camera at the room from a high corner."""
        client.camera.position = (cx - 0.3 * size, cy - 0.8 * size, 0.75 * size)
        client.camera.look_at = (cx, cy, 0.0)

    # --- per row ---

    def _leds_of(self, wanted: Wanted, rid: str, t_ns: int) -> np.ndarray | None:
        with self._lock:
            events = self._led_events.setdefault(wanted.recording_key, {})
            self._led_events.move_to_end(wanted.recording_key)
            while len(self._led_events) > MAX_LED_CACHES:
                self._led_events.popitem(last=False)
        if rid not in events:
            events[rid] = wanted.rec.led_events(rid)
        t, states = events[rid]
        k = int(np.searchsorted(t, t_ns, side="right")) - 1
        return None if k < 0 else states[k]

    def _update(self, view: ClientView, wanted: Wanted) -> None:
        rec, row = wanted.rec, wanted.row
        index = rec.index
        r = index.iloc[row]
        camera, t_ns = str(r["camera"]), int(r["t_ns"])
        same_frame = index[index["frame"] == r["frame"]]
        poses: dict[str, tuple[np.ndarray, np.ndarray]] = {
            camera: (_vec(r, "cam", ("x", "y", "z")), _vec(r, "cam", ("qx", "qy", "qz", "qw")))
        }
        for _, other in same_frame.iterrows():
            poses[str(other["peer"])] = (
                _vec(other, "peer", ("x", "y", "z")),
                _vec(other, "peer", ("qx", "qy", "qz", "qw")),
            )
        for rid, nodes in view.robot_nodes.items():
            pose = poses.get(rid)
            nodes["frame"].visible = pose is not None
            if pose is not None:
                nodes["frame"].position = tuple(pose[0])
                nodes["frame"].wxyz = wxyz(pose[1])
            states = self._leds_of(wanted, rid, t_ns)
            for k, sphere in enumerate(nodes["leds"].values()):
                on = states is not None and k < len(states) and bool(states[k])
                sphere.color = LED_ON if on else LED_OFF
            frustum = nodes["frustum"]
            if frustum is not None:
                frustum.visible = rid == camera
                if rid == camera:
                    frustum.image = _thumbnail(rec, row)
        t_s = (t_ns - int(index["t_ns"].iloc[0])) / 1e9
        seen = "peer in view" if bool(r["visible"]) else "peer not in view"
        view.status.content = (
            f"**{rec.path.name}** · row {row} · {t_s:.2f} s · {camera} → {r['peer']} · {seen}"
        )
        colour = (90, 220, 90) if bool(r["visible"]) else (200, 80, 80)
        view.sight.points = _sight(rec, r, poses)
        view.sight.colors = np.tile(np.array(colour, np.uint8), (1, 2, 1))
        view.sight.visible = str(r["peer"]) in poses

    def close(self) -> None:
        if self.gate is not None:
            self.gate.stop()
        with contextlib.suppress(Exception):
            self.server.stop()


def _add_robot(scene, rec: Recording, rid: str, robot, k: int) -> dict:
    """A robot's nodes (body, heading stripe, LEDs, label, camera frustum) in one client's scene."""
    colour = ROBOT_COLOURS[k % len(ROBOT_COLOURS)]
    base = f"/robots/{rid}"
    frame = scene.add_frame(base, show_axes=False)
    xs = [abs(led.position[0]) for led in robot.leds] or [0.16]
    ys = [abs(led.position[1]) for led in robot.leds] or [0.12]
    zs = [led.position[2] for led in robot.leds] or [0.2]
    length, width = 2 * max(xs), max(2 * max(ys) + 0.08, 0.22)
    top = max(zs)
    scene.add_box(
        f"{base}/chassis", color=colour, dimensions=(length, width, top * 0.55),
        position=(0, 0, top * 0.3), cast_shadow=False, receive_shadow=False,
    )  # fmt: skip
    scene.add_box(
        f"{base}/turret", color=tuple(int(c * 0.75) for c in colour),
        dimensions=(length * 0.45, max(2 * max(ys), 0.1), top * 0.3),
        position=(0, 0, top * 0.75), cast_shadow=False, receive_shadow=False,
    )  # fmt: skip
    scene.add_box(  # a stripe at the front, to read the heading
        f"{base}/front", color=(240, 240, 240), dimensions=(0.02, width * 0.6, 0.02),
        position=(length / 2, 0, top * 0.58), cast_shadow=False, receive_shadow=False,
    )  # fmt: skip
    leds = {
        led.name: scene.add_icosphere(
            f"{base}/led_{led.name}",
            radius=0.022,
            color=LED_OFF,
            position=tuple(led.position),
            subdivisions=2,
            cast_shadow=False,
            receive_shadow=False,
        )  # fmt: skip
        for led in robot.leds
    }
    scene.add_label(f"{base}/label", rid, position=(0, 0, top + 0.15))
    frustum = None
    if robot.camera_mount is not None and rid in rec.cameras:
        cam = rec.cameras[rid]
        fov = 2 * math.atan2(cam.height / 2, cam.fy)
        frustum = scene.add_camera_frustum(
            f"{base}/camera", fov=fov, aspect=cam.width / cam.height, scale=0.35,
            color=(230, 230, 80), position=tuple(robot.camera_mount.translation),
            wxyz=wxyz(robot.camera_mount.rotation_xyzw), thickness=0.006, format="jpeg",
            jpeg_quality=80, visible=False,
        )  # fmt: skip
    return {"frame": frame, "leds": leds, "frustum": frustum}


def _thumbnail(rec: Recording, row: int, width: int = 320) -> np.ndarray:
    """The frame shown on the frustum, small (a hint, sent with every row): decoded by libjpeg at
    a quarter or half of its size when that is still wider than `width`, at a fraction of the
    cost; RGB."""
    data = np.frombuffer(rec.jpeg(row), np.uint8)
    full_width = rec.cameras[str(rec.index["camera"].iloc[row])].width
    reduced = (
        cv2.IMREAD_REDUCED_COLOR_4 if full_width >= 4 * width
        else cv2.IMREAD_REDUCED_COLOR_2 if full_width >= 2 * width else cv2.IMREAD_COLOR
    )  # fmt: skip
    bgr = cv2.imdecode(data, reduced)
    image = rec.image(row) if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    width = min(width, image.shape[1])
    return cv2.resize(image, (width, round(image.shape[0] * width / image.shape[1])))


def _sight(rec: Recording, r, poses) -> np.ndarray:
    """Segment from the camera's optical centre to the peer's reference point."""
    camera, peer = str(r["camera"]), str(r["peer"])
    cam_robot, peer_robot = rec.robots[camera], rec.robots.get(peer)
    T_cam = geometry.pose_matrix(*poses[camera])
    if cam_robot.camera_mount is not None:
        T_cam = geometry.camera_poses(T_cam, cam_robot.camera_mount)
    start = T_cam[0, :3, 3]
    if peer_robot is None or peer not in poses:
        return np.stack([start, start])[None].astype(np.float32)
    T_peer = geometry.pose_matrix(*poses[peer])
    end = geometry.transform_points(T_peer, np.asarray([peer_robot.reference_point]))[0]
    return np.stack([start, end])[None].astype(np.float32)


def _vec(r, prefix: str, fields: tuple[str, ...]) -> np.ndarray:
    return np.array([float(r[f"{prefix}_{f}"]) for f in fields])


def _room_bounds(rec: Recording) -> tuple[tuple[float, float, float, float], float]:
    """(x0, y0, x1, y1) of the floor and the wall height: the synthetic room, else the mocap span."""
    config = rec.metadata.get("synth_config")
    if config:
        with contextlib.suppress(ValueError, TypeError, KeyError):
            size = float(json.loads(config)["room_size_m"])
            return (-size / 2, -size / 2, size / 2, size / 2), 2.5
    index = rec.index
    xs = np.concatenate([index["cam_x"].to_numpy(), index["peer_x"].to_numpy()])
    ys = np.concatenate([index["cam_y"].to_numpy(), index["peer_y"].to_numpy()])
    xs, ys = xs[np.isfinite(xs)], ys[np.isfinite(ys)]
    if not len(xs):
        return (-2.0, -2.0, 2.0, 2.0), 2.0
    margin = 0.5
    return (xs.min() - margin, ys.min() - margin, xs.max() + margin, ys.max() + margin), 2.0


__all__ = ["Scene", "TokenGate", "token_ok"]
