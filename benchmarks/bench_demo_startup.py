"""How long a new user waits for the demo's first page, after the one-time package installs.

    python benchmarks/bench_demo_startup.py            # a fresh data and runs folder each time

It starts `ledpretext serve --demo` as the README's `bash scripts/demo.sh` does (the demo room is
generated, the shipped model copied and evaluated), and times until the page, the recording list
and the first in-view frame with the model's overlays answer. Prints the phases and the total.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def get(url: str) -> bytes:
    with urllib.request.urlopen(url, timeout=30) as response:
        return response.read()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("--timeout-s", type=float, default=900.0)
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="demo-startup-"))
    port, scene = free_port(), free_port()
    command = [sys.executable, "-m", "app.cli", "serve", "--demo", "--data", str(root / "data"),
               "--runs", str(root / "runs"), "--port", str(port), "--viser-port", str(scene)]  # fmt: skip
    started = time.perf_counter()
    server = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    marks: dict[str, float] = {}
    base = f"http://127.0.0.1:{port}"
    try:
        while time.perf_counter() - started < args.timeout_s:
            if server.poll() is not None:
                print(server.stdout.read() if server.stdout else "", file=sys.stderr)
                print("the server stopped", file=sys.stderr)
                return 1
            try:
                get(f"{base}/")
            except OSError:
                time.sleep(0.5)
                continue
            marks["page"] = time.perf_counter() - started
            break
        else:
            print(f"no page within {args.timeout_s:.0f} s", file=sys.stderr)
            return 1
        recordings = json.loads(get(f"{base}/api/recordings"))
        timeline = json.loads(
            get(
                f"{base}/api/timeline?recording=demo.mcap&camera={recordings[0]['cameras'][0]['camera']}"
            )
        )
        row = timeline["rows"][timeline["visible"].index(True)]
        get(f"{base}/api/frame?recording=demo.mcap&row={row}&checkpoint=demo/best.safetensors"
            "&overlays=p,gt,pred")  # fmt: skip
        marks["first in-view frame with maps"] = time.perf_counter() - started
    finally:
        server.terminate()
        server.wait(15)
    log = server.stdout.read() if server.stdout else ""
    for line in log.splitlines():
        if line.startswith(("[demo", "demo model")):
            print(line)
    for name, seconds in marks.items():
        print(f"{name}: {seconds:.1f} s after `ledpretext serve --demo` started")
    total = marks["first in-view frame with maps"]
    print(f"first page with the model's first in-view frame: {total:.1f} s "
          f"({'within' if total <= 180 else 'over'} 3 minutes)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
