"""The Train and Evaluate forms, generated from the config dataclasses, and the checks that turn
what a form (or an API call) sends into a config before any job starts.

A form is the dataclass' fields, nested sections and all, with the defaults and the comments of
the source as help texts; only what the launcher decides itself (where results go, resuming,
progress bars, the LED count the recordings dictate) is left out. What comes back is merged onto
the defaults, recording and checkpoint ids are turned into files below the data and runs folders,
and the library's own preflight checks run; every refusal is a ConfigError naming the field.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import re
import time
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.db import db_path
from app.paths import NotListed, PathRefused, resolve_id
from ledpretext.audit.run import AuditConfig
from ledpretext.checkpoint import load_checkpoint
from ledpretext.config import TrainConfig
from ledpretext.configio import field_docs, from_dict, to_dict
from ledpretext.data import DataConfig
from ledpretext.errors import CheckpointError, ConfigError, LedpretextError
from ledpretext.evaluate import EvalConfig
from ledpretext.evaluate import preflight as eval_preflight
from ledpretext.model import MODELS, ModelConfig
from ledpretext.recipes import first_stage, recipe_names
from ledpretext.train import preflight as train_preflight

# Fields the launcher sets itself, per dataclass.
HIDDEN: dict[type, frozenset[str]] = {
    TrainConfig: frozenset({"run_dir", "resume", "progress"}),
    ModelConfig: frozenset({"n_leds"}),  # the recordings' LED count (checked if given)
    EvalConfig: frozenset({"out_dir", "progress"}),
    AuditConfig: frozenset({"store", "progress"}),
}
AUDITS_KEY = "audits"  # audit jobs' keys below the runs folder (they write the SQLite store only)
# Free-text fields that only take a few values.
CHOICES: dict[str, tuple[str, ...]] = {
    "recipe": recipe_names(),
    "model.builder": tuple(MODELS),
    "device": ("auto", "cpu", "cuda"),
}
# The Train form's fields shown unfolded: what a run is of (recordings, recipe) and where it
# runs; every other field keeps the recipe's value unless opened.
BASIC_TRAIN_FIELDS = frozenset({
    "recipe", "data.recordings", "data.train_recordings", "data.val_recordings",
    "data.test_recordings", "data.exclude", "seed", "init_from", "device", "threads",
})  # fmt: skip
RECORDING_LISTS = (
    "data.recordings",
    "data.train_recordings",
    "data.val_recordings",
    "data.test_recordings",
)
SECTIONS = {
    "data": "Data",
    "model": "Model",
    "loss": "Loss",
    "optim": "Optimization",
    "augment": "Augmentations",
    "": "Run",
}
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,79}")
NAME_HELP = "letters, digits, '.', '_', '-' (up to 80), starting with a letter or digit"


@dataclass(frozen=True)
class FormField:
    path: str  # dotted path in the config: "optim.epochs"
    label: str
    kind: str  # int | float | bool | choice | text | recordings | checkpoint | exclusions | numbers
    default: Any
    help: str
    section: str  # first path component ("" for top-level fields)
    choices: tuple[Any, ...] | None = None
    nullable: bool = False  # empty means None
    count: int | None = None  # "numbers": how many
    advanced: bool = False  # folded away in the form


def default_dict(cls: type) -> dict[str, Any]:
    """The defaults of a config dataclass as `to_dict` values (None for a required field)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            out[f.name] = to_dict(f.default)
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = to_dict(f.default_factory())
        else:
            out[f.name] = None
    return out


