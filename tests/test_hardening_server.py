"""Hardening of the dashboard server (issue 32): hostile requests never read or write outside the
data and runs folders (audited opens), cross-site requests change nothing, a full disk answers
a clear error, fan-out is capped, the 3D scene takes exactly its port, and no error the browser
gets names an absolute server path.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from test_app_site import Site, dashboard_site
from test_jobs import Workspace, client_for, make_workspace, train_config

from app.jobs.store import JobStore
from app.settings import Settings
from ledpretext.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
JSON = {"Content-Type": "application/json"}


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Site:
    return dashboard_site(tmp_path_factory)


@pytest.fixture
def workspace(site: Site, tmp_path: Path) -> Workspace:
    ws = make_workspace(site, tmp_path)
    shutil.copytree(site.runs / "tiny" / "eval", ws.runs / "tiny" / "eval")
    return ws


@pytest.fixture
def client(workspace: Workspace) -> Iterator[TestClient]:
    with client_for(workspace) as c:
        yield c


def absolute_paths(text: str) -> list[str]:
    """Absolute POSIX paths of two segments or more in `text`."""
    return re.findall(r"(?:^|[\s'\"(])(/[^\s'\"/]+/[^\s'\"]*)", text)


# ============================================================================================
# 13, 14: a sentinel folder outside data/ and runs/ is never opened, listed or written
# ============================================================================================

_watched: list[str] = []  # real paths whose opens are recorded while a test audits
_seen: list[tuple[str, str]] = []


def _audit(event: str, args: tuple[Any, ...]) -> None:
    if not _watched or event not in ("open", "os.listdir", "os.scandir", "sqlite3.connect"):
        return
    target = args[0] if args else None
    if isinstance(target, bytes):
        target = target.decode(errors="replace")
    if not isinstance(target, str | os.PathLike):
        return
    real = os.path.realpath(os.fspath(target))
    if any(real == w or real.startswith(w + os.sep) for w in _watched):
        _seen.append((event, real))


sys.addaudithook(_audit)  # hooks cannot be removed: it records only while `_watched` is set


@contextlib.contextmanager
def audited(*paths: Path) -> Iterator[list[tuple[str, str]]]:
    """Opens (and listings) of anything below `paths` made inside the block."""
    _seen.clear()
    _watched[:] = [os.path.realpath(p) for p in paths]
    try:
        yield _seen
    finally:
        _watched.clear()


def snapshot(folder: Path) -> dict[str, bytes]:
    out = {}
    for path in sorted(folder.rglob("*")):
        if path.is_file() and not path.is_symlink():
            out[path.relative_to(folder).as_posix()] = path.read_bytes()
    return out


def checkpoint_naming(ws: Workspace, name: str, recordings: list[str]) -> str:
    """A copy of the workspace's checkpoint whose embedded config names `recordings`."""
    from ledpretext.checkpoint import load_checkpoint, save_checkpoint
    from ledpretext.model import ModelConfig, build_model

    ckpt = load_checkpoint(ws.runs / ws.checkpoint)
    model = build_model(ModelConfig(builder=ckpt.config["model"]["builder"], n_leds=4))
    model.load_state_dict(ckpt.state_dict)
    config = dict(ckpt.config, data=dict(ckpt.config["data"], recordings=recordings))
    save_checkpoint(ws.runs / name / "best.safetensors", model, config, ckpt.robot, 1)
    return f"{name}/best.safetensors"


