"""Jobs: the SQLite store and its state machine, process helpers, the launch forms and their
checks, progress readers, and real tiny trainings and evaluations run through the runner as CLI
processes: end to end, cancelled, resumed, killed by pid and reconciled after an app restart.

Every wait polls for a state with a generous timeout (the test machine is shared and slow at
times); nothing asserts on durations.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from test_app_site import Site, dashboard_site

from app.db import connect, migrate, opened
from app.jobs import procs
from app.jobs.forms import Launcher, eval_form, merge, train_form
from app.jobs.runner import error_line, job_command
from app.jobs.store import MIGRATIONS as JOB_MIGRATIONS
from app.jobs.store import JobNotFound, JobStateError, JobStore
from app.jobs.watch import epoch_rows, read_jsonl, read_new_text, training_progress
from app.main import create_app
from app.settings import Settings
from ledpretext.checkpoint import load_checkpoint
from ledpretext.config import TrainConfig
from ledpretext.errors import ConfigError

LOCAL = "http://127.0.0.1"
JSON = {"Content-Type": "application/json"}  # what a bodiless POST needs (not cross-site)
WAIT_S = 900.0  # generous: jobs start a Python with torch, on a machine that may be busy
TERMINAL = {"succeeded", "failed", "cancelled"}


# ============================================================================================
# A workspace: a copy of the dashboard site's tiny recording and trained run, per test
# ============================================================================================


@dataclass(frozen=True)
class Workspace:
    data: Path
    runs: Path
    recording: str  # id below data
    checkpoint: str  # id below runs (a trained 4-LED checkpoint)


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Site:
    return dashboard_site(tmp_path_factory)


def make_workspace(site: Site, root: Path) -> Workspace:
    data, runs = root / "data", root / "runs"
    data.mkdir()
    for path in site.data.iterdir():  # the recording and its cached index (mtimes kept)
        shutil.copy2(path, data / path.name)
    shutil.copytree(site.runs / "tiny", runs / "tiny", ignore=shutil.ignore_patterns("eval"))
    return Workspace(data, runs, site.recording, site.checkpoint)


@pytest.fixture
def workspace(site: Site, tmp_path: Path) -> Workspace:
    return make_workspace(site, tmp_path)


def client_for(ws: Workspace, **settings: Any) -> TestClient:
    options: dict[str, Any] = dict(
        data_dir=ws.data, runs_dir=ws.runs, viser_port=None, cache_dir=ws.runs.parent / "cache"
    )
    return TestClient(create_app(Settings(**(options | settings))), base_url=LOCAL)


def train_config(ws: Workspace, epochs: int = 1, **extra: Any) -> dict[str, Any]:
    """A tiny training: the site's recording, small splits and batches, one thread."""
    return merge(
        {
            "recipe": "none",
            "data": {
                "recordings": [ws.recording],
                "split": {"block_s": 10, "val_share": 0.2, "test_share": 0.2, "guard_s": 1},
            },
            "model": {"builder": "cpu_128x72"},
            "optim": {"epochs": epochs, "batch_size": 16, "lr": 3e-3, "warmup_epochs": 0.2},
            "threads": 1,
        },
        extra,
    )


def wait_until(check: Callable[[], Any], what: str, timeout_s: float = WAIT_S) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        value = check()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.2)


def job(client: TestClient, job_id: str) -> dict[str, Any]:
    response = client.get(f"/api/jobs/{job_id}")
    assert response.status_code == 200, response.text
    return response.json()


def wait_state(client: TestClient, job_id: str, states: set[str]) -> dict[str, Any]:
    return wait_until(
        lambda: (j := job(client, job_id))["state"] in states and j, f"job {job_id} in {states}"
    )


def launch(client: TestClient, kind: str, name: str | None, config: dict) -> dict[str, Any]:
    response = client.post(f"/api/jobs/{kind}", json={"name": name, "config": config})
    assert response.status_code == 201, response.text
    return response.json()


@contextlib.contextmanager
def stopped_processes() -> Iterator[list[int]]:
    """Pids to kill at the end whatever happens (a failing test must not leave trainings)."""
    pids: list[int] = []
    try:
        yield pids
    finally:
        for pid in pids:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pid, signal.SIGKILL)
            with contextlib.suppress(ChildProcessError):
                os.waitpid(pid, 0)


# ============================================================================================
# The database file and the store's state machine
# ============================================================================================


