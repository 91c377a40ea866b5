"""The `ledpretext` command line: one sub-command per entry point, each a typed function for tyro.

User errors (bad files, bad configs) print one line and exit with code 2, never a traceback.
"""

from __future__ import annotations

import errno
import functools
import json
import sqlite3
import struct
import sys
import warnings
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import tyro

from ledpretext.audit.run import AuditConfig
from ledpretext.config import TrainConfig
from ledpretext.configio import from_dict
from ledpretext.errors import ConfigError, LedpretextError
from ledpretext.evaluate import EvalConfig
from ledpretext.io.h5 import H5ImportConfig
from ledpretext.io.rerun_export import RerunExportConfig
from ledpretext.synth import SynthConfig

Output = Annotated[Path, tyro.conf.arg(aliases=("-o",))]


def synth(
    out: Annotated[Path, tyro.conf.Positional],
    config: Annotated[SynthConfig, tyro.conf.OmitArgPrefixes],
) -> None:
    """Generate a synthetic two-robot recording (MCAP) with the paper's LED layout.

    The renderer's truth per frame (and what any injected fault changed) goes beside it as
    <stem>.truth.parquet.
    """
    from ledpretext.synth import generate, truth_path, write_truth

    truth = generate(config, out)
    try:
        write_truth(truth, out)
    except BaseException:
        Path(out).unlink(missing_ok=True)  # a recording without its truth is not the output asked
        raise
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
    """Train a model through a recipe's stages (default: cpu, the Table I Pretext on a CPU).

    `--recipe NAME` picks the stages (cpu, cpu-upperbound, paper, or none for this config
    alone); its first stage gives the flags' defaults, and each later stage changes some fields
    (`--stage wide.optim.epochs=6` changes one). `--config-file FILE` (first, a JSON TrainConfig
    as the dashboard's jobs write it) gives the defaults; flags after it override them.

    Args:
        config: The training config (the first stage's).
        exclude: Exclusion list of frames and LED labels to leave out of training and
            validation (as `ledpretext audit-export` writes it; same as --data.exclude).
    """
    from ledpretext.config import check_exclusion_list
    from ledpretext.data import read_exclusions
    from ledpretext.train import checked_plans
    from ledpretext.train import train as run_training

    if exclude is not None:
        config.data.exclude = exclude
    if config.data.exclude is not None:
        check_exclusion_list(config.data.exclude)
        listed = read_exclusions(config.data.exclude)
        names = sorted({name for name, _, _ in listed})
        frames = sum(not led for _, _, led in listed)
        print(
            f"exclusion list {config.data.exclude}: {frames} frames and {len(listed) - frames} "
            f"LED labels of {', '.join(names)}"
        )
    plans = checked_plans(config)
    for plan in plans:
        c = plan.config
        size = f" at input width {c.model.input_width}" if c.model.input_width else ""
        print(
            f"stage {plan.index + 1}/{len(plans)} {plan.name}: {c.loss.kind}, "
            f"{c.optim.epochs} epochs, {c.model.builder}{size}, lr {c.optim.lr:g} "
            f"({plan.summary})"
        )
    best = run_training(config)
    print(f"best checkpoint: {best}")


def eval(config: Annotated[EvalConfig, Flat]) -> None:  # noqa: A001
    """Evaluate a checkpoint: per-sample table (Parquet) and summary with 95% CIs.

    `--config-file FILE` (a JSON EvalConfig) gives the defaults; flags after it override them.
    """
    from ledpretext.evaluate import evaluate

    summary = evaluate(config)
    print(
        f"{int(summary['n_visible'])} visible frames: median E_uv {summary['E_uv_median']:.1f} px "
        f"[{summary['E_uv_median_lo']:.1f}, {summary['E_uv_median_hi']:.1f}], "
        f"median E_psi {summary['E_psi_median']:.1f} deg "
        f"[{summary['E_psi_median_lo']:.1f}, {summary['E_psi_median_hi']:.1f}], "
        f"LED AUC {summary['led_auc']:.3f}" + (" (test-time flip)" if config.flip_tta else "")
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
    whole_frames: bool = False,
) -> None:
    """Write an exclusion list (for `ledpretext train --exclude`) from a recording's audit.

    Args:
        recording: The audited recording (a path or its file name).
        out: The exclusion list to write (CSV: recording,row,led; led empty for a frame).
        store: The SQLite store the audit wrote.
        mode: "reviewed": rows reviewed 'bad label'; "score": rows with a finding of the latest
            audit scoring at least MIN_SCORE, unless reviewed 'fine' (plus the reviewed-bad ones).
        min_score: Score bound of the "score" mode.
        kinds: Only findings of these kinds (default: all).
        include_unsure: Also rows reviewed 'unsure'.
        whole_frames: Leave out the whole frame of an LED finding too (default: only that LED's
            label; the frame still trains P, the heading and the other LEDs).
    """
    from ledpretext.audit import AuditStore, ExclusionRule, write_exclusion_list
    from ledpretext.fsio import check_output_folder, refuse_input_as_output

    if not Path(store).is_file():
        raise ConfigError(f"no audit store at {store}: run `ledpretext audit` first", "store")
    refuse_input_as_output([store, recording], out, "out")
    check_output_folder(out, "out")
    rule = ExclusionRule(mode, min_score, kinds, include_unsure, per_led=not whole_frames)
    name = Path(recording).name
    # Read-only: an export must never create tables in (or a WAL journal mode on) the store.
    entries = AuditStore(store, read_only=True).exclusion_entries(name, rule)
    write_exclusion_list(
        out, [(name, r, led) for r, led in entries], [f"{name}: {rule.describe()}"]
    )
    frames = sum(not led for _, led in entries)
    print(
        f"wrote {out}: {frames} frames and {len(entries) - frames} LED labels of {name} "
        f"({rule.describe()})"
    )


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
    "import": import_,
    "export": export,
}


