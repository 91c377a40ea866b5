"""Faults (issue 32): the dashboard under load, `kill -9` in the middle of work, and a full disk.

1. Load: the real dashboard (uvicorn on loopback, in this process, on the demo data) with 16
   keep-alive clients for 60 s on a mix of the page's requests; errors, latency per route kind,
   requests/s, and the server's memory after the warm-up and at the end.
2. Kill: `ledpretext serve` as a process with a tiny training launched through the API, killed
   with SIGKILL (alone, then with the job), restarted; what the job became and whether the job
   database passes `PRAGMA integrity_check`. Then `ledpretext synth` killed in mid-write.
3. Full disk (root only): a 5 MiB tmpfs under synth, eval, train and the dashboard; exit codes,
   one-line errors, and what was left on the disk.

Figures are printed as they come; the targets are judged at the end (exit 1 if one failed). Run:
    nice -n 10 .venv/bin/python benchmarks/bench_faults.py [--data data] [--runs runs]
        [--seconds 60] [--clients 16] [--only load,kill,disk] [--work DIR]
"""

from __future__ import annotations

import argparse
import contextlib
import http.client
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))  # bench_dashboard, when run as a script
from bench_dashboard import OVERLAYS, Server, free_port, rss_mib  # noqa: E402

from app.settings import Settings  # noqa: E402
from ledpretext.demo import DEMO_RECORDING, DEMO_RUN, ensure_demo  # noqa: E402

JSON_HEADERS = {"Content-Type": "application/json"}  # what a state-changing request needs
WAIT_S = 600.0  # generous: jobs start a Python with torch on a machine that may be busy
TERMINAL = {"succeeded", "failed", "cancelled"}
TINY_BUILDER = "cpu_160x90"  # the tiny recording's own size: a training of a few seconds


@dataclass
class Targets:
    """Each target's verdict, in the order met; printed at the end."""

    verdicts: list[tuple[str, bool | None, str]] = field(default_factory=list)

    def judge(self, name: str, ok: bool, detail: str) -> None:
        self.verdicts.append((name, ok, detail))

    def skip(self, name: str, reason: str) -> None:
        """A target this machine cannot measure: shown, and not a failure."""
        self.verdicts.append((name, None, reason))

    def report(self) -> bool:
        print("\n== targets")
        for name, ok, detail in self.verdicts:
            print(f"{'SKIP' if ok is None else 'PASS' if ok else 'FAIL'}  {name}: {detail}")
        return all(ok is not False for _, ok, _ in self.verdicts)


def cli(*args: str | Path) -> list[str]:
    """The `ledpretext` command with these arguments, run by this Python."""
    return [sys.executable, "-m", "app.cli", *map(str, args)]


# ============================================================================================
# HTTP helpers
# ============================================================================================


