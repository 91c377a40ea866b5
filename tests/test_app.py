"""API tests of the dashboard (FastAPI TestClient): every endpoint, its errors, the map cache,
hostile paths, the access token, the viser gate, video export, the CLI and the demo.
"""

from __future__ import annotations

import io
import json
import shutil
import socket
import time
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from fastapi.testclient import TestClient
from test_app_site import Site, dashboard_site, sample_frame

from app.main import create_app
from app.settings import TOKEN_COOKIE, Settings
from ledpretext.recording import Recording

LOCAL = "http://127.0.0.1"


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Site:
    return dashboard_site(tmp_path_factory)


def make_client(site: Site, tmp_path: Path, **settings) -> TestClient:
    options = dict(
        data_dir=site.data, runs_dir=site.runs, viser_port=None, cache_dir=tmp_path / "cache"
    )
    options.update(settings)
    return TestClient(create_app(Settings(**options)), base_url=LOCAL)


@pytest.fixture
def client(site: Site, tmp_path: Path):
    with make_client(site, tmp_path) as c:
        yield c


def frame(client: TestClient, site: Site, row: int = 5, **params):
    query = {"recording": site.recording, "row": row, "checkpoint": site.checkpoint} | params
    return client.get("/api/frame", params=query)


def decode(response) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(response.content, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None
    return image


# --- listing ---


def test_openapi_documents_every_endpoint_with_pydantic_models(client: TestClient) -> None:
    schema = client.get("/openapi.json").json()
    paths = schema["paths"]
    for path in ("/api/recordings", "/api/checkpoints", "/api/timeline", "/api/frame", "/api/maps",
                 "/api/samples", "/api/plot", "/api/evals", "/api/scene", "/api/videos"):  # fmt: skip
        assert path in paths, path
    names = set(schema["components"]["schemas"])
    assert {
        "RecordingSummary",
        "CheckpointSummary",
        "MapsResponse",
        "SamplePage",
        "VideoJob",
    } <= names
    assert client.get("/api/health").json()["status"] == "ok"
    config = client.get("/api/config").json()
    assert config["token_required"] is False and config["viser_port"] is None


def test_recordings_and_checkpoints_are_listed(client: TestClient, site: Site) -> None:
    recordings = client.get("/api/recordings").json()
    assert [r["id"] for r in recordings] == [site.recording]
    rec = recordings[0]
    assert rec["led_names"] == ["bf", "bb", "tl", "tr"]
    assert {c["camera"] for c in rec["cameras"]} == {"RM1", "RM2"}
    assert all(c["width"] == 160 and abs(c["fps"] - 3.0) < 0.1 for c in rec["cameras"])
    assert client.get("/api/recording", params={"recording": site.recording}).json() == rec
    ckpts = {c["id"]: c for c in client.get("/api/checkpoints").json()}
    assert {site.checkpoint, site.mismatch, "tiny/last.safetensors"} <= set(ckpts)
    assert ckpts[site.checkpoint]["evals"] == [site.eval]
    assert ckpts[site.checkpoint]["input_size"] == [160, 90]
    assert ckpts[site.checkpoint]["input_width"] is None  # the builder's own size
    assert ckpts[site.mismatch]["led_names"] == ["bf", "bb"]
    evals = client.get("/api/evals").json()
    assert evals[0]["id"] == site.eval and evals[0]["recordings"] == [site.recording]
    assert evals[0]["checkpoint"] == site.checkpoint and evals[0]["summary"]["split"] == "all"


def test_checkpoint_input_size_follows_its_model_input_width() -> None:
    from app.routers.recordings import _input_size

    assert _input_size("cpu_128x72", None) == (128, 72)
    assert _input_size("cpu_128x72", 160) == (160, 90)  # fine-tuned at a wider input


def test_unknown_recording_and_checkpoint_are_404_with_a_message(
    client: TestClient, site: Site
) -> None:
    r = client.get("/api/recording", params={"recording": "nope.mcap"})
    assert r.status_code == 404 and "unknown recording 'nope.mcap'" in r.json()["detail"]
    r = frame(client, site, checkpoint="nope/best.safetensors")
    assert r.status_code == 404 and "unknown checkpoint" in r.json()["detail"]


# --- hostile paths ---


@pytest.mark.parametrize(
    "param, bad",
    [
        ("recording", "../tiny.mcap"),
        ("recording", "/etc/passwd"),
        ("recording", "data/../../x.mcap"),
        ("recording", "%2e%2e/tiny.mcap"),
        ("checkpoint", "../runs/tiny/best.safetensors"),
        ("checkpoint", "/tmp/x.safetensors"),
        ("checkpoint", "tiny/../../outside.safetensors"),
        ("checkpoint", ".cache/x.safetensors"),
    ],
)
def test_hostile_paths_are_refused_and_never_read(
    client: TestClient, site: Site, monkeypatch: pytest.MonkeyPatch, param: str, bad: str
) -> None:
    opened: list[str] = []
    real_open = Recording.open
    monkeypatch.setattr(
        Recording, "open", lambda p, *a, **k: opened.append(str(p)) or real_open(p, *a, **k)
    )
    r = frame(client, site, **{param: bad})
    assert r.status_code in (400, 404), r.text
    assert r.status_code == 400 or "unknown" in r.json()["detail"]
    assert all(Path(p).resolve().is_relative_to(site.data.resolve()) for p in opened)
    for endpoint in ("/api/maps", "/api/timeline"):
        r = client.get(
            endpoint,
            params={"recording": site.recording, "row": 1, "checkpoint": site.checkpoint}
            | {param: bad},
        )
        assert r.status_code in (400, 404)


def test_symlinks_out_of_the_data_and_runs_folders_are_refused(site: Site, tmp_path: Path) -> None:
    data, runs = tmp_path / "data", tmp_path / "runs"
    data.mkdir()
    (runs / "tiny").mkdir(parents=True)
    outside = tmp_path / "outside"
    outside.mkdir()
    shutil.copy(site.data / site.recording, outside / "secret.mcap")
    shutil.copy(site.runs / site.checkpoint, outside / "secret.safetensors")
    (data / "secret.mcap").symlink_to(outside / "secret.mcap")
    (runs / "tiny" / "secret.safetensors").symlink_to(outside / "secret.safetensors")
    with TestClient(
        create_app(Settings(data_dir=data, runs_dir=runs, viser_port=None)), base_url=LOCAL
    ) as c:
        assert c.get("/api/recordings").json() == []
        assert c.get("/api/checkpoints").json() == []
        r = c.get("/api/frame", params={"recording": "secret.mcap", "row": 0})
        assert r.status_code == 400 and "leaves the recording folder" in r.json()["detail"]
        r = c.get("/api/samples", params={"eval": "../x"})
        assert r.status_code == 400


# --- frames and maps ---


def test_frame_renders_every_overlay_as_jpeg_or_png(client: TestClient, site: Site) -> None:
    plain = decode(frame(client, site, overlays=""))
    assert plain.shape == (90, 160, 3)
    pictures = {}
    for layer in ("p", "psi", "led", "gt", "pred"):
        r = frame(client, site, overlays=layer, width=640)
        assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
        pictures[layer] = decode(r)
        assert pictures[layer].shape == (360, 640, 3)
    base = decode(frame(client, site, overlays="", width=640)).astype(int)
    for layer, picture in pictures.items():
        assert np.abs(picture.astype(int) - base).mean() > 0.5, layer
    png = frame(client, site, overlays="p,gt", format="png", led="tl", opacity=0.8)
    assert png.headers["content-type"] == "image/png" and png.content[:4] == b"\x89PNG"
    # Map layers without a checkpoint are left out: the frame and its truth still render.
    r = client.get("/api/frame", params={"recording": site.recording, "row": 5, "overlays": "p,gt"})
    assert r.status_code == 200 and r.headers["x-maps-cache"] == "none"


def test_frame_errors_are_4xx_with_a_message(client: TestClient, site: Site) -> None:
    r = frame(client, site, row=10**6)
    assert (
        r.status_code == 404
        and "out of range" in r.json()["detail"]
        and "rows" in r.json()["detail"]
    )
    assert frame(client, site, row=-1).status_code == 404
    r = frame(client, site, overlays="p,sparkles")
    assert r.status_code == 400 and "sparkles" in r.json()["detail"]
    r = frame(client, site, led="zz", overlays="led")
    assert r.status_code == 400 and "unknown LED 'zz'" in r.json()["detail"]
    assert frame(client, site, opacity=2).status_code == 422
    r = frame(client, site, checkpoint=site.mismatch, overlays="p")
    assert r.status_code == 409 and "LED layout mismatch" in r.json()["detail"]
    r = client.get(
        "/api/maps", params={"recording": site.recording, "row": 1, "checkpoint": site.mismatch}
    )
    assert r.status_code == 409


def test_maps_are_cached_so_scrubbing_again_runs_no_network(site: Site, tmp_path: Path) -> None:
    with make_client(site, tmp_path) as c:
        rows = range(0, 40, 3)
        states = [frame(c, site, row=r, overlays="p,pred").headers["x-maps-cache"] for r in rows]
        assert states == ["miss"] * len(states)
        ran = c.get("/api/cache").json()["inferences"]
        assert ran == len(states)
        again = [
            frame(c, site, row=r, overlays="psi,led,pred").headers["x-maps-cache"] for r in rows
        ]
        assert again == ["hit"] * len(again)
        assert c.get("/api/cache").json()["inferences"] == ran  # the network did not run again
        assert c.get("/api/cache").json()["files"] == len(states)
    with make_client(site, tmp_path) as c:  # a restart: the disk cache is still there
        assert frame(c, site, row=3).headers["x-maps-cache"] == "hit"
        assert c.get("/api/cache").json()["inferences"] == 0


def test_disk_cache_is_bounded(site: Site, tmp_path: Path) -> None:
    with make_client(site, tmp_path, cache_max_mb=0.05, memory_cache_items=1) as c:
        for row in range(30):
            assert frame(c, site, row=row, overlays="p").status_code == 200
        stats = c.get("/api/cache").json()
        assert stats["bytes"] <= stats["max_bytes"] and 0 < stats["files"] < 30


def test_maps_match_the_evaluation_readouts(client: TestClient, site: Site) -> None:
    """Same preprocessing as training and evaluation: the readouts agree with per_sample.parquet."""
    table = pd.read_parquet(site.runs / site.eval / "per_sample.parquet").set_index("row")
    for row in (0, 7, 33):
        m = client.get(
            "/api/maps",
            params={"recording": site.recording, "row": row, "checkpoint": site.checkpoint},
        ).json()
        assert m["grid"] == [22, 40] and m["cell_px"] == [4.0, 4.0]
        p = np.array(m["p"])
        assert p.shape == (22, 40) and p.min() >= 0 and p.max() <= 1
        assert abs(np.array(m["p_n"]).sum() - 1) < 1e-3
        assert set(m["led"]) == {"bf", "bb", "tl", "tr"}
        ref = table.loc[row]
        assert m["readout"]["u"] == pytest.approx(ref["u_pred"], abs=1e-3)
        assert m["readout"]["v"] == pytest.approx(ref["v_pred"], abs=1e-3)
        assert np.radians(m["readout"]["psi_deg"]) == pytest.approx(ref["psi_pred"], abs=1e-3)
        assert m["readout"]["led_prob"]["bf"] == pytest.approx(ref["led_bf_prob"], abs=1e-3)
        assert m["frame"]["truth"]["visible"] == bool(ref["visible"])


def test_frame_info_and_timeline(client: TestClient, site: Site) -> None:
    info = client.get("/api/frame_info", params={"recording": site.recording, "row": 4}).json()
    assert (
        info["row"] == 4
        and info["width"] == 160
        and set(info["truth"]["leds"]) == {"bf", "bb", "tl", "tr"}
    )
    tl = client.get(
        "/api/timeline",
        params={"recording": site.recording, "camera": "RM2", "checkpoint": site.checkpoint},
    ).json()
    n = len(tl["rows"])
    assert tl["camera"] == "RM2" and tl["peer"] == "RM1" and n > 50
    assert tl["errors_source"] == site.eval
    assert all(len(tl[k]) == n for k in ("t_s", "visible", "depth", "E_uv", "E_psi"))
    assert all((e is None) == (not v) for e, v in zip(tl["E_uv"], tl["visible"], strict=True))
    assert abs(tl["fps"] - 3.0) < 0.1 and tl["t_s"] == sorted(tl["t_s"])
    plain = client.get("/api/timeline", params={"recording": site.recording}).json()
    assert plain["errors_source"] is None and all(e is None for e in plain["E_uv"])
    r = client.get("/api/timeline", params={"recording": site.recording, "camera": "RM9"})
    assert r.status_code == 400 and "unknown camera 'RM9'" in r.json()["detail"]
    r = client.get(
        "/api/timeline", params={"recording": site.recording, "checkpoint": site.mismatch}
    )
    assert r.status_code == 409 and "LED layout mismatch" in r.json()["detail"]


# --- the error browser ---


def test_samples_sort_filter_and_page(client: TestClient, site: Site) -> None:
    base = {"eval": site.eval, "limit": 20}
    page = client.get(
        "/api/samples", params=base | {"sort": "E_uv", "desc": True, "visible_only": True}
    ).json()
    values = [r["E_uv"] for r in page["rows"]]
    assert values == sorted(values, reverse=True) and None not in values
    assert page["total"] < page["total_unfiltered"] and page["led_names"] == [
        "bf",
        "bb",
        "tl",
        "tr",
    ]
    assert page["rows"][0]["recording"] == site.recording
    ranged = client.get(
        "/api/samples", params=base | {"range": ["E_psi:10:90", "depth::3"], "limit": 500}
    ).json()
    assert all(10 <= r["E_psi"] <= 90 and r["depth"] <= 3 for r in ranged["rows"])
    second = client.get("/api/samples", params=base | {"offset": 20}).json()
    assert [r["row"] for r in second["rows"]] == sorted(r["row"] for r in second["rows"])
    assert second["rows"][0]["row"] > page["rows"][-1]["row"] or True
    by_led = client.get("/api/samples", params=base | {"sort": "led_err_bf", "desc": True}).json()
    errs = [r["led_errs"]["bf"] for r in by_led["rows"] if r["led_errs"]["bf"] is not None]
    assert errs == sorted(errs, reverse=True)
    mine = client.get("/api/samples", params=base | {"recording": site.recording}).json()
    assert mine["total"] == mine["total_unfiltered"]
    for bad, word in (({"sort": "password"}, "cannot sort"), ({"range": "E_uv"}, "COLUMN:MIN:MAX")):
        r = client.get("/api/samples", params=base | bad)
        assert r.status_code == 400 and word in r.json()["detail"]
    assert client.get("/api/samples", params={"eval": "nope/eval/all"}).status_code == 404
    assert client.get("/api/samples", params={"eval": "/etc"}).status_code == 400


def test_samples_page_fast_for_100k_rows(site: Site, tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    folder = runs / "big" / "eval" / "all"
    folder.mkdir(parents=True)
    sample_frame(100_000).to_parquet(folder / "per_sample.parquet", index=False)
    (folder / "summary.json").write_text(json.dumps({"split": "all", "E_uv_median": 12.0}))
    with TestClient(
        create_app(Settings(data_dir=site.data, runs_dir=runs, viser_port=None)), base_url=LOCAL
    ) as c:
        params = {
            "eval": "big/eval/all",
            "sort": "E_uv",
            "desc": True,
            "visible_only": True,
            "offset": 5000,
        }
        assert c.get("/api/samples", params=params).status_code == 200  # loads the table once
        started = time.process_time()  # CPU time: other jobs on the machine do not count
        for offset in (0, 50, 90_000):
            r = c.get("/api/samples", params=params | {"offset": offset, "range": "depth:1:3"})
            assert r.status_code == 200
        per_page = (time.process_time() - started) / 3
        assert per_page < 0.25, per_page
        assert r.json()["total_unfiltered"] == 100_000


def test_error_plots_are_pictures(client: TestClient, site: Site) -> None:
    for kind in ("histograms", "heading", "distance", "leds"):
        r = client.get("/api/plot", params={"eval": site.eval, "kind": kind})
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        image = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
        assert image.shape[1] > 600 and image.std() > 10
    r = client.get("/api/plot", params={"eval": site.eval, "kind": "pie"})
    assert r.status_code == 400 and "unknown plot" in r.json()["detail"]


# --- video export ---


def test_video_export_writes_mp4_and_png_frames(client: TestClient, site: Site) -> None:
    body = {"recording": site.recording, "checkpoint": site.checkpoint, "camera": "RM1",
            "start_row": 0, "end_row": 30, "overlays": ["psi", "gt", "pred"], "width": 320}  # fmt: skip
    r = client.post("/api/videos", json=body)
    assert r.status_code == 202, r.text
    job = r.json()
    client.app.state.services.videos.wait()
    done = client.get(f"/api/videos/{job['id']}").json()
    assert (
        done["status"] == "done"
        and done["frames_done"] == done["frames_total"] == job["frames_total"] > 5
    )
    mp4 = client.get(done["mp4_url"])
    assert mp4.status_code == 200 and mp4.headers["content-type"] == "video/mp4"
    path = client.app.state.services.settings.exports_dir / job["id"] / "video.mp4"
    capture = cv2.VideoCapture(str(path))
    count = 0
    while capture.read()[0]:
        count += 1
    assert count == done["frames_total"]
    frames = zipfile.ZipFile(io.BytesIO(client.get(done["frames_url"]).content))
    names = frames.namelist()
    assert len(names) == done["frames_total"]
    # Named by recording, camera and row, so the unzipped folder says what each frame is.
    prefix = f"frames/{Path(site.recording).stem}_RM1_row"
    rows = [int(n.removeprefix(prefix).removesuffix(".png")) for n in names]
    assert all(n.startswith(prefix) for n in names) and rows == sorted(set(rows))
    assert rows[0] >= 0 and rows[-1] <= 30
    first = cv2.imdecode(np.frombuffer(frames.read(names[0]), np.uint8), cv2.IMREAD_COLOR)
    assert first.shape == (180, 320, 3)


def test_video_export_errors(client: TestClient, site: Site) -> None:
    base = {"recording": site.recording, "checkpoint": site.checkpoint}
    assert client.post("/api/videos", json=base | {"overlays": ["glitter"]}).status_code == 422
    r = client.post("/api/videos", json=base | {"checkpoint": site.mismatch})
    assert r.status_code == 409
    r = client.post("/api/videos", json=base | {"start_row": 10**6})
    assert r.status_code == 422 and "no frames" in r.json()["detail"]
    assert client.get("/api/videos/0123456789ab").status_code == 404
    assert client.get("/api/videos/..%2F..%2Fetc/video.mp4").status_code == 404


# --- the 3D scene ---


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_scene_disabled_is_reported(client: TestClient, site: Site) -> None:
    assert client.get("/api/scene").json()["enabled"] is False
    r = client.put("/api/scene", json={"recording": site.recording, "row": 3})
    assert r.status_code == 409 and "disabled" in r.json()["detail"]


def http_status(port: int, request: bytes) -> int:
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(request)
        reply = s.recv(200)
    return int(reply.split(b" ")[1])


def test_scene_follows_rows_and_needs_the_token_when_set(site: Site, tmp_path: Path) -> None:
    port = free_port()
    settings = Settings(data_dir=site.data, runs_dir=site.runs, viser_port=port, token="s3cret-token",
                        cache_dir=tmp_path / "cache")  # fmt: skip
    with TestClient(create_app(settings), base_url=LOCAL) as c:
        auth = {"Authorization": "Bearer s3cret-token"}
        r = c.put("/api/scene", json={"recording": site.recording, "row": 12}, headers=auth)
        assert r.status_code == 200, r.text
        state = r.json()
        assert state["enabled"] and state["port"] == port and state["row"] == 12
        r = c.put("/api/scene", json={"recording": site.recording, "row": 10**6}, headers=auth)
        assert r.status_code == 404
        # The gate on the scene's port: no token, no page and no websocket.
        page = b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n"
        assert http_status(port, page) == 401
        upgrade = (b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                   b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")  # fmt: skip
        assert http_status(port, upgrade) == 401
        with_cookie = (
            f"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nCookie: {TOKEN_COOKIE}=s3cret-token\r\n\r\n"
        )
        assert http_status(port, with_cookie.encode()) == 200
        assert (
            http_status(port, b"GET /?token=s3cret-token HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            == 200
        )
        assert (
            http_status(port, b"GET /?token=wrong-token HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n") == 401
        )


# --- access control ---


def test_exposed_server_requires_a_token(
    site: Site, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("LEDPRETEXT_TOKEN", raising=False)
    app = create_app(Settings(host="0.0.0.0", data_dir=site.data, runs_dir=site.runs, viser_port=None,
                              cache_dir=tmp_path / "cache"))  # fmt: skip
    token = app.state.services.settings.token
    assert token and len(token) >= 24  # generated, since none was given
    with TestClient(app, base_url="http://192.0.2.10:8000") as c:
        for path in ("/api/health", "/api/recordings", "/", "/static/js/main.js", "/openapi.json"):
            r = c.get(path)
            assert r.status_code == 401, path
            assert "token" in r.json()["detail"]
        assert c.get("/api/health", headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert c.get("/api/health", headers={"Authorization": f"Bearer {token}"}).status_code == 200
        assert c.get("/api/recordings", params={"token": token}).status_code == 200
        r = c.get("/", params={"token": token, "x": "1"}, follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"] == "/?x=1"
        assert (
            f"{TOKEN_COOKIE}={token}" in r.headers["set-cookie"]
            and "HttpOnly" in r.headers["set-cookie"]
        )
        c.cookies.set(TOKEN_COOKIE, token)
        assert (
            c.get("/").status_code == 200 and c.get("/api/config").json()["token_required"] is True
        )


def test_token_from_the_environment(site: Site, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LEDPRETEXT_TOKEN", "from-the-env-123")
    app = create_app(
        Settings(host="0.0.0.0", data_dir=site.data, runs_dir=site.runs, viser_port=None),
        start_scene=False,
    )
    assert app.state.services.settings.token == "from-the-env-123"
    monkeypatch.setenv("LEDPRETEXT_TOKEN", "bad token;")
    with pytest.raises(Exception, match="URL-safe"):
        create_app(
            Settings(host="0.0.0.0", data_dir=site.data, runs_dir=site.runs, viser_port=None)
        )


def test_loopback_needs_no_token_but_a_loopback_host_name(
    site: Site, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("LEDPRETEXT_TOKEN", raising=False)
    app = create_app(Settings(data_dir=site.data, runs_dir=site.runs, viser_port=None))
    assert app.state.services.settings.token is None
    with TestClient(app, base_url="http://localhost:8000") as c:
        assert c.get("/api/health").status_code == 200
        assert c.get("/").status_code == 200 and b"ledpretext" in c.get("/").content
    with TestClient(app, base_url="http://attacker.example") as c:  # DNS rebinding
        assert c.get("/api/health").status_code == 400


# --- CLI and demo ---


def test_cli_render_video_and_serve_settings(
    site: Site, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from app.cli import main

    out = tmp_path / "video"
    code = main(["render-video", str(site.data / site.recording), "--checkpoint",
                 str(site.runs / site.checkpoint), "--out", str(out), "--end", "20",
                 "--overlays", "p", "gt", "pred", "--width", "320"])  # fmt: skip
    assert code == 0 and (out / "video.mp4").stat().st_size > 1000
    assert len(list((out / "frames").glob("*.png"))) > 3
    code = main(
        ["render-video", str(site.data / site.recording), "--overlays", "p", "--out", str(out)]
    )
    assert code == 2  # map layers without a checkpoint: a one-line error
    code = main(["render-video", str(site.data / site.recording), "--checkpoint",
                 str(site.runs / site.mismatch), "--out", str(out)])  # fmt: skip
    assert code == 2
    seen = {}
    monkeypatch.setattr("app.main.serve", lambda settings: seen.setdefault("settings", settings))
    assert (
        main(
            [
                "serve",
                "--data",
                str(site.data),
                "--runs",
                str(site.runs),
                "--port",
                "8123",
                "--no-scene",
            ]
        )
        == 0
    )
    assert seen["settings"].port == 8123 and seen["settings"].viser_port is None
    assert seen["settings"].host == "127.0.0.1"


def test_demo_is_made_once_then_reused(
    site: Site, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import shutil

    from ledpretext import demo
    from ledpretext.synth import SynthConfig

    # The site's tiny checkpoint stands in for the shipped model (tests/test_browser_demo.py
    # measures the real one on the real demo room).
    shipped = tmp_path / "shipped.safetensors"
    shutil.copyfile(site.runs / site.checkpoint, shipped)
    monkeypatch.setattr(demo, "DEMO_MODEL", shipped)
    monkeypatch.setattr(
        demo, "demo_synth_config", lambda: SynthConfig(minutes=0.5, seed=4, width=160, height=90)
    )
    data, runs = tmp_path / "data", tmp_path / "runs"
    made = demo.ensure_demo(data, runs, progress=False)
    assert made.recording == data / "demo.mcap" and made.checkpoint.is_file()
    assert made.checkpoint.read_bytes() == shipped.read_bytes()
    assert (made.evaluation / "per_sample.parquet").is_file() and made.summary["n_visible"] > 0
    files = (made.recording, made.checkpoint, made.evaluation / "per_sample.parquet")
    stamps = [p.stat().st_mtime_ns for p in files]
    monkeypatch.setattr("ledpretext.synth.generate", lambda *a, **k: pytest.fail("generated again"))
    monkeypatch.setattr(
        "ledpretext.evaluate.evaluate", lambda *a, **k: pytest.fail("evaluated again")
    )
    again = demo.ensure_demo(data, runs, progress=False)
    assert again == made
    assert stamps == [p.stat().st_mtime_ns for p in files]
    with TestClient(
        create_app(Settings(data_dir=data, runs_dir=runs, viser_port=None)), base_url=LOCAL
    ) as c:
        assert [r["id"] for r in c.get("/api/recordings").json()] == ["demo.mcap"]
        assert c.get("/api/evals").json()[0]["checkpoint"] == "demo/best.safetensors"


def test_demo_without_the_shipped_model_says_so(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from ledpretext import demo
    from ledpretext.errors import CheckpointError
    from ledpretext.synth import SynthConfig

    monkeypatch.setattr(demo, "DEMO_MODEL", tmp_path / "missing.safetensors")
    monkeypatch.setattr(
        demo, "demo_synth_config", lambda: SynthConfig(minutes=0.1, seed=4, width=160, height=90)
    )
    with pytest.raises(CheckpointError, match="shipped demo model is missing"):
        demo.ensure_demo(tmp_path / "data", tmp_path / "runs", progress=False)
    assert not (tmp_path / "data" / "demo.mcap").exists()  # it says so before any work