def test_db_is_wal_and_migrations_run_once_per_component(tmp_path: Path) -> None:
    path = tmp_path / "ledpretext.sqlite"
    steps = ["CREATE TABLE audit_x (id INTEGER PRIMARY KEY)", "ALTER TABLE audit_x ADD b TEXT"]
    with opened(path) as conn:
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert migrate(conn, "audit", steps[:1]) == 1
        assert migrate(conn, "audit", steps) == 2  # only the new step runs
        assert migrate(conn, "audit", steps) == 2
        columns = [r["name"] for r in conn.execute("PRAGMA table_info(audit_x)")]
        assert columns == ["id", "b"]
        with pytest.raises(RuntimeError, match="newer than this code"):
            migrate(conn, "audit", steps[:1])
    JobStore(path)  # a second component shares the file and the version table
    with opened(path) as conn:
        versions = dict(conn.execute("SELECT component, version FROM schema_version").fetchall())
    assert versions == {"audit": 2, "job": len(JOB_MIGRATIONS)}


def test_a_failed_migration_step_leaves_the_old_version(tmp_path: Path) -> None:
    path = tmp_path / "x.sqlite"
    with opened(path) as conn:
        migrate(conn, "c", ["CREATE TABLE c_a (x)"])
        with pytest.raises(sqlite3.OperationalError):
            migrate(conn, "c", ["CREATE TABLE c_a (x)", "CREATE TABLE c_b (y); BROKEN SQL;"])
        assert conn.execute("SELECT version FROM schema_version").fetchone()[0] == 1
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        assert "c_b" not in tables  # rolled back with its version bump


def make_job(store: JobStore, name: str = "run") -> str:
    record = store.create("train", name, {"optim": {"epochs": 1}}, name, f".jobs/{name}.log", None)
    return record.id


def test_state_machine_allows_only_its_transitions(tmp_path: Path) -> None:
    store = JobStore(tmp_path / "db.sqlite")
    first = make_job(store, "a")
    assert store.get(first).state == "queued" and store.get(first).created_at > 0
    with pytest.raises(JobStateError, match="queued; it cannot become succeeded"):
        store.transition(first, "succeeded")
    assert store.claim(first) and not store.claim(first)  # nobody claims it twice
    store.set_process(first, 4242, 99)
    running = store.get(first)
    assert (running.state, running.pid, running.pid_start) == ("running", 4242, 99)
    assert running.started_at is not None
    assert store.finish(first, "failed", exit_code=-9, error="killed by SIGKILL")
    assert not store.finish(first, "succeeded", exit_code=0)  # terminal states never change
    done = store.get(first)
    assert (done.state, done.exit_code, done.error) == ("failed", -9, "killed by SIGKILL")
    with pytest.raises(JobStateError, match="already failed"):
        store.request_cancel(first)
    with pytest.raises(ValueError, match="not a terminal state"):
        store.finish(first, "running")  # type: ignore[arg-type]

    queued = make_job(store, "b")
    assert store.request_cancel(queued).state == "cancelled"  # never started: cancelled at once
    running_id = make_job(store, "c")
    store.claim(running_id)
    flagged = store.request_cancel(running_id)
    assert flagged.state == "running" and flagged.cancel_requested  # the runner signals it
    assert [j.id for j in store.list(states=["running"])] == [running_id]
    assert [j.id for j in store.list()] == [running_id, queued, first]  # newest first
    assert [j.id for j in store.active_for("c")] == [running_id]
    with pytest.raises(JobNotFound):
        store.get("0123456789ab")
    with pytest.raises(sqlite3.IntegrityError), opened(store.path) as conn:  # unknown states
        conn.execute("UPDATE job SET state = 'paused' WHERE id = ?", (first,))


def test_two_connections_see_each_others_writes(tmp_path: Path) -> None:
    store = JobStore(tmp_path / "db.sqlite")
    other = JobStore(tmp_path / "db.sqlite")  # e.g. a second server on the same runs folder
    job_id = make_job(store)
    assert other.claim(job_id) and not store.claim(job_id)
    reader = connect(store.path)
    try:
        assert reader.execute("SELECT state FROM job").fetchone()[0] == "running"
    finally:
        reader.close()


# ============================================================================================
# Processes by pid
# ============================================================================================


def test_process_helpers_tell_live_dead_reused_and_foreign_processes() -> None:
    child = subprocess.Popen(["sleep", "30"], start_new_session=True)
    started = procs.start_time(child.pid)
    assert started is not None and procs.alive(child.pid, started)
    assert not procs.alive(child.pid, started + 1)  # same pid, another start: reused
    assert procs.reap(child.pid) is None  # still running
    assert procs.signal_job(child.pid, signal.SIGKILL)
    assert procs.wait_gone(child.pid, started, 30)  # a zombie counts as gone
    assert procs.reap(child.pid) == -signal.SIGKILL
    child.returncode = -signal.SIGKILL  # reaped by the helper: Popen must not wait (or warn) later
    assert not procs.signal_job(child.pid, signal.SIGTERM)
    assert (
        procs.describe_exit(-9) == "killed by SIGKILL" and procs.describe_exit(2) == "exit code 2"
    )
    assert procs.describe_exit(None) == "exit code unknown"

    # A process that is not our child (its parent exited): alive, but its exit code is unknown.
    out = subprocess.run(
        ["sh", "-c", "setsid sleep 30 >/dev/null 2>&1 & echo $!"], capture_output=True, text=True
    )
    orphan = int(out.stdout.strip())
    try:
        assert procs.alive(orphan, procs.start_time(orphan))
        assert procs.reap(orphan) is None
    finally:
        procs.signal_job(orphan, signal.SIGKILL)
    assert procs.wait_gone(orphan, None, 30)