def form_fields(
    cls: type,
    defaults: dict[str, Any] | None = None,
    prefix: str = "",
    basic: frozenset[str] | None = None,
) -> list[FormField]:
    """The form of config dataclass `cls`: one field per leaf, nested dataclasses flattened;
    with `basic` given, every other field is `advanced`."""
    defaults = default_dict(cls) if defaults is None else defaults
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    out: list[FormField] = []
    for f in dataclasses.fields(cls):
        if f.name in HIDDEN.get(cls, ()):
            continue
        path = f"{prefix}{f.name}"
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            nested = defaults.get(f.name) or default_dict(tp)  # type: ignore[arg-type]
            out += form_fields(tp, nested, f"{path}.", basic)  # type: ignore[arg-type]
            continue
        kind, choices, nullable, count = _widget(path, tp)
        out.append(
            FormField(
                path=path,
                label=f.name.replace("_", " "),
                kind=kind,
                default=defaults.get(f.name),
                help=docs.get(f.name, ""),
                section=path.split(".", 1)[0] if "." in path else "",
                choices=choices,
                nullable=nullable,
                count=count,
                advanced=basic is not None and path not in basic,
            )
        )
    return out


def _widget(path: str, tp: Any) -> tuple[str, tuple[Any, ...] | None, bool, int | None]:
    """(kind, choices, nullable, count) of a field's type."""
    nullable = False
    args = typing.get_args(tp)
    if typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in args:
        nullable = True
        rest = [a for a in args if a is not type(None)]
        tp = rest[0] if len(rest) == 1 else tp
        args = typing.get_args(tp)
    origin = typing.get_origin(tp)
    if origin is typing.Literal:
        return "choice", args, nullable, None
    if path in CHOICES:
        return "choice", CHOICES[path], nullable, None
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis and args[0] is Path:
            return "recordings", None, nullable, None
        if len(args) == 2 and args[1] is Ellipsis and args[0] is str:
            return "strings", None, nullable, None
        if args and all(a is float for a in args):
            return "numbers", None, nullable, len(args)
    if tp is Path:
        # Exclusion lists are the audit page's exports below the runs folder: offered as a pick.
        kind = {
            "checkpoint": "checkpoint",
            "init_from": "checkpoint",
            "data.exclude": "exclusions",
        }.get(path, "text")
        return kind, None, nullable, None
    if tp in (bool, int, float):
        return tp.__name__, None, nullable, None
    return "text", None, nullable, None


@functools.cache
def train_form(recipe: str = "cpu") -> list[FormField]:
    """The Train form with `recipe`'s first stage as its defaults, the recipe first."""
    defaults = to_dict(first_stage(recipe, TrainConfig()))
    fields = form_fields(TrainConfig, defaults, basic=BASIC_TRAIN_FIELDS)
    return sorted(fields, key=lambda f: f.path != "recipe")


@functools.cache
def eval_form() -> list[FormField]:
    return form_fields(EvalConfig)


# --- what comes back ---


def merge(base: dict[str, Any], given: dict[str, Any]) -> dict[str, Any]:
    """`given` over `base`, nested objects merged key by key."""
    out = dict(base)
    for key, value in given.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def lookup(data: dict[str, Any], path: str) -> tuple[bool, Any]:
    """(present, value) of a dotted path in nested dicts."""
    node: Any = data
    for part in path.split("."):
        if not isinstance(node, dict) or part not in node:
            return False, None
        node = node[part]
    return True, node


def refuse_hidden(cls: type, given: dict[str, Any], prefix: str = "") -> None:
    """A field the launcher sets itself may not come from the client."""
    hints = typing.get_type_hints(cls)
    reasons = {
        "run_dir": "is set by the run name ('name')",
        "out_dir": "is set by the evaluation name ('name')",
        "resume": "is the Resume action of a job, not a field",
        "progress": "is set by the launcher: a job's progress goes to its log or progress.json",
        "store": "is the runs folder's SQLite store, where the Audit tab reads findings",
    }
    for key, value in given.items():
        if key in HIDDEN.get(cls, ()) and key != "n_leds":
            raise ConfigError(reasons.get(key, "is set by the launcher"), field=f"{prefix}{key}")
        tp = hints.get(key)
        if tp is not None and dataclasses.is_dataclass(tp) and isinstance(value, dict):
            refuse_hidden(tp, value, f"{prefix}{key}.")  # type: ignore[arg-type]


