"""The audit review API: findings, reviews, exclusion lists; and `run_audit` with a real checkpoint.

The audit site copies the dashboard site's recording and checkpoint and stores an audit made
from synthetic predictions (the labels, with a few LED messages and frames contradicted), so the
review has findings of known rows without a trained model that finds them.
"""

from __future__ import annotations

import shutil
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from fastapi.testclient import TestClient
from test_app_site import dashboard_site

from app.main import create_app
from app.settings import Settings
from ledpretext.audit import AuditConfig, AuditStore, audit_index, run_audit
from ledpretext.audit.findings import CALIBRATION, Finding
from ledpretext.audit.leds import message_ids
from ledpretext.audit.predictions import predict_rows
from ledpretext.data import read_exclusions
from ledpretext.recording import Recording

LOCAL = "http://127.0.0.1"


@dataclass(frozen=True)
class AuditSite:
    data: Path
    runs: Path
    recording: str  # id in data
    checkpoint: str  # id in runs
    store: Path
    contradicted: frozenset[tuple[int, str]]  # (row, LED) whose label the predictions contradict
    example_row: int  # of the row-less calibration finding


_site: AuditSite | None = None
_lock = threading.Lock()


def synthetic_predictions(
    index: pd.DataFrame, led_names: tuple[str, ...], events: dict, seed: int = 0
) -> tuple[pd.DataFrame, set[tuple[int, str]]]:
    """Predictions that agree with the labels, except on the facing rows of one LED message for
    each of three LEDs (as if those messages had been flipped)."""
    rng = np.random.default_rng(seed)
    pred = pd.DataFrame({"row": index["row"], "held_out": True})
    messages = message_ids(index, events)
    visible = index["visible"].to_numpy(bool)
    contradicted: set[tuple[int, str]] = set()
    for j, name in enumerate(led_names):
        label = index[f"led_{name}"].to_numpy()
        z = np.where(label == 1, 3.0, -3.0) + rng.normal(0, 0.8, len(index))
        if j < 3:
            facing = index[f"facing_{name}"].to_numpy(bool) & visible & (label >= 0)
            ids, counts = np.unique(messages[facing], return_counts=True)
            chosen = ids[counts >= 2][j]  # a different message for each LED
            rows = np.flatnonzero(facing & (messages == chosen))
            z[rows] = -z[rows]
            contradicted |= {(int(index["row"].iloc[r]), name) for r in rows}
        pred[f"led_{name}_prob"] = 1 / (1 + np.exp(-z))
    presence = np.where(visible, 0.5, -3.0) + rng.normal(0, 0.4, len(index))
    pred["p_peak"] = 1 / (1 + np.exp(-presence))
    pred["u_pred"] = index["u"] + rng.normal(0, 2, len(index))
    pred["v_pred"] = index["v"] + rng.normal(0, 2, len(index))
    return pred, contradicted


def build_audit_site(root: Path, tmp_path_factory: pytest.TempPathFactory) -> AuditSite:
    base = dashboard_site(tmp_path_factory)
    data, runs = root / "data", root / "runs"
    (runs / "tiny").mkdir(parents=True)
    data.mkdir()
    for name in ("tiny.mcap", "tiny.mcap.index.parquet"):
        shutil.copy2(base.data / name, data / name)  # copy2 keeps the mtime: the index cache holds
    shutil.copy2(base.runs / base.checkpoint, runs / "tiny" / "best.safetensors")
    store = AuditStore(runs / "ledpretext.sqlite")
    with Recording.open(data / "tiny.mcap") as rec:
        robots = sorted(rec.robots)
        events = {r: rec.led_events(r) for r in robots}
        pred, contradicted = synthetic_predictions(rec.index, rec.led_names, events)
        result = audit_index(
            rec.index,
            led_names=rec.led_names,
            led_events=events,
            poses={r: rec.poses(r) for r in robots},
            cameras=rec.cameras,
            predictions=pred,
            read_jpeg=rec.jpeg,
        )
        example = int(
            rec.index.loc[rec.index["visible"] & (rec.index["camera"] == "RM1"), "row"].iloc[3]
        )
    calibration = Finding(
        CALIBRATION, 0.97, "the model's position sits (+8.0, -2.0) px from the projection "
        "(a test finding)", camera="RM1", data={"example_row": example},
    )  # fmt: skip
    store.save_run(
        data / "tiny.mcap",
        [*result.findings, calibration],
        started_at="2024-01-01T00:00:00Z",
        checkpoints=[str(runs / "tiny" / "best.safetensors")],
        summary=result.summary,
    )
    return AuditSite(
        data, runs, "tiny.mcap", "tiny/best.safetensors", store.path,
        frozenset(contradicted), example,
    )  # fmt: skip


