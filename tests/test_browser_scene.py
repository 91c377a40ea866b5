"""The 3D scene pane in a real headless Chromium: opened on demand, one scene per browser tab
(two tabs on two rows keep their own), a note when WebGL is rendered in software, and closed
again (its viewer disconnects)."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

import pytest
from browser_support import (
    ARTIFACTS,
    CHROMIUM,
    CHROMIUM_ARGS,
    browser_page,
    needs_chromium,
    site_server,
)
from test_app_site import Site, dashboard_site

sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
pytestmark = needs_chromium
TIMEOUT_MS = 30_000


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Site:
    return dashboard_site(tmp_path_factory)


@pytest.fixture(scope="module")
def server(site: Site, tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, object]]:
    with site_server(site, tmp_path_factory, "scene", scene=True) as served:
        yield served


def wait_until(condition, what: str, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"still not {what} after {timeout_s:.0f} s")
        time.sleep(0.1)


def row(page) -> int:
    return int(page.get_attribute("#frame", "data-row"))


def seek(page, position: int) -> None:
    page.eval_on_selector(
        "#scrubber", f"el => {{ el.value = {position}; el.dispatchEvent(new Event('input')); }}"
    )
    page.wait_for_function(
        "(s => s.shownRequest === s.requested && s.framesShown > 0)(window.__dash.stats)"
    )


@contextlib.contextmanager
def two_tabs(url: str) -> Iterator[tuple[object, object]]:
    """Two pages of one browser context (two tabs of one browser: localStorage shared)."""
    ARTIFACTS.mkdir(exist_ok=True)
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            context = browser.new_context(viewport={"width": 1600, "height": 1000})
            context.set_default_timeout(TIMEOUT_MS)
            pages = [context.new_page(), context.new_page()]
            for page in pages:
                page.goto(url)
                page.wait_for_selector("body[data-ready='1']")
                page.wait_for_function("document.getElementById('frame').dataset.row !== ''")
            yield pages[0], pages[1]
        finally:
            browser.close()


def open_scene(page) -> tuple[str, int]:
    """Open the pane (unless it opened itself); (the tab id, its viser client id)."""
    if page.get_attribute("#scene-toggle", "aria-expanded") != "true":
        page.click("#scene-toggle")
    page.wait_for_function("document.getElementById('scene-status').dataset.client > ''")
    return page.evaluate("window.__dash.stats.scene.tab"), int(
        page.get_attribute("#scene-status", "data-client")
    )


def test_the_pane_is_lazy_and_each_tab_keeps_its_own_scene(server) -> None:
    url, services = server
    scene = services.scene
    with two_tabs(url) as (a, b):
        # Closed at first: no iframe, no viewer connected.
        assert a.query_selector("#scene") is None
        assert a.get_attribute("#scene-toggle", "aria-expanded") == "false"
        assert scene.clients() == 0
        a.screenshot(path=str(ARTIFACTS / "scene-closed.png"))
        tab_a, client_a = open_scene(a)
        # On another site than the page (localhost for 127.0.0.1): its own renderer process.
        src = a.get_attribute("#scene-pane iframe#scene", "src")
        assert src.startswith(f"http://localhost:{scene.port}/?websocket="), src

        tab_b, client_b = open_scene(b)
        assert tab_a != tab_b and client_a != client_b

        seek(a, 5)
        seek(b, 30)
        row_a, row_b = row(a), row(b)
        assert row_a != row_b
        wait_until(
            lambda: (
                scene.shown_rows().get(client_a) == (tab_a, row_a)
                and scene.shown_rows().get(client_b) == (tab_b, row_b)
            ),
            "showing each tab's row in its own scene",
        )
        # Tab B moving again leaves tab A's scene where it was.
        seek(b, 40)
        row_b2 = row(b)
        wait_until(lambda: scene.shown_rows().get(client_b) == (tab_b, row_b2), "following tab B")
        assert scene.shown_rows()[client_a] == (tab_a, row_a)
        answer = a.evaluate(f"fetch('/api/scene?tab={tab_a}').then(r => r.json())")
        assert (answer["client"], answer["row"]) == (client_a, row_a)

        # Software WebGL is named in the pane; a hardware renderer gets no note.
        renderer = a.evaluate(
            """() => {
            const gl = document.createElement('canvas').getContext('webgl');
            if (!gl) return 'none';
            const info = gl.getExtension('WEBGL_debug_renderer_info');
            return String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
        }"""
        )
        software = any(
            word in renderer.lower() for word in ("swiftshader", "llvmpipe", "softpipe", "software")
        )
        note = a.locator("#scene-note")
        if renderer == "none":
            assert "no WebGL" in note.text_content()
        else:
            assert note.is_visible() == software, renderer
            if software:
                assert "software" in note.text_content()
        b.wait_for_timeout(1500)  # let the scene draw for the picture
        b.screenshot(path=str(ARTIFACTS / "scene-tab-b.png"))

        # Closing the pane removes the iframe: its viewer disconnects and renders nothing.
        b.click("#scene-toggle")
        assert b.query_selector("#scene") is None
        wait_until(lambda: client_b not in scene.shown_rows(), "disconnected")
        assert client_a in scene.shown_rows()


def test_the_pane_reopens_as_left_and_updates_are_throttled_while_playing(server) -> None:
    url, _ = server
    with browser_page(url, TIMEOUT_MS) as page:
        page.wait_for_function("document.getElementById('frame').dataset.row !== ''")
        page.click("#scene-toggle")
        page.reload()  # left open: it opens again by itself
        page.wait_for_selector("body[data-ready='1']")
        page.wait_for_selector("#scene-toggle[aria-expanded='true']")  # after the first frame
        open_scene(page)
        page.evaluate(
            "window.__t0 = performance.now(); window.__sent0 = window.__dash.stats.scene.sent"
        )
        page.select_option("#speed", "10")
        page.click("#play")
        # Playing on until the scene has followed at least once (after its longest wait).
        page.wait_for_function(
            "window.__dash.stats.playFrames > 40 && window.__dash.stats.scene.sent > window.__sent0"
        )
        page.click("#play")
        frames, sent, elapsed_s = page.evaluate(
            """() => [window.__dash.stats.playFrames, window.__dash.stats.scene.sent - window.__sent0,
                      (performance.now() - window.__t0) / 1000]"""
        )
        # One update per 330 ms at most, whatever the frame rate: a bound, not a timing.
        assert sent <= elapsed_s / 0.33 + 2, (sent, elapsed_s)
        assert sent >= 1 and frames > sent
