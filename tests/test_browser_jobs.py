"""Jobs in a real headless Chromium (Debian's `chromium`, driven by Playwright): fill the Train
form, see a bad value refused next to its field, launch a one-epoch training on the site's small
synthetic recording, watch its progress reach 100% and its checkpoint appear, evaluate it and see
its metrics in the comparison table. Screenshots go to test-artifacts/jobs-*.png.

The tests run in order on one page and one server (as test_browser.py); every wait is for a state
the page shows, with a generous timeout, never a fixed delay.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator

import pytest
from browser_support import ARTIFACTS, browser_page, free_port, live_server, needs_chromium
from test_app_site import Site, dashboard_site
from test_jobs import Workspace, make_workspace

pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
pytestmark = needs_chromium
TIMEOUT_MS = 30_000
JOB_MS = 900_000  # a job starts a Python with torch on a machine that may be busy
RUN = "browser-run"


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    site: Site = dashboard_site(tmp_path_factory)
    ws = make_workspace(site, tmp_path_factory.mktemp("browser_jobs"))
    shutil.copytree(site.runs / "tiny" / "eval", ws.runs / "tiny" / "eval")  # a run to compare
    return ws


@pytest.fixture(scope="module")
def server(workspace: Workspace) -> Iterator[tuple[str, object]]:
    from app.settings import Settings

    port = free_port()
    settings = Settings(
        data_dir=workspace.data,
        runs_dir=workspace.runs,
        port=port,
        viser_port=None,
        cache_dir=workspace.runs.parent / "cache",
    )
    with live_server(settings) as app:
        services = app.state.services
        yield f"http://127.0.0.1:{port}/", services
        for job in services.jobs.list():  # a failed test must not leave a training behind
            if job.state in ("queued", "running"):
                services.jobs.cancel(job.id)


@pytest.fixture(scope="module")
def page(server) -> Iterator[object]:
    url, _ = server
    with browser_page(url, TIMEOUT_MS) as page:
        for form in ("train-form", "eval-form"):  # both built from the server's schemas
            page.wait_for_selector(f"#{form}[data-ready='1']", state="attached")
        yield page


def field(name: str) -> str:
    """The input of a Train form field."""
    return f"#train-form .field[data-field='{name}'] :is(input, select)"


def open_all_fields(page) -> None:
    """Unfold every section's folded fields, as a user editing them does."""
    page.eval_on_selector_all(
        "#train-form details.advanced", "ds => ds.forEach(d => (d.open = true))"
    )


def fill_train_form(page, epochs: str) -> None:
    if page.input_value(field("recipe")) != "none":  # one stage: exactly the fields below
        page.select_option(field("recipe"), "none")
        page.wait_for_selector("#train-form[data-recipe='none']", state="attached")
    open_all_fields(page)
    page.fill("#train-name", RUN)
    page.check("#train-form .field[data-field='data.recordings'] input[value='tiny.mcap']")
    for name, value in [
        ("data.split.block_s", "10"),
        ("data.split.val_share", "0.2"),
        ("data.split.test_share", "0.2"),
        ("data.split.guard_s", "1"),
        ("optim.epochs", epochs),
        ("optim.batch_size", "16"),
        ("optim.lr", "0.003"),
        ("optim.warmup_epochs", "0.2"),
        ("threads", "1"),
    ]:
        page.fill(field(name), value)
    page.select_option(field("model.builder"), "cpu_128x72")
    page.select_option(field("loss.kind"), "pretext")
    page.select_option(field("loss.clamp"), "relu")


