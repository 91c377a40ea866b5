"""Navigation in a real headless Chromium (as tests/test_browser.py): the viewer's shortcuts
whatever control has focus, the "?" panel, every state field in the URL hash, hash changes
followed, bad links named in a banner, "Open in viewer" landing on the Viewer tab, and the page at
1024x700 (screenshot in test-artifacts/dashboard-1024x700.png).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from urllib.parse import parse_qs

import pytest
from browser_support import ARTIFACTS, browser_page, needs_chromium, site_server
from test_app_site import Site, dashboard_site

pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
pytestmark = needs_chromium
TIMEOUT_MS = 20_000
LOAD_TIMEOUT_MS = 60_000  # a page's first load, on a busy machine


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Site:
    return dashboard_site(tmp_path_factory)


@pytest.fixture(scope="module")
def base_url(site: Site, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    with site_server(site, tmp_path_factory, "browser_nav") as (url, _):
        yield url


@pytest.fixture(scope="module")
def page(base_url: str) -> Iterator[object]:
    with browser_page(base_url, LOAD_TIMEOUT_MS) as page:
        page.set_default_timeout(LOAD_TIMEOUT_MS)
        wait_row(page, None)
        page.set_default_timeout(TIMEOUT_MS)
        yield page


@contextmanager
def another_page(page, url: str, width: int = 1600, height: int = 1000) -> Iterator[object]:
    """A second page in the module's browser (Playwright allows one sync driver at a time)."""
    other = page.context.browser.new_page(viewport={"width": width, "height": height})
    try:
        errors: list[str] = []
        other.on("pageerror", lambda e: errors.append(str(e)))
        other.goto(url, timeout=LOAD_TIMEOUT_MS)
        other.wait_for_selector("body[data-ready='1']", timeout=LOAD_TIMEOUT_MS)
        other.set_default_timeout(TIMEOUT_MS)
        other.errors = errors
        yield other
    finally:
        other.close()


def row(page) -> int:
    return int(page.get_attribute("#frame", "data-row"))


def wait_row(page, expected: int | None) -> None:
    """Until the frame shows `expected` (any row when None) and answers the latest request."""
    wanted = "true" if expected is None else f"c.dataset.row === '{expected}'"
    page.wait_for_function(
        "(c => c.dataset.row !== '' && "
        f"{wanted})(document.getElementById('frame'))"
        " && (s => s.shownRequest === s.requested)(window.__dash.stats)"
    )


def rows(page) -> list[int]:
    return page.evaluate("window.__dash.state.timeline.rows")


def pos(page) -> int:
    return page.evaluate("window.__dash.state.pos")


def hash_fields(page) -> dict[str, str]:
    text = page.evaluate("location.hash.slice(1)")
    return {k: v[0] for k, v in parse_qs(text, keep_blank_values=True).items()}


def wait_hash(page, **fields: str) -> dict[str, str]:
    """Until the hash holds `fields` (it is written 300 ms after a change)."""
    checks = " && ".join(f"p.get({k!r}) === {v!r}" for k, v in fields.items())
    page.wait_for_function(f"(p => {checks})(new URLSearchParams(location.hash.slice(1)))")
    return hash_fields(page)


def go_to(page, hash_text: str) -> None:
    """A hash change in the open tab, as a user editing the URL does."""
    page.evaluate("h => { location.hash = h; }", hash_text)


def banner(page) -> str:
    page.wait_for_selector("#notice:not([hidden])")
    return page.inner_text("#notice-text")


def seek_to(page, position: int) -> None:
    page.evaluate(
        "async p => (await import('/static/js/timeline.js')).seek(p)",
        position,
    )
    wait_row(page, rows(page)[position])


