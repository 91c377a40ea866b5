"""The page's interactive charts, the error browser's thumbnails and tags, and the job list, in a
real headless Chromium (Debian's `chromium`, driven by Playwright), on a copy of the dashboard
test site with two finished jobs written to its store before the server starts.

Each bug of the first walk (issue 33) has its test here: a one-epoch job chart, the Table I
plot's split, the job list's columns at 1440 px, "Took" against "elapsed", and "Open in viewer"
on an evaluation job. Screenshots go to test-artifacts/plots-*.png.
"""

from __future__ import annotations

import shutil
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from browser_support import ARTIFACTS, browser_page, free_port, live_server, needs_chromium
from test_app_site import Site, dashboard_site

pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
pytestmark = needs_chromium
TIMEOUT_MS = 30_000
TOOK_S = 754  # the finished jobs' start-to-end time: 12:34


@dataclass(frozen=True)
class Jobs:
    site: Site
    eval_job: str
    train_job: str


@pytest.fixture(scope="module")
def jobs(tmp_path_factory: pytest.TempPathFactory) -> Jobs:
    from app.db import db_path
    from app.jobs.store import JobStore

    shared = dashboard_site(tmp_path_factory)
    root = tmp_path_factory.mktemp("plots_site")
    shutil.copytree(shared.data, root / "data")
    shutil.copytree(shared.runs, root / "runs", ignore=shutil.ignore_patterns("*.sqlite*"))
    site = Site(root, root / "data", root / "runs", shared.recording, shared.checkpoint,
                shared.mismatch, shared.eval)  # fmt: skip
    store = JobStore(db_path(site.runs))
    train = store.create("train", "a-training-run-with-a-long-descriptive-name", {},
                         out_dir="tiny", log_path="log.txt", metrics_path=None)  # fmt: skip
    evaluation = store.create("eval", "best-all", {"checkpoint": site.checkpoint},
                              out_dir=site.eval, log_path="log2.txt", metrics_path=None)  # fmt: skip
    outputs = {
        train.id: {"run": "tiny", "best": site.checkpoint, "last": site.checkpoint},
        evaluation.id: {"eval": site.eval, "summary": {"n_visible": 10}},
    }
    for job in (train, evaluation):
        store.claim(job.id)
        store.finish(job.id, "succeeded", exit_code=0, outputs=outputs[job.id])
    with sqlite3.connect(db_path(site.runs)) as conn:  # a start long before the end
        conn.execute("UPDATE job SET started_at = finished_at - ?", (TOOK_S,))
    return Jobs(site, evaluation.id, train.id)