def test_the_train_form_refuses_a_bad_value_next_to_its_field(page, server) -> None:
    _, services = server
    page.click(".tabs button[data-tab='train']")
    # The form is the TrainConfig: the recipe first, what a run is of unfolded, every other
    # field folded under its section.
    for name in ("recipe", "data.recordings", "seed", "init_from"):
        assert page.is_visible(f"#train-form .field[data-field='{name}']"), name
    for name in ("data.split.val_share", "model.builder", "loss.kind", "loss.clamp",
                 "optim.epochs", "optim.lr", "augment.hflip_p"):  # fmt: skip
        assert not page.is_visible(f"#train-form .field[data-field='{name}']"), name
    open_all_fields(page)
    for name in ("data.split.val_share", "model.builder", "optim.epochs", "augment.hflip_p"):
        assert page.is_visible(f"#train-form .field[data-field='{name}']"), name
    # Fine-tuning is optional: fresh weights unless a checkpoint of the runs folder is picked.
    init = "#train-form .field[data-field='init_from'] select"
    assert page.input_value(init) == ""
    assert "tiny/best.safetensors" in page.eval_on_selector(
        init, "s => [...s.options].map(o => o.value)"
    )
    fill_train_form(page, epochs="-1")
    page.click("#train-form [data-role='launch']")
    page.wait_for_selector("#train-form[data-result='refused']")
    error = page.inner_text("#train-form .field[data-field='optim.epochs'] .field-error")
    assert "got -1" in error and "1, 10000" in error  # the range, and the value given
    assert page.get_attribute("#train-form", "data-error-field") == "optim.epochs"
    assert services.jobs.list() == []  # refused before a job existed
    page.locator("#train-form .field[data-field='optim.epochs']").scroll_into_view_if_needed()
    page.screenshot(path=str(ARTIFACTS / "jobs-train-form.png"))
    # A network field is refused the same way; left empty it is the builder's own input size.
    page.fill(field("optim.epochs"), "2")
    page.fill(field("model.input_width"), "8")
    page.click("#train-form [data-role='launch']")
    page.wait_for_function(
        "document.getElementById('train-form').dataset.errorField === 'model.input_width'"
    )
    error = page.inner_text("#train-form .field[data-field='model.input_width'] .field-error")
    assert "at least 16 px, got 8" in error
    assert services.jobs.list() == []
    page.locator("#train-form .field[data-field='model.input_width']").scroll_into_view_if_needed()
    page.screenshot(path=str(ARTIFACTS / "jobs-train-form-input-width.png"))
    page.fill(field("model.input_width"), "")


def test_a_one_epoch_job_runs_to_100_percent_and_its_checkpoint_appears(page, server) -> None:
    page.fill(field("optim.epochs"), "1")
    page.click("#train-form [data-role='launch']")
    page.wait_for_selector("#tab-jobs.active")
    page.wait_for_selector("#job-detail[data-stream='open']")
    page.wait_for_function(
        "Number(document.getElementById('job-detail').dataset.fraction) > 0", timeout=JOB_MS
    )
    page.wait_for_function(
        "(d => d.dataset.state === 'succeeded' && d.dataset.fraction === '1')"
        "(document.getElementById('job-detail'))",
        timeout=JOB_MS,
    )
    assert page.inner_text("#job-percent") == "100%"
    best = f"{RUN}/best.safetensors"
    page.wait_for_selector(f"#job-outputs .chip[data-checkpoint='{best}']")
    page.wait_for_selector(
        f"#job-outputs .chip[data-checkpoint='{RUN}/checkpoints/epoch_001.safetensors']"
    )
    # The viewer's checkpoint picker lists it too (the lists refresh when a job ends).
    page.wait_for_function(
        f"[...document.getElementById('checkpoint').options].some(o => o.value === '{best}')"
    )
    # And the Train form's init_from picker, for a fine-tuning of it.
    page.wait_for_function(
        "[...document.querySelector(\"#train-form .field[data-field='init_from'] select\")"
        f".options].some(o => o.value === '{best}')"
    )
    page.wait_for_function(
        "document.getElementById('job-log').textContent.includes('[base]: train_loss')"
    )
    page.wait_for_function("Number(document.getElementById('curve-loss').dataset.points) > 0")
    assert page.inner_text("#job-facts dd[data-fact='epoch']") == "1 / 1"
    assert page.inner_text("#jobs-table tr[data-state='succeeded'] td:nth-child(3)") == RUN
    page.screenshot(path=str(ARTIFACTS / "jobs-progress.png"))


