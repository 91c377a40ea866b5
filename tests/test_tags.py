"""Per-sample tags of the error browser (stored in the runs folder's SQLite file beside the jobs'
and audits' tables), the tag filter of /api/samples, the exclusion list made of tags (read back
as `train --data.exclude` reads it), and the plot data behind the Plots tab's charts.
"""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from test_app import make_client
from test_app_site import Site, dashboard_site

from app.db import db_path
from app.jobs.store import JobStore
from app.services.tags import TagStore
from ledpretext.config import check_exclusion_list
from ledpretext.data import read_exclusions


@pytest.fixture
def site(tmp_path_factory: pytest.TempPathFactory, tmp_path: Path) -> Site:
    """A copy of the session's site: tags and exclusion lists written here stay here."""
    shared = dashboard_site(tmp_path_factory)
    root = tmp_path / "site"
    shutil.copytree(shared.data, root / "data")
    shutil.copytree(shared.runs, root / "runs", ignore=shutil.ignore_patterns("*.sqlite*"))
    return Site(root, root / "data", root / "runs", shared.recording, shared.checkpoint,
                shared.mismatch, shared.eval)  # fmt: skip


@pytest.fixture
def client(site: Site, tmp_path: Path):
    with make_client(site, tmp_path) as c:
        yield c


def tag(client: TestClient, site: Site, row: int, value: str | None, note: str = ""):
    body = {"recording": site.recording, "row": row, "tag": value, "note": note}
    return client.put("/api/tags", json=body)


def page(client: TestClient, site: Site, **params) -> dict:
    query = {"eval": site.eval, "sort": "row", "limit": 500} | params
    response = client.get("/api/samples", params=query)
    assert response.status_code == 200, response.text
    return response.json()


def test_tags_join_an_existing_store_without_touching_its_tables(tmp_path: Path) -> None:
    path = db_path(tmp_path)
    JobStore(path)  # a runs folder whose file already holds the jobs' tables
    with sqlite3.connect(path) as conn:
        before = conn.execute("SELECT version FROM schema_version WHERE component='job'").fetchone()
    store = TagStore(path)
    store.set("a.mcap", 3, "bad", "LEDs mislabelled")
    store.set("a.mcap", 4, None, "only a note")
    # A second store on the same file (a restarted server) sees them and migrates nothing twice.
    again = TagStore(path).of(["a.mcap"])
    assert {k: (t.tag, t.note) for k, t in again.items()} == {
        ("a.mcap", 3): ("bad", "LEDs mislabelled"),
        ("a.mcap", 4): (None, "only a note"),
    }
    with sqlite3.connect(path) as conn:
        versions = dict(conn.execute("SELECT component, version FROM schema_version").fetchall())
    assert versions["job"] == before[0] and versions["sample_tag"] == 1
    assert TagStore(path).set("a.mcap", 3, None, "") is None  # no tag, no note: removed
    assert list(TagStore(path).of(["a.mcap"])) == [("a.mcap", 4)]
    with pytest.raises(ValueError, match="tag must be one of"):
        store.set("a.mcap", 5, "maybe", "")


def test_tagged_rows_show_filter_and_survive_a_restart(
    client: TestClient, site: Site, tmp_path: Path
) -> None:
    rows = [r["row"] for r in page(client, site)["rows"]]
    bad, review = rows[2], rows[5]
    assert tag(client, site, bad, "bad", "peer hidden by the table").status_code == 200
    assert tag(client, site, review, "review").json()["tag"] == "review"
    shown = {r["row"]: (r["tag"], r["note"]) for r in page(client, site)["rows"]}
    assert shown[bad] == ("bad", "peer hidden by the table") and shown[review] == ("review", "")
    assert shown[rows[0]] == (None, "")
    assert [r["row"] for r in page(client, site, tag="bad")["rows"]] == [bad]
    assert {r["row"] for r in page(client, site, tag="tagged")["rows"]} == {bad, review}
    untagged = page(client, site, tag="untagged")
    assert untagged["total"] == page(client, site)["total"] - 2
    assert bad not in {r["row"] for r in untagged["rows"]}
    # A new server on the same runs folder reads them back.
    with make_client(site, tmp_path / "again") as fresh:
        listed = fresh.get("/api/tags", params={"recording": site.recording}).json()
    assert [(t["row"], t["tag"]) for t in listed] == sorted([(bad, "bad"), (review, "review")])
    cleared = tag(client, site, review, None)
    assert cleared.status_code == 200 and cleared.json()["tag"] is None
    assert [r["row"] for r in page(client, site, tag="tagged")["rows"]] == [bad]


def test_bad_tag_requests_are_refused(client: TestClient, site: Site) -> None:
    assert tag(client, site, 0, "maybe").status_code == 422
    assert tag(client, site, 10**6, "bad").status_code == 404
    hostile = {"recording": "../tiny.mcap", "row": 0, "tag": "bad", "note": ""}
    assert client.put("/api/tags", json=hostile).status_code == 400
    assert client.get("/api/samples", params={"eval": site.eval, "tag": "odd"}).status_code == 422


def test_tags_export_as_an_exclusion_list_train_reads(client: TestClient, site: Site) -> None:
    rows = [r["row"] for r in page(client, site)["rows"]][:4]
    for row, value in zip(rows, ("bad", "bad", "review", "good"), strict=True):
        tag(client, site, row, value)
    response = client.post("/api/tags/exclusions", json={"tags": ["bad"]})
    assert response.status_code == 200, response.text
    listed = response.json()
    assert listed["id"].startswith("exclusions/") and listed["rows"] == 2
    path = site.runs / listed["id"]
    check_exclusion_list(path)  # what `train --data.exclude` checks first
    assert read_exclusions(path) == {(Path(site.recording).name, r, "") for r in rows[:2]}
    both = client.post(
        "/api/tags/exclusions", json={"tags": ["bad", "review"], "recording": site.recording}
    ).json()
    assert read_exclusions(site.runs / both["id"]) == {
        (Path(site.recording).name, r, "") for r in rows[:3]
    }
    # The Train form's list of exclusion files offers them.
    offered = {f["id"] for f in client.get("/api/audit/exclusions").json()}
    assert {listed["id"], both["id"]} <= offered


@pytest.mark.parametrize("kind", ["histograms", "heading", "distance", "leds"])
def test_plot_data_names_the_split_and_the_frames_behind_points(
    client: TestClient, site: Site, kind: str
) -> None:
    response = client.get("/api/plot_data", params={"eval": site.eval, "kind": kind})
    assert response.status_code == 200, response.text
    data = response.json()
    assert "split all" in data["title"] and "test" not in data["title"]
    assert data["panels"] and all(p["series"] for p in data["panels"])
    visible = page(client, site, visible_only=True)["total"]
    if kind == "histograms":
        counts = data["panels"][0]["series"][0]["y"]
        assert sum(counts) == visible  # every visible sample with an E_uv is in a bar
    if kind in ("heading", "distance"):
        scatter = data["panels"][0]["series"][0]
        assert scatter["pick"] and len(scatter["x"]) == len(data["samples"]) == visible
        first = data["samples"][scatter["sample"][0]]
        assert first["recording"] == site.recording and isinstance(first["row"], int)
    assert client.get("/api/plot_data", params={"eval": site.eval, "kind": "x"}).status_code == 400
