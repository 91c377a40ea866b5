"""Viewer speed in Chromium with software WebGL, with the 3D scene pane closed and open in one
run: step latency (arrow key to the new frame on screen), playback frames/s at 10x, and the
first frame after the page loads; each checked against its target. The modes take turns on one
page (the pane's own button), so a machine whose load changes loads both alike.

Software WebGL (SwiftShader) is what a laptop without GPU acceleration or a browser on a remote
desktop gets: there every render of the scene costs CPU the viewer needs. The server runs in this
process on the demo data (made once by `ensure_demo`); the maps of the rows played are computed
before the browser starts, so both modes see the same warm cache. Run:
    nice -n 19 .venv/bin/python benchmarks/bench_viewer.py [--data data] [--runs runs]
        [--steps 40] [--rounds 4] [--play-seconds 10] [--loads 3]
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from bench_dashboard import Server, free_port, playback

from app.settings import Settings
from ledpretext.demo import DEMO_RECORDING, DEMO_RUN, ensure_demo

# Software WebGL: Debian's chromium has SwiftShader behind ANGLE (no --disable-gpu, which would
# turn WebGL off or onto another path than a GPU-less laptop takes).
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
]
STEP_GAP_MS = 250  # between key presses: a person stepping through frames, not a key held down
# Set before the page's scripts: the pane's remembered state, and the times the benchmark reads
# (a key's arrival, and the first animation frame after each new viewer frame).
INIT_SCRIPT = """
localStorage.setItem("ledpretext.scene.open", %s);
window.__bench = { key: 0, drawn: 0, first: 0, seen: 0 };
window.addEventListener("keydown", () => { window.__bench.key = performance.now(); }, true);
(function watch() {
  const stats = window.__dash && window.__dash.stats;
  if (stats && stats.framesShown !== window.__bench.seen) {
    window.__bench.seen = stats.framesShown;
    window.__bench.drawn = performance.now();
    if (!window.__bench.first) window.__bench.first = window.__bench.drawn;
  }
  requestAnimationFrame(watch);
})();
"""
RENDERER = """() => {
  const gl = document.createElement("canvas").getContext("webgl");
  if (!gl) return "no WebGL";
  const info = gl.getExtension("WEBGL_debug_renderer_info");
  return String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
}"""


@dataclass(frozen=True)
class Figures:
    steps_ms: list[float]
    play_fps: float
    first_frame_s: list[float]

    @property
    def step_median(self) -> float:
        return float(np.median(self.steps_ms))

    @property
    def step_p95(self) -> float:
        return float(np.percentile(self.steps_ms, 95))


def open_page(browser, url: str, scene_open: bool):
    context = browser.new_context(viewport={"width": 1600, "height": 1000})
    context.add_init_script(INIT_SCRIPT % ('"1"' if scene_open else '"0"'))
    page = context.new_page()
    page.set_default_timeout(300_000)  # a loaded machine: software WebGL starts slowly
    page.goto(url)
    page.wait_for_selector("body[data-ready='1']")
    page.wait_for_function("window.__bench.first > 0")
    if scene_open:  # the scene's viewer connected and was sent this tab's row
        page.wait_for_function("document.getElementById('scene-status').dataset.client > ''")
    return context, page


def first_frame(browser, url: str, scene_open: bool) -> float:
    """Seconds from navigation to the first frame on screen."""
    context, page = open_page(browser, url, scene_open)
    seconds = page.evaluate("window.__bench.first") / 1000
    context.close()
    return seconds


def step_latencies(page, steps: int) -> list[float]:
    """Milliseconds from each ArrowRight keydown to the first animation frame after its frame."""
    page.evaluate("document.activeElement && document.activeElement.blur()")
    out = []
    for _ in range(steps):
        before = page.evaluate("window.__dash.stats.framesShown")
        page.keyboard.press("ArrowRight")
        page.wait_for_function(
            f"(s => s.framesShown > {before} && s.shownRequest === s.requested)"
            "(window.__dash.stats) && window.__bench.seen > " + str(before)
        )
        out.append(page.evaluate("window.__bench.drawn - window.__bench.key"))
        page.wait_for_timeout(STEP_GAP_MS)
    return out


def set_scene(page, open_: bool) -> None:
    """Open or close the pane with its button; an opened scene is connected and settled."""
    if (page.get_attribute("#scene-toggle", "aria-expanded") == "true") != open_:
        page.click("#scene-toggle")
    if open_:
        page.wait_for_function("document.getElementById('scene-status').dataset.client > ''")
        page.wait_for_timeout(1500)  # its first build drawn, as a person would wait


def measure(browser, url: str, args) -> dict[bool, Figures]:
    """Both modes, taking turns (closed, open, closed, ...) so that they share the machine's
    load as it changes; keyed by "scene open"."""
    loads: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(args.loads):
        for mode in (False, True):
            loads[mode].append(first_frame(browser, url, mode))
    context, page = open_page(browser, url, False)
    steps: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(args.rounds):
        for mode in (False, True):
            set_scene(page, mode)
            steps[mode] += step_latencies(page, max(1, args.steps // args.rounds))
    fps: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(2):
        for mode in (False, True):
            set_scene(page, mode)
            fps[mode].append(playback(page, "10", args.play_seconds / 2)[0])
    print(f"  {page.evaluate('window.__dash.stats.scene.sent')} scene updates sent")
    context.close()
    return {mode: Figures(steps[mode], float(np.mean(fps[mode])), loads[mode]) for mode in loads}


def verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def report(closed: Figures, opened: Figures) -> None:
    for name, f in (("scene closed", closed), ("scene open", opened)):
        print(
            f"{name:<13} step median {f.step_median:6.0f} ms, p95 {f.step_p95:6.0f} ms "
            f"({len(f.steps_ms)} steps); playback at 10x {f.play_fps:5.1f} frames/s; first frame "
            f"{min(f.first_frame_s):.2f} s best, {max(f.first_frame_s):.2f} s worst of "
            f"{len(f.first_frame_s)} loads"
        )
    ratio = opened.step_p95 / max(closed.step_p95, 1e-9)
    first = max(opened.first_frame_s)
    print("targets, scene open:")
    print(f"  step p95 <= 150 ms            {opened.step_p95:6.0f} ms   {verdict(opened.step_p95 <= 150)}")  # fmt: skip
    print(f"  step p95 within 1.3x closed   {ratio:6.2f} x    {verdict(ratio <= 1.3)}")
    print(f"  playback at 10x >= 15 fps     {opened.play_fps:6.1f} fps  {verdict(opened.play_fps >= 15)}")  # fmt: skip
    print(f"  first frame <= 3 s (worst)    {first:6.2f} s    {verdict(first <= 3.0)}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--runs", type=Path, default=Path("runs"))
    parser.add_argument("--steps", type=int, default=40, help="arrow-key steps per mode")
    parser.add_argument("--rounds", type=int, default=4, help="turns of closed / open steps")
    parser.add_argument("--play-seconds", type=float, default=10.0)
    parser.add_argument("--loads", type=int, default=3, help="page loads timed per mode")
    args = parser.parse_args()

    chromium = shutil.which("chromium")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        chromium = None
    if chromium is None:
        raise SystemExit("bench_viewer needs Debian's chromium and the playwright package")
    ensure_demo(args.data, args.runs)
    checkpoint = f"{DEMO_RUN}/best.safetensors"
    with tempfile.TemporaryDirectory() as cache:
        settings = Settings(
            data_dir=args.data, runs_dir=args.runs, port=free_port(), viser_port=free_port(),
            cache_dir=Path(cache),
        )  # fmt: skip
        import torch

        torch.set_num_threads(1)  # as `ledpretext serve` runs inference
        with Server(settings) as server:
            timeline = server.services.catalog.recording(DEMO_RECORDING).index
            rows = [int(r) for r in range(len(timeline))]
            # The rows stepped and played, at most 40 frames/s of playback plus the steps.
            ahead = min(len(rows), args.steps + 2 + int(args.play_seconds * 40))
            server.services.frames.maps_many(checkpoint, DEMO_RECORDING, rows[:ahead])
            url = (
                f"http://127.0.0.1:{server.port}/#recording={DEMO_RECORDING}"
                f"&checkpoint={checkpoint}"
            )
            load = " ".join(f"{x:.1f}" for x in os.getloadavg())
            print(f"{DEMO_RECORDING}, checkpoint {checkpoint}; {os.cpu_count()} CPU cores; "
                  f"load average before: {load}")  # fmt: skip
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
                page = browser.new_page()
                print(f"WebGL renderer: {page.evaluate(RENDERER)}")
                page.close()
                figures = measure(browser, url, args)
                browser.close()
            report(figures[False], figures[True])
            print(f"load average after: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
