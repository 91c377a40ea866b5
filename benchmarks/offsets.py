"""Where P's peak sits relative to the ground truth: per run, the median offset (du, dv) of the
predicted from the true image position, the error with that offset removed, and both by distance
and by the side of the robot the camera sees (the true viewing heading).

    python benchmarks/offsets.py benchmarks/out/table/cpu/rooms-101-102-103-204-303/runs/pretext_r0 [RUN ...] \
        [--truth benchmarks/out/table/data/test_10min_seed303_led1s_obst4.truth.parquet]

Reads each run's `eval/test/per_sample.parquet` (written by `ledpretext eval` and the Table I
benchmark; `--eval test_flip` reads the test-time flip's). A constant offset at every distance is
a bias of where the model puts P (a part of the robot, or a cell beside it), not noise; one that
changes with the heading is P tracking a different part of the robot from each side.
docs/notebook/2026-12-method-measurements.md discusses what the runs showed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd


def offsets(table: pd.DataFrame, bins: int = 5) -> tuple[dict, pd.DataFrame, pd.DataFrame]:
    """Summary, per-distance-bin and per-heading-bin figures of the visible rows of a per-sample
    table. "E_uv_view_offset_removed" removes from each row the median offset of its 45-degree
    heading bin as a fixed 3D offset (the pixel offset times the depth, binned, divided by the
    row's depth): what is left once P may sit on another, fixed part of the robot per side."""
    v = table[table["visible"]].copy()
    v["du"], v["dv"] = v.u_pred - v.u_true, v.v_pred - v.v_true
    mu, mv = float(v.du.median()), float(v.dv.median())
    summary = {
        "n": len(v),
        "E_uv": float(v.E_uv.median()),
        "E_psi": float(v.E_psi.median()),
        "du": mu,
        "dv": mv,
        "E_uv_offset_removed": float(np.median(np.hypot(v.du - mu, v.dv - mv))),
        "share_below_30": float((v.E_uv < 30).mean()),
    }
    v["depth [m]"] = pd.qcut(v.depth, bins)
    by_depth = v.groupby("depth [m]", observed=True).agg(
        n=("E_uv", "size"), E_uv=("E_uv", "median"), du=("du", "median"), dv=("dv", "median")
    )
    v["psi [deg]"] = pd.cut(np.degrees(v.psi_true), np.arange(-180, 181, 45), include_lowest=True)
    side = v.groupby("psi [deg]", observed=True)
    by_heading = side.agg(
        n=("E_uv", "size"), E_uv=("E_uv", "median"), du=("du", "median"), dv=("dv", "median")
    )
    mu_3d = (v.du * v.depth).groupby(v["psi [deg]"], observed=True).transform("median")
    mv_3d = (v.dv * v.depth).groupby(v["psi [deg]"], observed=True).transform("median")
    summary["E_uv_view_offset_removed"] = float(
        np.median(np.hypot(v.du - mu_3d / v.depth, v.dv - mv_3d / v.depth))
    )
    return summary, by_depth, by_heading


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("runs", nargs="+", type=Path, help="run folders (with eval/test/)")
    parser.add_argument("--bins", type=int, default=5, help="distance quantile bins")
    parser.add_argument(
        "--eval",
        default="test",
        help="which evaluation of each run: eval/<EVAL>/per_sample.parquet (test_flip: the "
        "test-time flip readout)",
    )
    parser.add_argument(
        "--truth",
        type=Path,
        default=None,
        help="the test recording's renderer truth (<recording>.truth.parquet, written by the "
        "Table I benchmark beside each recording): also print the errors by how much of the "
        "peer obstacles hide",
    )
    args = parser.parse_args()
    if args.truth is not None and not args.truth.is_file():
        print(f"--truth: no such file {args.truth}", file=sys.stderr)
        return 2
    truth = pd.read_parquet(args.truth) if args.truth else None
    for run in args.runs:
        path = run / "eval" / args.eval / "per_sample.parquet"
        if not path.is_file():
            print(f"{run}: no {path.relative_to(run)} (evaluate the run first)", file=sys.stderr)
            return 2
        table = pd.read_parquet(path)
        s, by_depth, by_heading = offsets(table, args.bins)
        print(
            f"{run}: E_uv {s['E_uv']:.1f} px, E_psi {s['E_psi']:.1f} deg, median offset "
            f"({s['du']:+.1f}, {s['dv']:+.1f}) px, offset removed {s['E_uv_offset_removed']:.1f} px, "
            f"per-side offset removed {s['E_uv_view_offset_removed']:.1f} px, "
            f"{s['share_below_30']:.1%} under 30 px ({s['n']} visible)"
        )
        print(by_depth.round(1).to_string(), end="\n\n")
        print(by_heading.round(1).to_string(), end="\n\n")
        if truth is not None:
            print(by_occlusion(table, truth).round(1).to_string(), end="\n\n")
    return 0


def by_occlusion(table: pd.DataFrame, truth: pd.DataFrame) -> pd.DataFrame:
    """Errors of the visible rows by the share of the peer's pixels obstacles hide: "visible"
    is mocap's geometry (inside the image), so a peer fully behind an obstacle still counts, as
    in the paper's metric, and no model can find it there."""
    keys = ["t_ns", "camera", "peer"]
    v = table[table["visible"]].merge(truth[[*keys, "occluded_fraction"]], on=keys, how="left")
    hidden = pd.cut(v["occluded_fraction"], [-0.01, 0.05, 0.3, 0.7, 1.0])
    return v.groupby(hidden.rename("hidden share"), observed=True).agg(
        n=("E_uv", "size"), E_uv=("E_uv", "median"), E_psi=("E_psi", "median")
    )


if __name__ == "__main__":
    sys.exit(main())
