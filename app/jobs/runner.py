"""The runner: starts queued jobs as processes of the project's own CLI and sees them to the end.

Each job is `python -m ledpretext.cli train|eval --config-file <its config>` (an audit:
`ledpretext audit <recording>` and its flags) in a session of its own, its output captured to its log file, so a crash (or a bad config) cannot take the server
down and the server's Ctrl-C does not reach it. At most `max_parallel` jobs run at once over the
runs folder. Jobs outlive a server that stops; the next server started on the runs folder
reconciles: a job whose process still runs is adopted and watched again, one whose process is
gone is marked failed (or succeeded, when its outputs say it finished) and keeps its log.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import ledpretext
from app.jobs import procs
from app.jobs.forms import audit_argv
from app.jobs.store import JobRecord, JobStore, State
from app.jobs.watch import open_own, read_json
from app.paths import id_of, list_ids
from ledpretext.checkpoint import checkpoint_epoch
from ledpretext.errors import CheckpointError
from ledpretext.fsio import OutputError, write_text

JOBS_DIR = ".jobs"  # below the runs folder: hidden, so the catalog never lists it


def job_dir(runs_dir: Path, job_id: str) -> Path:
    return Path(runs_dir) / JOBS_DIR / job_id


def job_command(job: JobRecord, config_path: Path, python: str = sys.executable) -> list[str]:
    if job.kind == "audit":  # `ledpretext audit` takes flags (the config file is kept, for reading)
        return [python, "-m", "ledpretext.cli", "audit", *audit_argv(job.config)]
    return [python, "-m", "ledpretext.cli", job.kind, "--config-file", str(config_path)]


def child_env(base: Mapping[str, str] | None = None) -> dict[str, str]:
    """The server's environment, unbuffered output, and the folder this `ledpretext` was imported
    from first on PYTHONPATH: the job runs the very code the server runs."""
    env = dict(os.environ if base is None else base)
    env["PYTHONUNBUFFERED"] = "1"
    source = str(Path(ledpretext.__file__).resolve().parent.parent)
    paths = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    env["PYTHONPATH"] = os.pathsep.join([source, *(p for p in paths if p != source)])
    return env


# Handles of jobs still running when their runner closed. Kept for the life of the process: a
# collected Popen of a live child warns, and may reap it behind the back of the runner that adopts
# the job next (in the same process: tests, or an app created again).
_DETACHED: list[subprocess.Popen] = []


class Runner:
    def __init__(
        self,
        store: JobStore,
        runs_dir: Path,
        max_parallel: int = 1,
        cancel_grace_s: float = 15.0,
        poll_s: float = 0.5,
        python: str = sys.executable,
        cwd: Path | None = None,
    ) -> None:
        if max_parallel < 1:
            raise ValueError(f"max_parallel must be >= 1, got {max_parallel}")
        self.store = store
        self.runs_dir = Path(runs_dir)
        self.max_parallel = max_parallel
        self.cancel_grace_s = cancel_grace_s
        self.poll_s = poll_s
        self.python = python
        # Jobs run in the data folder: a recording path a checkpoint names relative is taken from
        # there, as the launcher checked it, never from wherever the server was started.
        self.cwd = cwd
        self._procs: dict[str, subprocess.Popen] = {}  # jobs this runner started
        self._adopted: dict[str, tuple[int, int | None]] = {}  # jobs of an earlier server
        self._lock = threading.RLock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # --- life cycle ---

    def start(self) -> None:
        """Reconcile what an earlier server left, then run the queue on a thread."""
        self.reconcile()
        self._thread = threading.Thread(target=self._loop, name="job-runner", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop watching; running jobs go on (the next server adopts them)."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        with self._lock:
            _DETACHED.extend(self._procs.values())
            self._procs.clear()

    def wake(self) -> None:
        self._wake.set()

    def running_pids(self) -> dict[str, int]:
        with self._lock:
            pids = {job_id: proc.pid for job_id, proc in self._procs.items()}
            pids |= {job_id: pid for job_id, (pid, _) in self._adopted.items()}
        return pids

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.poll()
            except Exception as exc:  # the loop must survive a bad row or a full disk
                print(f"ledpretext jobs: runner error: {exc}", file=sys.stderr)
            busy = bool(self._procs or self._adopted)
            # Idle, the loop sleeps until a submit wakes it (or a slow tick: another server on
            # the same runs folder may have queued work).
            self._wake.wait(self.poll_s if busy else 5.0)
            self._wake.clear()

    # --- one round ---

    def poll(self) -> None:
        """Finish jobs whose process ended, then start queued ones while there is room."""
        with self._lock:
            for job_id, proc in list(self._procs.items()):
                code = proc.poll()
                if code is not None:
                    del self._procs[job_id]
                    self._finalize(job_id, code, watched=True)
            for job_id, (pid, started) in list(self._adopted.items()):
                code = procs.reap(pid)  # ours only when this very process started it
                if code is not None or not procs.alive(pid, started):
                    del self._adopted[job_id]
                    self._finalize(job_id, code, watched=code is not None)
            running = len(self.store.list(states=["running"]))
            for job in self.store.list(states=["queued"], oldest_first=True):
                if running >= self.max_parallel:
                    break
                if self.store.claim(job.id):
                    self._spawn(self.store.get(job.id))
                    running += 1

    def reconcile(self) -> None:
        """Jobs marked running by an earlier server: adopt the live ones, settle the rest."""
        with self._lock:
            for job in self.store.list(states=["running"]):
                if job.id in self._procs or job.id in self._adopted:
                    continue
                if job.pid is not None and procs.alive(job.pid, job.pid_start):
                    self._adopted[job.id] = (job.pid, job.pid_start)
                    self.store.set_note(
                        job.id,
                        f"adopted after a server restart: process {job.pid} was still running",
                    )
                    continue
                code = procs.reap(job.pid) if job.pid is not None else None
                self._finalize(job.id, code, watched=code is not None, restarted=True)

    # --- starting and stopping ---

    def _spawn(self, job: JobRecord) -> None:
        folder = job_dir(self.runs_dir, job.id)
        config_path = folder / "config.json"
        command = job_command(job, config_path, self.python)
        log_path = self.runs_dir / job.log_path
        try:
            write_text(config_path, json.dumps(job.config, indent=2))
            with open(log_path, "ab") as log:
                log.write(f"$ {shlex.join(command)}\n".encode())
                log.flush()
                proc = subprocess.Popen(
                    command,
                    stdin=subprocess.DEVNULL,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    env=child_env(),
                    cwd=self.cwd if self.cwd is not None and self.cwd.is_dir() else None,
                    start_new_session=True,  # its own process group: cancel signals all of it
                )
        except (OSError, OutputError) as exc:  # a full disk, or a runs folder gone read-only
            self.store.finish(job.id, "failed", error=f"could not start the process: {exc}")
            return
        self._procs[job.id] = proc
        self.store.set_process(job.id, proc.pid, procs.start_time(proc.pid))
        if self.store.get(job.id).cancel_requested:  # cancelled while it was being started
            procs.signal_job(proc.pid, signal.SIGTERM)

    def cancel(self, job_id: str) -> JobRecord:
        """Cancel a job: a queued one at once; a running one gets SIGTERM, then SIGKILL after
        `cancel_grace_s`, and this waits for it to end. What it wrote (checkpoints) stays."""
        job = self.store.request_cancel(job_id)
        if job.state != "running" or job.pid is None:
            return job
        with self._lock:
            proc = self._procs.get(job_id)
        procs.signal_job(job.pid, signal.SIGTERM)
        if not self._wait(proc, job, self.cancel_grace_s):
            procs.signal_job(job.pid, signal.SIGKILL)
            self._wait(proc, job, 10.0)
        self.poll()
        return self.store.get(job_id)

    def _wait(self, proc: subprocess.Popen | None, job: JobRecord, timeout_s: float) -> bool:
        if proc is not None:
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                return False
            return True
        assert job.pid is not None
        return procs.wait_gone(job.pid, job.pid_start, timeout_s)

    # --- the end of a job ---

    def _finalize(
        self, job_id: str, code: int | None, watched: bool, restarted: bool = False
    ) -> None:
        """Settle a job whose process ended. `watched`: its exit code is known."""
        job = self.store.get(job_id)
        if job.state != "running":
            return
        outputs = collect_outputs(job, self.runs_dir)
        log_path = self.runs_dir / job.log_path
        state: State
        error = note = None
        if job.cancel_requested:
            state = "cancelled"
        elif watched:
            state = "succeeded" if code == 0 else "failed"
            if state == "failed":
                found = error_line(log_path)
                error = procs.describe_exit(code) + (f": {found}" if found else "")
        elif job.pid is None:
            state, error = "failed", "the server stopped before the job's process started"
        else:  # not our child: only its outputs can tell how it ended
            state = "succeeded" if finished_outputs(job, self.runs_dir) else "failed"
            if state == "failed":
                found = error_line(log_path)
                when = "was gone when the server started" if restarted else "ended"
                error = f"its process ({job.pid}) {when} with its outputs incomplete" + (
                    f": {found}" if found else " (killed, or lost in a crash)"
                )
            note = "exit code unknown (not this server's child process): judged from outputs"
        if restarted and watched and state == "failed":
            error = f"{error} (seen when the server started)"
        # The footer goes first: whoever sees the final state also finds the log complete.
        _append(log_path, f"[job {job_id} {state}: {procs.describe_exit(code)}]\n")
        self.store.finish(job_id, state, code, error, outputs, note)


def collect_outputs(job: JobRecord, runs_dir: Path) -> dict[str, Any]:
    """What a job left: checkpoints and epochs of a training, the summary of an evaluation."""
    folder = Path(runs_dir) / job.out_dir
    out: dict[str, Any] = {}
    if job.kind == "train":
        out["run"] = job.out_dir
        for name in ("best", "last"):
            path = folder / f"{name}.safetensors"
            if path.is_file():
                out[name] = id_of(Path(runs_dir), path)
        checkpoints = folder / "checkpoints"
        out["checkpoints"] = [
            f"{job.out_dir}/checkpoints/{c}" for c in list_ids(checkpoints, ".safetensors")
        ]
        last = folder / "last.safetensors"
        with contextlib.suppress(CheckpointError):  # what a resume starts from
            own = last.is_file() and not last.is_symlink()  # a link could lead out of runs/
            out["epochs_done"] = checkpoint_epoch(last) if own else 0
        progress = read_json(folder / "progress.json")
        if progress is not None:
            out["progress"] = progress
    elif job.kind == "audit":
        out["audit_of"] = job.config.get("recording")
        out |= audit_result(Path(runs_dir) / job.log_path)
    else:
        out["eval"] = job.out_dir
        summary = read_json(folder / "summary.json")
        if summary is not None:
            out["summary"] = {
                k: v for k, v in summary.items() if isinstance(v, int | float | str | None)
            }
    return out


def finished_outputs(job: JobRecord, runs_dir: Path) -> bool:
    """Whether a job's outputs are complete (for a process whose exit code nobody saw)."""
    folder = Path(runs_dir) / job.out_dir
    if job.kind == "audit":
        return "audit_run" in audit_result(Path(runs_dir) / job.log_path)
    if job.kind == "train":
        progress = read_json(folder / "progress.json") or {}
        epochs = job.config.get("optim", {}).get("epochs")
        return progress.get("phase") == "done" and progress.get("epochs") == epochs
    summary = folder / "summary.json"
    started = job.started_at or job.created_at
    return summary.is_file() and summary.stat().st_mtime >= started


