"""Data shown by the page is text, never markup (issue 32, item 18): a dashboard whose data folder
holds recordings with hostile file names, a run folder with one, and jobs whose name, error and
note carry markup, visited tab by tab in a real headless Chromium (Debian's `chromium`, driven by
Playwright). No script of theirs runs and each name reads as typed; a screenshot goes to
test-artifacts/hostile-names.png.

A source check beside it keeps every static/js module on the one escaping path (static/js/html.js).
"""

from __future__ import annotations

import re
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from browser_support import ARTIFACTS, browser_page, free_port, live_server, needs_chromium
from test_app_site import Site, dashboard_site

STATIC_JS = Path(__file__).resolve().parent.parent / "static" / "js"
TIMEOUT_MS = 30_000
# Each payload sets its own mark, so a failure says which one ran.
RECORDING = "<img src=x onerror=window.__pwned=1>.mcap"
QUOTED = "a&b'\"<i>q.mcap"  # accepted by the server: no '/', ':', '\\' or leading '.'
RUN = "<img src=x onerror=window.__pwned=2>"
JOB_NAME = "<img src=x onerror=window.__pwned=3>"
JOB_ERROR = "<img src=x onerror=window.__pwned=4> failed & stopped"
JOB_NOTE = "<script>window.__pwned=5</script>"


@dataclass(frozen=True)
class Hostile:
    data: Path
    runs: Path
    checkpoint: str  # id below runs: the hostile run's checkpoint
    eval: str  # id below runs: its evaluation on the hostile recording


def build_hostile(site: Site, root: Path) -> Hostile:
    """The site's recording under hostile names, its checkpoint in a hostile run folder with an
    evaluation on the hostile recording, and a failed training job named and described with
    markup (written to the job store before the server starts)."""
    from app.db import db_path
    from app.jobs.store import JobStore
    from ledpretext.evaluate import EvalConfig, evaluate

    data, runs = root / "data", root / "runs"
    data.mkdir(parents=True)
    for name in (RECORDING, QUOTED):
        shutil.copy2(site.data / site.recording, data / name)
    run = runs / RUN
    run.mkdir(parents=True)
    shutil.copy2(site.runs / site.checkpoint, run / "best.safetensors")
    evaluate(
        EvalConfig(
            checkpoint=run / "best.safetensors",
            recordings=(data / RECORDING, data / QUOTED),
            split="all",
            out_dir=run / "eval" / "all",
            bootstrap=20,
            progress=False,
        )
    )
    checkpoint = f"{RUN}/best.safetensors"
    store = JobStore(db_path(runs))
    job = store.create("train", JOB_NAME, {}, out_dir=RUN, log_path="log.txt", metrics_path=None)
    outputs = {"run": RUN, "best": checkpoint, "last": checkpoint, "checkpoints": [checkpoint]}
    store.finish(job.id, "failed", exit_code=2, error=JOB_ERROR, outputs=outputs, note=JOB_NOTE)
    return Hostile(data, runs, checkpoint, f"{RUN}/eval/all")


@pytest.fixture(scope="module")
def hostile(tmp_path_factory: pytest.TempPathFactory) -> Hostile:
    site = dashboard_site(tmp_path_factory)
    return build_hostile(site, tmp_path_factory.mktemp("hostile"))


@pytest.fixture(scope="module")
def page(hostile: Hostile, tmp_path_factory: pytest.TempPathFactory) -> Iterator[object]:
    pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    from app.settings import Settings

    port = free_port()
    settings = Settings(
        data_dir=hostile.data,
        runs_dir=hostile.runs,
        port=port,
        viser_port=None,
        cache_dir=tmp_path_factory.mktemp("hostile_cache"),
    )
    with live_server(settings), browser_page(f"http://127.0.0.1:{port}/", TIMEOUT_MS) as page:
        page.dialogs = []
        page.on("dialog", lambda d: (page.dialogs.append(d.message), d.dismiss()))
        yield page


def assert_no_script_ran(page) -> None:
    assert page.evaluate("window.__pwned") is None, "a hostile name ran as script"
    assert page.dialogs == []
    # Not even inert: no element the payloads would have made exists.
    made = "img[src='x'], i:not([class]):not([id]), script:not([src])"  # the page's <i> are named
    assert page.evaluate(f'document.querySelectorAll("{made}").length') == 0


ONLY_ROWS_OF = """name => {
    const rows = [...document.querySelectorAll('#samples tbody tr')];
    return rows.length > 0 && rows.every(tr => tr.dataset.recording === name);
}"""


def text(page, selector: str) -> str:
    return page.eval_on_selector(selector, "el => el.textContent")


def open_tab(page, name: str) -> None:
    page.click(f".tabs button[data-tab='{name}']")
    page.wait_for_selector(f"#tab-{name}.active")


