"""Audit jobs: `ledpretext audit` started from the dashboard's API as a job of the job list (with
its progress), its findings then served to the Audit tab; the launch's refusals; the command
line a stored config becomes; progress read from the job's log; and the Audit tab's "Run audit"
in a real headless Chromium.

Every wait polls for a state with a generous timeout; nothing asserts on durations.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest
from browser_support import ARTIFACTS, browser_page, free_port, live_server, needs_chromium
from test_app_site import Site, dashboard_site
from test_jobs import JSON, WAIT_S, Workspace, client_for, make_workspace, wait_until

from app.jobs.forms import audit_argv
from app.jobs.service import audit_progress
from app.jobs.store import JobRecord
from ledpretext.audit.run import AuditConfig
from ledpretext.configio import to_dict

TERMINAL = {"succeeded", "failed", "cancelled"}
# A quick audit of the tiny recording: no frame decoding pass, one prediction per row.
QUICK = {"images": False, "flip_tta": False, "bootstrap": 20, "batch_size": 16}


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Site:
    return dashboard_site(tmp_path_factory)


@pytest.fixture
def workspace(site: Site, tmp_path: Path) -> Workspace:
    return make_workspace(site, tmp_path)


def launch(client, ws: Workspace, **body: Any):
    request = {"recording": ws.recording, "checkpoints": [ws.checkpoint], "options": QUICK}
    return client.post("/api/audit/jobs", json=request | body)


def test_an_audit_job_runs_listed_with_progress_and_its_findings_open(workspace) -> None:
    ws = workspace
    with client_for(ws) as client:
        r = launch(client, ws)
        assert r.status_code == 201, r.text
        job = r.json()
        assert job["kind"] == "audit" and job["state"] in ("queued", "running")
        assert job["config"]["recording"] == ws.recording
        listed = client.get("/api/jobs").json()
        assert [j["id"] for j in listed if j["kind"] == "audit"] == [job["id"]]
        phases: set[str] = set()

        def ended() -> dict[str, Any] | None:
            view = client.get(f"/api/jobs/{job['id']}").json()
            if view["progress"] is not None:
                phases.add(view["progress"]["phase"])
                assert 0.0 <= view["progress"]["fraction"] <= 1.0
            return view if view["state"] in TERMINAL else None

        done = wait_until(ended, "the audit job to end")
        log = client.get(f"/api/jobs/{job['id']}/log").json()["lines"]
        assert done["state"] == "succeeded", (done["error"], log[-20:])
        assert done["progress"]["phase"] == "done" and done["progress"]["fraction"] == 1.0
        assert phases & {"loading", "predicting", "auditing", "done"}
        outputs = done["outputs"]
        assert outputs["audit_of"] == ws.recording
        assert isinstance(outputs["audit_run"], int) and isinstance(outputs["findings"], int)
        # The Audit tab's request: the latest audit of the recording is this job's.
        page = client.get("/api/audit/findings", params={"recording": ws.recording}).json()
        assert page["run"]["id"] == outputs["audit_run"]
        assert page["run"]["checkpoints"] == [ws.checkpoint]
        assert page["total"] == outputs["findings"]
        assert any("audit of" in line for line in log)


def test_audit_launches_are_refused_naming_the_field(workspace) -> None:
    ws = workspace
    with client_for(ws) as client:
        cases = [
            ({"recording": "nope.mcap"}, "recording"),
            ({"checkpoints": ["tiny/missing.safetensors"]}, "checkpoint"),
            ({"checkpoints": ["../outside.safetensors"]}, "checkpoint"),
            ({"options": {"store": "/tmp/elsewhere.sqlite"}}, "store"),
            ({"options": {"progress": False}}, "progress"),
            ({"options": {"min_posterior": 2.0}}, "min_posterior"),
            ({"options": {"no_such_option": 1}}, "no_such_option"),
            ({"name": "../x"}, "name"),
        ]
        for body, field in cases:
            r = launch(client, ws, **body)
            assert r.status_code == 422, (body, r.text)
            assert r.json()["field"] == field, (body, r.json())
        assert client.get("/api/jobs").json() == []  # nothing was queued
        first = launch(client, ws)
        assert first.status_code == 201, first.text
        again = launch(client, ws)  # the same recording while the first is queued or running
        assert again.status_code == 422 and again.json()["field"] == "recording"
        cancelled = client.post(f"/api/jobs/{first.json()['id']}/cancel", headers=JSON)
        assert cancelled.status_code == 200, cancelled.text


def test_the_generic_jobs_route_launches_audits_too(workspace) -> None:
    ws = workspace
    with client_for(ws) as client:
        config = {"recording": ws.recording, "checkpoint": ws.checkpoint} | QUICK
        checked = client.post("/api/jobs/audit/check", json={"config": config})
        assert checked.status_code == 200, checked.text
        assert checked.json()["kind"] == "audit"
        assert checked.json()["config"]["config"]["images"] is False


def test_a_stored_audit_config_becomes_the_cli_flags(tmp_path: Path) -> None:
    config = AuditConfig(
        checkpoint=(tmp_path / "a.safetensors", tmp_path / "b.safetensors"),
        store=tmp_path / "ledpretext.sqlite",
        images=False,
        min_posterior=0.8,
    )
    stored = {"recording": "r.mcap", "recording_file": "/data/r.mcap", "config": to_dict(config)}
    argv = audit_argv(stored)
    assert argv[0] == "/data/r.mcap"
    flags = " ".join(argv[1:])
    assert f"--checkpoint {tmp_path}/a.safetensors {tmp_path}/b.safetensors" in flags
    assert f"--store {tmp_path}/ledpretext.sqlite" in flags
    assert "--no-images" in argv and "--min-posterior" in argv
    assert "--flip-tta" not in flags and "--bootstrap" not in flags  # defaults stay implicit
    from ledpretext.cli import COMMANDS

    assert "audit" in COMMANDS


def test_audit_progress_follows_the_prediction_bar_in_the_log(tmp_path: Path) -> None:
    log = tmp_path / ".jobs" / "j" / "log.txt"
    log.parent.mkdir(parents=True)
    now = time.time()
    job = JobRecord(
        id="0" * 12, kind="audit", state="running", name="a", config={}, out_dir="audits/r",
        log_path=".jobs/j/log.txt", metrics_path=None, created_at=now - 5, started_at=now - 4,
    )  # fmt: skip
    log.write_text("$ python -m ledpretext.cli audit r.mcap\n")
    assert audit_progress(job, tmp_path, now).phase == "loading"
    bars = "".join(
        f"\rpredict: {p:3d}%|###       | {n}/200 [00:0{k}<00:05, 40.0row/s]"
        for k, (p, n) in enumerate([(10, 20), (50, 100)])
    )
    log.write_text(log.read_text() + bars)
    progress = audit_progress(job, tmp_path, now)
    assert (progress.phase, progress.step, progress.steps) == ("predicting", 100, 200)
    assert progress.fraction == pytest.approx(0.45)
    log.write_text(log.read_text() + "\rpredict: 100%|##########| 200/200 [00:05<00:00]\r")
    assert audit_progress(job, tmp_path, now).phase == "auditing"


@needs_chromium
def test_the_audit_tab_runs_an_audit_job_and_shows_its_findings(workspace) -> None:
    pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    from app.settings import Settings

    ws = workspace
    port = free_port()
    settings = Settings(data_dir=ws.data, runs_dir=ws.runs, port=port, viser_port=None,
                        cache_dir=ws.runs.parent / "cache")  # fmt: skip
    with (
        live_server(settings, start_timeout_s=30) as app,
        browser_page(f"http://127.0.0.1:{port}/", 30_000) as page,
    ):
        page.click(".tabs button[data-tab='audit']")
        page.wait_for_selector("#audit-table[data-loaded]")
        assert page.input_value("#audit-checkpoint") == ws.checkpoint  # the viewer's model
        page.click("#audit-start")
        page.wait_for_selector("#audit-job[data-state]")
        jobs = app.state.services.jobs
        [job] = jobs.list()
        assert job.kind == "audit" and job.config["recording"] == ws.recording
        page.wait_for_selector("#audit-job[data-state='succeeded']", timeout=WAIT_S * 1000)
        run = jobs.get(job.id).outputs["audit_run"]
        # Its findings replace the "no audit yet" line without a reload.
        page.wait_for_function(
            f"window.__dash.audit.run && window.__dash.audit.run.id === {run}", timeout=60_000
        )
        assert f"audit #{run}" in page.text_content("#audit-run")
        assert f"audit #{run}" in page.text_content("#audit-job")
        page.screenshot(path=str(ARTIFACTS / "audit-job.png"))
        assert page.errors == []