def test_arrows_and_space_work_after_a_click_on_an_overlay_checkbox(page) -> None:
    seek_to(page, 5)
    page.click("#overlays input[data-overlay='p']")
    assert page.is_checked("#overlays input[data-overlay='p']")
    assert page.evaluate("document.activeElement.dataset.overlay") == "p"  # focus stays there
    page.keyboard.press("ArrowRight")
    wait_row(page, rows(page)[6])
    page.keyboard.press("Shift+ArrowLeft")
    wait_row(page, rows(page)[0])
    page.keyboard.press("Space")
    page.wait_for_function("window.__dash.state.playing === true")
    page.keyboard.press("Space")
    page.wait_for_function("window.__dash.state.playing === false")
    assert page.is_checked("#overlays input[data-overlay='p']")  # Space did not untick it
    page.click("#overlays input[data-overlay='p']")  # back to the default overlays
    assert not page.is_checked("#overlays input[data-overlay='p']")
    assert page.errors == []


def test_space_on_a_focused_button_toggles_playback_once(page) -> None:
    seek_to(page, 0)
    page.focus("#next")
    page.keyboard.press("Space")
    page.wait_for_function("window.__dash.state.playing === true")
    assert pos(page) <= 1  # not a click on "next" as well (that stops playback)
    page.keyboard.press("Space")
    page.wait_for_function("window.__dash.state.playing === false")
    page.focus("#scrubber")  # a range: the arrows still step frames
    before = pos(page)
    page.keyboard.press("ArrowRight")
    page.wait_for_function(f"window.__dash.state.pos === {before + 1}")


def test_keys_typed_in_a_text_field_stay_there(page) -> None:
    seek_to(page, 3)
    page.click("#export-start")
    page.keyboard.type("12")
    page.keyboard.press("ArrowLeft")
    page.keyboard.press("Space")
    page.keyboard.press("Home")
    page.keyboard.type("?")
    page.wait_for_timeout(200)  # give a wrongly handled key time to act; the checks do not time it
    assert pos(page) == 3
    assert not page.evaluate("window.__dash.state.playing")
    assert not page.evaluate("document.getElementById('keys-panel').open")
    page.fill("#export-start", "")
    page.evaluate("document.activeElement.blur()")


def test_question_mark_lists_every_shortcut_and_esc_closes_it(page) -> None:
    page.click("#overlays input[data-overlay='gt']")  # from a checkbox as well
    page.click("#overlays input[data-overlay='gt']")
    page.keyboard.press("?")
    page.wait_for_function("document.getElementById('keys-panel').open")
    text = page.inner_text("#keys-panel")
    for what in ("previous / next frame", "play / pause", "first / last frame", "next finding"):
        assert what in text
    assert "Page Down" in text and "Space" in text
    page.screenshot(path=str(ARTIFACTS / "dashboard-shortcuts.png"))
    page.keyboard.press("Escape")
    page.wait_for_function("!document.getElementById('keys-panel').open")
    page.click("#keys-open")
    page.wait_for_function("document.getElementById('keys-panel').open")
    page.click("#keys-close")
    page.wait_for_function("!document.getElementById('keys-panel').open")
    assert page.is_checked("#overlays input[data-overlay='gt']")


def test_every_state_field_is_in_the_hash(page, base_url: str, site: Site) -> None:
    seek_to(page, 7)
    page.click("#overlays input[data-overlay='psi']")
    page.fill("#opacity", "0.8")
    page.dispatch_event("#opacity", "input")
    leds = page.evaluate("window.__dash.state.recordingInfo.led_names")
    page.select_option("#led", leds[-1])
    page.select_option("#camera", "RM2")
    page.wait_for_function("window.__dash.state.timeline.camera === 'RM2'")
    seek_to(page, 4)
    shown = row(page)
    fields = wait_hash(page, row=str(shown), camera="RM2", opacity="0.80", led=leds[-1])
    assert fields["recording"] == site.recording
    assert fields["checkpoint"] == site.checkpoint
    assert set(fields["overlays"].split(",")) == {"gt", "pred", "psi", "led"}
    assert fields["tab"] == "viewer"
    page.click(".tabs button[data-tab='errors']")
    assert wait_hash(page, tab="errors")["tab"] == "errors"
    link = f"{base_url}#{page.evaluate('location.hash.slice(1)')}"
    # The link, opened in a new browser, shows the same view.
    with another_page(page, link) as other:
        assert other.is_visible("#tab-errors") and not other.is_visible("#tab-viewer")
        state = other.evaluate(
            """(s => ({row: document.getElementById('frame').dataset.row, camera: s.camera,
            led: s.led, opacity: s.opacity, overlays: [...s.overlays].sort(),
            checkpoint: s.checkpoint}))(window.__dash.state)"""
        )
        assert state == {
            "row": str(shown),
            "camera": "RM2",
            "led": leds[-1],
            "opacity": 0.8,
            "overlays": ["gt", "led", "pred", "psi"],
            "checkpoint": site.checkpoint,
        }
        assert other.is_checked("#overlays input[data-overlay='psi']")
        assert other.input_value("#opacity") == "0.8"
        assert other.is_hidden("#notice")
        assert other.errors == []
    page.click(".tabs button[data-tab='viewer']")


