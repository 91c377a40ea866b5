"""What each inference backend of `ledpretext.predictor` buys on this machine, side by side.

    python benchmarks/bench_inference.py                 # both networks, 1 and 2 threads
    python benchmarks/bench_inference.py --repeats 5 --calls 20

Networks: the `cpu` recipe's (the shipped demo checkpoint, 160x90 input) and `paper` at 640x360
(random weights: the paper's network is trained on a GPU). Frames: in-view frames of a synthetic
recording generated at the start (640x360 JPEGs, as the paper's camera).

In one process, every variant is timed interleaved, in a shuffled order per repeat, for
`--repeats` repeats of `--calls` calls each; a figure is the median per call and the range of
the repeats' medians. Printed:
- forward [ms] at batch 1 and images/s at batch 16 of every backend, and its ratio to eager fp32
  on an NCHW batch (the reference), with 1 and with 2 threads;
- `Predictor.predict` end to end at batch 1 (JPEG decode at the network's size, self mask,
  forward, readouts): the `auto` backend against `torch`;
- readout agreement with `torch` on the frames: share of identical argmax cells, largest
  heading difference;
- the thread policy: each backend's 2-thread time over its 1-thread time;
- the roofline: the network's multiply-adds per image, the GFLOP/s each backend reaches and what
  one core reaches on a large fp32 matrix product (about the most any fp32 backend can).
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from ledpretext.checkpoint import load_checkpoint, save_checkpoint
from ledpretext.configio import to_dict
from ledpretext.demo import DEMO_MODEL
from ledpretext.model import ModelConfig, build_model
from ledpretext.predictor import Predictor, available_backends
from ledpretext.recording import Recording
from ledpretext.synth.generate import SynthConfig, generate

THREADS = (1, 2)
# The reference of the ratios: eager fp32 on a contiguous NCHW batch. The `torch` backend is eager
# too, on the channels_last batch that the decode's HWC arrays give for free.
REFERENCE = "eager NCHW"


def frames(folder: Path, n: int) -> list[bytes]:
    """`n` in-view JPEG frames of a short synthetic recording (640x360)."""
    path = folder / "bench.mcap"
    generate(SynthConfig(minutes=1.0, seed=23), path, progress=False)
    with Recording.open(path) as rec:
        rows = np.flatnonzero(rec.index["visible"].to_numpy(bool))
        rows = rows[np.linspace(0, len(rows) - 1, min(n, len(rows))).astype(int)]
        return [rec.jpeg(int(r)) for r in rows]


def checkpoints(folder: Path) -> dict[str, Path]:
    """The two networks as checkpoint files in `folder` (where ONNX caches its graphs)."""
    cpu = folder / "cpu.safetensors"
    shutil.copyfile(DEMO_MODEL, cpu)
    demo = load_checkpoint(cpu)
    torch.manual_seed(0)
    config = ModelConfig(builder="paper", p_gain=4.0)
    paper = folder / "paper.safetensors"
    model = build_model(config, n_leds=len(demo.robot.leds))
    save_checkpoint(paper, model, {"model": to_dict(config), "data": demo.config.get("data", {})},
                    demo.robot, 0)  # fmt: skip
    return {"cpu": cpu, "paper": paper}


def macs_per_image(model: torch.nn.Module, width: int, height: int) -> int:
    """Multiply-adds of the network's convolutions for one image (the rest is negligible)."""
    total = 0

    def count(module: torch.nn.Conv2d, _inputs: object, out: torch.Tensor) -> None:
        nonlocal total
        kh, kw = module.kernel_size
        total += out[0].numel() * (module.in_channels // module.groups) * kh * kw

    hooks = [m.register_forward_hook(count) for m in model.modules()
             if isinstance(m, torch.nn.Conv2d)]  # fmt: skip
    with torch.no_grad():
        model(torch.zeros(1, 3, height, width))
    for hook in hooks:
        hook.remove()
    return total


def matmul_gflops(n: int = 1024, calls: int = 20) -> float:
    """fp32 GFLOP/s of an n x n matrix product on one thread: near this core's vector peak."""
    torch.set_num_threads(1)
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    return 2 * n**3 / (per_call_ms(lambda: torch.mm(a, b), calls) / 1e3) / 1e9


def per_call_ms(call: Callable[[], object], calls: int) -> float:
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3


def interleaved(variants: dict[str, Callable[[], object]], repeats: int, calls: int,
                rng: random.Random) -> dict[str, list[float]]:  # fmt: skip
    """Median ms per call of each variant, per repeat, in a shuffled order each repeat."""
    results: dict[str, list[float]] = {k: [] for k in variants}
    for call in variants.values():
        call()  # warm-up: allocation, kernel choice, compilation
    for _ in range(repeats):
        order = list(variants)
        rng.shuffle(order)
        for key in order:
            results[key].append(per_call_ms(variants[key], calls))
    return results


def fmt(values: list[float]) -> str:
    return f"{statistics.median(values):8.2f} [{min(values):.2f}-{max(values):.2f}]"


def agreement(reference: Predictor, other: Predictor, jpegs: list[bytes]) -> tuple[float, float]:
    """(share of frames with the same argmax cell, largest heading difference [deg])."""
    a, b = reference.predict(jpegs, batch_size=16), other.predict(jpegs, batch_size=16)
    same = float(np.mean((a.uv_plain == b.uv_plain).all(axis=1)))
    dpsi = np.degrees(np.abs(np.angle(np.exp(1j * (a.psi - b.psi)))))
    return same, float(dpsi.max())


def bench_network(name: str, path: Path, jpegs: list[bytes], args: argparse.Namespace,
                  rng: random.Random) -> None:  # fmt: skip
    backends = [b for b in available_backends() if b not in args.skip]
    predictors: dict[tuple[str, int], Predictor] = {}
    for threads in THREADS:
        torch.set_num_threads(threads)
        for backend in backends:
            start = time.perf_counter()
            predictors[backend, threads] = Predictor.from_checkpoint(path, backend, threads=threads)  # type: ignore[arg-type]
            predictors[backend, threads].predict(jpegs[:1])  # compile / first run
            predictors[backend, threads].predict(jpegs[:16])
            print(f"  {name}: {backend}, {threads} thread(s) ready in "
                  f"{time.perf_counter() - start:.1f} s")  # fmt: skip
    torch.set_num_threads(1)
    auto = Predictor.from_checkpoint(path, "auto", threads=1)
    print(f"  {name}: auto -> {auto.describe()}")
    reference = predictors["torch", 1]
    one, _ = reference.network_input(jpegs[:1])
    sixteen, _ = reference.network_input((jpegs * 16)[:16])

    def timed(backend: str, threads: int, batch: torch.Tensor) -> Callable[[], object]:
        predictor = predictors[backend, threads]

        def call() -> object:
            torch.set_num_threads(threads)  # torch and compiled read it per call; ORT has its own
            return predictor.forward(batch)

        return call

    def eager_nchw(threads: int, batch: torch.Tensor) -> Callable[[], object]:
        contiguous = batch.contiguous()  # the layout `ledpretext eval` used before the Predictor

        def call() -> object:
            torch.set_num_threads(threads)
            with torch.no_grad():
                return reference.model(contiguous)

        return call

    batches = ((1, one), (16, sixteen))
    variants = {(b, t, n): timed(b, t, x) for b, t in predictors for n, x in batches}
    for t in THREADS:
        for n, x in batches:
            variants[REFERENCE, t, n] = eager_nchw(t, x)
    keyed = {f"{b}|{t}|{n}": call for (b, t, n), call in variants.items()}
    times = interleaved(keyed, args.repeats, args.calls, rng)

    def ms(b: str, t: int, n: int) -> list[float]:
        return times[f"{b}|{t}|{n}"]

    W, H = reference.input_size
    print(f"\n{name} network, {W}x{H} input: forward per call (median [range of {args.repeats} "
          "repeats])")  # fmt: skip
    print(f"{'backend':<12} {'threads':>7} {'batch 1 [ms]':>22} {'x eager':>8} "
          f"{'batch 16 [img/s]':>18} {'x eager':>8}")  # fmt: skip
    for t in THREADS:
        base1 = statistics.median(ms(REFERENCE, t, 1))
        base16 = statistics.median(ms(REFERENCE, t, 16))
        for b in (REFERENCE, *backends):
            m1, m16 = ms(b, t, 1), ms(b, t, 16)
            rate = [16e3 / x for x in m16]
            print(f"{b:<12} {t:>7} {fmt(m1):>22} {base1 / statistics.median(m1):8.2f} "
                  f"{statistics.median(rate):10.0f} [{min(rate):.0f}-{max(rate):.0f}] "
                  f"{base16 / statistics.median(m16):8.2f}")  # fmt: skip
    print(f"auto picked {auto.backend}: batch 1, 1 thread, "
          f"{statistics.median(ms(REFERENCE, 1, 1)) / statistics.median(ms(auto.backend, 1, 1)):.2f}x "
          "eager fp32 NCHW")  # fmt: skip

    macs = macs_per_image(reference.model, W, H)
    peak = matmul_gflops()
    print(f"\nroofline: {macs / 1e6:.1f} M multiply-adds per image; a 1024x1024 fp32 matrix "
          f"product runs at {peak:.0f} GFLOP/s on one thread here")  # fmt: skip
    for b in (REFERENCE, *backends):
        g1 = 2 * macs / (statistics.median(ms(b, 1, 1)) / 1e3) / 1e9
        g16 = 16 * 2 * macs / (statistics.median(ms(b, 1, 16)) / 1e3) / 1e9
        print(f"  {b:<12} 1 thread: batch 1 {g1:5.1f} GFLOP/s ({g1 / peak:4.0%} of it), "
              f"batch 16 {g16:5.1f} GFLOP/s ({g16 / peak:4.0%})")  # fmt: skip
    base = statistics.median(ms(REFERENCE, 1, 1))
    need = 2 * macs / (base / 4 / 1e3) / 1e9
    print(
        f"  4x eager at batch 1 means {base / 4:.2f} ms, {need:.0f} GFLOP/s "
        f"({need / peak:.0%} of the matrix product's)"
    )

    print("\nthread policy: 2-thread time / 1-thread time (below 1: the second thread helps)")
    for b in (REFERENCE, *backends):
        r1 = statistics.median(ms(b, 2, 1)) / statistics.median(ms(b, 1, 1))
        r16 = statistics.median(ms(b, 2, 16)) / statistics.median(ms(b, 1, 16))
        print(f"  {b:<12} batch 1 {r1:5.2f}   batch 16 {r16:5.2f}")

    torch.set_num_threads(1)
    jpeg = [jpegs[len(jpegs) // 2]]
    ends = interleaved(
        {"torch": lambda: reference.predict(jpeg), "auto": lambda: auto.predict(jpeg)},
        args.repeats, args.calls, rng,
    )  # fmt: skip
    ratio = statistics.median(ends["torch"]) / statistics.median(ends["auto"])
    print(f"\nPredictor.predict end to end, batch 1, 1 thread (decode included): torch "
          f"{fmt(ends['torch'])} ms, auto ({auto.backend}) {fmt(ends['auto'])} ms: "
          f"{ratio:.2f}x")  # fmt: skip

    print(f"\nreadouts against torch on {len(jpegs)} in-view frames:")
    for b in backends:
        if b != "torch":
            same, dpsi = agreement(reference, predictors[b, 1], jpegs)
            print(f"  {b:<12} identical argmax {same:.1%}, largest heading difference "
                  f"{dpsi:.4f} deg")  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("--frames", type=int, default=50, help="in-view frames for agreement")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--calls", type=int, default=10, help="calls per variant per repeat")
    parser.add_argument("--networks", nargs="+", default=["cpu", "paper"], choices=["cpu", "paper"])
    parser.add_argument("--skip", nargs="*", default=[], help="backends to leave out")
    args = parser.parse_args()
    rng = random.Random(0)
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; "
          f"torch {torch.__version__}; backends here: {', '.join(available_backends())}")  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="bench-inference-") as tmp:
        folder = Path(tmp)
        jpegs = frames(folder, args.frames)
        paths = checkpoints(folder)
        for name in args.networks:
            bench_network(name, paths[name], jpegs, args, rng)
    print(f"\nload average at the end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
