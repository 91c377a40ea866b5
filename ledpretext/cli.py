"""The `ledpretext` command line: one sub-command per entry point, each a typed function for tyro.

User errors (bad files, bad configs) print one line and exit with code 2, never a traceback.
"""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import tyro

from ledpretext.audit.run import AuditConfig
from ledpretext.configio import from_dict
from ledpretext.errors import ConfigError, LedpretextError
from ledpretext.evaluate import EvalConfig
from ledpretext.io.h5 import H5ImportConfig
from ledpretext.io.rerun_export import RerunExportConfig
from ledpretext.synth import SynthConfig
from ledpretext.train import TrainConfig

Output = Annotated[Path, tyro.conf.arg(aliases=("-o",))]


def synth(
    out: Annotated[Path, tyro.conf.Positional],
    config: Annotated[SynthConfig, tyro.conf.OmitArgPrefixes],
) -> None:
    """Generate a synthetic two-robot recording (MCAP) with the paper's LED layout.

    The renderer's truth per frame (and what any injected fault changed) goes beside it as
    <stem>.truth.parquet.
    """
    from ledpretext.synth import generate, truth_path

    truth = generate(config, out)
    truth.to_parquet(truth_path(out), index=False)
    visible = float(truth["visible"].mean()) if len(truth) else 0.0
    print(f"wrote {out}: {len(truth)} frame rows, {visible:.1%} with the peer visible")
    print(f"wrote {truth_path(out)}: the truth per frame row")


def info(recording: Annotated[Path, tyro.conf.Positional], rebuild_index: bool = False) -> None:
    """Print a recording's robots, topics, frame count, visible share and time span."""
    from ledpretext.recording import Recording

    with Recording.open(recording, rebuild_index=rebuild_index) as rec:
        print(rec.info().format())


# `arg(name="")` drops the `config.` prefix of this level only (`--data.recordings`, `--seed`);
# tyro's OmitArgPrefixes would drop every level's prefix and clash (data.split.seed vs seed).
Flat = tyro.conf.arg(name="")


def train(config: Annotated[TrainConfig, Flat], exclude: Path | None = None) -> None:
    """Train a Pretext (LED labels only) or Upperbound (u, v, psi labels) model.

    `--config-file FILE` (first, a JSON TrainConfig as the dashboard's jobs write it) gives the
    defaults; flags after it override them.

    Args:
        config: The training config.
        exclude: Exclusion list of frames to leave out of training and validation (as
            `ledpretext audit-export` writes it; same as --data.exclude).
    """
    from ledpretext.data import read_exclusions
    from ledpretext.train import train as run_training

    if exclude is not None:
        config.data.exclude = exclude
    if config.data.exclude is not None:
        listed = read_exclusions(config.data.exclude)
        names = sorted({name for name, _ in listed})
        print(f"exclusion list {config.data.exclude}: {len(listed)} rows of {', '.join(names)}")
    best = run_training(config)
    print(f"best checkpoint: {best}")


def eval(config: Annotated[EvalConfig, Flat]) -> None:  # noqa: A001
    """Evaluate a checkpoint: per-sample table (Parquet) and summary with 95% CIs.

    `--config-file FILE` (a JSON EvalConfig) gives the defaults; flags after it override them.
    """
    from ledpretext.evaluate import evaluate

    summary = evaluate(config)
    print(
        f"{summary['n_visible']} visible frames: median E_uv {summary['E_uv_median']:.1f} px "
        f"[{summary['E_uv_median_lo']:.1f}, {summary['E_uv_median_hi']:.1f}], "
        f"median E_psi {summary['E_psi_median']:.1f} deg "
        f"[{summary['E_psi_median_lo']:.1f}, {summary['E_psi_median_hi']:.1f}], "
        f"LED AUC {summary['led_auc']:.3f}"
    )


def audit(
    recording: Annotated[Path, tyro.conf.Positional],
    config: Annotated[AuditConfig, tyro.conf.OmitArgPrefixes],
) -> None:
    """Audit a recording's labels: LED labels, LED/camera clock offset, mocap, projection, data.

    Findings go to the SQLite store (--store), where the dashboard's Audit page reviews them.

    Args:
        recording: The recording (*.mcap) to audit.
    """
    from ledpretext.audit.run import format_result, run_audit

    run_id, result = run_audit(recording, config)
    print(format_result(run_id, config.store, recording, result))


