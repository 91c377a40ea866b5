"""The dashboard in a real headless Chromium (Debian's `chromium`, driven by Playwright; never a
downloaded browser). One live server and one page for the module; screenshots go to
test-artifacts/ (the ones looked at are kept in docs/images/).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

import pytest
from browser_support import ARTIFACTS, browser_page, needs_chromium, site_server
from test_app_site import Site, dashboard_site

sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
pytestmark = needs_chromium
TIMEOUT_MS = 20_000


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Site:
    return dashboard_site(tmp_path_factory)


@pytest.fixture(scope="module")
def server(site: Site, tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, object]]:
    with site_server(site, tmp_path_factory, "browser", scene=True) as served:
        yield served


@pytest.fixture(scope="module")
def page(server) -> Iterator[object]:
    url, _ = server
    with browser_page(url, TIMEOUT_MS) as page:
        page.wait_for_function("document.getElementById('frame').dataset.row !== ''")
        yield page


def shown(page) -> int:
    return page.evaluate("window.__dash.stats.framesShown")


def wait_new_frame(page, before: int) -> None:
    """Until a frame was drawn after `before` and it answers the latest request (no stale one)."""
    page.wait_for_function(
        f"(s => s.framesShown > {before} && s.shownRequest === s.requested)(window.__dash.stats)"
    )


def signature(page) -> str:
    """A cheap checksum of the frame canvas' pixels."""
    return page.evaluate(
        """() => {
        const c = document.getElementById('frame');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let h = 0;
        for (let i = 0; i < d.length; i += 97) h = (h * 31 + d[i]) >>> 0;
        return `${c.width}x${c.height}:${h}`;
    }"""
    )


def row(page) -> int:
    return int(page.get_attribute("#frame", "data-row"))


def dismiss_webgl_notice(page) -> None:
    """Close viser's "software WebGL" notice (headless Chromium has no GPU) before a picture."""
    with contextlib.suppress(sync_api.Error):
        page.frame_locator("#scene").locator(".mantine-Notification-root button").first.click(
            timeout=3000
        )


def act(page, action) -> str:
    """Run an action that re-renders the frame; return the new frame's signature."""
    before = shown(page)
    action()
    wait_new_frame(page, before)
    page.wait_for_timeout(50)
    return signature(page)


def test_page_loads_with_recording_checkpoint_and_frame(page, site: Site) -> None:
    assert page.input_value("#recording") == site.recording
    assert page.input_value("#checkpoint") == site.checkpoint  # the evaluated best checkpoint
    assert page.get_attribute("#frame", "width") == "640"  # 160x90 upscaled for legibility
    # It opens on the first frame with the peer in view.
    timeline = page.evaluate(
        """async () => (await fetch(`/api/timeline?recording=${document.getElementById('recording')
        .value}&camera=${document.getElementById('camera').value}`)).json()"""
    )
    first = timeline["visible"].index(True)
    assert f"frame {first + 1}/" in page.inner_text("#position")
    assert page.errors == []


def test_pick_checkpoint_and_camera(page, site: Site) -> None:
    with_maps = signature(page)
    without = act(page, lambda: page.select_option("#checkpoint", ""))
    assert without != with_maps
    assert page.get_attribute("#frame", "data-cache") == "none"
    act(page, lambda: page.select_option("#checkpoint", site.checkpoint))
    assert page.get_attribute("#frame", "data-cache") in ("hit", "miss")
    first_rm1 = row(page)
    act(page, lambda: page.select_option("#camera", "RM2"))
    assert page.evaluate("window.__dash.state.timeline.camera") == "RM2"
    assert row(page) != first_rm1
    act(page, lambda: page.select_option("#camera", "RM1"))


def test_scrub_with_keys_slider_and_playback(page) -> None:
    rows = page.evaluate("window.__dash.state.timeline.rows")
    page.click("#frame-wrap")
    act(page, lambda: page.keyboard.press("Home"))
    assert row(page) == rows[0]
    act(page, lambda: page.keyboard.press("ArrowRight"))
    assert row(page) == rows[1]
    act(page, lambda: page.keyboard.press("Shift+ArrowRight"))
    assert row(page) == rows[11]
    act(page, lambda: page.keyboard.press("ArrowLeft"))
    assert row(page) == rows[10]
    act(page, lambda: page.eval_on_selector(
        "#scrubber", "el => { el.value = 40; el.dispatchEvent(new Event('input')); }"
    ))  # fmt: skip
    assert row(page) == rows[40]
    page.select_option("#speed", "10")
    page.click("#play")
    page.wait_for_function("window.__dash.stats.playFrames >= 8")
    page.click("#play")  # pause
    page.wait_for_selector("#play[data-state='paused']")
    assert row(page) > rows[40]
    act(page, lambda: page.keyboard.press("Home"))