def audit_site(tmp_path_factory: pytest.TempPathFactory) -> AuditSite:
    """The session's audit site (built on first use; the browser test shares it)."""
    global _site
    with _lock:
        if _site is None:
            _site = build_audit_site(tmp_path_factory.mktemp("audit_site"), tmp_path_factory)
        return _site


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> AuditSite:
    return audit_site(tmp_path_factory)


@pytest.fixture
def client(site: AuditSite, tmp_path: Path):
    settings = Settings(
        data_dir=site.data, runs_dir=site.runs, viser_port=None, cache_dir=tmp_path / "cache"
    )
    with TestClient(create_app(settings), base_url=LOCAL) as c:
        yield c


def findings(client: TestClient, site: AuditSite, **params) -> dict:
    r = client.get("/api/audit/findings", params={"recording": site.recording, **params})
    assert r.status_code == 200, r.text
    return r.json()


def test_the_latest_audit_is_listed_with_counts_and_a_known_finding(client, site) -> None:
    page = findings(client, site, limit=500)
    run = page["run"]
    assert run["recording"] == "tiny.mcap" and run["checkpoints"] == [site.checkpoint]
    counts = page["counts"]
    assert counts["led_label"]["unreviewed"] == counts["led_label"]["total"]
    assert sum(c["total"] for c in counts.values()) == page["total"]
    led = [f for f in page["findings"] if f["kind"] == "led_label"]
    found = {(f["row"], f["subject"]) for f in led}
    # 45 s hold few LED messages per LED: not every contradicted one is sure enough to be found,
    # but what is found is what was contradicted (detection power is tested in test_audit.py).
    assert len(found & site.contradicted) >= 5 and len(found - site.contradicted) <= 2
    assert all(f["overlays"] == ["led", "gt", "pred"] and f["led"] == f["subject"] for f in led)
    scores = [f["score"] for f in page["findings"]]
    assert scores == sorted(scores, reverse=True)
    calibration = next(f for f in page["findings"] if f["kind"] == "calibration")
    assert calibration["row"] is None and calibration["open_row"] == site.example_row
    assert calibration["overlays"] == ["p", "gt", "pred"] and calibration["t_s"] is None
    kinds = client.get("/api/audit/kinds").json()
    assert {"led_label", "mocap_gap", "calibration"} <= {k["name"] for k in kinds}
    runs = client.get("/api/audit/runs", params={"recording": site.recording}).json()
    assert runs[0]["id"] == run["id"]


def test_filters_sorting_and_paging(client, site) -> None:
    only = findings(client, site, kind="led_label", min_score=0.9, sort="row", desc=False)
    rows = [f["row"] for f in only["findings"]]
    assert rows == sorted(rows) and all(f["score"] >= 0.9 for f in only["findings"])
    assert {f["kind"] for f in only["findings"]} == {"led_label"}
    first, second = findings(client, site, limit=2), findings(client, site, limit=2, offset=2)
    assert first["total"] == second["total"] and first["findings"] != second["findings"]
    for params, status in (
        ({"sort": "explanation"}, 400),
        ({"kind": "nonsense"}, 400),
        ({"verdict": "maybe"}, 400),
        ({"run": 999}, 404),
        ({"recording": "nope.mcap"}, 404),
        ({"recording": "../x.mcap"}, 400),
    ):
        r = client.get("/api/audit/findings", params={"recording": site.recording, **params})
        assert r.status_code == status, (params, r.text)
        assert "detail" in r.json()


