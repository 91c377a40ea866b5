"""Bad input to train, eval and audit: one line, exit 2, and no output that looks complete.

Issue 32, items 3-6, 12 (train, eval, audit), 16, and the CLI's error boundary.
"""

from __future__ import annotations

import contextlib
import errno
import json
import resource
import signal
import sqlite3
from collections.abc import Iterator
from pathlib import Path

import pandas as pd
import pytest
import torch
from test_train import tiny_config, tiny_recording  # noqa: F401 - fixtures

from ledpretext.audit.run import AuditConfig
from ledpretext.audit.store import AuditStore, StoreError
from ledpretext.checkpoint import load_optimizer, save_checkpoint, save_optimizer
from ledpretext.cli import main
from ledpretext.config import TrainConfig
from ledpretext.configio import to_dict
from ledpretext.data import DataConfig
from ledpretext.errors import CheckpointError, ConfigError, LedpretextError
from ledpretext.evaluate import EvalConfig, write_results
from ledpretext.fsio import OutputError
from ledpretext.model import ModelConfig, build_model
from ledpretext.robots import robomaster_s1


def one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    """The CLI's stderr, which must be exactly one `ledpretext: error:` line."""
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ledpretext: error: "), lines
    return lines[0]


def leftovers(folder: Path) -> list[str]:
    """Temporary files a failed write left behind."""
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".") or "tmp" in p.name)


