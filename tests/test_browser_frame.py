"""The frame view in a real headless Chromium: the newest request wins (superseded ones aborted,
a late answer never drawn), playback prefetches a bounded look-ahead, zoom and pan keep the hover
readout right, both cameras side by side, and the strip's time axis and audit findings.
Screenshots go to test-artifacts/.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from browser_support import ARTIFACTS, browser_page, needs_chromium, site_server
from test_app_audit import AuditSite, build_audit_site
from test_browser import TIMEOUT_MS

pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
pytestmark = needs_chromium

LABEL_W = 58  # the strip's label column (static/js/timeline.js)
AXIS_H = 16  # its time axis


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> AuditSite:
    # An audited recording with two cameras and an evaluated checkpoint.
    return build_audit_site(tmp_path_factory.mktemp("browser_frame"), tmp_path_factory)


@pytest.fixture(scope="module")
def page(site: AuditSite, tmp_path_factory: pytest.TempPathFactory) -> Iterator[object]:
    with (
        site_server(site, tmp_path_factory, "browser_frame") as (url, _),
        browser_page(url, TIMEOUT_MS) as page,
    ):
        page.wait_for_function("document.getElementById('frame').dataset.row !== ''")
        yield page


def stats(page) -> dict:
    return page.evaluate("({...window.__dash.stats})")


def settled(page) -> None:
    """Until the latest frame request is drawn and the hover maps are those of its row."""
    page.wait_for_function(
        "(s => s.shownRequest === s.requested && document.getElementById('hover-canvas')"
        ".dataset.mapsRow === document.getElementById('frame').dataset.row)(window.__dash.stats)"
    )


def seek_position(page, pos: int) -> None:
    page.eval_on_selector(
        "#scrubber", f"el => {{ el.value = {pos}; el.dispatchEvent(new Event('input')); }}"
    )


def row(page) -> int:
    return int(page.get_attribute("#frame", "data-row"))


def test_a_scrub_over_40_positions_aborts_the_superseded_requests(page) -> None:
    settled(page)
    rows = page.evaluate("window.__dash.state.timeline.rows")
    before = stats(page)
    # 40 slider positions in one go, as a fast drag gives them: each supersedes the last.
    page.eval_on_selector(
        "#scrubber",
        """el => { for (let pos = 10; pos < 50; pos++) {
            el.value = pos; el.dispatchEvent(new Event('input')); } }""",
    )
    settled(page)
    after = stats(page)
    assert row(page) == rows[49]
    assert after["abortedFrames"] - before["abortedFrames"] >= 39
    assert after["framesShown"] - before["framesShown"] == 1, "only the newest frame is drawn"
    assert page.is_hidden("#frame-error")
    assert page.errors == []


def test_a_late_answer_for_an_old_row_never_replaces_the_newer_frame(page) -> None:
    settled(page)
    rows = page.evaluate("window.__dash.state.timeline.rows")
    slow, fast = rows[60], rows[61]
    # The answer for `slow` comes 1.5 s late and ignores the abort (a stale response).
    page.evaluate(
        """slow => {
        const original = window.fetch;
        window.__restoreFetch = () => { window.fetch = original; };
        window.fetch = async (url, options = {}) => {
          if (String(url).startsWith('/api/frame?') && String(url).includes(`row=${slow}&`)) {
            const { signal, ...rest } = options;
            const response = await original(url, rest);
            await new Promise((r) => setTimeout(r, 1500));
            return response;
          }
          return original(url, options);
        };
        }""",
        slow,
    )
    try:
        seek_position(page, 60)
        seek_position(page, 61)
        page.wait_for_function(f"document.getElementById('frame').dataset.row === '{fast}'")
        page.wait_for_timeout(2500)  # the late answer has arrived by now
        assert row(page) == fast
        assert page.evaluate("window.__dash.stats.lastRow") == fast
        assert page.is_hidden("#frame-error")
    finally:
        page.evaluate("window.__restoreFetch()")
    settled(page)


def test_playback_prefetches_a_bounded_look_ahead_and_drops_it_on_pause(page) -> None:
    settled(page)
    seek_position(page, 0)
    settled(page)
    before = stats(page)
    page.select_option("#speed", "10")
    page.click("#play")
    page.wait_for_function("window.__dash.stats.playFrames >= 6")
    page.click("#play")
    page.wait_for_selector("#play[data-state='paused']")
    settled(page)
    after = stats(page)
    drawn = after["framesShown"] - before["framesShown"]
    prefetched = after["prefetched"] - before["prefetched"]
    dropped = after["prefetchDropped"] - before["prefetchDropped"]
    assert drawn >= 7
    assert 1 <= after["prefetchMax"] <= 8, "a bounded look-ahead"
    # Every frame fetched ahead was drawn or dropped at the pause (one may be dropped in hand).
    assert drawn + dropped <= prefetched <= drawn + dropped + 1
    assert prefetched > drawn, "frames were requested ahead of the one drawn"
    page.select_option("#speed", "1")


def hover_pixel(page, fx: float, fy: float) -> tuple[float, float]:
    """The frame pixel the hover readout names with the cursor at (fx, fy) of the pane."""
    box = page.locator("#frame-wrap").bounding_box()
    page.mouse.move(box["x"] + box["width"] * fx, box["y"] + box["height"] * fy)
    text = page.evaluate(
        """[...document.querySelectorAll('#hover dt')].find((d) => d.textContent === 'pixel')
        ?.nextElementSibling.textContent ?? ''"""
    )
    assert text, page.inner_text("#hover")
    x, y = (float(v) for v in text.split(","))
    return x, y


def test_zoom_and_pan_keep_the_hover_readout_on_the_cell_under_the_cursor(page) -> None:
    settled(page)
    width, height = page.evaluate(
        "[window.__dash.state.maps.frame.width, window.__dash.state.maps.frame.height]"
    )
    x1, y1 = hover_pixel(page, 0.25, 0.25)
    assert abs(x1 - 0.25 * width) <= 1 and abs(y1 - 0.25 * height) <= 1
    page.click("#frame-wrap .zoom-bar [data-zoom='in']")
    page.click("#frame-wrap .zoom-bar [data-zoom='in']")  # 2.25x about the centre
    assert page.get_attribute("#frame-wrap", "data-zoom") == "2.250"
    share = 0.5 + (0.25 - 0.5) / 2.25
    x2, y2 = hover_pixel(page, 0.25, 0.25)
    assert abs(x2 - share * width) <= 1 and abs(y2 - share * height) <= 1
    page.wait_for_function("document.getElementById('hover').innerText.includes('Psi')")
    # Drag 100 px left: the frame moves with the cursor, so the same spot shows pixels further right.
    box = page.locator("#frame-wrap").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(cx, cy)
    page.mouse.down()
    page.mouse.move(cx - 50, cy, steps=3)
    page.mouse.move(cx - 100, cy, steps=3)
    page.mouse.up()
    x3, y3 = hover_pixel(page, 0.25, 0.25)
    assert abs(x3 - (x2 + 100 / (box["width"] * 2.25) * width)) <= 1
    assert abs(y3 - y2) <= 1
    page.screenshot(path=str(ARTIFACTS / "viewer-zoomed.png"))
    # The wheel zooms about the cursor; a double-click shows the whole frame again.
    page.mouse.move(cx, cy)
    page.mouse.wheel(0, -400)
    page.wait_for_function("Number(document.getElementById('frame-wrap').dataset.zoom) > 2.25")
    page.mouse.dblclick(cx, cy)
    assert page.get_attribute("#frame-wrap", "data-zoom") == "1.000"
    x4, y4 = hover_pixel(page, 0.25, 0.25)
    assert abs(x4 - x1) <= 1 and abs(y4 - y1) <= 1


def frame_info(page, row_id: int) -> dict:
    return page.evaluate(
        """async row => (await fetch(`/api/frame_info?recording=${window.__dash.state.recording}`
        + `&row=${row}`)).json()""",
        row_id,
    )


def test_both_cameras_side_by_side_follow_the_timeline(page) -> None:
    settled(page)
    assert page.is_visible("#both-cameras-label")
    assert page.is_hidden("#frame-wrap-2")
    before = stats(page)["secondShown"]
    page.check("#both-cameras")
    page.wait_for_function(f"window.__dash.stats.secondShown > {before}")
    assert page.is_visible("#frame-wrap-2")
    first, second = row(page), int(page.get_attribute("#frame-2", "data-row"))
    a, b = frame_info(page, first), frame_info(page, second)
    assert a["camera"] == "RM1" and b["camera"] == "RM2"
    fps = page.evaluate("window.__dash.state.timeline.fps")
    assert abs(a["t_s"] - b["t_s"]) <= 1.0 / fps, "the other camera's frame nearest in time"
    # A step moves both panes, each with a request of its own.
    shown = stats(page)["secondShown"]
    seek_position(page, page.evaluate("window.__dash.state.pos") + 5)
    page.wait_for_function(f"window.__dash.stats.secondShown > {shown}")
    settled(page)
    b2 = frame_info(page, int(page.get_attribute("#frame-2", "data-row")))
    assert b2["camera"] == "RM2" and b2["t_s"] > b["t_s"]
    boxes = [page.locator(s).bounding_box() for s in ("#frame-wrap", "#frame-wrap-2")]
    assert boxes[0]["x"] + boxes[0]["width"] <= boxes[1]["x"] + 1, "side by side"
    page.wait_for_timeout(200)
    page.screenshot(path=str(ARTIFACTS / "viewer-both-cameras.png"))
    page.uncheck("#both-cameras")
    page.wait_for_selector("#frame-wrap-2", state="hidden")


def test_the_strip_has_a_time_axis_and_marks_audit_findings_that_open_their_row(page) -> None:
    settled(page)
    page.wait_for_function("(window.__dash.stripFindings || []).length > 0")
    t_s = page.evaluate("window.__dash.state.timeline.t_s")
    ticks = [float(t) for t in page.get_attribute("#strip", "data-ticks").split()]
    step = float(page.get_attribute("#strip", "data-tick-step"))
    assert len(ticks) >= 3
    assert t_s[0] - 1e-6 <= ticks[0] < t_s[0] + step and ticks[-1] <= t_s[-1] + 1e-6
    assert all(abs(b - a - step) < 1e-6 for a, b in zip(ticks, ticks[1:], strict=False))
    findings = page.evaluate("window.__dash.stripFindings")
    rows = page.evaluate("window.__dash.state.timeline.rows")
    target = max(findings, key=lambda f: f["score"])
    if abs(target["pos"] - page.evaluate("window.__dash.state.pos")) <= 3:
        seek_position(page, (target["pos"] + len(rows) // 2) % len(rows))  # away from it first
        settled(page)
    box = page.locator("#strip").bounding_box()
    x = LABEL_W + (box["width"] - LABEL_W) * (target["pos"] + 0.5) / len(rows)
    y = box["height"] - AXIS_H - 6  # the audit row just above the axis
    page.mouse.click(box["x"] + x, box["y"] + y)
    page.wait_for_function(f"document.getElementById('frame').dataset.row === '{target['row']}'")
    assert page.get_attribute("#strip", "data-opened-finding") == str(target["id"])
    page.locator("#strip").screenshot(path=str(ARTIFACTS / "viewer-strip.png"))


def test_a_saved_frame_is_named_by_recording_camera_and_row(page) -> None:
    settled(page)
    shown = row(page)
    with page.expect_download() as download:
        page.click("#export-frame")
    saved = download.value
    assert saved.suggested_filename == f"tiny_RM1_row{shown:06d}.png"
    path = saved.path()
    assert path is not None and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    page.wait_for_function(
        "document.getElementById('export-status').textContent.startsWith('saved')"
    )