def request(
    port: int, method: str, path: str, body: Any = None, timeout: float = 60.0
) -> tuple[int, Any]:
    """(status, JSON body or raw bytes) of one request on a fresh connection."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    try:
        payload = None if body is None else json.dumps(body).encode()
        conn.request(method, path, body=payload, headers=JSON_HEADERS if method == "POST" else {})
        response = conn.getresponse()
        data = response.read()
    finally:
        conn.close()
    if response.getheader("Content-Type", "").startswith("application/json"):
        return response.status, json.loads(data)
    return response.status, data


def wait_until(check: Callable[[], Any], what: str, timeout_s: float = WAIT_S) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        with contextlib.suppress(OSError):  # a server still starting refuses connections
            value = check()
            if value:
                return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for {what}")
        time.sleep(0.2)


# ============================================================================================
# 1. Load
# ============================================================================================


@dataclass(frozen=True)
class Site:
    """What the load clients ask about."""

    recording: str
    checkpoint: str
    eval: str | None
    n_rows: int
    hot_rows: list[int]  # a stretch the page plays back: its maps are cached after the warm-up


@dataclass
class Sample:
    at: float  # seconds since the start
    kind: str
    ms: float
    ok: bool
    detail: str = ""


def load_paths(site: Site, rng: np.random.Generator) -> tuple[str, str, Any]:
    """(route kind, path, POST body or None) of one request, drawn with the page's mix."""
    rec, ckpt = site.recording, site.checkpoint
    row = int(rng.integers(0, site.n_rows))
    frame = f"/api/frame?recording={rec}&checkpoint={ckpt}&overlays={OVERLAYS}&opacity=0.5&row="
    draw = rng.random()
    if draw < 0.30:
        return "frame, played rows", frame + str(int(rng.choice(site.hot_rows))), None
    if draw < 0.45:
        return "frame, any row", frame + str(row), None
    if draw < 0.55:
        return "frame_info", f"/api/frame_info?recording={rec}&row={row}", None
    if draw < 0.60:
        return "timeline", f"/api/timeline?recording={rec}&checkpoint={ckpt}", None
    if draw < 0.70 and site.eval is not None:
        offset = int(rng.integers(0, max(site.n_rows - 50, 1)))
        sort = str(rng.choice(["row", "E_uv", "E_psi"]))
        return "samples", f"/api/samples?eval={site.eval}&sort={sort}&offset={offset}", None
    if draw < 0.85:
        listing = str(rng.choice(["recordings", "checkpoints", "evals", "jobs"]))
        return "listings", f"/api/{listing}", None
    if draw < 0.92:
        return "cache", "/api/cache", None
    if draw < 0.97:
        return "maps", f"/api/maps?recording={rec}&row={row}&checkpoint={ckpt}", None
    config = {"recipe": "none", "data": {"recordings": [rec]}}
    return "train check (POST)", "/api/jobs/train/check", {"name": "load-check", "config": config}


def client_loop(
    port: int, site: Site, seed: int, start: float, deadline: float, out: list[Sample]
) -> None:
    """One client: keep-alive requests until `deadline`, each recorded (errors too)."""
    rng = np.random.default_rng(seed)
    conn: http.client.HTTPConnection | None = None
    while time.perf_counter() < deadline:
        kind, path, body = load_paths(site, rng)
        began = time.perf_counter()
        try:
            if conn is None:
                conn = http.client.HTTPConnection("127.0.0.1", port, timeout=120)
            if body is None:
                conn.request("GET", path)
            else:
                conn.request("POST", path, body=json.dumps(body).encode(), headers=JSON_HEADERS)
            response = conn.getresponse()
            data = response.read()
            ok = 200 <= response.status < 300
            detail = "" if ok else f"{response.status} {path}: {data[:200]!r}"
        except (OSError, http.client.HTTPException) as exc:
            ok, detail = False, f"{type(exc).__name__} {path}: {exc}"
            if conn is not None:
                conn.close()
            conn = None  # a fresh connection for the next request
        now = time.perf_counter()
        out.append(Sample(began - start, kind, (now - began) * 1000, ok, detail))
    if conn is not None:
        conn.close()


def watch_memory(stop: threading.Event, start: float, trail: list[tuple[float, float]]) -> None:
    while not stop.is_set():
        trail.append((time.perf_counter() - start, rss_mib()))
        stop.wait(1.0)


def load_site(server: Server, recording: str, checkpoint: str) -> Site:
    rec = server.services.catalog.recording(recording)
    n_rows = len(rec.index)
    status, evals = request(server.port, "GET", "/api/evals")
    ids = (
        [e["id"] for e in evals if e["id"].startswith(checkpoint.rsplit("/", 1)[0] + "/")]
        if status == 200
        else []
    )
    start = n_rows // 3
    return Site(
        recording, checkpoint, ids[0] if ids else None, n_rows, list(range(start, start + 40))
    )


def bench_load(args: argparse.Namespace, targets: Targets) -> None:
    print(
        f"\n== load: {args.clients} clients for {args.seconds:.0f} s (warm-up {args.warmup:.0f} s)"
    )
    ensure_demo(args.data, args.runs)
    with tempfile.TemporaryDirectory() as cache:
        settings = Settings(
            data_dir=args.data,
            runs_dir=args.runs,
            port=free_port(),
            viser_port=None,
            cache_dir=Path(cache),
        )
        import torch

        torch.set_num_threads(1)  # as `ledpretext serve` runs inference
        with Server(settings) as server:
            site = load_site(server, DEMO_RECORDING, f"{DEMO_RUN}/best.safetensors")
            print(
                f"{site.recording} ({site.n_rows} rows), checkpoint {site.checkpoint}, evaluation "
                f"{site.eval}; {os.cpu_count()} CPU cores, load average "
                f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}"
            )
            samples, trail = run_clients(server.port, site, args.clients, args.seconds)
    print_load(samples, trail, args.warmup, args.seconds, targets)


