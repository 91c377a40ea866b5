"""The demo as a new user first sees it: `serve --demo`'s room and shipped model in Chromium.

The demo room is generated here as `ensure_demo` makes it on a fresh machine (a seed the shipped
model was never trained or selected on); the page opens on its first frame with the peer in
view. The first screen's picture goes to test-artifacts/demo-first-screen.png.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator

import numpy as np
import pandas as pd
import pytest
from browser_support import ARTIFACTS, browser_page, free_port, live_server, needs_chromium

sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
pytestmark = needs_chromium


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory):
    from ledpretext.demo import ensure_demo

    root = tmp_path_factory.mktemp("demo")
    return ensure_demo(root / "data", root / "runs", progress=False)


@pytest.fixture(scope="module")
def page(demo, tmp_path_factory: pytest.TempPathFactory) -> Iterator[object]:
    from app.settings import Settings

    port = free_port()
    settings = Settings(
        data_dir=demo.recording.parent,
        runs_dir=demo.checkpoint.parent.parent,
        port=port,
        viser_port=None,
        cache_dir=tmp_path_factory.mktemp("demo_cache"),
    )
    with (
        live_server(settings, start_timeout_s=20) as _,
        browser_page(f"http://127.0.0.1:{port}/", 30_000) as page,
    ):
        page.wait_for_function("document.getElementById('frame').dataset.row !== ''")
        yield page


def test_the_demo_model_finds_the_robot_in_a_room_it_never_saw(demo) -> None:
    summary = json.loads((demo.evaluation / "summary.json").read_text())
    assert summary["n_visible"] > 100
    # Against the best constant guess for this very room (its own mean position and heading):
    # an untrained or collapsed model reads about 1x; the shipped one read 0.37x / 0.54x.
    table = pd.read_parquet(demo.evaluation / "per_sample.parquet")
    seen = table[table["visible"]]
    u, v, psi = (seen[c].to_numpy(float) for c in ("u_true", "v_true", "psi_true"))
    constant_uv = float(np.median(np.hypot(u - u.mean(), v - v.mean())))
    mean_psi = np.angle(np.exp(1j * psi).mean())
    constant_psi = float(np.median(np.degrees(np.abs(np.angle(np.exp(1j * (psi - mean_psi)))))))
    assert summary["E_uv_median"] <= 0.5 * constant_uv, (summary["E_uv_median"], constant_uv)
    assert summary["E_psi_median"] <= 0.7 * constant_psi, (summary["E_psi_median"], constant_psi)
    assert summary["presence_auc"] >= 0.8
    from ledpretext.checkpoint import load_checkpoint
    from ledpretext.demo import DEMO_MODEL, DEMO_SEED

    shipped = load_checkpoint(DEMO_MODEL)
    assert shipped.provenance["recipe"] == "cpu" and shipped.provenance["stage"] == "wide"
    assert shipped.provenance["command"].startswith("python benchmarks/train_demo_model.py")
    assert len(shipped.provenance["git_commit"]) >= 40
    seen = shipped.provenance["trained_on"] + shipped.provenance["selected_on"]
    seeds = {int(name.split("seed")[1].split("_")[0]) for name in seen}
    assert DEMO_SEED not in seeds
    assert DEMO_MODEL.stat().st_size < 400_000  # small enough to keep in the repository


def test_the_first_screen_shows_the_prediction_on_the_robot(page, demo) -> None:
    assert page.input_value("#checkpoint") == "demo/best.safetensors"
    row = int(page.get_attribute("#frame", "data-row"))
    maps = page.evaluate(
        f"""async () => (await fetch(`/api/maps?recording=demo.mcap&row={row}`
        + `&checkpoint=demo/best.safetensors`)).json()"""
    )
    truth, readout = maps["frame"]["truth"], maps["readout"]
    assert truth["visible"] and readout["in_view"]
    error = math.hypot(readout["u"] - truth["u"], readout["v"] - truth["v"])
    assert error <= 25.0, (row, error)
    page.wait_for_timeout(300)
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "demo-first-screen.png"))
    assert page.errors == []


def test_the_train_form_offers_the_recipe_first_and_folds_the_rest(page) -> None:
    page.click(".tabs button[data-tab='train']")
    form = page.locator("#train-form")
    # The run's name (the page's own field), then the recipe before every config field.
    fields = form.locator(".field")
    assert [fields.nth(k).get_attribute("data-field") for k in range(2)] == ["name", "recipe"]
    visible = form.locator(".field:visible").count()
    assert 0 < visible <= 25
    folded = form.locator("details.advanced .field").count()
    assert folded > 30  # every other field is there, folded
    # Another recipe: its first stage's values replace the folded fields' defaults.
    page.select_option("#train-form .field[data-field='recipe'] select", "paper")
    page.wait_for_selector("#train-form[data-recipe='paper']", state="attached")
    builder = "#train-form .field[data-field='model.builder'] select"
    assert page.input_value(builder) == "paper"
    assert form.locator(".field[data-field='recipe'] select").input_value() == "paper"
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "train-form-recipe.png"), full_page=True)
    assert page.errors == []