@contextlib.contextmanager
def file_size_limit(n_bytes: int) -> Iterator[None]:
    """Writes past `n_bytes` in one file fail (EFBIG), as on a full disk, for this process."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the error, not the signal
    resource.setrlimit(resource.RLIMIT_FSIZE, (n_bytes, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, handler)


# --- item 16 (and 4): every numeric field has a range, checked before launch ---

TRAIN_BAD = [
    ("device", "x", "device"),
    ("device", "cuda:x", "device"),
    ("threads", -5, "threads"),
    ("threads", 10**9, "threads"),
    ("seed", 2**70, "seed"),
    ("seed", 2**32, "seed"),
    ("optim.epochs", 10**12, "optim.epochs"),
    ("optim.lr", float("inf"), "optim.lr"),
    ("optim.lr", float("nan"), "optim.lr"),
    ("optim.lr", 11.0, "optim.lr"),
    ("optim.weight_decay", -5.0, "optim.weight_decay"),
    ("optim.weight_decay", float("nan"), "optim.weight_decay"),
    ("optim.restarts", 10**9, "optim.restarts"),
    ("optim.batch_size", 10**9, "optim.batch_size"),
    ("optim.warmup_epochs", float("inf"), "optim.warmup_epochs"),
    ("optim.grad_clip", float("nan"), "optim.grad_clip"),
    ("loss.led_aux", float("nan"), "loss.led_aux"),
    ("model.width", 1e6, "model.width"),
    ("model.width", 0.0, "model.width"),
    ("model.input_width", 10**7, "model.input_width"),
    ("model.input_width", 8, "model.input_width"),
    ("model.p_gain", float("inf"), "model.p_gain"),
    ("data.self_mask", (float("nan"), 0.0, 1.0, 1.0), "data.self_mask"),
    ("data.self_mask", (0.5, 0.0, 0.2, 1.0), "data.self_mask"),
    ("data.pair_window_s", float("nan"), "data.pair_window_s"),
    ("augment.max_rot_deg", float("nan"), "augment.max_rot_deg"),
    ("data.split.seed", -1, "data.split.seed"),
]


def with_value(config: object, dotted: str, value: object) -> object:
    *parents, name = dotted.split(".")
    target = config
    for part in parents:
        target = getattr(target, part)
    object.__setattr__(target, name, value)
    return config


@pytest.mark.parametrize(
    ("name", "value", "field"), TRAIN_BAD, ids=[f"{n}={v}" for n, v, _ in TRAIN_BAD]
)
def test_train_fields_out_of_range_name_the_field(
    tmp_path: Path, name: str, value: object, field: str
) -> None:
    config = TrainConfig(recipe="none", data=DataConfig(recordings=(tmp_path / "r.mcap",)))
    with pytest.raises(ConfigError) as info:
        with_value(config, name, value).validate()  # type: ignore[union-attr]
    assert info.value.field == field and "\n" not in str(info.value)


@pytest.mark.parametrize("device", ["cpu", "cuda", "cuda:0", "cuda:999", "auto", "mps"])
def test_the_known_devices_pass_where_the_machine_has_them(tmp_path: Path, device: str) -> None:
    config = TrainConfig(
        recipe="none", device=device, data=DataConfig(recordings=(tmp_path / "r",))
    )
    there = device in ("cpu", "auto") or (
        torch.backends.mps.is_available()
        if device == "mps"
        else int(device.partition(":")[2] or 0) < torch.cuda.device_count()
    )
    with pytest.raises(ConfigError) as info:  # else only the missing recording is refused
        config.validate()
    assert info.value.field == ("data.recordings" if there else "device")
    if not there:
        assert "not available" in str(info.value)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"bootstrap": 10**10}, "bootstrap"),
        ({"bootstrap": 0}, "bootstrap"),
        ({"device": "gpu"}, "device"),
    ],
)
def test_eval_fields_out_of_range_name_the_field(change: dict, field: str) -> None:
    with pytest.raises(ConfigError) as info:
        EvalConfig(checkpoint=Path("x.safetensors"), **change).validate()
    assert info.value.field == field


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"bootstrap": 10**9}, "bootstrap"),
        ({"seed": 2**70}, "seed"),
        ({"device": "x"}, "device"),
        ({"offset_max_ms": float("inf")}, "offset_max_ms"),
        ({"offset_step_ms": 1e-9}, "offset_step_ms"),
        ({"batch_size": 10**9}, "batch_size"),
        ({"led_max_offset_radii": float("nan")}, "led_max_offset_radii"),
    ],
)
def test_audit_fields_out_of_range_name_the_field(change: dict, field: str) -> None:
    with pytest.raises(ConfigError) as info:
        AuditConfig(**change).validate()
    assert info.value.field == field


@pytest.mark.parametrize(
    "flags",
    [
        ["--device", "x"],
        ["--seed", str(2**70)],
        ["--threads", "-5"],
        ["--optim.lr", "inf"],
        ["--optim.epochs", str(10**12)],
        ["--model.width", "1e6"],
        ["--data.self-mask", "nan", "0", "1", "1"],
    ],
)
def test_cli_train_refuses_bad_numbers_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], flags: list[str]
) -> None:
    args = ["train", "--recipe", "none", "--data.recordings", str(tmp_path / "r.mcap"), *flags]
    assert main(args) == 2
    assert flags[0].lstrip("-").replace("-", "_") in one_error_line(capsys)
    assert not (tmp_path / "runs").exists()


# --- item 3: a binary exclusion list ---


def test_cli_train_with_a_binary_exclusion_list_is_one_line(
    tiny_recording: Path,  # noqa: F811
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    binary = tmp_path / "photo.jpg"
    binary.write_bytes(b"\xff\xd8\xff\xe0\x00\x10JFIF\x00" + bytes(range(256)) * 4)
    args = ["train", "--data.recordings", str(tiny_recording), "--exclude", str(binary)]
    assert main(args) == 2
    line = one_error_line(capsys)
    assert "data.exclude" in line and str(binary) in line and "not a text file" in line
    config = tiny_config(tiny_recording, tmp_path / "run")
    config.data.exclude = binary  # what the dashboard's train check validates
    with pytest.raises(ConfigError) as info:
        config.validate()
    assert info.value.field == "data.exclude"


# --- item 5: a store that is not SQLite; audit-export is read-only ---


@pytest.mark.parametrize("content", [b"", b"not a database at all" * 100])
def test_audit_export_never_creates_or_changes_the_store(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: bytes
) -> None:
    store = tmp_path / "store.sqlite"
    store.write_bytes(content)
    out = tmp_path / "excluded.csv"
    args = ["audit-export", "rec.mcap", "--out", str(out), "--store", str(store)]
    assert main(args) == 2
    assert str(store) in one_error_line(capsys)
    assert store.read_bytes() == content
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store.sqlite"]  # no -wal, no output


def test_audit_export_reads_a_real_store_without_writing_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    store = tmp_path / "store.sqlite"
    AuditStore(store).save_run(Path("rec.mcap"), [], started_at="2026-01-01T00:00:00Z")
    for extra in tmp_path.glob("store.sqlite-*"):  # checkpoint the WAL: only the file is left
        extra.unlink()
    before = store.read_bytes()
    out = tmp_path / "excluded.csv"
    assert main(["audit-export", "rec.mcap", "--out", str(out), "--store", str(store)]) == 0
    assert store.read_bytes() == before
    assert out.read_text().splitlines()[-1] == "recording,row,led"


def test_audit_with_a_store_that_is_not_sqlite_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from conftest import write_test_recording

    recording = write_test_recording(tmp_path / "rec.mcap", duration_s=1.2).path
    store = tmp_path / "store.sqlite"
    store.write_bytes(b"\x00garbage" * 200)
    assert main(["audit", str(recording), "--store", str(store), "--no-images"]) == 2
    assert "not an SQLite database" in one_error_line(capsys)
    assert store.read_bytes() == b"\x00garbage" * 200
    fresh = tmp_path / "fresh.sqlite"
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n")
    assert main(["audit", str(bad), "--store", str(fresh), "--no-images"]) == 2
    assert "bad.mcap" in one_error_line(capsys)
    assert not fresh.exists()  # a failed audit creates no store


def test_store_errors_from_sqlite_are_one_config_error(tmp_path: Path) -> None:
    store = tmp_path / "store.sqlite"
    AuditStore(store).runs()
    with sqlite3.connect(store) as conn:  # a foreign table of the same name: queries fail
        conn.executescript("DROP TABLE audit_finding; CREATE TABLE audit_finding (x);")
    with pytest.raises(StoreError) as info:  # a ConfigError, of its own class for servers
        AuditStore(store).findings(1)
    assert str(store) in str(info.value) and "\n" not in str(info.value)


def test_a_full_disk_while_storing_an_audit_leaves_the_store_as_it_was(tmp_path: Path) -> None:
    from ledpretext.audit.findings import LED_LABEL, Finding

    store = AuditStore(tmp_path / "store.sqlite")
    store.save_run(Path("rec.mcap"), [], started_at="2026-01-01T00:00:00Z")
    findings = [
        Finding(LED_LABEL, 0.5, "x" * 2000, row=k, subject="tl", camera="RM1") for k in range(500)
    ]
    with file_size_limit(200_000), pytest.raises(StoreError) as info:
        store.save_run(Path("rec.mcap"), findings, started_at="2026-01-01T00:00:00Z")
    assert str(tmp_path / "store.sqlite") in str(info.value) and "\n" not in str(info.value)
    runs = AuditStore(tmp_path / "store.sqlite").runs()
    assert len(runs) == 1  # the failed audit is not in it, not even in part
    with sqlite3.connect(tmp_path / "store.sqlite") as conn:
        assert conn.execute("SELECT COUNT(*) FROM audit_finding").fetchone()[0] == 0


# --- item 6: a pickled or garbage optimizer state on resume ---


class Planted:
    """Unpickling this creates `marker`: what an attacker's pickle would run instead."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):  # noqa: ANN204
        return (open, (str(self.marker), "w"))