# Sub-commands whose config can come from a JSON file (`--config-file`), and its dataclass.
CONFIG_FILES: dict[str, type] = {"train": TrainConfig, "eval": EvalConfig}


def with_config_file(
    argv: list[str], commands: dict[str, Callable[..., Any]] = COMMANDS
) -> tuple[dict[str, Callable[..., Any]], list[str]]:
    """`commands` with the config of `argv`'s sub-command defaulting to `--config-file`'s content,
    and for `train`, to the first stage of the recipe `--recipe` names."""
    if not argv or argv[0] not in CONFIG_FILES:
        return commands, argv
    command, rest, config = argv[0], argv[1:], None
    if len(rest) >= 2 and rest[0] == "--config-file":
        path = Path(rest[1])
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError, RecursionError) as exc:  # RecursionError: nested too deep
            raise ConfigError(
                f"cannot read {path}: {_first_line(str(exc)) or type(exc).__name__}",
                field="--config-file",
            ) from exc
        config = from_dict(CONFIG_FILES[command], data)
        rest = rest[2:]
    recipe = _flag_value(rest, "--recipe")
    if command == "train" and recipe is not None:
        from ledpretext.recipes import first_stage

        config = first_stage(recipe, config if config is not None else TrainConfig())
    if config is None:
        return commands, argv
    return commands | {command: functools.partial(commands[command], config=config)}, [
        command,
        *rest,
    ]


def _flag_value(args: list[str], flag: str) -> str | None:
    """The value of `flag` in `args` (`--flag VALUE` or `--flag=VALUE`; the last one wins)."""
    value = None
    for k, arg in enumerate(args):
        if arg == flag and k + 1 < len(args):
            value = args[k + 1]
        elif arg.startswith(flag + "="):
            value = arg.split("=", 1)[1]
    return value


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:  # noqa: ANN001
    """A warning as one line naming what it is about, not Python's two lines quoting source."""
    print(f"warning: {message}", file=file or sys.stderr)


# Errors a file's content (not the code) causes while it is decoded: bad text, JSON or
# compressed data, a truncated binary structure.
DECODING_ERRORS: tuple[type[Exception], ...] = (
    UnicodeError,
    json.JSONDecodeError,
    struct.error,
    zlib.error,
    EOFError,
)


def boundary_message(exc: BaseException) -> str:
    """One line for an error no library code turned into a LedpretextError."""
    if isinstance(exc, OSError):
        name = exc.filename if exc.filename is not None else None
        where = f"{name}: " if name is not None else ""
        if exc.errno == errno.ENOSPC:
            return f"{where}no space left on device" + (" writing it" if where else "")
        if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
            return f"{where}not allowed (permission denied or read-only)"
        return f"{where}{exc.strerror or _first_line(str(exc)) or type(exc).__name__}"
    if isinstance(exc, sqlite3.Error):
        return f"SQLite error: {_first_line(str(exc)) or type(exc).__name__}"
    return f"cannot decode an input file ({type(exc).__name__}: {_first_line(str(exc))})"


def _first_line(text: str) -> str:
    """The first non-empty line: third-party messages (torch's, SQLite's) run to several."""
    return next((line.strip() for line in text.splitlines() if line.strip()), "")


def main(argv: list[str] | None = None, commands: dict[str, Callable[..., Any]] = COMMANDS) -> int:
    """Run one sub-command of `commands` (the dashboard's `app.cli` adds serve and render-video)."""
    warnings.showwarning = _one_line_warning
    try:
        commands, args = with_config_file(list(sys.argv[1:] if argv is None else argv), commands)
        tyro.extras.subcommand_cli_from_dict(commands, args=args, prog="ledpretext")
    except LedpretextError as err:
        print(f"ledpretext: error: {_first_line(str(err))}", file=sys.stderr)
        return 2
    except (OSError, sqlite3.Error, *DECODING_ERRORS) as exc:
        # The safety net: the library raises its own errors naming the file where it can.
        print(f"ledpretext: error: {boundary_message(exc)}", file=sys.stderr)
        return 2
    except RuntimeError as exc:
        # Python 3.11's Path.resolve() raises RuntimeError("Symlink loop from ...") (3.13: OSError).
        if not str(exc).startswith("Symlink loop from "):
            raise
        where = str(exc).removeprefix("Symlink loop from ").strip("'\"")
        print(f"ledpretext: error: {where}: a symlink loop (it points to itself)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ledpretext: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