def gone_orphan() -> tuple[int, int | None]:
    """The pid of a process that ran, was not our child, and has exited."""
    out = subprocess.run(
        ["sh", "-c", "setsid sleep 0.2 >/dev/null 2>&1 & echo $!"], capture_output=True, text=True
    )
    pid = int(out.stdout.strip())
    start = procs.start_time(pid)
    assert procs.wait_gone(pid, start, 30)
    return pid, start


def test_reconciliation_judges_a_foreign_process_by_its_outputs(tmp_path: Path) -> None:
    from app.jobs.runner import Runner

    runs = tmp_path / "runs"
    store = JobStore(runs / "ledpretext.sqlite")
    finished, lost, unstarted = (make_job(store, name) for name in ("finished", "lost", "never"))
    for job_id, name in ((finished, "finished"), (lost, "lost")):
        (runs / name).mkdir(parents=True)
        store.claim(job_id)
        store.set_process(job_id, *gone_orphan())
        (runs / ".jobs").mkdir(exist_ok=True)
        (runs / f".jobs/{name}.log").write_text("$ python -m ledpretext.cli train\nepoch 1: ...\n")
    (runs / "finished" / "progress.json").write_text('{"phase": "done", "epochs": 1}')
    (runs / "lost" / "progress.json").write_text('{"phase": "training", "epochs": 1}')
    store.claim(unstarted)  # the server stopped between claiming and starting it
    Runner(store, runs).reconcile()
    ok, failed, never = store.get(finished), store.get(lost), store.get(unstarted)
    assert ok.state == "succeeded" and ok.exit_code is None and "judged from outputs" in ok.note
    assert failed.state == "failed" and "was gone when the server started" in failed.error
    assert "(killed, or lost in a crash)" in failed.error
    assert (runs / ".jobs/lost.log").read_text().endswith("failed: exit code unknown]\n")
    assert never.state == "failed" and "before the job's process started" in never.error


# ============================================================================================
# Forms and checks (no job started)
# ============================================================================================


def test_the_train_form_is_generated_from_train_config() -> None:
    form = train_form()
    fields = {f.path: f for f in form}
    defaults = TrainConfig()
    # The recipe comes first; the fields most runs leave at the recipe's values are folded.
    assert form[0].path == "recipe" and "cpu" in form[0].choices and "paper" in form[0].choices
    unfolded = [f.path for f in form if not f.advanced]
    assert len(unfolded) <= 25 and {"recipe", "data.recordings", "seed"} <= set(unfolded)
    assert fields["optim.lr"].advanced and fields["stage"].kind == "strings"
    # Another recipe's form has that recipe's first stage as its defaults.
    paper = {f.path: f for f in train_form("paper")}
    assert paper["model.builder"].default == "paper" and paper["recipe"].default == "paper"
    assert fields["optim.epochs"].default == defaults.optim.epochs
    assert fields["optim.epochs"].help == "passes over the training split"  # the source comment
    assert fields["loss.kind"].kind == "choice" and fields["loss.kind"].choices == (
        "pretext",
        "upperbound",
    )
    assert fields["loss.clamp"].choices == ("relu", "shifted")  # the W clamp
    assert "cpu_128x72" in fields["model.builder"].choices
    assert fields["data.recordings"].kind == "recordings"
    assert fields["data.split.val_share"].section == "data"
    assert fields["data.self_mask"].kind == "numbers" and fields["data.self_mask"].nullable
    assert fields["data.self_mask"].count == 4
    assert fields["augment.hflip_p"].default == defaults.augment.hflip_p
    assert fields["seed"].section == "" and fields["data.val_recordings"].help  # shared comment
    # What the launcher decides is not in the form.
    for hidden in ("run_dir", "resume", "progress", "model.n_leds"):
        assert hidden not in fields
    evals = {f.path: f for f in eval_form()}
    assert set(evals) == {
        "checkpoint", "recordings", "split", "refine", "flip_tta", "bootstrap", "device", "backend",
    }  # fmt: skip
    assert evals["backend"].kind == "choice" and "onnxruntime" in evals["backend"].choices