@pytest.fixture
def hostile(workspace: Workspace, tmp_path: Path) -> tuple[Workspace, Path]:
    """The workspace with a sentinel folder beside it (a readable recording, a secret, lists)
    and every kind of way out: symlinks from data and runs, checkpoints naming outside files."""
    ws = workspace
    sentinel = tmp_path / "sentinel"
    sentinel.mkdir()
    shutil.copy2(ws.data / ws.recording, sentinel / "x.mcap")  # would open fine if reached
    shutil.copy2(ws.data / ws.recording, sentinel / ws.recording)
    (sentinel / "secret.txt").write_text("secret\n")
    (sentinel / "list.csv").write_text("tiny.mcap,1\n")
    (sentinel / "summary.json").write_text(json.dumps({"split": "stolen", "secret": "s"}))
    (sentinel / "metrics.jsonl").write_text('{"epoch": 1, "stolen": 1}\n')
    (sentinel / "evals").mkdir()
    (ws.data / "link.mcap").symlink_to(sentinel / "x.mcap")
    (ws.data / "linkdir").symlink_to(sentinel)
    (ws.runs / "evil").symlink_to(sentinel)
    (ws.runs / "exclusions").symlink_to(sentinel)
    summary = ws.runs / "tiny" / "eval" / "all" / "summary.json"
    summary.unlink()
    summary.symlink_to(sentinel / "summary.json")
    metrics = ws.runs / "tiny" / "metrics.jsonl"
    metrics.unlink()
    metrics.symlink_to(sentinel / "metrics.jsonl")
    checkpoint_naming(ws, "absolute", [str(sentinel / "x.mcap")])
    checkpoint_naming(ws, "relative", ["../sentinel/x.mcap"])
    checkpoint_naming(ws, "passwd", ["/etc/passwd"])
    checkpoint_naming(ws, "nothing", ["/nonexistent-folder-3b1f/passwd"])
    checkpoint_naming(ws, "byname", [ws.recording])  # relative: the data folder's, not the cwd's
    checkpoint_naming(ws, "linked", ["linkdir/x.mcap"])
    # An evaluation folder of its own that leads out of runs/ (an eval job must not write there).
    (ws.runs / "absolute" / "eval").symlink_to(sentinel / "evals")
    return ws, sentinel


def hostile_requests(ws: Workspace, sentinel: Path) -> list[tuple[str, str, dict[str, Any]]]:
    """(method, path, request arguments) over every route that takes a file id or a config."""
    out: list[tuple[str, str, dict[str, Any]]] = []
    bad_recordings = [
        "../sentinel/x.mcap", f"{sentinel}/x.mcap", "link.mcap", "linkdir/x.mcap",
        "%2e%2e/sentinel/x.mcap", "data/../../sentinel/x.mcap", "/etc/passwd",
    ]  # fmt: skip
    bad_checkpoints = [
        "evil/best.safetensors",
        f"{sentinel}/best.safetensors",
        "../sentinel/best.safetensors",
    ]
    for rec in bad_recordings:
        for path in ("frame", "frame_info", "recording", "timeline", "audit/runs"):
            out.append(("GET", f"/api/{path}", {"params": {"recording": rec, "row": 0}}))
        out.append(("GET", "/api/samples", {"params": {"eval": "tiny/eval/all", "recording": rec}}))
        out.append(("PUT", "/api/scene", {"json": {"recording": rec, "row": 0}}))
        out.append(("POST", "/api/videos", {"json": {"recording": rec}}))
        out.append(("POST", "/api/audit/exclusions", {"json": {"recording": rec}}))
        config = train_config(ws)
        config["data"]["recordings"] = [rec]
        out.append(("POST", "/api/jobs/train/check", {"json": {"config": config}}))
        out.append(("POST", "/api/jobs/eval/check",
                    {"json": {"config": {"checkpoint": ws.checkpoint, "recordings": [rec]}}}))  # fmt: skip
    for ckpt in bad_checkpoints:
        params = {"recording": ws.recording, "row": 0, "checkpoint": ckpt}
        out.append(("GET", "/api/frame", {"params": params}))
        out.append(("GET", "/api/maps", {"params": params}))
        out.append(("POST", "/api/jobs/eval/check", {"json": {"config": {"checkpoint": ckpt}}}))
        out.append(("POST", "/api/jobs/train/check",
                    {"json": {"config": train_config(ws, init_from=ckpt)}}))  # fmt: skip
    for name in ("absolute", "relative", "passwd", "nothing", "linked", "byname"):
        config = {"checkpoint": f"{name}/best.safetensors"}
        out.append(("POST", "/api/jobs/eval/check", {"json": {"config": config}}))
    for exclude in ("evil/list.csv", "../sentinel/list.csv", f"{sentinel}/list.csv",
                    "exclusions/list.csv"):  # fmt: skip
        out.append(("POST", "/api/jobs/train/check",
                    {"json": {"config": train_config(ws, data={"exclude": exclude})}}))  # fmt: skip
    for eval_id in ("evil/eval/all", "../sentinel", f"{sentinel}"):
        out.append(("GET", "/api/samples", {"params": {"eval": eval_id}}))
        out.append(("GET", "/api/plot", {"params": {"eval": eval_id, "kind": "cdf_uv"}}))
        out.append(("GET", "/api/compare/table", {"params": {"eval": eval_id}}))
    out.append(("POST", "/api/audit/exclusions", {"json": {"recording": ws.recording}}))
    for listing in ("recordings", "checkpoints", "evals", "audit/exclusions", "jobs"):
        out.append(("GET", f"/api/{listing}", {}))
    out.append(("GET", "/api/evals", {}))
    out.append(("GET", "/api/compare/evolution", {"params": {"run": "tiny"}}))
    out.append(("GET", "/api/compare/evolution", {"params": {"run": "evil"}}))
    out.append(("GET", "/api/audit/exclusions/download", {"params": {"id": "exclusions/list.csv"}}))
    out.append(("GET", "/api/audit/exclusions/download",
                {"params": {"id": "exclusions/../evil/list.csv"}}))  # fmt: skip
    return out