@pytest.fixture(scope="module")
def server(jobs: Jobs, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    from app.settings import Settings

    port = free_port()
    settings = Settings(
        data_dir=jobs.site.data,
        runs_dir=jobs.site.runs,
        port=port,
        viser_port=None,
        cache_dir=tmp_path_factory.mktemp("plots_cache"),
    )
    with live_server(settings):
        yield f"http://127.0.0.1:{port}/"


@pytest.fixture(scope="module")
def page(server: str) -> Iterator[object]:
    with browser_page(server, TIMEOUT_MS, width=1440, height=900) as page:
        page.wait_for_function("document.getElementById('frame').dataset.row !== ''")
        yield page


def tab(page, name: str) -> None:
    page.click(f".tabs button[data-tab='{name}']")
    page.wait_for_selector(f"#tab-{name}.active")


def point(page, selector: str, series: int, index: int) -> dict:
    """Where a chart draws a point, in page pixels (charts.js pointAt)."""
    return page.evaluate(
        """async ([selector, series, index]) => {
        const { pointAt } = await import('/static/js/charts.js');
        return pointAt(document.querySelector(selector), series, index);
    }""",
        [selector, series, index],
    )


def test_plots_are_charts_with_hover_and_a_click_opens_the_frame(page) -> None:
    tab(page, "plots")
    page.wait_for_function(
        "[...document.querySelectorAll('#plots figure')].filter(f => f.dataset.state === 'ready')"
        ".length === 4"
    )
    assert page.locator("#plots img").count() == 0  # no server pictures on the page
    assert page.locator("#plots figure[data-kind='heading'] canvas").count() >= 2
    title = page.inner_text("#plots figure[data-kind='histograms'] h4")
    assert "split all" in title
    chart = "#plots figure[data-kind='heading'] .chart"
    assert page.get_attribute(chart, "data-pickable") == "1"
    # Hover the first scatter point: the tooltip names its row; click it: the viewer shows it.
    at = point(page, chart, 0, 0)
    assert at is not None
    page.mouse.move(at["x"], at["y"])
    tip = page.locator(f"{chart} .chart-tip").first
    tip.wait_for(state="visible")
    wanted = int(tip.inner_text().split("·")[0].split()[1])
    page.screenshot(path=str(ARTIFACTS / "plots-charts.png"), full_page=True)
    page.mouse.down()
    page.mouse.up()
    page.wait_for_selector("#tab-viewer.active")
    page.wait_for_function(f"document.getElementById('frame').dataset.row === '{wanted}'")
    assert page.errors == []  # type: ignore[attr-defined]


def test_a_drag_zooms_and_a_double_click_resets(page) -> None:
    tab(page, "plots")
    chart = "#plots figure[data-kind='histograms'] .chart"
    box = page.locator(f"{chart} .u-over").first.bounding_box()

    def spacing() -> float:  # the distance between two bars: larger when zoomed in
        return point(page, chart, 0, 12)["x"] - point(page, chart, 0, 10)["x"]

    before = spacing()
    page.mouse.move(box["x"] + box["width"] * 0.2, box["y"] + box["height"] * 0.5)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] * 0.5, box["y"] + box["height"] * 0.52, steps=5)
    page.mouse.up()
    assert spacing() > 2 * before  # a third of the x span in the same width
    page.mouse.dblclick(box["x"] + box["width"] * 0.5, box["y"] + box["height"] * 0.5)
    assert abs(spacing() - before) < 0.5


def test_a_one_epoch_chart_draws_e_uv_and_e_psi_apart(page) -> None:
    tab(page, "jobs")
    probe = page.evaluate(
        """async () => {
        const { drawMetrics } = await import('/static/js/jobs.js');
        const { pointAt } = await import('/static/js/charts.js');
        const el = document.createElement('div');
        el.className = 'chart';
        el.id = 'one-epoch-probe';
        el.style.cssText = 'width: 560px; position: fixed; top: 60px; left: 20px; background: #161a21';
        document.body.append(el);
        drawMetrics(el, [{ epoch: 1, val_E_uv_px640: 31.5, val_E_psi_deg: 47.0 }], 1);
        await new Promise((done) => requestAnimationFrame(() => requestAnimationFrame(done)));
        return { uv: pointAt(el, 0, 0), psi: pointAt(el, 1, 0) };
    }"""
    )
    page.locator("#one-epoch-probe").screenshot(path=str(ARTIFACTS / "plots-one-epoch.png"))
    page.evaluate("document.getElementById('one-epoch-probe').remove()")
    uv, psi = probe["uv"], probe["psi"]
    box = uv["box"]
    for p in (uv, psi):  # both drawn inside the plot, not on its edge
        assert box["left"] + 5 < p["x"] < box["right"] - 5
        assert box["top"] + 5 < p["y"] < box["bottom"] - 5
    assert abs(uv["y"] - psi["y"]) > 20, (uv, psi)


def test_table_one_plot_is_drawn_here_and_names_the_split(page) -> None:
    tab(page, "compare")
    page.wait_for_selector("#cmp-plot:not([hidden]) #cmp-plot-uv canvas")
    title = page.inner_text("#cmp-plot h4")
    assert "split all" in title and "test" not in title
    assert page.get_attribute("#cmp-plot-uv", "data-points") == "1"
    page.locator("#cmp-plot").screenshot(path=str(ARTIFACTS / "plots-table-one.png"))