@pytest.fixture
def launcher(workspace: Workspace) -> Launcher:
    return Launcher(workspace.data, workspace.runs, busy=lambda out: out == "busy-run")


@pytest.mark.parametrize(
    "given, field",
    [
        ({"optim": {"epochs": -1}}, "optim.epochs"),
        ({"optim": {"epochs": "ten"}}, "optim.epochs"),
        ({"optim": {"lr": 0}}, "optim.lr"),
        ({"data": {"recordings": ["nope.mcap"]}}, "data.recordings"),
        ({"data": {"recordings": ["../tiny.mcap"]}}, "data.recordings"),
        ({"data": {"recordings": []}}, "data.recordings"),
        ({"data": {"split": {"val_share": 0.6, "test_share": 0.5}}}, "data.split"),
        ({"model": {"builder": "resnet"}}, "model.builder"),
        ({"model": {"n_leds": 2}}, "model.n_leds"),
        ({"loss": {"kind": "dense"}}, "loss.kind"),
        ({"augment": {"hue": 0.9}}, "augment.hue"),
        ({"optim": {"batch_size": 100000}}, "optim.batch_size"),
        ({"run_dir": "/tmp/x"}, "run_dir"),
        ({"resume": True}, "resume"),
        ({"optimizer": {}}, "optimizer"),
        ({"data": {"exclude": "../etc/passwd"}}, "data.exclude"),
        ({"init_from": "../../x.safetensors"}, "init_from"),
        ({"init_from": "nope/best.safetensors"}, "init_from"),
        ({"init_from": "tiny/config.json"}, "init_from"),
    ],
)
def test_invalid_train_configs_name_the_field(
    launcher: Launcher, workspace: Workspace, given: dict, field: str
) -> None:
    config = merge(train_config(workspace), given)
    with pytest.raises(ConfigError) as err:
        launcher.train_config("ok-name", config)
    assert err.value.field == field, err.value


def test_run_names_are_checked(launcher: Launcher, workspace: Workspace) -> None:
    for bad in ("../up", "a/b", ".hidden", "x" * 81, "tiny", "busy-run"):
        with pytest.raises(ConfigError) as err:
            launcher.train_config(bad, train_config(workspace))
        assert err.value.field == "name", bad
    name, config = launcher.train_config(None, train_config(workspace))
    assert name.startswith("pretext-cpu_128x72-s0-")
    assert config.run_dir == workspace.runs / name and not config.progress
    assert config.data.recordings == (workspace.data / workspace.recording,)
    assert config.model.n_leds == 4  # from the recording


def test_a_training_can_start_from_a_checkpoint_of_the_runs_folder(
    launcher: Launcher, workspace: Workspace
) -> None:
    fields = {f.path: f for f in train_form()}
    assert fields["init_from"].kind == "checkpoint" and fields["init_from"].nullable
    # The checkpoint's network, as a user copies it into the form's model fields.
    network = load_checkpoint(workspace.runs / workspace.checkpoint).config["model"]
    network.pop("n_leds")
    given = train_config(workspace, init_from=workspace.checkpoint, model=network)
    _, config = launcher.train_config("tuned", given)
    assert config.init_from == workspace.runs / workspace.checkpoint
    _, config = launcher.train_config("fresh", train_config(workspace, init_from=""))
    assert config.init_from is None
    # Another network than the checkpoint's: refused, naming the field that differs.
    given = train_config(workspace, init_from=workspace.checkpoint, model=network | {"p_gain": 9})
    with pytest.raises(ConfigError, match="model.p_gain") as err:
        launcher.train_config("other", given)
    assert err.value.field == "init_from"


def test_a_recording_with_another_led_layout_is_refused(
    launcher: Launcher, workspace: Workspace, recording_factory
) -> None:
    import dataclasses

    from ledpretext.robots import robomaster_s1

    two = [
        dataclasses.replace(robomaster_s1(r), leds=robomaster_s1(r).leds[:2]) for r in ("A", "B")
    ]
    written = recording_factory("two.mcap", robots=two)
    shutil.copy2(written.path, workspace.data / "two.mcap")
    config = train_config(workspace)
    config["data"]["recordings"] = [workspace.recording, "two.mcap"]
    with pytest.raises(ConfigError, match="LED layout") as err:
        launcher.train_config("mixed", config)
    assert err.value.field == "data.recordings"
    # Evaluating the 4-LED checkpoint on the 2-LED recording: the LED count mismatch, named.
    with pytest.raises(ConfigError, match="LED layout mismatch: checkpoint has 4 LEDs") as err:
        launcher.eval_config(None, {"checkpoint": workspace.checkpoint, "recordings": ["two.mcap"]})
    assert err.value.field == "recordings"