def run_clients(
    port: int, site: Site, n_clients: int, seconds: float
) -> tuple[list[Sample], list[tuple[float, float]]]:
    per_client: list[list[Sample]] = [[] for _ in range(n_clients)]
    trail: list[tuple[float, float]] = []
    stop = threading.Event()
    start = time.perf_counter()
    deadline = start + seconds
    threads = [
        threading.Thread(target=client_loop, args=(port, site, i, start, deadline, per_client[i]))
        for i in range(n_clients)
    ]
    monitor = threading.Thread(target=watch_memory, args=(stop, start, trail))
    monitor.start()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    stop.set()
    monitor.join()
    trail.append((time.perf_counter() - start, rss_mib()))
    return [s for samples in per_client for s in samples], trail


def print_load(
    samples: list[Sample],
    trail: list[tuple[float, float]],
    warmup: float,
    seconds: float,
    targets: Targets,
) -> None:
    errors = [s for s in samples if not s.ok]
    measured = [s for s in samples if s.at >= warmup]
    span = max(seconds - warmup, 1e-9)
    print(
        f"requests: {len(samples)} ({len(samples) / seconds:.1f}/s overall, "
        f"{len(measured) / span:.1f}/s after the warm-up); errors: {len(errors)}"
    )
    for s in errors[:5]:
        print(f"  error at {s.at:.1f} s: {s.detail}")
    print(
        f"  {'route kind':<20} {'n':>6} {'errors':>6} {'p50 ms':>7} {'p95 ms':>7} (after warm-up)"
    )
    for kind in sorted({s.kind for s in samples}):
        n = sum(s.kind == kind for s in samples)
        failed = sum(s.kind == kind for s in errors)
        ms = np.array([s.ms for s in measured if s.kind == kind] or [np.nan])
        p50, p95 = np.percentile(ms, 50), np.percentile(ms, 95)
        print(f"  {kind:<20} {n:>6} {failed:>6} {p50:>7.1f} {p95:>7.1f}")
    after_warmup = next((rss for at, rss in trail if at >= warmup), trail[-1][1])
    end = trail[-1][1]
    growth = (end - after_warmup) / after_warmup * 100
    marks = [p for i, p in enumerate(trail[:-1]) if i % 10 == 0] + [trail[-1]]
    print(
        f"  process RSS [MiB] (server and clients) at t [s]: "
        f"{', '.join(f'{at:.0f}: {rss:.0f}' for at, rss in marks)}"
    )
    print(
        f"  RSS after the warm-up {after_warmup:.0f} MiB, at the end {end:.0f} MiB: "
        f"growth {growth:+.1f}%, peak {max(r for _, r in trail):.0f} MiB"
    )
    targets.judge("load: errors", not errors, f"{len(errors)} of {len(samples)} requests")
    targets.judge("load: RSS growth after warm-up <= 10%", growth <= 10.0, f"{growth:+.1f}%")


# ============================================================================================
# 2. Kill
# ============================================================================================


class ServeProcess:
    """`ledpretext serve` on a free loopback port, as its own process (so that it can be killed)."""

    def __init__(self, data: Path, runs: Path, log: Path) -> None:
        self.port = free_port()
        self.data, self.runs = data, runs
        self.log = log
        command = cli("serve", "--data", data, "--runs", runs, "--port", self.port, "--no-scene")
        with open(log, "ab") as out:
            self.proc = subprocess.Popen(
                command, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT
            )
        wait_until(self._healthy, f"the dashboard on port {self.port}", 300)

    def _healthy(self) -> bool:
        if self.proc.poll() is not None:
            raise RuntimeError(f"the server exited ({self.proc.returncode}); see {self.log}")
        return request(self.port, "GET", "/api/health", timeout=5)[0] == 200

    def job(self, job_id: str) -> dict[str, Any]:
        status, body = request(self.port, "GET", f"/api/jobs/{job_id}")
        if status != 200:
            raise RuntimeError(f"GET /api/jobs/{job_id}: {status} {body}")
        return body

    def restart(self) -> ServeProcess:
        """A new server on the same folders (after this one died)."""
        return ServeProcess(self.data, self.runs, self.log)

    def kill(self) -> None:
        """SIGKILL, as a crash or the OOM killer would; nothing of the server's shutdown runs."""
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.kill()


