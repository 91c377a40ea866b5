"""The audit page in a real headless Chromium (Debian's `chromium`, as tests/test_browser.py):
open it, review findings one by one and in bulk, open one in the viewer, export the exclusion
list. Screenshots go to test-artifacts/ (the ones looked at are kept in docs/images/audit-*.png).
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from browser_support import ARTIFACTS, browser_page, needs_chromium, site_server
from test_app_audit import AuditSite, build_audit_site
from test_browser import TIMEOUT_MS

pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
pytestmark = needs_chromium


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> AuditSite:
    # A copy of its own: the API tests review findings of the shared audit site.
    return build_audit_site(tmp_path_factory.mktemp("browser_audit"), tmp_path_factory)


@pytest.fixture(scope="module")
def base_url(site: AuditSite, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    with site_server(site, tmp_path_factory, "browser_audit") as (url, _):
        yield url


@pytest.fixture(scope="module")
def page(base_url: str) -> Iterator[object]:
    with browser_page(base_url, TIMEOUT_MS, width=1720) as page:
        yield page


def loads(page) -> int:
    return int(page.get_attribute("#audit-table", "data-loaded") or 0)


def wait_reload(page, before: int) -> None:
    page.wait_for_function(
        f"Number(document.getElementById('audit-table').dataset.loaded || 0) > {before}"
    )


def wait_frame(page) -> None:
    page.wait_for_function(
        "(img => !img.hidden && img.complete && img.naturalWidth > 0"
        " && img.dataset.shown === img.dataset.findingId)(document.getElementById('audit-frame'))"
    )


def api(page, path: str, **params) -> dict:
    response = page.request.get(page.url.split("#")[0] + f"api/{path}", params=params)
    assert response.ok, response.text()
    return response.json()


def findings_in_table(page) -> list[dict]:
    return page.evaluate("window.__dash.audit.findings")


def test_open_the_audit_page_and_see_findings_by_kind_and_score(page, site: AuditSite) -> None:
    before = loads(page)
    page.click(".tabs button[data-tab='audit']")
    wait_reload(page, before)
    page.wait_for_selector("#audit-table tbody tr")
    assert "audit #" in page.inner_text("#audit-run")
    chips = page.eval_on_selector_all("#audit-kinds .chip", "cs => cs.map(c => c.dataset.kind)")
    assert "led_label" in chips and "calibration" in chips
    scores = [f["score"] for f in findings_in_table(page)]
    assert scores == sorted(scores, reverse=True) and len(scores) > 5
    wait_frame(page)  # the first finding is picked and its frame shown
    assert page.errors == []


def test_review_one_by_one_with_keys_and_see_the_led_overlay(page, site: AuditSite) -> None:
    before = loads(page)
    page.select_option("#audit-kind", "led_label")
    wait_reload(page, before)
    page.locator("#audit-table tbody tr").nth(1).click()
    wait_frame(page)
    first = findings_in_table(page)[1]
    assert f"LED {first['subject']}" in page.inner_text("#audit-frame-note")
    page.screenshot(path=str(ARTIFACTS / "audit-review.png"))
    page.keyboard.press("b")  # bad label, then the next one is picked
    page.wait_for_selector("#audit-table tbody tr[data-index='1'] .v-bad_label")
    wait_frame(page)
    second = findings_in_table(page)[2]
    page.keyboard.press("f")
    page.wait_for_selector("#audit-table tbody tr[data-index='2'] .v-fine")
    stored = {f["id"]: f["verdict"] for f in api(page, "audit/findings", recording=site.recording,
                                                  limit=500)["findings"]}  # fmt: skip
    assert stored[first["id"]] == "bad_label" and stored[second["id"]] == "fine"
    total = len(findings_in_table(page))
    chip(page, "led_label", f"{total - 2} open")  # the counts follow the reviews
    # A ticked selection box keeps the focus, and the review keys keep working.
    box = page.locator("#audit-table tbody tr[data-index='3'] input[type=checkbox]")
    box.click()
    page.keyboard.press("u")
    page.wait_for_selector("#audit-table tbody tr[data-index='3'] .v-unsure")
    box.click()  # untick, so the next tests start with no selection


def chip(page, kind: str, text: str) -> None:
    page.wait_for_function(
        f"(document.querySelector('#audit-kinds .chip[data-kind={kind}]')?.innerText || '')"
        f".includes('{text}')"
    )


def test_bulk_review_of_a_selection(page, site: AuditSite) -> None:
    page.click("#audit-select-all")
    n = len(findings_in_table(page))
    assert page.inner_text("#audit-selected") == f"{n} selected"
    page.locator("#audit-table tbody input[type=checkbox]").nth(0).click()  # all but the first
    before = loads(page)
    page.click("#audit-mark-unsure")
    wait_reload(page, before)
    table = findings_in_table(page)
    assert [f["verdict"] for f in table[1:]] == ["unsure"] * (n - 1)
    assert table[0]["verdict"] is None
    chip(page, "led_label", "1 open")
    before = loads(page)
    page.select_option("#audit-verdict", "unreviewed")
    wait_reload(page, before)
    assert all(f["verdict"] is None for f in findings_in_table(page))
    before = loads(page)
    page.select_option("#audit-verdict", "")
    wait_reload(page, before)
    for k in (3, 4):
        page.locator("#audit-table tbody input[type=checkbox]").nth(k).click()
    before = loads(page)
    page.click("#audit-mark-bad")
    wait_reload(page, before)
    assert [f["verdict"] for f in findings_in_table(page)[3:5]] == ["bad_label"] * 2


def test_a_finding_opens_in_the_viewer_with_its_overlay(page, site: AuditSite) -> None:
    page.locator("#audit-table tbody tr").nth(0).click()
    finding = findings_in_table(page)[0]
    page.click("#audit-open")
    page.wait_for_function(
        f"document.getElementById('frame').dataset.row === '{finding['open_row']}'"
    )
    assert page.is_visible("#tab-viewer") and not page.is_visible("#tab-audit")
    assert page.is_checked("#overlays input[data-overlay='led']")
    assert page.input_value("#led") == finding["led"]
    before = loads(page)
    page.click(".tabs button[data-tab='audit']")
    wait_reload(page, before)


def test_export_the_exclusion_list(page, site: AuditSite) -> None:
    bad = api(page, "audit/findings", recording=site.recording, verdict="bad_label", limit=500)
    rows = {f["row"] for f in bad["findings"]}
    assert rows  # the bulk review marked two findings
    page.click("#audit-export-go")
    page.wait_for_selector("#audit-export-link")
    assert page.get_attribute("#audit-export-result", "data-rows") == str(len(rows))
    href = page.get_attribute("#audit-export-link", "href")
    text = page.request.get(page.url.split("#")[0] + href.lstrip("/")).text()
    listed = {int(line.split(",")[1]) for line in text.splitlines()
              if line and not line.startswith(("#", "recording,"))}  # fmt: skip
    assert listed == rows
    assert (site.runs / "exclusions" / "tiny-reviewed.csv").read_text() == text
    page.check("input[name='audit-export-mode'][value='score']")
    page.fill("#audit-export-score", "0.9")
    page.click("#audit-export-go")
    page.wait_for_function(
        "document.getElementById('audit-export-result').dataset.id === 'exclusions/tiny-score0.90.csv'"
    )
    page.screenshot(path=str(ARTIFACTS / "audit-export.png"))
    assert page.errors == []


def test_the_train_form_offers_the_exported_lists(page, site: AuditSite) -> None:
    page.click(".tabs button[data-tab='train']")
    page.wait_for_selector("#train-form[data-ready='1']", state="attached")
    picker = "#train-form .field[data-field='data.exclude'] select"
    page.wait_for_function(
        f"[...document.querySelector(\"{picker}\").options].some(o => o.value === 'exclusions/tiny-reviewed.csv')"
    )
    offered = page.eval_on_selector_all(f"{picker} option", "os => os.map(o => o.value)")
    assert offered[0] == ""  # no list unless one is picked
    assert {"exclusions/tiny-reviewed.csv", "exclusions/tiny-score0.90.csv"} <= set(offered)
    page.select_option(picker, "exclusions/tiny-reviewed.csv")
    page.click("#train-form [data-role='check']")
    page.wait_for_function("document.getElementById('train-form').dataset.result")
    # The check accepts the pick or refuses another field; never the exclusion list.
    assert page.get_attribute("#train-form", "data-error-field") != "data.exclude"
    assert page.errors == []