def test_eval_configs_are_checked_and_named_after_their_checkpoint(
    launcher: Launcher, workspace: Workspace
) -> None:
    name, config, out = launcher.eval_config(
        None,
        {"checkpoint": workspace.checkpoint, "recordings": [workspace.recording], "split": "all"},
    )
    assert (name, out) == ("best-all-tiny", "tiny/eval/best-all-tiny")
    assert config.out_dir == workspace.runs / out and config.checkpoint.is_file()
    (workspace.runs / out).mkdir(parents=True)
    again, _, _ = launcher.eval_config(
        None,
        {"checkpoint": workspace.checkpoint, "recordings": [workspace.recording], "split": "all"},
    )
    assert again == "best-all-tiny-2"  # results are never overwritten
    for given, field in [
        ({"checkpoint": "nope/best.safetensors"}, "checkpoint"),
        ({"checkpoint": "../x.safetensors"}, "checkpoint"),
        ({}, "checkpoint"),
        ({"checkpoint": workspace.checkpoint, "bootstrap": 0}, "bootstrap"),
        ({"checkpoint": workspace.checkpoint, "split": "everything"}, "split"),
        ({"checkpoint": workspace.checkpoint, "recordings": ["nope.mcap"]}, "recordings"),
        ({"checkpoint": workspace.checkpoint, "out_dir": "/tmp"}, "out_dir"),
    ]:
        with pytest.raises(ConfigError) as err:
            launcher.eval_config(None, given)
        assert err.value.field == field, given


# ============================================================================================
# Readers of a running job's files (pure)
# ============================================================================================


