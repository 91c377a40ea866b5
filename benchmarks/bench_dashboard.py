"""Dashboard speed and memory at 640x360: frame + overlays latency (uncached and cached maps),
playback frames/s sustained by one browser, and server memory while scrubbing 10k frames.

Runs the real server (uvicorn on loopback, in this process) on the demo data (made once by
`ensure_demo`, as `ledpretext serve --demo` does) and measures over HTTP, as the page sees it.
The browser part needs Debian's chromium and Playwright; it is skipped without them. Run:
    nice -n 19 .venv/bin/python benchmarks/bench_dashboard.py [--data data] [--runs runs]
        [--recording ID --checkpoint ID] [--scrub 10000] [--play-seconds 10] [--scene]
        [--screenshots docs/images]
"""

from __future__ import annotations

import argparse
import contextlib
import http.client
import os
import shutil
import socket
import tempfile
import threading
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from app.main import create_app
from app.settings import Settings
from ledpretext.demo import DEMO_RECORDING, DEMO_RUN, ensure_demo

OVERLAYS = "p,psi,gt,pred"  # the heaviest usual view: two map layers, both markers, the panel


def rss_mib() -> float:
    """Resident memory of this process (the server runs in it) [MiB]."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """The dashboard on a loopback port in a thread."""

    def __init__(self, settings: Settings) -> None:
        import uvicorn

        self.app = create_app(settings)
        self.port = settings.port
        config = uvicorn.Config(self.app, host="127.0.0.1", port=self.port, log_level="warning")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> Server:
        self.thread.start()
        while not self.server.started:
            time.sleep(0.05)
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(10)

    @property
    def services(self):
        return self.app.state.services


def frame_path(recording: str, row: int, checkpoint: str) -> str:
    return (
        f"/api/frame?recording={recording}&row={row}&checkpoint={checkpoint}"
        f"&overlays={OVERLAYS}&opacity=0.5"
    )


class Phase(NamedTuple):
    """One run of GETs: latency [ms] each, X-Maps-Cache states, the server's stage times [ms]."""

    ms: np.ndarray
    states: list[str]
    stages: list[dict[str, float]]
    cpu_s: float = 0.0


def server_timing(header: str | None) -> dict[str, float]:
    """{stage: ms} of a Server-Timing header ("decode;dur=1.20, overlay;dur=2.31")."""
    out = {}
    for part in (header or "").split(","):
        name, _, dur = part.strip().partition(";dur=")
        if name and dur:
            out[name] = float(dur)
    return out