def test_evaluate_the_checkpoint_and_see_its_metrics_in_the_comparison_table(page, server) -> None:
    _, services = server
    assert page.errors == []  # type: ignore[attr-defined]
    page.click("#job-evaluate")
    page.wait_for_selector("#tab-train.active")
    checkpoint = "#eval-form .field[data-field='checkpoint'] select"
    assert page.input_value(checkpoint) == f"{RUN}/best.safetensors"
    page.fill("#eval-form .field[data-field='bootstrap'] input", "200")
    page.click("#eval-form [data-role='launch']")
    page.wait_for_selector("#tab-jobs.active")
    page.wait_for_function(
        "(d => d.dataset.kind === 'eval' && d.dataset.state === 'succeeded')"
        "(document.getElementById('job-detail'))",
        timeout=JOB_MS,
    )
    page.wait_for_selector("#job-outputs [data-role='summary']")
    job = next(j for j in services.jobs.list() if j.kind == "eval")
    assert job.state == "succeeded", job.error
    eval_id = job.outputs["eval"]
    summary = job.outputs["summary"]
    assert eval_id == f"{RUN}/eval/best-test"

    page.click("#job-outputs button:has-text('compare')")
    page.wait_for_selector("#tab-compare.active")
    page.wait_for_function(
        f"(document.getElementById('cmp-table').dataset.evals || '').split(',').includes('{eval_id}')"
    )
    row = page.locator("#cmp-table tbody tr", has_text=eval_id)
    assert row.locator("td[data-col='E_uv']").inner_text() == f"{summary['E_uv_median']:.1f}"
    assert row.locator("td[data-col='E_psi']").inner_text() == f"{summary['E_psi_median']:.1f}"
    assert page.locator("#cmp-table tbody tr").count() == 2  # with the site's run beside it
    page.wait_for_selector("#cmp-plot:not([hidden]) #cmp-plot-uv canvas")
    # Two checkpoints on one frame: both frames and the P difference load, and the ranking fills.
    for image in ("cmp-img-a", "cmp-img-b", "cmp-img-diff", "evo-img"):
        page.wait_for_function(
            f"(i => i.complete && i.naturalWidth > 0)(document.getElementById('{image}'))"
        )
    page.wait_for_function(
        "document.getElementById('cmp-ranking-note').textContent.includes('visible frames')"
    )
    assert page.errors == []  # type: ignore[attr-defined]
    page.screenshot(path=str(ARTIFACTS / "jobs-compare.png"), full_page=True)


def test_evaluate_with_the_test_time_flip_from_the_form(page, server) -> None:
    _, services = server
    before = {j.id for j in services.jobs.list()}
    page.click(".tabs button[data-tab='train']")
    page.wait_for_selector("#tab-train.active")
    box = "#eval-form .field[data-field='flip_tta'] input[type=checkbox]"
    assert not page.is_checked(box)  # off by default: the paper's readout
    page.check(box)
    page.fill("#eval-form .field[data-field='bootstrap'] input", "200")
    page.locator("#eval-form").screenshot(path=str(ARTIFACTS / "jobs-eval-form-flip.png"))
    page.click("#eval-form [data-role='launch']")
    page.wait_for_selector("#tab-jobs.active")
    new = [j for j in services.jobs.list() if j.id not in before]
    assert len(new) == 1 and new[0].kind == "eval"
    # The detail panel shows the new id at once but the previous job's state until the new
    # job's record arrives, so the store says when the job has ended; the page follows.
    job = new[0]
    for _ in range(JOB_MS // 200):
        job = services.jobs.get(job.id)
        if job.state not in ("queued", "running"):
            break
        page.wait_for_timeout(200)
    page.wait_for_function(
        f"(d => d.dataset.job === '{job.id}' && d.dataset.state === '{job.state}')"
        "(document.getElementById('job-detail'))"
    )
    assert job.state == "succeeded", job.error
    assert job.outputs["eval"] == f"{RUN}/eval/best-test-flip"
    assert job.outputs["summary"]["flip_tta"] is True
    assert page.errors == []  # type: ignore[attr-defined]