def test_each_overlay_toggle_and_opacity_and_led_channel_change_the_frame(page) -> None:
    previous = signature(page)
    for layer in ("p", "psi", "led", "gt", "pred"):
        now = act(page, lambda layer=layer: page.click(f"#overlays input[data-overlay='{layer}']"))
        assert now != previous, layer
        previous = now
    # Now p, psi and led are on, gt and pred off: put the markers back, psi off, for the rest.
    for layer in ("gt", "pred", "psi", "led"):
        previous = act(
            page, lambda layer=layer: page.click(f"#overlays input[data-overlay='{layer}']")
        )
    more = act(page, lambda: page.eval_on_selector(
        "#opacity", "el => { el.value = 0.9; el.dispatchEvent(new Event('input')); }"
    ))  # fmt: skip
    assert more != previous and page.inner_text("#opacity-value") == "0.90"
    channel = act(page, lambda: page.select_option("#led", "tl"))
    assert page.is_checked("#overlays input[data-overlay='led']")
    other = act(page, lambda: page.select_option("#led", "bb"))
    assert channel != more and other != channel
    page.screenshot(path=str(ARTIFACTS / "dashboard-led-map.png"))
    act(page, lambda: page.click("#overlays input[data-overlay='led']"))
    act(page, lambda: page.eval_on_selector(
        "#opacity", "el => { el.value = 0.5; el.dispatchEvent(new Event('input')); }"
    ))  # fmt: skip


def test_hover_shows_the_cell_values(page) -> None:
    page.wait_for_function(
        "document.getElementById('hover-canvas').dataset.mapsRow === document.getElementById('frame').dataset.row"
    )
    box = page.locator("#hover-canvas").bounding_box()
    page.mouse.move(box["x"] + box["width"] * 0.4, box["y"] + box["height"] * 0.4)
    page.wait_for_function("document.getElementById('hover').innerText.includes('Psi')")
    text = page.inner_text("#hover")
    for word in ("cell (i, j)", "P\n", "P_n", "Psi", "LED bf", "LED tr"):
        assert word in text, word


def test_psi_view_screenshot(page) -> None:
    act(page, lambda: page.click("#overlays input[data-overlay='p']"))  # p off
    act(page, lambda: page.click("#overlays input[data-overlay='psi']"))  # psi on
    visible = page.evaluate("window.__dash.state.timeline.visible.indexOf(true)")
    act(page, lambda: page.eval_on_selector(
        "#scrubber", f"el => {{ el.value = {visible + 3}; el.dispatchEvent(new Event('input')); }}"
    ))  # fmt: skip
    dismiss_webgl_notice(page)
    page.wait_for_timeout(1200)  # let the 3D scene catch up for the picture
    page.screenshot(path=str(ARTIFACTS / "dashboard-viewer.png"))


def test_3d_scene_connects_and_follows_the_timeline(page, server) -> None:
    _, services = server
    if page.get_attribute("#scene-toggle", "aria-expanded") != "true":
        page.click("#scene-toggle")  # the pane is lazy: no scene until it is opened
    page.wait_for_function("document.getElementById('scene-status').dataset.client > ''")
    assert services.scene.clients() >= 1
    current = row(page)
    deadline = time.time() + 10
    while services.scene.row != current and time.time() < deadline:
        time.sleep(0.1)
    assert services.scene.row == current
    assert services.scene.recording == page.input_value("#recording")


def test_error_table_sorts_and_a_row_opens_its_frame(page) -> None:
    page.click(".tabs button[data-tab='errors']")
    page.wait_for_selector("#samples tbody tr")
    assert "of" in page.inner_text("#pg-label")
    page.click("#samples th[data-sort='E_psi']")
    page.wait_for_function("document.getElementById('samples').dataset.sort === 'E_psi:desc'")
    page.wait_for_timeout(100)
    column = page.eval_on_selector_all(
        "#samples tbody tr", "rows => rows.map(r => r.children[7].innerText)"
    )
    values = [float(v) for v in column if v != "—"]
    assert values == sorted(values, reverse=True) and len(values) > 5
    page.click("#samples th[data-sort='E_psi']")  # again: ascending
    page.wait_for_function("document.getElementById('samples').dataset.sort === 'E_psi:asc'")
    page.click("#samples th[data-sort='E_psi']")
    page.wait_for_function("document.getElementById('samples').dataset.sort === 'E_psi:desc'")
    page.wait_for_timeout(100)
    page.screenshot(path=str(ARTIFACTS / "dashboard-errors.png"))
    target = page.locator("#samples tbody tr").nth(2)
    wanted = int(target.get_attribute("data-row"))
    before = shown(page)
    target.click()
    wait_new_frame(page, before)
    page.wait_for_function(f"document.getElementById('frame').dataset.row === '{wanted}'")
    assert page.is_visible("#tab-viewer") and not page.is_visible("#tab-errors")


def test_plots_page_draws_its_charts(page) -> None:
    page.click(".tabs button[data-tab='plots']")
    page.wait_for_function(
        "[...document.querySelectorAll('#plots figure')]"
        ".filter(f => f.dataset.state === 'ready' && f.querySelector('canvas')).length === 4"
    )
    assert "median E_uv" in page.inner_text("#summary")
    page.screenshot(path=str(ARTIFACTS / "dashboard-plots.png"), full_page=True)
    page.click(".tabs button[data-tab='viewer']")


def test_mismatched_checkpoint_shows_its_message(page, site: Site) -> None:
    page.select_option("#checkpoint", site.mismatch)
    page.wait_for_selector("#frame-error:not([hidden])")
    assert "LED layout mismatch" in page.inner_text("#frame-error")
    act(page, lambda: page.select_option("#checkpoint", site.checkpoint))
    assert page.is_hidden("#frame-error")
    assert page.errors == []