def test_hostile_requests_never_open_or_change_anything_outside_data_and_runs(
    hostile: tuple[Workspace, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    ws, sentinel = hostile
    # Relative recording paths in a checkpoint resolve against data/, never the cwd: run the
    # server from the sentinel folder, which holds a recording of the same name.
    monkeypatch.chdir(sentinel)
    before = snapshot(sentinel)
    passwd = Path("/etc/passwd")
    statuses: dict[str, int] = {}
    with client_for(ws) as client:
        store = JobStore(ws.runs / "ledpretext.sqlite")
        job = store.create("train", "tiny", {}, "tiny", ".jobs/x/log.txt", None)
        requests = hostile_requests(ws, sentinel)
        requests.append(("GET", f"/api/jobs/{job.id}/curves", {}))
        with audited(sentinel, passwd) as seen:
            for method, path, kwargs in requests:
                response = client.request(method, path, **kwargs)
                statuses[f"{method} {path} {kwargs}"] = response.status_code
                assert response.status_code < 500, (path, kwargs, response.text)
                if response.status_code >= 400:  # a launch's config names its files in full
                    assert not absolute_paths(response.text), (path, response.text)
            listed = client.get("/api/evals").json()
            curves = client.get(f"/api/jobs/{job.id}/curves").json()
        assert seen == [], seen
    assert snapshot(sentinel) == before
    assert list((sentinel / "evals").iterdir()) == []
    assert all(e["summary"].get("split") != "stolen" for e in listed)
    assert curves["epochs"] == []  # the symlinked metrics.jsonl was not read
    # The checkpoint naming its recording by a relative name found it in data/ (200), while
    # every way out was refused with a message.
    byname = {"json": {"config": {"checkpoint": "byname/best.safetensors"}}}
    assert statuses[f"POST /api/jobs/eval/check {byname}"] == 200


def test_a_refused_outside_recording_does_not_say_whether_it_exists(
    hostile: tuple[Workspace, Path],
) -> None:
    ws, _ = hostile
    with client_for(ws) as client:
        answers = [
            client.post("/api/jobs/eval/check", json={"config": {"checkpoint": f"{n}/best.safetensors"}})
            for n in ("passwd", "nothing")
        ]  # fmt: skip
    assert [a.status_code for a in answers] == [422, 422]
    assert answers[0].json() == answers[1].json()  # /etc/passwd exists, the other does not
    assert answers[0].json()["field"] == "recordings"
    assert "outside the data folder" in answers[0].json()["detail"]


def test_an_eval_job_never_writes_through_a_symlinked_folder_in_runs(
    hostile: tuple[Workspace, Path],
) -> None:
    ws, sentinel = hostile
    config = {"checkpoint": "absolute/best.safetensors", "recordings": [ws.recording]}
    with client_for(ws) as client:
        launched = client.post("/api/jobs/eval", json={"config": config, "name": "out"})
        assert launched.status_code == 422, launched.text
        assert launched.json()["field"] == "name"
        assert "leads out of the runs folder" in launched.json()["detail"]
        assert client.get("/api/jobs").json() == []
    assert list((sentinel / "evals").iterdir()) == []


def test_a_database_symlinked_out_of_runs_is_never_opened(
    workspace: Workspace, tmp_path: Path
) -> None:
    sentinel = tmp_path / "sentinel"
    sentinel.mkdir()
    (sentinel / "db.sqlite").write_bytes(b"")
    (workspace.runs / "ledpretext.sqlite").symlink_to(sentinel / "db.sqlite")
    with audited(sentinel) as seen, client_for(workspace) as client:
        jobs = client.get("/api/jobs")
        audits = client.get("/api/audit/runs", params={"recording": workspace.recording})
    assert jobs.status_code == 503 and "leads out of the runs folder" in jobs.json()["detail"]
    assert audits.status_code == 500 and not absolute_paths(audits.text)
    assert seen == [] and (sentinel / "db.sqlite").read_bytes() == b""


def test_jobs_run_in_the_data_folder_so_relative_paths_are_its_own(workspace: Workspace) -> None:
    with client_for(workspace) as client:
        runner = client.app.state.services.jobs.runner  # type: ignore[attr-defined]
        assert runner.cwd == workspace.data.resolve()


# ============================================================================================
# 15: state-changing requests from another site are refused, on loopback too
# ============================================================================================


@pytest.mark.parametrize(
    "headers, content",
    [
        ({}, None),  # a cross-site form POST with no body
        ({"Content-Type": "application/x-www-form-urlencoded"}, b"a=1"),
        ({"Content-Type": "text/plain"}, b"{}"),
        ({**JSON, "Sec-Fetch-Site": "cross-site"}, b"{}"),
        ({**JSON, "Sec-Fetch-Site": "same-site"}, b"{}"),
        ({**JSON, "Origin": "http://attacker.example"}, b"{}"),
        ({**JSON, "Origin": "null"}, b"{}"),
        ({"X-Requested-With": "x", "Origin": "http://127.0.0.1:9"}, None),
    ],
)
def test_cross_site_state_changes_are_refused(
    client: TestClient, headers: dict[str, str], content: bytes | None
) -> None:
    for path in ("/api/jobs/0123456789ab/cancel", "/api/jobs/0123456789ab/resume"):
        response = client.post(path, headers=headers, content=content)
        assert response.status_code == 403, (path, headers, response.text)
        assert response.json()["detail"].startswith("refused:")
    assert client.put("/api/scene", headers=headers, content=content).status_code == 403


def test_the_dashboards_own_requests_pass(client: TestClient) -> None:
    own = {**JSON, "Origin": "http://127.0.0.1", "Sec-Fetch-Site": "same-origin"}
    assert client.post("/api/jobs/0123456789ab/cancel", headers=own).status_code == 404
    assert client.post("/api/jobs/0123456789ab/cancel", headers={"X-Requested-With": "1"}).status_code == 404  # fmt: skip
    assert client.get("/api/jobs", headers={"Sec-Fetch-Site": "cross-site"}).status_code == 200
    # Every request of the page that changes something sends the JSON content type.
    for name in ("api.js", "train.js", "jobs.js"):
        source = (ROOT / "static" / "js" / name).read_text()
        for call in re.findall(r'method: "(?:POST|PUT|DELETE)".{0,200}', source, re.S):
            assert '"Content-Type": "application/json"' in call, (name, call)


# ============================================================================================
# 17: fan-out caps
# ============================================================================================


def test_compare_table_caps_evaluations_and_resamples(client: TestClient) -> None:
    many = [f"run{k}/eval/all" for k in range(49)]
    response = client.get("/api/compare/table", params={"eval": many})
    assert response.status_code == 400 and "at most 48" in response.json()["detail"]
    for path in ("/api/compare/table", "/api/compare/plot"):
        response = client.get(path, params={"eval": "tiny/eval/all", "bootstrap": 5001})
        assert response.status_code == 422
    assert client.get("/api/compare/table", params={"eval": "tiny/eval/all", "bootstrap": 50}).status_code == 200  # fmt: skip
    ranges = [f"E_uv:{k}:" for k in range(17)]
    response = client.get("/api/samples", params={"eval": "tiny/eval/all", "range": ranges})
    assert response.status_code == 400


# ============================================================================================
# 3: a binary exclusion list is one line naming the field, not a 500
# ============================================================================================


def test_a_binary_exclusion_list_is_refused_naming_the_field(workspace: Workspace) -> None:
    folder = workspace.runs / "exclusions"
    folder.mkdir()
    (folder / "binary.csv").write_bytes(bytes(range(256)) * 64)
    config = train_config(workspace, data={"exclude": "exclusions/binary.csv"})
    with client_for(workspace) as client:
        response = client.post("/api/jobs/train/check", json={"config": config})
    assert response.status_code == 422, response.text
    body = response.json()
    assert body["field"] == "data.exclude" and "not a text file" in body["detail"]
    assert "\n" not in body["detail"] and not absolute_paths(body["detail"])


# ============================================================================================
# 12: a full disk
# ============================================================================================


def test_frames_and_maps_answer_when_the_map_cache_cannot_be_written(
    site: Site, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cache = tmp_path / "cache"
    real = Path.write_bytes

    def full(self: Path, data: bytes) -> int:
        if str(self).startswith(str(cache)):
            real(self, data[: len(data) // 2])  # half of it reached the disk
            raise OSError(errno.ENOSPC, "No space left on device", str(self))
        return real(self, data)

    monkeypatch.setattr(Path, "write_bytes", full)
    settings = Settings(data_dir=site.data, runs_dir=site.runs, viser_port=None, cache_dir=cache)
    from app.main import create_app

    with TestClient(create_app(settings), base_url="http://127.0.0.1") as client:
        params = {"recording": site.recording, "checkpoint": site.checkpoint}
        assert client.get("/api/frame", params=params | {"row": 3}).status_code == 200
        assert client.get("/api/maps", params=params | {"row": 4}).status_code == 200
        assert client.get("/api/cache").json()["files"] == 0
    left = [p for p in cache.rglob("*") if p.is_file()]
    assert left == []  # no temporary file, no half-written map


@contextlib.contextmanager
def small_disk(folder: Path, size: str = "2m") -> Iterator[Path]:
    """A tmpfs of `size` at `folder` (root only; skipped otherwise)."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("a full disk is simulated with a small tmpfs, which needs root")
    folder.mkdir(parents=True)
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)],
                             capture_output=True, text=True)  # fmt: skip
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], check=False)


def fill(folder: Path) -> None:
    # Unbuffered: a write that did not fit leaves nothing for close() to fail on.
    with open(folder / "filler", "wb", buffering=0) as f, contextlib.suppress(OSError):
        while True:
            f.write(b"\0" * 65536)


def test_jobs_on_a_full_disk_list_launch_507_and_leave_no_temporary_files(
    workspace: Workspace, tmp_path: Path
) -> None:
    with small_disk(tmp_path / "small") as disk:
        runs = disk / "runs"
        runs.mkdir()
        ws = Workspace(workspace.data, runs, workspace.recording, workspace.checkpoint)
        with client_for(ws, cache_dir=disk / "cache") as client:
            assert client.get("/api/jobs").status_code == 200
            fill(disk)
            assert client.get("/api/jobs").status_code == 200  # reading needs no new file
            launched = client.post("/api/jobs/train", json={"config": train_config(ws)})
            assert launched.status_code == 507, launched.text
            assert not absolute_paths(launched.text)
        (disk / "filler").unlink()
        temps = [p for p in disk.rglob("*") if p.name.endswith((".tmp", ".partial"))]
        assert temps == []


# ============================================================================================
# 19: the 3D scene binds exactly its port
# ============================================================================================


@contextlib.contextmanager
def busy_port() -> Iterator[int]:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        yield taken.getsockname()[1]


def test_a_busy_viser_port_fails_in_one_line_naming_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from app.cli import main
    from app.scene import check_port_free

    with busy_port() as port, busy_port() as other:
        with pytest.raises(ConfigError, match=f"port {port}") as err:
            check_port_free("127.0.0.1", port, "the 3D scene", "viser_port")
        assert err.value.field == "viser_port"
        free = socket.socket()
        free.bind(("127.0.0.1", 0))
        dashboard = free.getsockname()[1]
        free.close()
        args = ["serve", "--data", str(tmp_path), "--runs", str(tmp_path), "--no-jobs"]
        assert main([*args, "--port", str(dashboard), "--viser-port", str(port)]) == 2
        assert main([*args, "--port", str(other), "--no-scene"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 2, lines
    assert lines[0].startswith("ledpretext: error: viser_port: port ") and str(port) in lines[0]
    assert lines[1].startswith("ledpretext: error: port: port ") and str(other) in lines[1]
    with pytest.raises(ConfigError, match="dashboard's own"):
        Settings(port=8123, viser_port=8123).resolved()


def test_viser_moving_to_another_port_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("viser")
    import app.scene as scene

    monkeypatch.setattr(scene, "check_port_free", lambda *a: None)  # taken after the check
    with busy_port() as port, pytest.raises(ConfigError, match=f"port {port} is not free"):
        scene.Scene("127.0.0.1", port, None)


# ============================================================================================
# 20: no absolute server path in what the browser gets
# ============================================================================================


def test_error_details_name_no_absolute_server_path(workspace: Workspace) -> None:
    (workspace.data / "broken.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\0" * 64)
    with client_for(workspace) as client:
        response = client.get("/api/recording", params={"recording": "broken.mcap"})
        assert 400 <= response.status_code < 500
        detail = response.json()["detail"]
        assert "broken.mcap" in detail and not absolute_paths(detail), detail
        store = JobStore(workspace.runs / "ledpretext.sqlite")
        job = store.create("eval", "e", {}, "tiny/eval/e", ".jobs/e/log.txt", None)
        store.finish(job.id, "failed", error=f"{workspace.runs}/tiny/eval/e: no space; /etc/x/y")
        shown = client.get(f"/api/jobs/{job.id}").json()["error"]
    assert shown == "runs/tiny/eval/e: no space; y"


def test_redact_paths_keeps_folder_relative_names() -> None:
    from app.paths import redact_paths

    roots = {Path("/srv/d/data"): "data", Path("/srv/d/runs"): "runs"}
    text = "/srv/d/runs/a/best.safetensors: bad (/srv/d/data, '/home/u/x.mcap') 3/4 http://h/a/b"
    assert redact_paths(text, roots) == (
        "runs/a/best.safetensors: bad (data, 'x.mcap') 3/4 http://h/a/b"
    )
