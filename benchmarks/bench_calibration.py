"""Does the calibration audit tell a camera's calibration error from the model's own offset?

    python benchmarks/bench_calibration.py --checkpoint benchmarks/out/table/cpu/rooms-101-102-103-204-303/runs/pretext_r0/best.safetensors

A Pretext model's P sits on the LED that faces the camera, not on the reference point, so its
positions are off the projections by an amount that moves between rooms (docs/audits.md). This
generates a clean room and the same room with its recorded principal point off by `--shift` px
(cached in --out), adds any `--recording` given (e.g. the audit benchmark's clean twin), and
prints, per recording and camera, the offset the calibration audit fits beyond the model's own,
its 95% interval and whether it is a finding with and without the between-room tolerance.
Every visible (mocap) row counts as one the model sees: the audit's presence gate is left out,
so that a model whose presence score fails it can still be measured.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd

from ledpretext.audit import projection
from ledpretext.audit.predictions import predict_rows, reference_offset
from ledpretext.predictor import Predictor, resolve_device
from ledpretext.recording import Recording
from ledpretext.synth import FaultConfig, SynthConfig, generate


def cases(args: argparse.Namespace) -> dict[str, Path]:
    """Name -> recording: the given ones, a clean room and the same room with the shift."""
    base = SynthConfig(
        minutes=args.minutes, seed=args.seed, width=640, height=360, led_jitter_s=1.5
    )
    dx, dy = args.shift
    tag = f"{args.minutes:g}min_seed{args.seed}"
    made = {
        f"clean room ({args.minutes:g} min, seed {args.seed})": ((0.0, 0.0), f"clean_{tag}"),
        f"same room, principal point recorded ({dx:+g}, {dy:+g}) px off": (
            (dx, dy),
            f"shift_{dx:g}_{dy:g}_{tag}",
        ),
    }
    out = {p.name: p for p in args.recording}
    for name, (shift, stem) in made.items():
        path = args.out / f"{stem}.mcap"
        if not path.exists():
            faults = FaultConfig(calibration_shift_px=shift)
            generate(dataclasses.replace(base, faults=faults), path, progress=True)
        out[name] = path
    return out


def audit_calibration(path: Path, checkpoint: Path, device: str) -> list[dict]:
    with Recording.open(path) as rec:
        pred, _ = predict_rows(rec, [checkpoint], device=device)
        index = rec.index
        widths = {c: rec.cameras[c].width for c in rec.cameras}
    sees = index["visible"].to_numpy(float)
    untolerant = pred.assign(u_ref_tolerance=0.0, v_ref_tolerance=0.0)
    _, with_tol = projection.calibration_findings(index, pred, sees, widths)
    _, without = projection.calibration_findings(index, untolerant, sees, widths)
    rows = []
    for camera, s in with_tol.items():
        if "n" not in s:
            rows.append({"camera": camera, "note": s.get("note", "")})
            continue
        rows.append(
            {
                "camera": camera,
                "rows": s["n"],
                "offset beyond its own [px]": f"({s['offset_px'][0]:+.1f}, {s['offset_px'][1]:+.1f})",
                "95% CI u": f"{s['ci_u'][0]:+.1f} .. {s['ci_u'][1]:+.1f}",
                "95% CI v": f"{s['ci_v'][0]:+.1f} .. {s['ci_v'][1]:+.1f}",
                "without tolerance": bool(without[camera]["significant"]),
                "with tolerance": bool(s["significant"]),
            }
        )
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--recording", type=Path, nargs="*", default=[], help="more to audit")
    parser.add_argument("--shift", type=float, nargs=2, default=(30.0, 15.0), metavar=("DX", "DY"))
    parser.add_argument("--minutes", type=float, default=6.0)
    parser.add_argument("--seed", type=int, default=12)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/out/calibration"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    device = str(resolve_device("auto"))
    recordings = cases(args)
    ref = reference_offset(Predictor.from_checkpoint(args.checkpoint, device=device), Path("-"))
    print(f"{args.checkpoint}: {ref.note}")
    each = np.array(ref.per_recording) * [640, 360] if ref.per_recording else np.zeros((0, 2))
    print("  per recording of its data config [px at 640x360]:", np.round(each, 1).tolist())
    table = []
    for name, path in recordings.items():
        for row in audit_calibration(path, args.checkpoint, device):
            table.append({"recording": name, **row})
    print(pd.DataFrame(table).to_string(index=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