def check_name(name: str, field: str = "name") -> str:
    if not NAME.fullmatch(name):
        raise ConfigError(f"{name!r} is not a usable name: {NAME_HELP}", field=field)
    return name


class Launcher:
    """Turns form data into configs whose files lie below the data and runs folders."""

    def __init__(self, data_dir: Path, runs_dir: Path, busy: typing.Callable[[str], bool]):
        self.data_dir = Path(data_dir).resolve()
        self.runs_dir = Path(runs_dir).resolve()
        self.busy = busy  # out_dir (runs-relative) -> a queued or running job writes there

    def recording(self, recording_id: Any, field: str) -> str:
        if not isinstance(recording_id, str):
            raise ConfigError(f"expected a recording id, got {recording_id!r}", field=field)
        return str(_resolve(self.data_dir, recording_id, ".mcap", "recording", "data", field))

    def recordings(self, data: dict[str, Any], path: str) -> None:
        """Replace the recording ids at `path` (a list) by their files, in place."""
        present, ids = lookup(data, path)
        if not present or ids is None:
            return
        if not isinstance(ids, list):
            raise ConfigError(f"expected a list of recording ids, got {ids!r}", field=path)
        *parents, key = path.split(".")
        node = data
        for part in parents:
            node = node[part]
        node[key] = [self.recording(i, path) for i in ids]

    # --- training ---

    def train_config(self, name: str | None, given: Any) -> tuple[str, TrainConfig]:
        """(run name, config) of a training launched with form data `given`."""
        if not isinstance(given, dict):
            raise ConfigError("expected an object of config fields", field="config")
        refuse_hidden(TrainConfig, given)
        recipe = given.get("recipe", "cpu")
        if not isinstance(recipe, str):
            raise ConfigError(f"expected a recipe name, got {recipe!r}", field="recipe")
        data = merge(to_dict(first_stage(recipe, TrainConfig())), given)
        for path in RECORDING_LISTS:
            self.recordings(data, path)
        present, exclude = lookup(data, "data.exclude")
        if present and exclude not in (None, ""):
            data["data"]["exclude"] = self._runs_file(exclude, "data.exclude")
        elif present:
            data["data"]["exclude"] = None
        init = data.get("init_from")
        data["init_from"] = None if init in (None, "") else str(self._checkpoint(init, "init_from"))
        config = from_dict(TrainConfig, data)
        name = check_name(name or default_run_name(config))
        if os.path.lexists(self.runs_dir / name) or self.busy(name):
            raise ConfigError(
                f"the runs folder already has a run {name!r}; pick another name, or resume "
                "that run's job",
                field="name",
            )
        config.run_dir = self.output_dir(name, "name")
        config.progress = False
        try:
            robot = train_preflight(config)  # a binary exclusion list: ConfigError on its field
        except ConfigError:
            raise
        except LedpretextError as exc:
            raise ConfigError(exc.problem, field="data.recordings") from exc
        n_leds = len(robot.leds)
        given_leds, value = lookup(given, "model.n_leds")
        if given_leds and value != n_leds:
            raise ConfigError(
                f"the recordings' robots have {n_leds} LEDs ({', '.join(robot.led_names)}), "
                f"not {value}; leave it out to take theirs",
                field="model.n_leds",
            )
        config.model.n_leds = n_leds
        return name, config

    def _runs_file(self, file_id: Any, field: str) -> str:
        """The file of an id below the runs folder (an exclusion list)."""
        if not isinstance(file_id, str):
            raise ConfigError(f"expected a file id below the runs folder, got {file_id!r}", field)
        return str(_resolve(self.runs_dir, file_id, "", "file", "runs", field))

    def _checkpoint(self, checkpoint_id: Any, field: str) -> Path:
        """The file of a checkpoint id (a .safetensors path below the runs folder)."""
        if not isinstance(checkpoint_id, str) or not checkpoint_id:
            raise ConfigError("pick a checkpoint", field=field)
        return _resolve(self.runs_dir, checkpoint_id, ".safetensors", "checkpoint", "runs", field)

    # --- evaluation ---

    def eval_config(self, name: str | None, given: Any) -> tuple[str, EvalConfig, str]:
        """(evaluation name, config, output folder relative to the runs folder)."""
        if not isinstance(given, dict):
            raise ConfigError("expected an object of config fields", field="config")
        refuse_hidden(EvalConfig, given)
        data = merge(default_dict(EvalConfig), given)
        checkpoint = self._checkpoint(data.get("checkpoint"), "checkpoint")
        data["checkpoint"] = str(checkpoint)
        self.recordings(data, "recordings")
        config = from_dict(EvalConfig, data)
        config.validate()
        config.progress = False
        chosen = bool(config.recordings)
        if not chosen:
            # The checkpoint's own recordings, checked here: the library would open whatever
            # its config names, relative to the server's working directory.
            config.recordings = tuple(self.checkpoint_recordings(checkpoint))
        eval_preflight(config)
        run = (
            checkpoint.parent.parent
            if checkpoint.parent.name == "checkpoints"
            else checkpoint.parent
        )
        base = run.relative_to(self.runs_dir) / "eval"
        if name:
            name = check_name(name)
            out = (base / name).as_posix()
            if os.path.lexists(self.runs_dir / out) or self.busy(out):
                raise ConfigError(f"the run already has an evaluation {name!r}", field="name")
        else:
            named = config if chosen else dataclasses.replace(config, recordings=())
            stem = default_eval_name(checkpoint, named)
            name, k = stem, 1
            while os.path.lexists(self.runs_dir / base / name) or self.busy(
                (base / name).as_posix()
            ):
                k += 1
                name = f"{stem}-{k}"
            out = (base / name).as_posix()
        config.out_dir = self.output_dir(out, "name")
        return name, config, out

    # --- audit ---

    def audit_config(self, name: str | None, given: Any) -> tuple[str, AuditConfig, str, str, Path]:
        """(job name, config, the job's key below the runs folder, recording id and file) of an
        audit of
        `given["recording"]` with `given["checkpoint"]` (a checkpoint id or a list of them) and
        any other AuditConfig field; its findings go to the runs folder's SQLite store."""
        if not isinstance(given, dict):
            raise ConfigError("expected an object of config fields", field="config")
        given = dict(given)
        recording_id = given.pop("recording", None)
        path = Path(self.recording(recording_id, "recording"))
        refuse_hidden(AuditConfig, given)
        checkpoints = given.get("checkpoint", [])
        if isinstance(checkpoints, str):
            checkpoints = [checkpoints]
        if not isinstance(checkpoints, list):
            raise ConfigError(f"expected checkpoint ids, got {checkpoints!r}", field="checkpoint")
        given["checkpoint"] = [str(self._checkpoint(c, "checkpoint")) for c in checkpoints]
        config = from_dict(AuditConfig, merge(default_dict(AuditConfig), given))
        config.store = db_path(self.runs_dir)  # where the Audit tab reads findings
        config.progress = True  # the prediction's progress bar in the log is the job's progress
        config.validate()
        key = f"{AUDITS_KEY}/{path.stem}"  # one audit of a recording at a time
        if self.busy(key):
            raise ConfigError(
                f"an audit of {recording_id} is already queued or running", field="recording"
            )
        name = check_name(name or f"audit-{path.stem}-{time.strftime('%Y%m%d-%H%M%S')}"[:80])
        return name, config, key, str(recording_id), path

    def output_dir(self, out: str, field: str) -> Path:
        """The folder `out` (runs-relative) a job writes, refused when a symlink on the way
        leads it out of the runs folder: the job would write through it."""
        path = self.runs_dir / out
        if not path.resolve().is_relative_to(self.runs_dir):
            raise ConfigError(
                f"the output folder runs/{out} leads out of the runs folder (a symlink on the "
                "way); refused",
                field=field,
            )
        return path

    def check_inside(self, config: TrainConfig) -> None:
        """ConfigError when a stored training config names a file outside the data or runs
        folder (a job launched when the server ran on other folders), before anything opens."""
        for path in config.data.all_recordings():
            if inside(self.data_dir, path) is None:
                raise ConfigError(
                    f"the run's recording {Path(path).name} is not below the data folder",
                    field="data.recordings",
                )
        for field, path in (("data.exclude", config.data.exclude), ("init_from", config.init_from)):
            if path is not None and inside(self.runs_dir, path) is None:
                raise ConfigError(
                    f"the run's {Path(path).name} is not below the runs folder", field=field
                )

    def checkpoint_recordings(self, checkpoint: Path) -> list[Path]:
        """The recordings a checkpoint's embedded config names, as files below the data folder:
        relative paths are taken from the data folder; anything outside it is refused unread."""
        try:
            data_cfg = from_dict(
                DataConfig, load_checkpoint(checkpoint).config.get("data", {}), prefix="data."
            )
        except (CheckpointError, ConfigError) as exc:
            raise ConfigError(exc.problem, field="checkpoint") from exc
        paths = []
        for given in data_cfg.all_recordings():
            path = inside(self.data_dir, given)
            if path is None:
                # Refused before any look: the answer is the same whether such a file exists.
                raise ConfigError(
                    f"the checkpoint's config names a recording outside the data folder "
                    f"({Path(given).name}); pick the recordings to evaluate on",
                    field="recordings",
                )
            paths.append(path)
        return paths