def test_a_hash_change_in_the_open_tab_moves_the_view(page, site: Site) -> None:
    go_to(page, f"recording={site.recording}&camera=RM1&overlays=p,gt&opacity=0.3")
    page.wait_for_function("window.__dash.state.timeline.camera === 'RM1'")
    target = rows(page)[9]
    go_to(page, f"recording={site.recording}&camera=RM1&row={target}&overlays=p,gt&opacity=0.3")
    wait_row(page, target)
    assert page.is_checked("#overlays input[data-overlay='p']")
    assert not page.is_checked("#overlays input[data-overlay='pred']")
    assert page.input_value("#opacity") == "0.3"
    go_to(page, f"row={target}&checkpoint=&tab=plots")  # the fields not named stay
    page.wait_for_selector("#tab-plots", state="visible")  # the tab switches once the view moved
    assert page.evaluate("window.__dash.state.checkpoint") == ""
    assert page.input_value("#checkpoint") == ""
    assert page.is_hidden("#notice")
    go_to(
        page, f"tab=viewer&checkpoint={site.checkpoint}&overlays=gt,pred&opacity=0.5&row={target}"
    )
    page.wait_for_function(f"window.__dash.state.checkpoint === {site.checkpoint!r}")
    wait_row(page, target)
    page.wait_for_selector("#tab-viewer", state="visible")


@pytest.mark.parametrize(
    ("link", "message"),
    [
        ("recording=x.mcap", "recording 'x.mcap' not found; showing 'tiny.mcap'"),
        ("checkpoint=runs/nope.safetensors", "checkpoint 'runs/nope.safetensors' not found"),
        ("camera=RM9", "camera 'RM9' not found in 'tiny.mcap'; showing 'RM1'"),
        ("row=999999", "row 999999 not found: camera RM1 of 'tiny.mcap' has rows"),
        ("row=abc", "row 'abc' is not a row number"),
        ("overlays=gt,sparkles", "overlay 'sparkles' not found"),
        ("opacity=7", "opacity '7' is not a number from 0 to 1"),
        ("led=zz", "LED channel 'zz' not found in 'tiny.mcap'"),
        ("tab=nowhere", "tab 'nowhere' not found; showing 'viewer'"),
        ("colour=red", "link field 'colour' not known"),
    ],
)
def test_a_bad_link_is_named_in_a_banner(page, site: Site, link: str, message: str) -> None:
    base = f"recording={site.recording}&camera=RM1&checkpoint={site.checkpoint}&tab=viewer"
    go_to(page, base)
    page.wait_for_function("window.__dash.state.timeline.camera === 'RM1'")
    page.wait_for_function("document.getElementById('notice').hidden")
    go_to(page, f"{base}&{link}")
    assert message in banner(page)
    # The view stays usable and the URL then says what is shown.
    wait_row(page, None)
    page.wait_for_function(
        "(p => p.get('row') === document.getElementById('frame').dataset.row"
        " && p.getAll('recording').length === 1 && !p.has('colour'))"
        "(new URLSearchParams(location.hash.slice(1)))"
    )
    fields = hash_fields(page)
    assert fields["recording"] == site.recording and fields["tab"] == "viewer"
    assert fields["row"] == str(row(page))
    assert link not in page.evaluate("location.hash")
    page.click("#notice-close")
    assert page.is_hidden("#notice")
    assert page.errors == []