@pytest.mark.parametrize("kind", ["code", "garbage", "list"])
def test_a_foreign_optimizer_state_is_one_line_and_never_run(tmp_path: Path, kind: str) -> None:
    path, marker = tmp_path / "last.optim.pt", tmp_path / "ran"
    if kind == "code":
        torch.save({"optimizer": Planted(marker)}, path)
    elif kind == "garbage":
        path.write_bytes(b"PK\x03\x04" + bytes(range(200)))
    else:
        torch.save([1, 2, 3], path)
    with pytest.raises(CheckpointError) as info:
        load_optimizer(path)
    assert "\n" not in str(info.value) and str(path) in str(info.value)
    assert not marker.exists()


def test_cli_resume_with_a_pickled_optimizer_state_is_one_line(
    tiny_recording: Path,  # noqa: F811
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    config = tiny_config(tiny_recording, tmp_path / "run")
    config.optim.epochs = 1
    path = tmp_path / "config.json"
    path.write_text(json.dumps(to_dict(config)))
    assert main(["train", "--config-file", str(path)]) == 0
    marker = tmp_path / "ran"
    torch.save({"optimizer": Planted(marker), "epoch": 1}, tmp_path / "run" / "last.optim.pt")
    capsys.readouterr()
    kept = {n: (tmp_path / "run" / n).read_bytes() for n in ("config.json", "progress.json")}
    resume = ["train", "--config-file", str(path), "--optim.epochs", "2", "--resume"]
    assert main(resume) == 2
    assert "last.optim.pt: cannot resume" in one_error_line(capsys)
    assert not marker.exists()
    for name, content in kept.items():  # refused before the run folder was written
        assert (tmp_path / "run" / name).read_bytes() == content


# --- item 12: a full disk leaves no file that looks complete ---


def test_eval_results_are_never_left_cut_or_empty(tmp_path: Path) -> None:
    table = pd.DataFrame({"E_uv": [1.0, 2.0], "recording": ["a", "b"]})
    summary = {"n_visible": 2, "notes": "x" * 200_000}  # the summary is what does not fit
    out = tmp_path / "eval"
    out.mkdir()
    (out / "summary.json").write_text("{}")  # an earlier run's
    with file_size_limit(100_000), pytest.raises(OutputError) as info:
        write_results(out, table, summary)
    assert "summary.json" in str(info.value) and "\n" not in str(info.value)
    assert not (out / "summary.json").exists()  # neither 0 bytes, cut, nor the earlier run's
    assert leftovers(out) == []
    write_results(out, table, summary)
    assert json.loads((out / "summary.json").read_text())["n_visible"] == 2


def test_a_checkpoint_or_optimizer_state_that_does_not_fit_leaves_nothing(tmp_path: Path) -> None:
    model = build_model(ModelConfig())
    optimizer = torch.optim.AdamW(model.parameters())
    model(torch.zeros(1, 3, 72, 128)).p_logit.sum().backward()
    optimizer.step()  # moments for every weight: a state as large as the weights
    target = tmp_path / "last.safetensors"
    with file_size_limit(20_000):
        with pytest.raises(OutputError, match="last.safetensors: cannot write it"):
            save_checkpoint(target, model, {}, robomaster_s1("RM1"), 1)
        with pytest.raises(OutputError, match="last.optim.pt: cannot write it"):
            save_optimizer(tmp_path / "last.optim.pt", optimizer, {"epoch": 1})
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_a_symlink_loop_as_an_output_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    loop = tmp_path / "loop.csv"
    loop.symlink_to(loop)
    store = tmp_path / "store.sqlite"
    AuditStore(store).runs()
    args = ["audit-export", "rec.mcap", "--out", str(loop), "--store", str(store)]
    assert main(args) == 2
    assert f"{loop}: a symlink loop" in one_error_line(capsys)


def test_a_config_file_nested_too_deep_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "deep.json"
    path.write_text("[" * 100_000 + "]" * 100_000)
    assert main(["train", "--config-file", str(path)]) == 2
    assert "--config-file: cannot read" in one_error_line(capsys)


# --- the CLI's error boundary ---


def raising(exc: BaseException):  # noqa: ANN201
    def command() -> None:
        raise exc

    return command


@pytest.mark.parametrize(
    ("exc", "expected"),
    [
        (OSError(errno.ENOSPC, "No space left on device", "out.mcap"), "out.mcap: no space left"),
        (OSError(errno.EACCES, "Permission denied", "/x"), "/x: not allowed"),
        (sqlite3.DatabaseError("file is not a database"), "SQLite error: file is not a"),
        (UnicodeDecodeError("utf-8", b"\xff", 0, 1, "invalid start byte"), "cannot decode"),
        (json.JSONDecodeError("Expecting value", "x", 0), "cannot decode an input file"),
        (LedpretextError("two\nlines", "f.mcap"), "f.mcap: two"),
        (RuntimeError("Symlink loop from '/d/x.mcap'"), "/d/x.mcap: a symlink loop"),
    ],
)
def test_the_boundary_prints_one_line_and_exits_2(
    capsys: pytest.CaptureFixture[str], exc: BaseException, expected: str
) -> None:
    commands = {"boom": raising(exc), "other": lambda: None}
    assert main(["boom"], commands=commands) == 2
    assert expected in one_error_line(capsys)


def test_a_store_that_is_not_a_regular_file_is_refused_before_sqlite_opens_it() -> None:
    from ledpretext.audit.store import AuditStore, StoreError

    with (
        pytest.raises(StoreError, match="not a regular file"),
        AuditStore(Path("/dev/null")).connect(),
    ):
        pass
    assert not Path("/dev/null-journal").exists() and not Path("/dev/null-wal").exists()