def audit_export(
    recording: Annotated[Path, tyro.conf.Positional],
    out: Path,
    store: Path = Path("runs/ledpretext.sqlite"),
    mode: Literal["reviewed", "score"] = "reviewed",
    min_score: float = 0.5,
    kinds: tuple[str, ...] = (),
    include_unsure: bool = False,
) -> None:
    """Write an exclusion list (for `ledpretext train --exclude`) from a recording's audit.

    Args:
        recording: The audited recording (a path or its file name).
        out: The exclusion list to write (CSV: recording,row).
        store: The SQLite store the audit wrote.
        mode: "reviewed": rows reviewed 'bad label'; "score": rows with a finding of the latest
            audit scoring at least MIN_SCORE, unless reviewed 'fine' (plus the reviewed-bad ones).
        min_score: Score bound of the "score" mode.
        kinds: Only findings of these kinds (default: all).
        include_unsure: Also rows reviewed 'unsure'.
    """
    from ledpretext.audit import AuditStore, ExclusionRule, write_exclusion_list
    from ledpretext.errors import ConfigError

    if not Path(store).is_file():
        raise ConfigError(f"no audit store at {store}: run `ledpretext audit` first", "store")
    rule = ExclusionRule(mode, min_score, kinds, include_unsure)
    name = Path(recording).name
    rows = AuditStore(store).excluded_rows(name, rule)
    write_exclusion_list(out, [(name, r) for r in rows], [f"{name}: {rule.describe()}"])
    print(f"wrote {out}: {len(rows)} rows of {name} ({rule.describe()})")


def serve(
    data: Path = Path("data"),
    runs: Path = Path("runs"),
    host: str = "127.0.0.1",
    port: int = 8000,
    viser_port: int = 8081,
    scene: bool = True,
    demo: bool = False,
    cache_mb: float = 512.0,
    jobs: bool = True,
    max_jobs: int = 1,
) -> None:
    """Serve the dashboard: belief maps, 3D scene and per-sample errors in the browser.

    Args:
        data: Folder with the recordings (*.mcap) to list.
        runs: Folder with the checkpoints (*.safetensors) and evaluations to list.
        host: Interface to bind. Anything but loopback requires the access token (printed, or
            from LEDPRETEXT_TOKEN) on every request and 3D-scene connection.
        port: HTTP port of the dashboard.
        viser_port: Port of the 3D scene (viser).
        scene: Start the 3D scene (viser) on VISER_PORT.
        demo: First make the demo recording and checkpoint in DATA and RUNS (once).
        cache_mb: Bound of the on-disk cache of computed maps (RUNS/.cache/maps) [MiB].
        jobs: Launch training and evaluation jobs from the page (RUNS/ledpretext.sqlite).
        max_jobs: Jobs that run at once, each its own process.
    """
    from app.main import serve as run_server
    from app.settings import Settings

    if demo:
        from ledpretext.demo import ensure_demo

        ensure_demo(data, runs)
    run_server(
        Settings(
            data_dir=data,
            runs_dir=runs,
            host=host,
            port=port,
            viser_port=viser_port if scene else None,
            cache_max_mb=cache_mb,
            jobs=jobs,
            max_jobs=max_jobs,
        )
    )


def render_video(
    recording: Annotated[Path, tyro.conf.Positional],
    out: Path = Path("video"),
    checkpoint: Path | None = None,
    camera: str | None = None,
    peer: str | None = None,
    start: int = 0,
    end: int = -1,
    overlays: tuple[str, ...] = ("p", "gt", "pred"),
    opacity: float = 0.5,
    led: str | None = None,
    fps: float = 3.0,
    width: int | None = None,
    png: bool = True,
) -> None:
    """Render the dashboard's view over a range of rows as OUT/video.mp4 and OUT/frames/*.png.

    Args:
        recording: The recording (*.mcap).
        out: Output folder.
        checkpoint: Checkpoint for the map overlays and the prediction.
        camera: Whose camera (default: the first).
        peer: Which peer's truth to draw (default: the first).
        start: First index row.
        end: Last index row, inclusive (-1: the last).
        overlays: Layers: p (P heatmap), psi (hue wheel), led (one LED map), gt, pred.
        opacity: Opacity of the map layers.
        led: LED channel of the led layer (default: the first LED).
        fps: Frame rate of the MP4.
        width: Output width [px] (default: the recording's).
        png: Also write every frame as a PNG.
    """
    from app.services.video import render_video_files

    result = render_video_files(
        recording,
        out,
        checkpoint=checkpoint,
        camera=camera,
        peer=peer,
        start_row=start,
        end_row=None if end < 0 else end,
        overlays=overlays,
        opacity=opacity,
        led=led,
        fps=fps,
        width=width,
        png=png,
    )
    print(f"wrote {result.mp4} ({result.frames} frames, {result.size[0]}x{result.size[1]})")