def timed_gets(port: int, paths: list[str]) -> Phase:
    """Latency [ms] of each GET over one keep-alive connection, with its cache state and stages."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
    times, states, stages = [], [], []
    for path in paths:
        started = time.perf_counter()
        conn.request("GET", path)
        response = conn.getresponse()
        body = response.read()
        times.append((time.perf_counter() - started) * 1000)
        assert response.status == 200 and body[:2] == b"\xff\xd8", (response.status, body[:200])
        states.append(response.getheader("X-Maps-Cache") or "")
        stages.append(server_timing(response.getheader("Server-Timing")))
    conn.close()
    return Phase(np.array(times), states, stages)


def summary(name: str, phase: Phase, target: str) -> None:
    ms = phase.ms
    print(
        f"{name:<34} median {np.median(ms):6.1f} ms   p95 {np.percentile(ms, 95):6.1f} ms   "
        f"CPU {phase.cpu_s * 1000 / len(ms):5.1f} ms/frame   (n={len(ms)}; target {target})"
    )
    names = list(dict.fromkeys(name for stages in phase.stages for name in stages))
    parts = []
    for stage in names:
        values = [stages.get(stage, 0.0) for stages in phase.stages]
        parts.append(f"{stage} {np.median(values):.2f}/{np.percentile(values, 95):.2f}")
    if parts:
        print(f"  server stages, median/p95 [ms]: {', '.join(parts)}")


def timed_phase(port: int, paths: list[str]) -> Phase:
    """timed_gets plus the CPU time this process (client and server) spent on it [s].

    On a machine shared with other jobs the wall times grow; the CPU time per frame tells what a
    request costs, whatever else runs.
    """
    started = time.process_time()
    phase = timed_gets(port, paths)
    return phase._replace(cpu_s=time.process_time() - started)


def bench_latency(server: Server, recording: str, checkpoint: str, rows: list[int]) -> None:
    paths = [frame_path(recording, r, checkpoint) for r in rows]
    cold = timed_phase(server.port, paths)
    assert set(cold.states) == {"miss"}, cold.states
    warm = timed_phase(server.port, paths)
    assert set(warm.states) == {"hit"}, warm.states
    summary("frame + overlays, uncached maps", cold, "p95 <= 40 ms")
    summary("frame + overlays, cached maps", warm, "p95 <= 20 ms")
    other = [frame_path(recording, r, checkpoint).replace(OVERLAYS, "gt") for r in rows]
    summary("frame + ground truth only", timed_phase(server.port, other), "-")


def bench_scrub(server: Server, recording: str, checkpoint: str, n_rows: int, total: int) -> None:
    """Random scrubbing over the whole recording; memory after every quarter."""
    if total <= 0:
        return
    rng = np.random.default_rng(0)
    marks = [0]
    memory = [rss_mib()]
    done = 0
    started = time.perf_counter()
    while done < total:
        part = min(total // 4 or total, total - done)
        rows = rng.integers(0, n_rows, part)
        timed_gets(server.port, [frame_path(recording, int(r), checkpoint) for r in rows])
        done += part
        marks.append(done)
        memory.append(rss_mib())
    seconds = time.perf_counter() - started
    stats = server.services.cache.stats()
    trail = ", ".join(f"{m}: {v:.0f}" for m, v in zip(marks, memory, strict=True))
    print(f"scrub {total} random frames: {total / seconds:.0f} frames/s over HTTP, {seconds:.0f} s")
    print(f"  server RSS [MiB] after n frames: {trail}")
    print(
        f"  map cache: {stats.files} files, {stats.bytes / 2**20:.1f} of {stats.max_bytes / 2**20:.0f}"
        f" MiB on disk, {stats.memory_items} maps in memory"
    )


def bench_browser(
    server: Server,
    recording: str,
    checkpoint: str,
    seconds: float,
    shots: Path | None,
    shot_row: int | None = None,
):
    chromium = shutil.which("chromium")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        chromium = None
    if chromium is None:
        print("browser playback: skipped (needs Debian's chromium and the playwright package)")
        return
    url = f"http://127.0.0.1:{server.port}/#recording={recording}&checkpoint={checkpoint}&row=0"
    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=chromium,
            args=["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"],
        )
        page = browser.new_page(viewport={"width": 1600, "height": 1000})
        page.goto(url)
        page.wait_for_selector("body[data-ready='1']", timeout=120_000)
        for layer in ("p", "psi"):  # the same view as the latency figures
            page.click(f"#overlays input[data-overlay='{layer}']")
        rows = page.evaluate("window.__dash.state.timeline.rows")
        # Warm the map cache for the stretch we play (as a first viewing would).
        server.services.frames.maps_many(checkpoint, recording, rows)
        speeds = (("10", "10x real time (30 frames/s asked)"), ("0", "as fast as possible"))
        for speed, label in speeds if seconds > 0 else ():  # --play-seconds 0: screenshots only
            fps, elapsed = playback(page, speed, seconds)
            print(f"browser playback, {label:<34} {fps:5.1f} frames/s sustained "
                  f"over {elapsed:.0f} s (target >= 30 with cached maps)")  # fmt: skip
        if shots is not None:
            screenshots(page, rows, shots, shot_row)
        browser.close()


def playback(page, speed: str, seconds: float) -> tuple[float, float]:
    """Play from the first frame at `speed` ("0": as fast as possible) for `seconds`: frames
    drawn per second, and the seconds it played."""
    page.click("#first")
    page.select_option("#speed", speed)
    page.click("#play")
    page.wait_for_timeout(seconds * 1000)
    frames, elapsed = page.evaluate(
        "[window.__dash.stats.playFrames,"
        " (performance.now() - window.__dash.stats.playStarted) / 1000]"
    )
    page.click("#play")
    page.wait_for_selector("#play[data-state='paused']")
    return frames / elapsed, elapsed


def screenshots(page, rows: list[int], out: Path, shot_row: int | None = None) -> None:
    """The README's pictures: viewer (hue wheel) at `shot_row` (default: the first in-view row
    after 40), errors table, plots."""
    out.mkdir(parents=True, exist_ok=True)
    page.click("#overlays input[data-overlay='p']")  # psi view: hue wheel masked by P
    visible = page.evaluate("window.__dash.state.timeline.visible")
    pos = next((i for i in range(len(visible)) if visible[i] and i > 40), 0)
    if shot_row is not None and shot_row in rows:
        pos = rows.index(shot_row)
    page.eval_on_selector(
        "#scrubber", f"el => {{ el.value = {pos}; el.dispatchEvent(new Event('input')); }}"
    )
    with contextlib.suppress(Exception):  # viser's "software WebGL" notice (no GPU headless)
        page.frame_locator("#scene").locator(".mantine-Notification-root button").first.click(
            timeout=3000
        )
    page.wait_for_timeout(2500)
    page.screenshot(path=str(out / "dashboard-viewer.png"))
    page.click(".tabs button[data-tab='errors']")
    page.click("#samples th[data-sort='E_uv']")
    page.wait_for_timeout(1500)
    page.screenshot(path=str(out / "dashboard-errors.png"))
    page.click(".tabs button[data-tab='plots']")
    page.wait_for_timeout(4000)
    page.screenshot(path=str(out / "dashboard-plots.png"), full_page=True)
    print(f"screenshots in {out}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--runs", type=Path, default=Path("runs"))
    parser.add_argument("--recording", default=None, help="recording id (default: the demo's)")
    parser.add_argument("--checkpoint", default=None, help="checkpoint id (default: the demo's)")
    parser.add_argument("--latency-frames", type=int, default=100)
    parser.add_argument("--scrub", type=int, default=10_000)
    parser.add_argument("--play-seconds", type=float, default=10.0)
    parser.add_argument("--screenshots", type=Path, default=None)
    parser.add_argument("--shot-row", type=int, default=None, help="index row of the viewer shot")
    parser.add_argument(
        "--scene", action="store_true", help="run the 3D scene too (software WebGL when headless)"
    )
    args = parser.parse_args()

    if args.recording is None or args.checkpoint is None:
        ensure_demo(args.data, args.runs)
    recording = args.recording or DEMO_RECORDING
    checkpoint = args.checkpoint or f"{DEMO_RUN}/best.safetensors"
    with tempfile.TemporaryDirectory() as cache:
        settings = Settings(
            data_dir=args.data, runs_dir=args.runs, port=free_port(),
            viser_port=free_port() if args.scene or args.screenshots else None,
            cache_dir=Path(cache),
        )  # fmt: skip
        import torch

        torch.set_num_threads(1)  # as `ledpretext serve` runs inference
        with Server(settings) as server:
            rec = server.services.catalog.recording(recording)
            cam = rec.cameras[str(rec.index["camera"].iloc[0])]
            n_rows = len(rec.index)
            print(
                f"{recording} ({n_rows} rows, {cam.width}x{cam.height}), checkpoint "
                f"{checkpoint}; {os.cpu_count()} CPU cores; overlays {OVERLAYS}"
            )
            rng = np.random.default_rng(1)
            print(f"load average before: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
            rows = sorted(rng.choice(n_rows, size=min(args.latency_frames, n_rows), replace=False))
            bench_latency(server, recording, checkpoint, [int(r) for r in rows])
            bench_browser(
                server, recording, checkpoint, args.play_seconds, args.screenshots, args.shot_row
            )
            bench_scrub(server, recording, checkpoint, n_rows, args.scrub)
            print(f"load average after: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