# `ledpretext audit`'s last line but its details, and its prediction's progress bar (tqdm).
AUDIT_DONE = re.compile(r"audit of .*?: (\d+) findings \(run (\d+) in ")
AUDIT_BAR = re.compile(r"predict:\s+\d+%\|[^|]*\|\s*(\d+)/(\d+)")


def _log_tail(log_path: Path, max_bytes: int = 64 * 1024) -> str:
    try:
        with open_own(log_path) as f:
            f.seek(max(0, log_path.stat().st_size - max_bytes))
            return f.read().decode("utf-8", errors="replace")
    except OSError:
        return ""


def audit_result(log_path: Path) -> dict[str, int]:
    """The audit run id and finding count an audit job's log reports (empty: not finished)."""
    found = AUDIT_DONE.findall(_log_tail(log_path))
    if not found:
        return {}
    findings, run = found[-1]
    return {"audit_run": int(run), "findings": int(findings)}


def audit_bar(log_path: Path) -> tuple[int, int] | None:
    """(rows predicted, rows to predict) from the last progress bar in an audit job's log."""
    found = AUDIT_BAR.findall(_log_tail(log_path, 8 * 1024))
    return (int(found[-1][0]), int(found[-1][1])) if found else None


def error_line(log_path: Path, max_bytes: int = 64 * 1024) -> str | None:
    """The line that says why a job failed: the CLI's one-line error, or a traceback's last."""
    try:
        with open_own(log_path) as f:
            f.seek(max(0, log_path.stat().st_size - max_bytes))
            lines = f.read().decode("utf-8", errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        if line.startswith("ledpretext: error:"):
            return line.removeprefix("ledpretext: error:").strip()
    starts = [k for k, line in enumerate(lines) if line.startswith("Traceback")]
    if starts:  # the exception line: the last unindented line after the last traceback
        tail = [x for x in lines[starts[-1] + 1 :] if x.strip() and not x.startswith(" ")]
        return tail[-1].strip() if tail else None
    return None


def _append(path: Path, text: str) -> None:
    try:
        with open(path, "a") as f:
            f.write(text)
    except OSError:
        pass  # the log's folder was removed by hand: the job's state is what matters


def wait_for(store: JobStore, job_id: str, states: set[str], timeout_s: float = 300.0) -> JobRecord:
    """Poll until the job is in one of `states` (tests and scripts); TimeoutError otherwise."""
    deadline = time.monotonic() + timeout_s
    while True:
        job = store.get(job_id)
        if job.state in states:
            return job
        if time.monotonic() > deadline:
            raise TimeoutError(f"job {job_id} is still {job.state} after {timeout_s:.0f} s")
        time.sleep(0.1)