@dataclass
class ImportH5:
    """Import one of the authors' HDF5 datasets; their projections become the labels."""

    file: Annotated[Path, tyro.conf.Positional]  # the .h5 file (e.g. four_leds_training.h5)
    out: Output  # the recording to write (.mcap)
    config: Annotated[H5ImportConfig, tyro.conf.OmitArgPrefixes]

    def run(self) -> None:
        from ledpretext.io.h5 import import_h5

        print(import_h5(self.file, self.out, self.config).format())


@dataclass
class ImportRos2:
    """Import a ROS 2 bag (rosbag2 MCAP or sqlite3; no ROS install needed) via a topic map."""

    bag: Annotated[Path, tyro.conf.Positional]  # bag directory, or its .mcap / .db3 file
    map: Path  # the topic map (TOML), see docs/importing.md
    out: Output  # the recording to write (.mcap)

    def run(self) -> None:
        from ledpretext.io.ros2 import import_ros2

        print(import_ros2(self.bag, self.map, self.out).format())


ImportSource = Union[  # noqa: UP007 - tyro reads the subcommand annotations of a Union
    Annotated[ImportRos2, tyro.conf.subcommand("ros2")],
    Annotated[ImportH5, tyro.conf.subcommand("h5")],
]


def import_(source: Annotated[ImportSource, tyro.conf.arg(name="")]) -> None:
    """Import data recorded with other tools into a recording (see docs/importing.md)."""
    source.run()


def export(
    target: Annotated[Literal["rerun"], tyro.conf.Positional],
    recording: Annotated[Path, tyro.conf.Positional],
    out: Output,
    config: Annotated[RerunExportConfig, tyro.conf.OmitArgPrefixes],
) -> None:
    """Export a recording (and a checkpoint's maps and predictions) for another viewer.

    Args:
        target: rerun: a .rrd file for the Rerun viewer (`rerun out.rrd`).
        recording: The recording (*.mcap).
        out: The file to write (.rrd).
    """
    from ledpretext.io.rerun_export import export_rerun

    print(export_rerun(recording, out, config).format())


COMMANDS: dict[str, Callable[..., None]] = {
    "synth": synth,
    "info": info,
    "train": train,
    "eval": eval,
    "audit": audit,
    "audit-export": audit_export,
    "serve": serve,
    "render-video": render_video,
    "import": import_,
    "export": export,
}


# Sub-commands whose config can come from a JSON file (`--config-file`), and its dataclass.
CONFIG_FILES: dict[str, type] = {"train": TrainConfig, "eval": EvalConfig}


def with_config_file(argv: list[str]) -> tuple[dict[str, Callable[..., Any]], list[str]]:
    """COMMANDS with the config of `argv`'s sub-command defaulting to `--config-file`'s content."""
    if len(argv) < 3 or argv[0] not in CONFIG_FILES or argv[1] != "--config-file":
        return COMMANDS, argv
    command, path = argv[0], Path(argv[2])
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"cannot read {path}: {exc}", field="--config-file") from exc
    config = from_dict(CONFIG_FILES[command], data)
    return COMMANDS | {command: functools.partial(COMMANDS[command], config=config)}, [
        command,
        *argv[3:],
    ]


def main(argv: list[str] | None = None) -> int:
    try:
        commands, args = with_config_file(list(sys.argv[1:] if argv is None else argv))
        tyro.extras.subcommand_cli_from_dict(commands, args=args, prog="ledpretext")
    except LedpretextError as err:
        print(f"ledpretext: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ledpretext: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