def test_job_list_fits_1440_px_and_took_agrees_with_elapsed(page, jobs: Jobs) -> None:
    tab(page, "jobs")
    page.wait_for_selector(f"#jobs-table tr[data-job='{jobs.eval_job}']")
    panel = page.evaluate(
        "(el => [el.scrollWidth, el.clientWidth])(document.querySelector('.jobs-list'))"
    )
    assert panel[0] <= panel[1], f"the job list scrolls sideways: {panel}"
    right = page.evaluate(
        "(() => { const p = document.querySelector('.jobs-list').getBoundingClientRect();"
        " return [...document.querySelectorAll('#jobs-table td[data-col=took]')]"
        ".every(td => td.getBoundingClientRect().right <= p.right + 0.5); })()"
    )
    assert right
    took = page.inner_text(f"#jobs-table tr[data-job='{jobs.eval_job}'] td[data-col='took']")
    assert took == "12:34"
    page.click(f"#jobs-table tr[data-job='{jobs.eval_job}']")
    page.wait_for_selector(f"#job-detail[data-job='{jobs.eval_job}'] dd[data-fact='elapsed']")
    assert page.inner_text("#job-facts dd[data-fact='elapsed']") == took
    page.screenshot(path=str(ARTIFACTS / "plots-jobs-1440.png"))


def test_open_in_viewer_on_an_evaluation_job_opens_the_viewer(page, jobs: Jobs) -> None:
    tab(page, "jobs")
    page.select_option("#checkpoint", "")  # so that the viewer must switch to the job's
    page.click(f"#jobs-table tr[data-job='{jobs.eval_job}']")
    page.wait_for_selector(f"#job-detail[data-job='{jobs.eval_job}'][data-state='succeeded']")
    page.click("#job-open")
    page.wait_for_selector("#tab-viewer.active")
    assert not page.is_visible("#tab-compare")
    page.wait_for_function(
        f"document.getElementById('checkpoint').value === '{jobs.site.checkpoint}'"
    )


def test_error_browser_thumbnails_tags_filter_and_export(page, jobs: Jobs) -> None:
    tab(page, "errors")
    page.wait_for_selector("#samples tbody tr")
    page.wait_for_function(
        "(i => i && i.complete && i.naturalWidth > 0)"
        "(document.querySelector('#samples tbody tr img.thumb'))"
    )
    row = page.locator("#samples tbody tr").nth(1)
    wanted = row.get_attribute("data-row")
    row.locator("select[data-tag]").select_option("bad")
    page.wait_for_selector(f"#samples tbody tr[data-row='{wanted}'][data-tag='bad']")
    note = row.locator("input[data-note]")
    note.fill("peer behind the box")
    note.press("Enter")
    page.wait_for_function("document.getElementById('status').textContent.includes('box')")
    assert page.is_visible("#tab-errors")  # tagging does not open the viewer
    page.select_option("#f-tag", "bad")
    page.wait_for_function("document.getElementById('samples').dataset.total === '1'")
    assert page.get_attribute("#samples tbody tr", "data-row") == wanted
    page.wait_for_function("location.hash.includes('f.tag=bad')")  # the filter is in the link
    page.screenshot(path=str(ARTIFACTS / "plots-errors-tags.png"))
    # A reload (the link kept the filter) shows the tag again: it is stored on the server.
    page.reload()
    page.wait_for_selector("body[data-ready='1']", state="attached")
    tab(page, "errors")
    page.wait_for_function("document.getElementById('samples').dataset.total === '1'")
    assert page.input_value("#samples tbody tr input[data-note]") == "peer behind the box"
    page.click("#tag-export")
    page.wait_for_function("document.getElementById('tag-export-result').dataset.file")
    file_id = page.get_attribute("#tag-export-result", "data-file")
    text = (jobs.site.runs / file_id).read_text()
    assert f"{Path(jobs.site.recording).name},{wanted}," in text
    page.select_option("#f-tag", "any")
    assert page.errors == []  # type: ignore[attr-defined]