def test_reviews_are_stored_with_time_and_shown(client, site) -> None:
    page = findings(client, site, kind="led_label", limit=5)
    ids = [f["id"] for f in page["findings"]]
    r = client.post("/api/audit/reviews", json={"ids": ids[:3], "verdict": "bad_label"})
    assert r.status_code == 200 and r.json() == {"updated": 3, "verdict": "bad_label"}
    client.post("/api/audit/reviews", json={"ids": ids[3:4], "verdict": "unsure"})
    after = findings(client, site, kind="led_label", limit=5)
    verdicts = {f["id"]: f["verdict"] for f in after["findings"]}
    assert [verdicts[i] for i in ids[:4]] == ["bad_label"] * 3 + ["unsure"]
    assert all(f["reviewed_at"].endswith("Z") for f in after["findings"] if f["verdict"])
    assert findings(client, site, verdict="bad_label")["total"] == 3
    assert after["counts"]["led_label"]["bad_label"] == 3
    assert (
        client.post("/api/audit/reviews", json={"ids": [10**9], "verdict": "fine"}).status_code
        == 404
    )
    assert (
        client.post("/api/audit/reviews", json={"ids": ids[:1], "verdict": "wrong"}).status_code
        == 422
    )
    assert client.post("/api/audit/reviews", json={"ids": [], "verdict": "fine"}).status_code == 422
    cleared = client.post("/api/audit/reviews", json={"ids": ids[3:4], "verdict": None})
    assert cleared.json()["verdict"] is None
    assert findings(client, site, verdict="unsure")["total"] == 0


def test_exclusion_lists_are_written_listed_and_downloaded(client, site) -> None:
    bad = findings(client, site, verdict="bad_label", limit=500)["findings"]
    assert bad, "the review test marks findings first"
    r = client.post("/api/audit/exclusions", json={"recording": site.recording, "mode": "reviewed"})
    assert r.status_code == 200, r.text
    export = r.json()
    assert export["id"] == "exclusions/tiny-reviewed.csv" and export["recordings"] == ["tiny.mcap"]
    listed = read_exclusions(site.runs / export["id"])
    led_kinds = ("led_label", "led_lag")
    expected = {("tiny.mcap", f["row"], f["subject"] if f["kind"] in led_kinds else "")
                for f in bad}  # fmt: skip
    frames = {(n, r) for n, r, led in expected if not led}
    assert listed == {e for e in expected if not e[2] or e[:2] not in frames}
    assert export["rows"] == len({(n, r) for n, r, _ in listed})
    assert export["frames"] + export["led_labels"] == len(listed)
    by_score = client.post(
        "/api/audit/exclusions",
        json={
            "recording": site.recording,
            "mode": "score",
            "min_score": 0.5,
            "kinds": ["led_label"],
        },
    ).json()
    assert by_score["id"] == "exclusions/tiny-score0.50.csv" and by_score["rows"] >= export["rows"]
    files = {f["id"]: f for f in client.get("/api/audit/exclusions").json()}
    assert set(files) == {export["id"], by_score["id"]}
    download = client.get(export["download_url"])
    assert download.status_code == 200 and download.headers["content-type"].startswith("text/csv")
    assert download.text == (site.runs / export["id"]).read_text()
    assert "ledpretext train --exclude" in download.text
    for bad_id in ("../tiny.mcap.csv", "exclusions/../../x.csv", "tiny/best.safetensors"):
        r = client.get("/api/audit/exclusions/download", params={"id": bad_id})
        assert r.status_code in (400, 404), bad_id
    r = client.post("/api/audit/exclusions", json={"recording": site.recording, "kinds": ["x"]})
    assert r.status_code == 400


def test_a_finding_frame_renders_with_its_overlays(client, site) -> None:
    f = findings(client, site, kind="led_label", limit=1)["findings"][0]
    params = {"recording": site.recording, "row": f["open_row"], "checkpoint": site.checkpoint,
              "overlays": ",".join(f["overlays"]), "led": f["led"]}  # fmt: skip
    r = client.get("/api/frame", params=params)
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"


