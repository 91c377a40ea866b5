"""Runs comparison: replicas grouped into Table I rows (pure and over the API), the point plot,
the frames where checkpoint B is worse than A, the P difference map, checkpoint evolution.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd
import pytest
from test_app_site import Site, dashboard_site
from test_jobs import Workspace, client_for, make_workspace

from app.services.compare import (
    EvalItem,
    group_replicas,
    p_on_frame,
    rank_frames,
    render_p_difference,
)
from app.services.inference import FrameMaps
from ledpretext.checkpoint import load_checkpoint, save_checkpoint
from ledpretext.predictor import load_model

# ============================================================================================
# Pure parts
# ============================================================================================


def item(eval_id: str, run: str, seed: int = 0, lr: float = 2e-3, kind: str = "pretext",
         checkpoint: str = "best", split: str = "test") -> EvalItem:  # fmt: skip
    config = {"seed": seed, "run_dir": f"/runs/{run}", "loss": {"kind": kind},
              "optim": {"lr": lr, "epochs": 15}, "data": {"recordings": ["/d/a.mcap"]}}  # fmt: skip
    return EvalItem(eval_id, run, config, checkpoint, split, ("a.mcap",))


def test_replicas_differ_only_in_the_seed_and_labels_say_what_differs() -> None:
    groups = group_replicas([
        item("r0/eval/t", "r0", seed=0),
        item("r1/eval/t", "r1", seed=1),
        item("fast/eval/t", "fast", lr=1e-2),
        item("ub/eval/t", "ub", kind="upperbound"),
        item("r0/eval/t-last", "r0", checkpoint="last"),
        item("r0/eval/again", "r0", seed=0),  # the same run again is no replica
    ])  # fmt: skip
    members = {label: [m.eval_id for m in items] for label, items in groups.items()}
    assert members == {
        "Pretext (checkpoint=best, optim.lr=0.002)": ["r0/eval/t", "r1/eval/t"],
        "Pretext (checkpoint=best, optim.lr=0.01)": ["fast/eval/t"],
        "Upperbound": ["ub/eval/t"],
        "Pretext (checkpoint=last, optim.lr=0.002)": ["r0/eval/t-last"],
        "Pretext (checkpoint=best, optim.lr=0.002) · r0/eval/again": ["r0/eval/again"],
    }


def per_sample(
    rows: list[int], e_uv: list[float], visible: list[bool] | None = None
) -> pd.DataFrame:
    n = len(rows)
    return pd.DataFrame({
        "row": rows, "t_ns": np.arange(n) * 10**9, "camera": ["RM1"] * n,
        "visible": visible or [True] * n, "E_uv": e_uv, "E_psi": [10.0] * n,
    })  # fmt: skip


def test_rank_frames_lists_where_b_is_worse_first() -> None:
    a = per_sample([0, 1, 2, 3, 4], [5.0, 5.0, 5.0, 5.0, 5.0])
    b = per_sample([1, 2, 3, 4, 5], [50.0, 4.0, 25.0, np.nan, 1.0], [True, True, True, True, True])
    ranked = rank_frames(a, b, "E_uv")
    assert ranked["row"].tolist() == [1, 3, 2]  # only frames both cover with finite errors
    assert ranked["delta"].tolist() == [45.0, 20.0, -1.0]


def fake_maps(
    p: np.ndarray, stride: int = 8, input_size: tuple[int, int] | None = None
) -> FrameMaps:
    h, w = p.shape
    zeros = np.zeros_like(p)
    size = input_size or (w * stride, h * stride)
    return FrameMaps(p, p / p.sum(), zeros, zeros + 1, np.zeros((4, h, w), np.float32),
                     np.zeros(2), 0.0, np.zeros(4), (stride, stride), size)  # fmt: skip


def test_p_difference_shows_where_each_checkpoint_believes_more() -> None:
    p_a = np.full((9, 16), 0.05, np.float32)
    p_b = p_a.copy()
    p_a[2, 3] = 0.95  # A believes top left, B bottom right
    p_b[7, 12] = 0.95
    frame = np.full((90, 160, 3), 128, np.uint8)
    on_a = p_on_frame(fake_maps(p_a), 160, 90)
    assert on_a.shape == (90, 160) and on_a[2 * 10 + 5, 3 * 10 + 5] == pytest.approx(0.95)
    image = render_p_difference(frame, on_a, p_on_frame(fake_maps(p_b), 160, 90), out_width=640)
    assert image.shape == (360, 640, 3)
    blue_a = image[int((2.5 / 9) * 360), int((3.5 / 16) * 640)]
    red_b = image[int((7.5 / 9) * 360), int((12.5 / 16) * 640)]
    assert blue_a[0] > blue_a[2] + 60  # BGR: blue where A's P is higher
    assert red_b[2] > red_b[0] + 60  # red where B's is higher
    # A grid that stops short of the frame leaves the rest uncoloured.
    short = p_on_frame(fake_maps(np.ones((4, 8), np.float32), 16, (160, 90)), 160, 90)
    assert np.isnan(short[80, 150]) and short[10, 10] == 1.0


# ============================================================================================
# Over the API, on copies of the dashboard site's run
# ============================================================================================


def copy_run(ws: Workspace, name: str, change: dict[str, Any], worse_rows: int = 0) -> str:
    """A copy of run `tiny` as run `name`: its checkpoint's config changed (e.g. another seed),
    its evaluation copied and pointed at the copy (E_uv raised on the first `worse_rows`)."""
    site_ckpt = load_checkpoint(ws.runs / "tiny" / "best.safetensors")
    config = json.loads(json.dumps(site_ckpt.config))
    for key, value in change.items():
        node = config
        *parents, last = key.split(".")
        for part in parents:
            node = node[part]
        node[last] = value
    model = load_model(site_ckpt)
    target = ws.runs / name / "best.safetensors"
    save_checkpoint(target, model, config, site_ckpt.robot, site_ckpt.epoch)
    return copy_eval(ws, "tiny/eval/all", target, f"{name}/eval/all", worse_rows)


def copy_eval(
    ws: Workspace, source: str, checkpoint: Path, target: str, worse_rows: int = 0
) -> str:
    out = ws.runs / target
    shutil.copytree(ws.runs / source, out)
    summary = json.loads((out / "summary.json").read_text())
    summary["checkpoint"] = str(checkpoint)
    (out / "summary.json").write_text(json.dumps(summary))
    if worse_rows:
        table = pd.read_parquet(out / "per_sample.parquet")
        visible = table.index[table["visible"]][:worse_rows]
        table.loc[visible, "E_uv"] += 100.0 + np.arange(len(visible))
        table.to_parquet(out / "per_sample.parquet", index=False)
    return target


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Site:
    return dashboard_site(tmp_path_factory)


@pytest.fixture
def compared(site: Site, tmp_path: Path) -> Workspace:
    workspace = make_workspace(site, tmp_path)
    # The site's evaluation of tiny/best, and two more "runs": a replica and a slower one.
    shutil.copytree(site.runs / "tiny" / "eval", workspace.runs / "tiny" / "eval")
    shutil.copytree(site.runs / "twoled", workspace.runs / "twoled")  # another LED layout
    copy_run(workspace, "tiny-s1", {"seed": 1}, worse_rows=5)
    copy_run(workspace, "tiny-lr", {"optim.lr": 0.01})
    return workspace


def test_table_one_over_the_api_groups_replicas(compared: Workspace) -> None:
    evals = ["tiny/eval/all", "tiny-s1/eval/all", "tiny-lr/eval/all"]
    with client_for(compared, jobs=False) as client:
        response = client.get("/api/compare/table", params={"eval": evals, "bootstrap": 50})
        assert response.status_code == 200, response.text
        rows = {r["model"]: r for r in response.json()["rows"]}
        assert len(rows) == 2
        replicas = next(r for r in rows.values() if r["replicas"] == 2)
        assert replicas["members"] == ["tiny/eval/all", "tiny-s1/eval/all"]
        assert replicas["E_uv_lo"] <= replicas["E_uv"] <= replicas["E_uv_hi"]
        medians = [float(x) for x in replicas["E_uv_replicas"].split(", ")]
        assert replicas["E_uv"] == pytest.approx(np.mean(medians), abs=0.051)
        other = next(label for label, r in rows.items() if r["replicas"] == 1)
        assert "optim.lr=0.01" in other
        assert "| Model | E_uv [px]" in response.json()["markdown"]
        plot = client.get("/api/compare/plot", params={"eval": evals, "bootstrap": 50})
        assert plot.headers["content-type"] == "image/png"
        image = cv2.imdecode(np.frombuffer(plot.content, np.uint8), cv2.IMREAD_COLOR)
        assert image is not None and image.shape[1] > 500
        assert client.get("/api/compare/table").status_code == 400
        assert client.get("/api/compare/table", params={"eval": "../x"}).status_code == 400
        assert client.get("/api/compare/table", params={"eval": "nope/eval/x"}).status_code == 404


def test_frames_where_b_is_worse_and_the_p_difference(compared: Workspace, site: Site) -> None:
    params = {"recording": compared.recording, "a": "tiny/best.safetensors",
              "b": "tiny-s1/best.safetensors"}  # fmt: skip
    with client_for(compared, jobs=False) as client:
        ranking = client.get("/api/compare/frames", params=params)
        assert ranking.status_code == 200, ranking.text
        body = ranking.json()
        assert body["b_eval"] == "tiny-s1/eval/all" and body["worse"] == 5
        assert [r["delta"] for r in body["rows"]] == pytest.approx([104, 103, 102, 101, 100])
        assert body["rows"][0]["E_uv_b"] == pytest.approx(body["rows"][0]["E_uv_a"] + 104)
        missing = client.get("/api/compare/frames", params=params | {"b": site.mismatch})
        assert missing.status_code == 404 and "evaluate it first" in missing.json()["detail"]
        hostile = client.get("/api/compare/frames", params=params | {"a": "../x.safetensors"})
        assert hostile.status_code == 400

        row = body["rows"][0]["row"]
        diff = client.get("/api/compare/pdiff", params=params | {"row": row})
        assert diff.status_code == 200 and diff.headers["content-type"] == "image/png"
        image = cv2.imdecode(np.frombuffer(diff.content, np.uint8), cv2.IMREAD_COLOR)
        assert image.shape[:2] == (360, 640)  # 160x90 shown at 640
        mismatch = client.get(
            "/api/compare/pdiff", params=params | {"row": row, "b": site.mismatch}
        )
        assert mismatch.status_code == 409 and "LED layout mismatch" in mismatch.json()["detail"]
        out_of_range = client.get("/api/compare/pdiff", params=params | {"row": 10**6})
        assert out_of_range.status_code == 404


def test_evolution_lists_a_runs_epoch_checkpoints(compared: Workspace) -> None:
    with client_for(compared, jobs=False) as client:
        body = client.get("/api/compare/evolution", params={"run": "tiny"}).json()
        assert [c["checkpoint"] for c in body["checkpoints"]] == [
            "tiny/checkpoints/epoch_001.safetensors"
        ]
        assert body["checkpoints"][0]["epoch"] == 1
        assert body["checkpoints"][0]["metrics"]["train_loss"] > 0
        for run in ("nope", "../tiny", "/etc"):
            assert client.get("/api/compare/evolution", params={"run": run}).status_code == 404