@needs_chromium
def test_hostile_names_are_shown_as_text_on_every_tab(page, hostile: Hostile) -> None:
    # Viewer: the recordings and the checkpoint are listed, a frame of the hostile one shown.
    page.wait_for_function("document.getElementById('frame').dataset.row !== ''")
    page.wait_for_function("document.getElementById('frameinfo').children.length > 0")
    options = page.eval_on_selector_all("#recording option", "os => os.map(o => o.value)")
    assert sorted(options) == sorted([RECORDING, QUOTED])
    groups = page.eval_on_selector_all("#checkpoint optgroup", "gs => gs.map(g => g.label)")
    assert groups == [f"run {RUN}"]
    assert page.input_value("#checkpoint") == hostile.checkpoint
    assert_no_script_ran(page)

    # Errors: the evaluation picker, the recording filter and the per-sample rows.
    open_tab(page, "errors")
    page.wait_for_selector("#samples tbody tr")
    assert f"{hostile.eval} (" in text(page, "#eval")
    filters = page.eval_on_selector_all("#f-recording option", "os => os.map(o => o.textContent)")
    assert sorted(filters) == sorted(["all", RECORDING, QUOTED])
    for name in (RECORDING, QUOTED):  # each one's rows, through the same table code
        page.select_option("#f-recording", name)
        page.wait_for_function(ONLY_ROWS_OF, arg=name)
        assert name in text(page, "#samples tbody tr:first-child td:first-child")
        assert_no_script_ran(page)
    page.select_option("#f-recording", "")

    # Plots: the summary cards name the checkpoint.
    open_tab(page, "plots")
    page.wait_for_selector("#summary .card")
    assert hostile.checkpoint in text(page, "#summary")
    assert_no_script_ran(page)

    # Compare: the evaluations, Table I (its model and members) and the pickers.
    open_tab(page, "compare")
    page.wait_for_selector("#cmp-table tbody tr")
    assert hostile.eval in text(page, "#cmp-evals")
    assert hostile.eval in text(page, "#cmp-table tbody")
    assert RECORDING in text(page, "#cmp-recording")
    assert hostile.checkpoint in text(page, "#cmp-a")
    assert_no_script_ran(page)

    # Jobs: the list and the job's facts, error and checkpoint chips.
    open_tab(page, "jobs")
    page.wait_for_selector("#jobs-table tbody tr")
    assert text(page, "#jobs-table tbody tr td:nth-child(3)") == JOB_NAME
    page.click("#jobs-table tbody tr")
    page.wait_for_selector("#job-detail[data-state='failed']")
    page.wait_for_selector("#job-outputs .chip")
    assert text(page, "#job-error") == JOB_ERROR
    assert text(page, "#job-facts dd[data-fact='note']") == JOB_NOTE
    assert text(page, "#job-outputs .chip .mono") == hostile.checkpoint
    assert page.get_attribute("#job-outputs .chip", "data-checkpoint") == hostile.checkpoint
    assert_no_script_ran(page)

    # Audit: no audit yet; the page names the recording as text.
    open_tab(page, "audit")
    page.wait_for_function(
        "document.getElementById('audit-run').textContent.includes('no audit of')"
    )
    assert RECORDING in text(page, "#audit-run")
    assert_no_script_ran(page)

    open_tab(page, "errors")
    page.wait_for_selector("#samples tbody tr")
    page.screenshot(path=str(ARTIFACTS / "hostile-names.png"))
    assert page.errors == []  # type: ignore[attr-defined]


@needs_chromium
def test_the_helper_escapes_values_and_refuses_plain_strings(page) -> None:
    shown, refused = page.evaluate(
        """async () => {
        const { html, setHTML } = await import('/static/js/html.js');
        const el = document.createElement('div');
        setHTML(el, html`<b title="${'"&'}">${'<img src=x onerror=window.__pwned=9>'}</b>`);
        let refused = false;
        try { setHTML(el, '<b>a plain string</b>'); } catch (e) { refused = e instanceof TypeError; }
        return [el.innerHTML, refused];
    }"""
    )
    assert shown == '<b title="&quot;&amp;">&lt;img src=x onerror=window.__pwned=9&gt;</b>'
    assert refused
    assert_no_script_ran(page)


# Markup may be set only through html.js, which takes nothing but html`…` templates.
SINKS = re.compile(r"\.innerHTML\b|\.outerHTML\b|insertAdjacentHTML|document\.write|\.srcdoc\b")


def test_every_module_sets_markup_through_the_escaping_helper() -> None:
    found = [
        f"{path.name}:{k}: {line.strip()}"
        for path in sorted(STATIC_JS.glob("*.js"))
        if path.name != "html.js"
        for k, line in enumerate(path.read_text().splitlines(), 1)
        if SINKS.search(line)
    ]
    assert not found, "\n".join(found)