def test_no_store_means_no_audit(site, tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    runs.mkdir()
    settings = Settings(
        data_dir=site.data, runs_dir=runs, viser_port=None, cache_dir=tmp_path / "c"
    )
    with TestClient(create_app(settings), base_url=LOCAL) as c:
        page = c.get("/api/audit/findings", params={"recording": site.recording}).json()
        assert page["run"] is None and page["total"] == 0
        assert c.get("/api/audit/runs", params={"recording": site.recording}).json() == []
        assert c.post("/api/audit/reviews", json={"ids": [1], "verdict": "fine"}).status_code == 404
        assert c.get("/api/audit/exclusions").json() == []
        schema = c.get("/openapi.json").json()
    assert {"/api/audit/findings", "/api/audit/reviews", "/api/audit/exclusions"} <= set(
        schema["paths"]
    )
    assert {"AuditFindingPage", "ReviewRequest", "ExclusionExport"} <= set(
        schema["components"]["schemas"]
    )


def test_run_audit_with_a_checkpoint_predicts_every_row(
    site, tmp_path: Path, tmp_path_factory: pytest.TempPathFactory
) -> None:
    base = dashboard_site(tmp_path_factory)  # the recording the checkpoint was trained on
    store = tmp_path / "ledpretext.sqlite"
    checkpoint = base.runs / base.checkpoint
    config = AuditConfig(checkpoint=(checkpoint,), store=store, bootstrap=20, progress=False)
    run_id, result = run_audit(base.data / base.recording, config)
    with Recording.open(base.data / base.recording) as rec:
        n = len(rec.index)
    predictions = result.summary["predictions"]
    assert predictions["rows"] == n
    # The checkpoint trained on the train blocks of this recording: the rest is held out.
    assert 0.2 < predictions["held_out_share"] < 0.95
    assert "training split recomputed" in result.summary["checkpoint_notes"][0]
    # Its validation rows are in the audited recording itself: no independent reference offset.
    assert "no reference offset" in result.summary["checkpoint_notes"][1]
    assert {e["camera"] for e in result.summary["clock_offsets"]} == {"RM1", "RM2"}
    run = AuditStore(store).run(run_id)
    assert run.checkpoints == [str(checkpoint.resolve())]
    assert run.summary["counts"] == result.counts()
    # A copy elsewhere with the same name cannot be told from it: every row counts as in-sample.
    _, copy = run_audit(site.data / site.recording, config)
    assert copy.summary["predictions"]["held_out_share"] == 0.0
    assert "elsewhere" in copy.summary["checkpoint_notes"][0]
    # The original is another file: the model's own offset comes from its rows there (one
    # recording: no spread between recordings to tolerate).
    assert "own offset on" in copy.summary["checkpoint_notes"][1]
    assert "too few recordings for its spread" in copy.summary["checkpoint_notes"][1]


def test_predict_rows_with_the_flip_keeps_position_and_presence_of_the_plain_pass(
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    base = dashboard_site(tmp_path_factory)
    checkpoint = base.runs / base.checkpoint
    with Recording.open(base.data / base.recording) as rec:
        plain, _ = predict_rows(rec, [checkpoint])
        flip, notes = predict_rows(rec, [checkpoint], flip_tta=True)
        names = rec.led_names
    assert not any("without the test-time flip" in n for n in notes)
    for column in ("u_pred", "v_pred", "p_peak", "p_max_logit"):
        assert np.array_equal(plain[column].to_numpy(), flip[column].to_numpy()), column
    assert np.isfinite(flip["p_max_logit"]).all()
    # Heading and LED probabilities are the mean of the two readouts: they move, within range.
    assert not np.allclose(plain["psi_pred"], flip["psi_pred"])
    leds = [f"led_{k}_prob" for k in names]
    assert not np.allclose(plain[leds], flip[leds])
    assert ((flip[leds] >= 0) & (flip[leds] <= 1)).all().all()