def test_jsonl_reads_complete_lines_only_and_epochs_dedupe(tmp_path: Path) -> None:
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"epoch": 1, "loss": 1.0}\n{"epoch": 2, "loss": 0.5}\n{"epoch": 2, "lo')
    rows, offset = read_jsonl(path)
    assert [r["epoch"] for r in rows] == [1, 2]
    with open(path, "a") as f:  # the half-written line is completed; a resumed run repeats 2
        f.write('ss": 0.4}\n{"epoch": 2, "loss": NaN}\n')
    more, offset2 = read_jsonl(path, offset)
    assert [r["loss"] for r in more][0] == 0.4 and offset2 == path.stat().st_size
    assert epoch_rows(rows + more) == [{"epoch": 1, "loss": 1.0}, {"epoch": 2, "loss": None}]
    log = tmp_path / "log.txt"
    log.write_text("a\nb\nbar 10%\rbar 50%\npartial")
    lines, at = read_new_text(log, 0)
    assert lines == ["a", "b", "bar 50%"] and at == log.stat().st_size - len("partial")


def test_training_progress_fraction_and_eta() -> None:
    now = 1000.0
    state = {"phase": "training", "epoch": 2, "epochs": 4, "step": 5, "steps": 10,
             "loss": 0.3, "start_epoch": 0, "train_started": now - 150.0}  # fmt: skip
    p = training_progress(state, now)
    assert p is not None and p.fraction == pytest.approx(1.5 / 4)
    assert p.eta_s == pytest.approx(2.5 * 150.0 / 1.5)  # this process' pace
    resumed = training_progress(state | {"start_epoch": 1, "train_started": now - 50.0}, now)
    assert resumed is not None and resumed.eta_s == pytest.approx(2.5 * 50.0 / 0.5)
    done = training_progress(state | {"phase": "done", "epoch": 4, "time": now - 30.0}, now + 600)
    assert done is not None and (done.fraction, done.eta_s) == (1.0, 0.0)
    assert done.elapsed_s == pytest.approx(120.0)  # to its last write, not to now
    assert training_progress(None, now) is None


def test_error_line_finds_the_cli_error_or_the_traceback(tmp_path: Path) -> None:
    log = tmp_path / "log.txt"
    log.write_text("epoch 1: ...\nledpretext: error: data.recordings: no such recording\n")
    assert error_line(log) == "data.recordings: no such recording"
    log.write_text('Traceback (most recent call last):\n  File "x"\nValueError: boom\n')
    assert error_line(log) == "ValueError: boom"
    log.write_text("epoch 1: fine\n")
    assert error_line(log) is None


def test_the_job_command_is_the_projects_own_cli(tmp_path: Path) -> None:
    store = JobStore(tmp_path / "db.sqlite")
    record = store.get(make_job(store))
    command = job_command(record, tmp_path / "c.json", python="/usr/bin/python3")
    assert command == ["/usr/bin/python3", "-m", "ledpretext.cli", "train", "--config-file",
                       str(tmp_path / "c.json")]  # fmt: skip


# ============================================================================================
# Real jobs through the runner (CLI processes)
# ============================================================================================


def test_a_tiny_training_runs_end_to_end_then_its_evaluation(workspace: Workspace) -> None:
    with client_for(workspace) as client:
        launched = launch(client, "train", "e2e", train_config(workspace, epochs=2))
        assert launched["state"] in ("queued", "running")
        done = wait_state(client, launched["id"], TERMINAL)
        log = client.get(f"/api/jobs/{launched['id']}/log").json()["lines"]
        assert done["state"] == "succeeded", (done["error"], log)
        assert done["exit_code"] == 0 and done["progress"]["fraction"] == 1.0
        assert log[0].startswith("$ ") and " -m ledpretext.cli train --config-file " in log[0]
        assert any(line.startswith("epoch 2/2 [base]: train_loss") for line in log)
        assert done["outputs"]["best"] == "e2e/best.safetensors"
        assert done["outputs"]["checkpoints"] == [
            "e2e/checkpoints/epoch_001.safetensors",
            "e2e/checkpoints/epoch_002.safetensors",
        ]
        assert (workspace.runs / "e2e" / "best.safetensors").is_file()
        ids = [c["id"] for c in client.get("/api/checkpoints").json()]
        assert "e2e/best.safetensors" in ids  # the dashboard lists what the job wrote
        curves = client.get(f"/api/jobs/{launched['id']}/curves").json()
        assert [r["epoch"] for r in curves["epochs"]] == [1, 2] and curves["steps"]
        assert all(isinstance(r["loss"], float) for r in curves["steps"])
        # The event stream of a finished job: everything, then the end.
        with client.stream("GET", f"/api/jobs/{launched['id']}/events") as stream:
            assert stream.headers["content-type"].startswith("text/event-stream")
            text = "".join(stream.iter_text())
        events = [block.split("\n")[0] for block in text.split("\n\n") if block.startswith("event")]
        assert events == ["event: job", "event: epochs", "event: steps", "event: log", "event: end"]
        assert '"state": "succeeded"' in text

        evaluation = launch(client, "eval", None, {
            "checkpoint": "e2e/best.safetensors", "recordings": [workspace.recording],
            "split": "all", "bootstrap": 50,
        })  # fmt: skip
        finished = wait_state(client, evaluation["id"], TERMINAL)
        assert finished["state"] == "succeeded", finished["error"]
        assert finished["outputs"]["eval"] == "e2e/eval/best-all-tiny"
        assert finished["outputs"]["summary"]["n_visible"] > 0
        evals = {e["id"]: e for e in client.get("/api/evals").json()}
        assert evals["e2e/eval/best-all-tiny"]["checkpoint"] == "e2e/best.safetensors"


def test_cancel_stops_the_process_and_resume_continues_from_its_checkpoint(
    workspace: Workspace,
) -> None:
    with client_for(workspace) as client, stopped_processes() as pids:
        launched = launch(client, "train", "long", train_config(workspace, epochs=200))
        first_epoch = workspace.runs / "long" / "checkpoints" / "epoch_001.safetensors"
        running = wait_until(
            lambda: first_epoch.is_file() and job(client, launched["id"]), "the first checkpoint"
        )
        pids.append(running["pid"])
        cancelled = client.post(f"/api/jobs/{launched['id']}/cancel", headers=JSON)
        assert cancelled.status_code == 200
        body = cancelled.json()
        assert body["state"] == "cancelled" and body["exit_code"] == -signal.SIGTERM
        assert not procs.alive(running["pid"])
        assert body["resumable"] and body["outputs"]["last"] == "long/last.safetensors"
        assert first_epoch.is_file()  # what it wrote stays
        log = client.get(f"/api/jobs/{launched['id']}/log").json()["lines"]
        assert log[-1] == f"[job {launched['id']} cancelled: killed by SIGTERM]"
        again = client.post(f"/api/jobs/{launched['id']}/cancel", headers=JSON)
        assert again.status_code == 409 and "already cancelled" in again.json()["detail"]

        done = body["outputs"]["epochs_done"]
        assert done >= 1
        too_few = client.post(f"/api/jobs/{launched['id']}/resume", json={"epochs": done})
        assert too_few.status_code == 422 and too_few.json()["field"] == "optim.epochs"
        resumed = client.post(f"/api/jobs/{launched['id']}/resume", json={"epochs": done + 1})
        assert resumed.status_code == 201, resumed.text
        second = resumed.json()
        assert second["resumed_from"] == launched["id"] and second["config"]["resume"] is True
        assert second["config"]["optim"]["epochs"] == done + 1
        finished = wait_state(client, second["id"], TERMINAL)
        assert finished["state"] == "succeeded", finished["error"]
        lines = (workspace.runs / "long" / "metrics.jsonl").read_text().splitlines()
        epochs = [json.loads(line)["epoch"] for line in lines]
        # Continued, not restarted (an epoch logged but not checkpointed when it stopped is
        # trained again, so it may appear twice).
        assert sorted(set(epochs)) == list(range(1, done + 2)) and epochs[-1] == done + 1
        assert (
            finished["outputs"]["checkpoints"][-1]
            == f"long/checkpoints/epoch_{done + 1:03d}.safetensors"
        )
        nothing_left = client.post(f"/api/jobs/{second['id']}/resume", headers=JSON)
        assert nothing_left.status_code == 409 and "all its" in nothing_left.json()["detail"]


def test_a_job_killed_by_pid_is_failed_with_its_log_after_an_app_restart(
    workspace: Workspace,
) -> None:
    with stopped_processes() as pids:
        with client_for(workspace) as client:
            launched = launch(client, "train", "crash", train_config(workspace, epochs=200))
            running = wait_until(
                lambda: (
                    (j := job(client, launched["id"]))["progress"]
                    and j["progress"]["phase"] in ("training", "validating")
                    and j
                ),
                "the training loop",
            )
            pids.append(running["pid"])
        # The app is gone (its runner stopped watching); the job's process is killed from outside.
        os.kill(running["pid"], signal.SIGKILL)
        assert procs.wait_gone(running["pid"], None, 60)  # dead (a zombie) before the restart
        with client_for(workspace) as client:  # restart: reconciliation at start-up
            after = job(client, launched["id"])
            assert after["state"] == "failed"
            assert "server started" in after["error"]
            # The exit status is readable only while the zombie is uncollected: subprocess's own
            # clean-up of dropped Popen objects may reap it first (timing-dependent), and then
            # the outputs decide. Either way the job is failed and says why.
            assert "killed by SIGKILL" in after["error"] or "outputs incomplete" in after["error"]
            log = client.get(f"/api/jobs/{launched['id']}/log").json()["lines"]
            assert log[0].startswith("$ ")  # the log is kept, with the settling footer
            assert log[-1].startswith(f"[job {launched['id']} failed")
            listed = {j["id"]: j["state"] for j in client.get("/api/jobs").json()}
            assert listed[launched["id"]] == "failed"  # nothing stays "running"


def test_a_job_still_running_at_restart_is_adopted_and_seen_to_its_end(
    workspace: Workspace,
) -> None:
    with stopped_processes() as pids:
        with client_for(workspace) as client:
            launched = launch(client, "train", "adopt", train_config(workspace, epochs=1))
            running = wait_until(
                lambda: (j := job(client, launched["id"]))["pid"] and j, "the process to start"
            )
            pids.append(running["pid"])
            # Paused, so that it is certainly still there when the next app starts.
            os.killpg(running["pid"], signal.SIGSTOP)
        with client_for(workspace) as client:
            adopted = job(client, launched["id"])
            assert adopted["state"] == "running" and "adopted" in adopted["note"]
            os.killpg(running["pid"], signal.SIGCONT)
            done = wait_state(client, launched["id"], TERMINAL)
            assert done["state"] == "succeeded", done["error"]
            # Its exit code is known if this process still could collect it (it started it);
            # a server that did not start it judges from the outputs, and says so.
            assert done["exit_code"] == 0 or "judged from outputs" in done["note"]
            assert (workspace.runs / "adopt" / "best.safetensors").is_file()


def test_jobs_wait_their_turn_one_at_a_time(workspace: Workspace) -> None:
    with client_for(workspace) as client, stopped_processes() as pids:
        first = launch(client, "train", "first", train_config(workspace, epochs=200))
        second = launch(client, "train", "second", train_config(workspace, epochs=1))
        running = wait_until(
            lambda: (j := job(client, first["id"]))["pid"] and j, "the first job's process"
        )
        pids.append(running["pid"])
        assert job(client, second["id"])["state"] == "queued"  # max_jobs = 1
        cancelled = client.post(f"/api/jobs/{second['id']}/cancel", headers=JSON).json()
        assert cancelled["state"] == "cancelled" and cancelled["pid"] is None  # never started
        assert (
            client.post(f"/api/jobs/{first['id']}/cancel", headers=JSON).json()["state"]
            == "cancelled"
        )


# ============================================================================================
# The jobs API without running anything
# ============================================================================================


def test_refused_launches_start_nothing_and_name_the_field(workspace: Workspace) -> None:
    with client_for(workspace) as client:
        for kind, config, field in [
            ("train", train_config(workspace, epochs=-1), "optim.epochs"),
            ("train", merge(train_config(workspace), {"data": {"recordings": ["x.mcap"]}}),
             "data.recordings"),
            ("train", merge(train_config(workspace), {"model": {"n_leds": 3}}), "model.n_leds"),
            ("eval", {"checkpoint": "tiny/nope.safetensors"}, "checkpoint"),
        ]:  # fmt: skip
            for path in (f"/api/jobs/{kind}", f"/api/jobs/{kind}/check"):
                response = client.post(path, json={"name": "refused", "config": config})
                assert response.status_code == 422, (path, response.text)
                body = response.json()
                assert body["field"] == field and field in body["detail"]
        assert client.get("/api/jobs").json() == []  # no job was made
        assert not (workspace.runs / "refused").exists()
        assert client.post("/api/jobs/train", json={"config": []}).status_code == 422
        assert client.post("/api/jobs/dance", json={}).status_code == 422

        checked = client.post(
            "/api/jobs/train/check", json={"name": "fine", "config": train_config(workspace)}
        )
        assert checked.status_code == 200, checked.text
        body = checked.json()
        assert body["out_dir"] == "fine" and body["config"]["model"]["n_leds"] == 4
        assert body["config"]["data"]["recordings"] == [str(workspace.data / workspace.recording)]
        assert client.get("/api/jobs").json() == []  # a check starts nothing


def test_job_endpoints_refuse_unknown_jobs_and_the_forms_are_served(workspace: Workspace) -> None:
    with client_for(workspace) as client:
        for path in ("/api/jobs/0123456789ab", "/api/jobs/../../etc", "/api/jobs/xyz/log"):
            assert client.get(path).status_code == 404, path
        assert client.post("/api/jobs/0123456789ab/cancel", headers=JSON).status_code == 404
        assert client.post("/api/jobs/0123456789ab/resume", headers=JSON).status_code == 404
        form = client.get("/api/jobs/forms/train").json()
        assert form["config"] == "ledpretext.config.TrainConfig"
        sections = {s["name"]: s for s in form["sections"]}
        assert list(sections) == ["", "data", "model", "loss", "optim", "augment"]
        epochs = next(f for f in sections["optim"]["fields"] if f["path"] == "optim.epochs")
        assert epochs["kind"] == "int" and epochs["default"] == 12 and epochs["advanced"]
        paper = client.get("/api/jobs/forms/train", params={"recipe": "paper"}).json()
        epochs = next(
            f for s in paper["sections"] for f in s["fields"] if f["path"] == "optim.epochs"
        )
        assert epochs["default"] == 40
        refused = client.get("/api/jobs/forms/train", params={"recipe": "fast"})
        assert refused.status_code == 422 and refused.json()["field"] == "recipe"
        assert client.get("/api/jobs/forms/eval").json()["sections"][0]["fields"][0]["kind"] == (
            "checkpoint"
        )
        paths = client.get("/openapi.json").json()["paths"]
        for path in ("/api/jobs", "/api/jobs/{kind}", "/api/jobs/{kind}/check",
                     "/api/jobs/{job_id}", "/api/jobs/{job_id}/events", "/api/jobs/{job_id}/log",
                     "/api/jobs/{job_id}/curves", "/api/jobs/{job_id}/cancel",
                     "/api/jobs/{job_id}/resume", "/api/jobs/forms/train"):  # fmt: skip
            assert path in paths, path
    with client_for(workspace, jobs=False) as client:
        response = client.get("/api/jobs")
        assert response.status_code == 503 and "off" in response.json()["detail"]


def test_resume_refuses_what_cannot_be_resumed(workspace: Workspace) -> None:
    from app.jobs.service import Jobs

    jobs = Jobs(workspace.data, workspace.runs, start=False)  # no runner: nothing starts
    store = jobs.store
    empty = store.create("train", "empty", {"optim": {"epochs": 2}}, "empty", ".jobs/e.log", None)
    store.request_cancel(empty.id)  # cancelled before it wrote a checkpoint
    with pytest.raises(JobStateError, match="no checkpoint"):
        jobs.resume(empty.id)
    evaluation = store.create("eval", "e", {}, "tiny/eval/e", ".jobs/v.log", None)
    with pytest.raises(JobStateError, match="only training"):
        jobs.resume(evaluation.id)
    queued = store.create("train", "q", {}, "tiny", ".jobs/q.log", None)
    with pytest.raises(JobStateError, match="queued; it can be resumed once it ended"):
        jobs.resume(queued.id)
    store.request_cancel(queued.id)
    other = store.create("train", "o", {}, "tiny", ".jobs/o.log", None)
    with pytest.raises(JobStateError, match=f"job {other.id} is already writing run 'tiny'"):
        jobs.resume(queued.id)