def tiny_train(recording: str, epochs: int) -> dict[str, Any]:
    """The job config of a training of a few seconds (as tests/test_jobs.py's)."""
    return {
        "recipe": "none",
        "data": {
            "recordings": [recording],
            "split": {"block_s": 10, "val_share": 0.2, "test_share": 0.2, "guard_s": 1},
        },
        "model": {"builder": TINY_BUILDER},
        "optim": {"epochs": epochs, "batch_size": 16, "lr": 3e-3, "warmup_epochs": 0.2},
        "threads": 1,
    }


def integrity(db: Path) -> str:
    """`PRAGMA integrity_check` of the job database ("ok" when intact)."""
    try:
        with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as conn:
            return ", ".join(str(row[0]) for row in conn.execute("PRAGMA integrity_check"))
    except sqlite3.Error as exc:
        return f"cannot check: {exc}"


def make_tiny_recording(data: Path) -> str:
    """A 45 s recording at 160x90 (as the tests' site), by the CLI; its id below `data`."""
    data.mkdir(parents=True, exist_ok=True)
    path = data / "tiny.mcap"
    if not path.is_file():
        args = ("--minutes", 0.75, "--seed", 3, "--width", 160, "--height", 90, "--peer-bias", 0.8)
        done = subprocess.run(cli("synth", *args, path), capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"synth of {path} failed ({done.returncode}): {done.stderr[-500:]}")
    return path.name


def launch_and_wait_training(
    server: ServeProcess, recording: str, name: str, epochs: int, checkpointed: bool = False
) -> dict:
    """Launch a tiny training; its view once it trains (and, if asked, has a checkpoint)."""
    status, job = request(
        server.port,
        "POST",
        "/api/jobs/train",
        {"name": name, "config": tiny_train(recording, epochs)},
    )
    if status != 201:
        raise RuntimeError(f"launch refused: {status} {job}")

    def training() -> dict | None:
        j = server.job(job["id"])
        if j["state"] in TERMINAL:
            raise RuntimeError(
                f"job {j['id']} ended before it was killed: {j['state']} {j['error']}"
            )
        progress = j.get("progress") or {}
        in_loop = j["pid"] and progress.get("phase") in ("training", "validating")
        written = not checkpointed or (server.runs / j["out_dir"] / "last.safetensors").is_file()
        return j if in_loop and written else None

    return wait_until(training, f"job {job['id']} in its training loop")


def bench_kill(work: Path, targets: Targets, pids: list[int]) -> None:
    print("\n== kill -9")
    data, runs = work / "data", work / "runs"
    recording = make_tiny_recording(data)
    log = work / "serve.log"
    server = ServeProcess(data, runs, log)
    try:
        server = kill_server_alone(server, recording, targets, pids)
        server = kill_server_and_job(server, recording, targets, pids)
    finally:
        server.stop()
    kill_synth(work / "out", targets)


def kill_server_alone(
    server: ServeProcess, recording: str, targets: Targets, pids: list[int]
) -> ServeProcess:
    """The server dies, its training goes on: the next server adopts it and sees it end."""
    running = launch_and_wait_training(server, recording, "adopt", epochs=3)
    pids.append(running["pid"])
    server.kill()
    print(f"server killed (SIGKILL) while job {running['id']} trained (pid {running['pid']})")
    server = server.restart()
    after = server.job(running["id"])
    adopted = after["state"] == "running" and "adopted" in (after["note"] or "")
    print(f"  after the restart: {after['state']}; note: {after['note']}")
    done = wait_until(
        lambda: (j := server.job(running["id"]))["state"] in TERMINAL and j, "its end"
    )
    print(
        f"  then: {done['state']} (exit code {done['exit_code']}; {done['note'] or done['error']})"
    )
    check = integrity(server.runs / "ledpretext.sqlite")
    print(f"  job database integrity_check: {check}")
    targets.judge(
        "kill server alone: job adopted, then succeeded",
        adopted and done["state"] == "succeeded",
        f"after the restart {after['state']} ({'adopted' if adopted else 'not adopted'}), "
        f"then {done['state']}",
    )
    targets.judge("kill server alone: database intact", check == "ok", check)
    return server