def inside(root: Path, given: str | Path) -> Path | None:
    """`given` (relative paths taken from `root`) resolved, symlinks followed, when it is below
    `root`; None otherwise. Nothing is opened or looked at outside `root`."""
    path = Path(given)
    if ".." in path.parts:
        return None
    resolved = (root / path).resolve()  # root / an absolute path is that path
    return resolved if resolved.is_relative_to(root) else None


def _resolve(root: Path, file_id: str, suffix: str, kind: str, folder: str, field: str) -> Path:
    """The file of an id below `root`, or a ConfigError for `field` saying why not."""
    try:
        return resolve_id(root, file_id, suffix, kind)
    except PathRefused as exc:
        raise ConfigError(str(exc), field=field) from exc
    except NotListed:
        raise ConfigError(
            f"unknown {kind} {file_id!r}: no such file below the {folder} folder", field=field
        ) from None


def default_run_name(config: TrainConfig) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return f"{config.loss.kind}-{config.model.builder}-s{config.seed}-{stamp}"


def default_eval_name(checkpoint: Path, config: EvalConfig) -> str:
    parts = [checkpoint.stem, config.split]
    if config.flip_tta:
        parts.append("flip")
    if config.recordings:
        parts.append("+".join(Path(p).stem for p in config.recordings))
    return re.sub(r"[^A-Za-z0-9._-]", "_", "-".join(parts))[:80]


def audit_argv(config: dict[str, Any]) -> list[str]:
    """The `ledpretext audit` arguments of an audit job's stored config: the recording, then a
    flag for each AuditConfig field that differs from its default (tyro's spelling)."""
    audit = from_dict(AuditConfig, config["config"])
    defaults = AuditConfig()
    argv = [config["recording_file"]]
    for f in dataclasses.fields(AuditConfig):
        value = getattr(audit, f.name)
        if value == getattr(defaults, f.name):
            continue
        flag = "--" + f.name.replace("_", "-")
        if isinstance(value, bool):
            argv.append(flag if value else f"--no-{f.name.replace('_', '-')}")
        elif isinstance(value, tuple):
            argv += [flag, *(str(v) for v in value)] if value else []
        else:
            argv += [flag, str(value)]
    return argv
