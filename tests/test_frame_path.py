"""The dashboard's frame path: colour tables, the one-pass map blend, the reduced JPEG decode,
deferred map cache writes and the stage times the frame response reports.

The fast paths must draw what the plain OpenCV calls drew; none of these tests time anything.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from test_app_site import Site, dashboard_site, fake_maps

from app.main import create_app
from app.services.cache import MapCache
from app.services.frames import Stages, decode_view_frame
from app.services.overlay import (
    ViewOptions,
    _blend_cells,
    _hue_cells,
    colour_cells,
    draw_view,
    nearest_resize,
    render_view,
)
from app.settings import Settings

NAMES = ("bf", "bb", "tl", "tr")


# --- colour tables ---


@pytest.mark.parametrize("cmap", [cv2.COLORMAP_INFERNO, cv2.COLORMAP_VIRIDIS])
def test_colour_table_gives_apply_color_maps_colours_exactly(cmap: int) -> None:
    rng = np.random.default_rng(0)
    values = rng.uniform(-0.2, 1.2, (23, 41)).astype(np.float32)  # out of range too: clipped
    u8 = np.clip(values * 255.0 + 0.5, 0, 255).astype(np.uint8)
    assert np.array_equal(colour_cells(values, cmap), cv2.applyColorMap(u8, cmap))


def test_hue_table_gives_the_hsv_conversions_colours() -> None:
    psi = np.concatenate(
        [np.linspace(-4 * np.pi, 4 * np.pi, 2001), [-1e-20, 0.0, np.pi, -np.pi]]
    ).reshape(1, -1)
    hue = ((np.degrees(psi) % 360.0) / 2.0).astype(np.uint8)  # -1e-20 lands on 180
    hsv = np.stack([hue, np.full_like(hue, 255), np.full_like(hue, 255)], axis=-1)
    one_by_one = np.stack([cv2.cvtColor(px[None, None], cv2.COLOR_HSV2BGR)[0, 0] for px in hsv[0]])
    assert np.array_equal(_hue_cells(psi)[0], one_by_one)
    # A wide row takes OpenCV's vectorized path, which is off by at most one level.
    wide = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR).astype(int)
    assert np.abs(_hue_cells(psi).astype(int) - wide).max() <= 1


# --- map layers ---


@pytest.mark.parametrize(
    ("cells", "size"), [((22, 40), (640, 352)), ((23, 40), (631, 353)), ((5, 7), (1280, 720))]
)
def test_nearest_resize_is_opencvs_pixel_for_pixel(
    cells: tuple[int, int], size: tuple[int, int]
) -> None:
    small = np.random.default_rng(1).integers(0, 256, (*cells, 3), dtype=np.uint8)
    expected = cv2.resize(small, size, interpolation=cv2.INTER_NEAREST)
    assert np.array_equal(nearest_resize(small, *size), expected)


def blend_one_by_one(img: np.ndarray, region, layers) -> np.ndarray:
    """The blend as layer after layer of full-size float alpha blending (the reference)."""
    rw, rh = region
    out = img.astype(np.float64)
    for colour, alpha in layers:
        big = cv2.resize(colour, (rw, rh), interpolation=cv2.INTER_NEAREST).astype(np.float64)
        a = cv2.resize(alpha, (rw, rh), interpolation=cv2.INTER_NEAREST)[..., None]
        out[:rh, :rw] = big * a + out[:rh, :rw] * (1.0 - a)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def test_one_pass_blend_matches_layer_by_layer_blending() -> None:
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (360, 640, 3), dtype=np.uint8)
    p = rng.random((22, 40)).astype(np.float32)
    layers = [
        (rng.integers(0, 256, (22, 40, 3), dtype=np.uint8), np.full((22, 40), 0.5, np.float32)),
        (rng.integers(0, 256, (22, 40, 3), dtype=np.uint8), 0.5 * p),
        (rng.integers(0, 256, (22, 40, 3), dtype=np.uint8), np.full((22, 40), 0.3, np.float32)),
    ]
    region = (600, 330)  # the grid may stop short of the border
    out = img.copy()
    _blend_cells(out, region, layers)
    diff = np.abs(out.astype(int) - blend_one_by_one(img, region, layers).astype(int))
    assert diff.max() <= 2 and diff.mean() < 0.6
    assert np.array_equal(out[330:], img[330:]) and np.array_equal(out[:, 600:], img[:, 600:])
    # Opacity 0 leaves the frame as it was; opacity 1 shows the layer's colour.
    clear = img.copy()
    _blend_cells(clear, region, [(layers[0][0], np.zeros((22, 40), np.float32))])
    assert np.array_equal(clear, img)
    solid = img.copy()
    _blend_cells(solid, region, [(layers[0][0], np.ones((22, 40), np.float32))])
    expected = cv2.resize(layers[0][0], region, interpolation=cv2.INTER_NEAREST)
    assert np.array_equal(solid[:330, :600], expected)


# --- decoding at the output size ---


def camera_jpeg(width: int = 640, height: int = 360) -> bytes:
    x = np.linspace(0, 255, width, dtype=np.float32)[None, :, None]
    y = np.linspace(0, 255, height, dtype=np.float32)[:, None, None]
    image = np.concatenate([x + 0 * y, y + 0 * x, (x + y) / 2], axis=2).astype(np.uint8)
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return data.tobytes()


@pytest.mark.parametrize(
    ("out_width", "decoded"),
    [(None, (640, 360)), (640, (640, 360)), (400, (640, 360)), (320, (320, 180)),
     (200, (320, 180)), (160, (160, 90)), (64, (160, 90))],
)  # fmt: skip
def test_reduced_decode_gives_the_frame_at_most_the_scale_asked(
    out_width: int | None, decoded: tuple[int, int]
) -> None:
    image, size = decode_view_frame(camera_jpeg(), (640, 360), out_width)
    assert (image.shape[1], image.shape[0]) == decoded and size == (640, 360)


def test_reduced_decode_trusts_the_jpeg_over_the_camera_info() -> None:
    # A camera description that does not fit the frame: decoded whole, at the frame's own size.
    image, size = decode_view_frame(camera_jpeg(600, 338), (640, 360), 160)
    assert image.shape[:2] == (338, 600) and size == (600, 338)
    image, size = decode_view_frame(camera_jpeg(), None, 160)
    assert image.shape[:2] == (360, 640) and size == (640, 360)
    assert decode_view_frame(b"not a jpeg", (640, 360), 160) is None
    assert decode_view_frame(b"not a jpeg", (640, 360), None) is None


def test_a_reduced_frame_draws_the_view_the_whole_frame_draws() -> None:
    jpeg = camera_jpeg()
    whole = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    options = ViewOptions(frozenset({"p", "psi", "pred"}), 0.5, 0, 320)
    maps = dataclasses.replace(fake_maps(h=90, w=160, peak=(40, 100)), input_size=(640, 360))
    reference = render_view(whole[..., ::-1], maps, None, options, NAMES)
    reduced, size = decode_view_frame(jpeg, (640, 360), 320)
    out = draw_view(reduced, size, maps, None, options, NAMES)
    assert out.shape == reference.shape == (180, 320, 3)
    assert np.abs(out.astype(int) - reference.astype(int)).mean() < 1.5


# --- map cache ---


def test_remembered_maps_are_served_from_memory_and_kept_once_written(tmp_path: Path) -> None:
    maps = fake_maps()
    cache = MapCache(tmp_path / "maps", max_bytes=10**7)
    cache.remember("ck-rec/1", maps)
    assert cache.get("ck-rec/1") is maps and not cache.path("ck-rec/1").exists()
    assert cache.stats().files == 0
    cache.write("ck-rec/1", maps)
    assert cache.path("ck-rec/1").is_file() and cache.stats().files == 1
    again = MapCache(tmp_path / "maps", max_bytes=10**7)
    got = again.get("ck-rec/1")
    assert got is not None and np.allclose(got.p, maps.p, atol=1e-3)


def test_stages_add_up_and_make_a_server_timing_header() -> None:
    stages = Stages()
    for name in ("decode", "overlay", "decode"):
        with stages.time(name):
            pass
    assert list(stages.ms) == ["decode", "overlay"]
    parts = [part.split(";dur=") for part in stages.header().split(", ")]
    assert [name for name, _ in parts] == ["decode", "overlay"]
    assert all(float(ms) >= 0 for _, ms in parts)


# --- the frame endpoint ---


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Site:
    return dashboard_site(tmp_path_factory)


def server_timing(response) -> dict[str, float]:
    parts = [part.split(";dur=") for part in response.headers["server-timing"].split(", ")]
    return {name: float(ms) for name, ms in parts}


def test_frame_reports_its_stages_and_writes_new_maps_to_disk(site: Site, tmp_path: Path) -> None:
    settings = Settings(
        data_dir=site.data, runs_dir=site.runs, viser_port=None, cache_dir=tmp_path / "cache"
    )
    with TestClient(create_app(settings), base_url="http://127.0.0.1") as c:
        query = {"recording": site.recording, "row": 7, "checkpoint": site.checkpoint,
                 "overlays": "p,psi,gt,pred"}  # fmt: skip
        miss = c.get("/api/frame", params=query)
        assert miss.status_code == 200 and miss.headers["x-maps-cache"] == "miss"
        stages = server_timing(miss)
        assert {"inference", "cache_write", "decode", "overlay", "encode"} <= set(stages)
        # The disk write ran after the response (the test client waits for it).
        assert c.get("/api/cache").json()["files"] == 1
        hit = c.get("/api/frame", params=query | {"width": 64})
        assert hit.headers["x-maps-cache"] == "hit"
        assert {"cache_read", "decode", "overlay", "encode"} <= set(server_timing(hit))
        assert "inference" not in server_timing(hit)
        image = cv2.imdecode(np.frombuffer(hit.content, np.uint8), cv2.IMREAD_COLOR)
        assert image.shape == (36, 64, 3)  # decoded at half size (80x45), then resized
        plain = c.get("/api/frame", params={"recording": site.recording, "row": 7})
        assert set(server_timing(plain)) == {"decode", "overlay", "encode"}


def test_the_served_backend_is_the_one_the_settings_name(site: Site, tmp_path: Path) -> None:
    settings = Settings(
        data_dir=site.data, runs_dir=site.runs, viser_port=None, cache_dir=tmp_path / "cache",
        inference_backend="torch",
    )  # fmt: skip
    with TestClient(create_app(settings), base_url="http://127.0.0.1") as c:
        query = {"recording": site.recording, "row": 3, "checkpoint": site.checkpoint,
                 "overlays": "p"}  # fmt: skip
        assert c.get("/api/frame", params=query).status_code == 200
        model = c.app.state.services.catalog.model(site.checkpoint)
        assert model.backend == "torch" and model.checks == []