def test_a_bad_link_opened_fresh_says_what_was_not_found(page, base_url: str, site: Site) -> None:
    link = f"{base_url}#recording=gone.mcap&row=999999"
    with another_page(page, link) as fresh:
        text = banner(fresh)
        assert f"recording 'gone.mcap' not found; showing '{site.recording}'" in text
        assert "row 999999 not found" in text
        assert fresh.input_value("#recording") == site.recording
        assert fresh.errors == []


def test_open_in_viewer_lands_on_the_viewer_tab(page, site: Site) -> None:
    page.click(".tabs button[data-tab='jobs']")
    # What "Open in viewer" on an evaluation job emits: its checkpoint on its recording.
    page.evaluate(
        """async c => (await import('/static/js/state.js'))
        .emit('open', {recording: 'tiny.mcap', row: null, checkpoint: c})""",
        site.checkpoint,
    )
    page.wait_for_function("document.getElementById('tab-viewer').classList.contains('active')")
    assert page.is_hidden("#tab-compare") and page.is_hidden("#tab-jobs")
    page.wait_for_function(f"window.__dash.state.checkpoint === {site.checkpoint!r}")
    assert wait_hash(page, tab="viewer")["checkpoint"] == site.checkpoint
    # An error-browser row does the same.
    page.click(".tabs button[data-tab='errors']")
    page.wait_for_selector("#samples tbody tr")
    wanted = int(page.get_attribute("#samples tbody tr >> nth=2", "data-row"))
    page.click("#samples tbody tr >> nth=2")
    wait_row(page, wanted)
    assert page.is_visible("#tab-viewer") and page.is_hidden("#tab-errors")
    assert wait_hash(page, tab="viewer", row=str(wanted))["row"] == str(wanted)
    # A row the camera does not have is named, as in a link.
    page.evaluate(
        """async () => (await import('/static/js/state.js'))
        .emit('open', {recording: 'tiny.mcap', row: 999999, camera: 'RM1'})"""
    )
    assert "row 999999 not found" in banner(page)
    page.click("#notice-close")


def assert_top_bar_is_one_line(page, width: int) -> None:
    boxes = page.evaluate(
        """() => [...document.querySelector('.topbar').children]
        .filter(el => el.offsetParent !== null)
        .map(el => { const r = el.getBoundingClientRect();
                     return {id: el.id || el.className, top: r.top, bottom: r.bottom,
                             right: r.right}; })"""
    )
    middles = {round((b["top"] + b["bottom"]) / 2) for b in boxes}
    assert max(middles) - min(middles) <= 2, (width, boxes)  # one line: no wrapped item
    assert max(b["right"] for b in boxes) <= width, (width, boxes)


def test_at_1024x700_the_top_bar_is_one_line_and_the_strip_above_the_fold(page, base_url) -> None:
    with another_page(page, base_url, width=1024, height=700) as small:
        wait_row(small, None)
        small.wait_for_timeout(300)  # the strip is drawn on the next frame
        small.screenshot(path=str(ARTIFACTS / "dashboard-1024x700.png"))
        assert_top_bar_is_one_line(small, 1024)
        strip = small.evaluate(
            "(r => ({top: r.top, bottom: r.bottom}))"
            "(document.getElementById('strip').getBoundingClientRect())"
        )
        assert strip["bottom"] <= 700, strip
        assert small.evaluate("document.documentElement.scrollWidth") <= 1024
        # No room for the status line in the bar: it floats, whole, inside the window.
        small.evaluate(
            "async () => (await import('/static/js/state.js')).setStatus('a status line', true)"
        )
        status = small.evaluate(
            "(r => ({left: r.left, right: r.right, bottom: r.bottom, width: r.width}))"
            "(document.getElementById('status').getBoundingClientRect())"
        )
        assert status["width"] > 60 and status["left"] >= 0
        assert status["right"] <= 1024 and status["bottom"] <= 700, status
        for width in (1280, 1440, 1600, 1920):
            small.set_viewport_size({"width": width, "height": 900})
            assert_top_bar_is_one_line(small, width)
        assert small.errors == []