def kill_server_and_job(
    server: ServeProcess, recording: str, targets: Targets, pids: list[int]
) -> ServeProcess:
    """The server and its training die together: the job is failed, and resumable from the
    checkpoint it wrote."""
    running = launch_and_wait_training(server, recording, "crash", epochs=200, checkpointed=True)
    pids.append(running["pid"])
    with contextlib.suppress(ProcessLookupError):
        os.killpg(running["pid"], signal.SIGKILL)
    server.kill()
    print(f"server and job {running['id']} (pid {running['pid']}) killed together (SIGKILL)")
    server = server.restart()
    after = server.job(running["id"])
    print(
        f"  after the restart: {after['state']}, resumable {after['resumable']}; {after['error']}"
    )
    check = integrity(server.runs / "ledpretext.sqlite")
    print(f"  job database integrity_check: {check}")
    targets.judge(
        "kill server and job: failed and resumable",
        after["state"] == "failed" and after["resumable"],
        f"{after['state']}, resumable {after['resumable']}",
    )
    targets.judge("kill server and job: database intact", check == "ok", check)
    return server


def kill_synth(out: Path, targets: Targets) -> None:
    """`ledpretext synth` killed once it has started writing: nothing may be at its -o path."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / "killed.mcap"
    args = ("--minutes", 3, "--width", 640, "--height", 360)  # a minute or more of writing
    proc = subprocess.Popen(
        cli("synth", *args, path), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        wait_until(lambda: written(out) or proc.poll() is not None, "synth to start writing", 300)
        time.sleep(1.0)  # well into the write
    finally:
        ended_first = proc.poll() is not None
        proc.kill()
        proc.wait()
    left = ", ".join(f"{p.name} ({p.stat().st_size} B)" for p in sorted(out.iterdir()))
    outputs = [p for p in (path, path.with_name("killed.truth.parquet")) if p.exists()]
    print(
        f"synth killed (SIGKILL) in mid-write{' (it had ended already)' if ended_first else ''}: "
        f"at its output paths: {', '.join(p.name for p in outputs) or 'nothing'}; "
        f"in the folder: {left or 'nothing'}"
    )
    targets.judge(
        "kill synth: nothing at its output paths",
        not outputs and not ended_first,
        ", ".join(map(str, outputs)) or ("it ended before the kill" if ended_first else "nothing"),
    )


def written(folder: Path) -> bool:
    """True once a file in `folder` holds data."""
    return any(p.is_file() and p.stat().st_size > 0 for p in folder.iterdir())


# ============================================================================================
# 3. Full disk
# ============================================================================================


@contextlib.contextmanager
def small_tmpfs(folder: Path, size: str = "5m") -> Iterator[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)],
        check=True,
        capture_output=True,
    )
    try:
        yield folder
    finally:
        if subprocess.run(["umount", str(folder)], check=False).returncode != 0:
            subprocess.run(["umount", "-l", str(folder)], check=False)  # detached once unused


BALLAST = ".ballast"  # what fills the disk; not an output


def fill(disk: Path, leave_bytes: int | None) -> None:
    """Empty the disk, then fill it but for `leave_bytes` (None: leave it empty)."""
    for path in disk.iterdir():
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
    if leave_bytes is None:
        return
    stat = os.statvfs(disk)
    size = stat.f_bavail * stat.f_frsize - leave_bytes
    if size > 0:
        with open(disk / BALLAST, "wb") as f:
            f.write(b"\0" * size)


def leftovers(disk: Path) -> list[tuple[str, int]]:
    return sorted(
        (str(p.relative_to(disk)), p.stat().st_size)
        for p in disk.rglob("*")
        if p.is_file() and p.name != BALLAST
    )


def suspicious(files: list[tuple[str, int]]) -> list[str]:
    """Files that look like half-written or temporary outputs."""
    marks = (".partial", ".tmp", "-journal")
    return [name for name, size in files if size == 0 or any(m in name for m in marks)]


def disk_case(
    name: str,
    disk: Path,
    leave: int | None,
    command: list[str],
    outputs: list[str],
    targets: Targets,
) -> None:
    fill(disk, leave)
    done = subprocess.run(command, capture_output=True, timeout=900)
    stderr = done.stderr.decode("utf-8", "replace")  # bytes: text mode turns "\r" into "\n"
    # Progress bars redraw with carriage returns: the lines without one are what was said.
    lines = [line for line in stderr.split("\n") if line.strip() and "\r" not in line]
    one_line = len(lines) == 1 and "Traceback" not in stderr
    files = leftovers(disk)
    bad = suspicious(files) + [o for o in outputs if (disk / o).exists()]
    print(
        f"{name}: exit {done.returncode}; stderr {len(lines)} line(s), "
        f"{'one line, no traceback' if one_line else 'NOT one line'}: {lines[-1] if lines else ''!r}"
    )
    print(f"  left on the disk: {', '.join(f'{n} ({s} B)' for n, s in files) or 'nothing'}")
    targets.judge(
        f"disk full, {name}: exit 2 with one line",
        done.returncode == 2 and one_line,
        f"exit {done.returncode}, {len(lines)} stderr line(s)",
    )
    targets.judge(f"disk full, {name}: no partial output", not bad, ", ".join(bad) or "none")


EVAL_FLAGS = ["--split", "all", "--bootstrap", "100", "--no-progress"]
TRAIN_FLAGS = [  # the tiny training of the kill scenario, one epoch
    "--recipe", "none", "--model.builder", TINY_BUILDER, "--optim.epochs", "1",
    "--optim.batch-size", "16", "--data.split.block-s", "10", "--data.split.val-share", "0.2",
    "--data.split.test-share", "0.2", "--data.split.guard-s", "1", "--threads", "1",
    "--no-progress",
]  # fmt: skip


def bench_disk(work: Path, args: argparse.Namespace, targets: Targets) -> None:
    print("\n== full disk (5 MiB tmpfs)")
    if os.geteuid() != 0:
        print("disk full: skipped (needs root to mount a tmpfs)")
        targets.skip("disk full", "needs root to mount a tmpfs")
        return
    recording = work / "data" / make_tiny_recording(work / "data")
    ensure_demo(args.data, args.runs, progress=False)
    checkpoint = (args.runs / DEMO_RUN / "best.safetensors").resolve()
    with contextlib.ExitStack() as stack:
        try:
            disk = stack.enter_context(small_tmpfs(work / "full"))
        except subprocess.CalledProcessError as exc:  # a container without CAP_SYS_ADMIN
            reason = f"mount failed: {exc.stderr.decode().strip()}"
            print(f"disk full: skipped ({reason})")
            targets.skip("disk full", reason)
            return
        synth = cli("synth", "--minutes", 1, disk / "rec.mcap")  # about 11 MB
        disk_case("synth", disk, None, synth, ["rec.mcap", "rec.truth.parquet"], targets)
        evaluate = cli(
            "eval", "--checkpoint", checkpoint, "--recordings", recording, "--out-dir",
            disk / "eval", *EVAL_FLAGS,
        )  # fmt: skip
        outputs = ["eval/per_sample.parquet", "eval/summary.json"]
        disk_case("eval", disk, 8192, evaluate, outputs, targets)
        train = cli(
            "train", *TRAIN_FLAGS, "--data.recordings", recording, "--run-dir", disk / "run"
        )
        outputs = ["run/best.safetensors", "run/last.safetensors"]
        disk_case("train", disk, 65536, train, outputs, targets)  # room for its logs only
        serve_on_full_disk(disk, work, args, targets)


def serve_on_full_disk(disk: Path, work: Path, args: argparse.Namespace, targets: Targets) -> None:
    """`ledpretext serve` with its runs folder (database, map cache) on the full disk: frames
    still answer, job routes answer 507 in one line, never 500; no temporary file is left."""
    fill(disk, 1 << 20)
    runs = disk / "runs"
    shutil.copytree(args.runs / DEMO_RUN, runs / DEMO_RUN, ignore=shutil.ignore_patterns(".cache"))
    server = ServeProcess(args.data.resolve(), runs, work / "serve-full.log")
    statuses: dict[str, list[int]] = {}
    try:
        fill_rest(disk)  # after the start: the server has made its database
        _, recording = request(server.port, "GET", f"/api/recording?recording={DEMO_RECORDING}")
        for row in np.random.default_rng(5).integers(0, recording["rows"], 10):
            path = (
                f"/api/frame?recording={DEMO_RECORDING}&checkpoint={DEMO_RUN}/best.safetensors"
                f"&overlays={OVERLAYS}&row={row}"
            )
            statuses.setdefault("frame", []).append(request(server.port, "GET", path)[0])
        statuses["jobs"] = [request(server.port, "GET", "/api/jobs")[0]]
        config = {"name": "full", "config": tiny_train(DEMO_RECORDING, 1)}
        status, body = request(server.port, "POST", "/api/jobs/train", config)
        statuses["launch"] = [status]
        print(f"dashboard on the full disk: launch answered {status}: {str(body)[:200]}")
        time.sleep(2.0)  # the runner tries to start it
        status, jobs = request(server.port, "GET", "/api/jobs")
        statuses["jobs after launch"] = [status]
        for job in jobs if status == 200 else []:  # none should run; if one does, it must end
            if job["state"] not in TERMINAL:
                request(server.port, "POST", f"/api/jobs/{job['id']}/cancel")
    finally:
        server.stop()
    files = leftovers(disk)
    temp = [n for n in suspicious(files) if not n.endswith((".sqlite-wal", ".sqlite-shm"))]
    print("  statuses: " + "; ".join(f"{k} {sorted(set(v))}" for k, v in statuses.items()))
    print(f"  temporary or empty files left: {', '.join(temp) or 'none'}")
    errors = [s for v in statuses.values() for s in v if s == 500]
    targets.judge("disk full, dashboard: no 500", not errors, f"{len(errors)} answers 500")
    targets.judge(
        "disk full, dashboard: no temporary files left", not temp, ", ".join(temp) or "none"
    )


def fill_rest(disk: Path) -> None:
    """Take what is still free (the server has opened its database by now)."""
    stat = os.statvfs(disk)
    with open(disk / f"{BALLAST}2", "wb") as f, contextlib.suppress(OSError):
        f.write(b"\0" * (stat.f_bavail * stat.f_frsize))


# ============================================================================================


def run_scenario(name: str, scenario: Callable[[], None], targets: Targets) -> None:
    """Run one scenario; one that breaks is a failed target, and the next one still runs."""
    try:
        scenario()
    except Exception as exc:  # a product bug or a timeout: reported, not raised
        print(f"{name}: stopped by {type(exc).__name__}: {exc}")
        targets.judge(f"{name}: ran to its end", False, f"{type(exc).__name__}: {exc}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("data"), help="the demo's data folder")
    parser.add_argument("--runs", type=Path, default=Path("runs"), help="the demo's runs folder")
    parser.add_argument(
        "--seconds", type=float, default=60.0, help="load: duration, warm-up included"
    )
    parser.add_argument("--warmup", type=float, default=10.0, help="load: warm-up [s]")
    parser.add_argument("--clients", type=int, default=16)
    parser.add_argument("--only", default="load,kill,disk", help="comma list of load, kill, disk")
    parser.add_argument(
        "--work", type=Path, default=None, help="scratch folder (default: a temporary one)"
    )
    args = parser.parse_args()
    parts = set(args.only.split(","))
    targets = Targets()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_faults_"))
    work.mkdir(parents=True, exist_ok=True)
    pids: list[int] = []  # job processes to stop whatever happens
    scenarios: dict[str, Callable[[], None]] = {
        "load": lambda: bench_load(args, targets),
        "kill": lambda: bench_kill(work, targets, pids),
        "disk": lambda: bench_disk(work, args, targets),
    }
    try:
        for name, scenario in scenarios.items():
            if name in parts:
                run_scenario(name, scenario, targets)
    finally:
        for pid in pids:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pid, signal.SIGKILL)
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    return 0 if targets.report() else 1


if __name__ == "__main__":
    sys.exit(main())
