"""The job store: every training, evaluation and audit job the dashboard launched, in SQLite.

A job's life is a small state machine; every change is one guarded UPDATE, so two threads (or
two servers on one runs folder) can never both start a job or both finish it:

    queued -> running -> succeeded | failed | cancelled
    queued -> cancelled (cancelled before it started) | failed (its process could not start)

Terminal states never change again; resuming a run makes a new job.
"""

from __future__ import annotations

import json
import sqlite3
import time
import uuid
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from app.db import migrate, opened

Kind = Literal["train", "eval", "audit"]
State = Literal["queued", "running", "succeeded", "failed", "cancelled"]
KINDS: tuple[Kind, ...] = ("train", "eval", "audit")
STATES: tuple[State, ...] = ("queued", "running", "succeeded", "failed", "cancelled")
ACTIVE: frozenset[str] = frozenset({"queued", "running"})
TERMINAL: frozenset[str] = frozenset({"succeeded", "failed", "cancelled"})
# The states each state may be entered from.
ENTERED_FROM: dict[str, tuple[str, ...]] = {
    "running": ("queued",),
    "succeeded": ("running",),
    "failed": ("queued", "running"),
    "cancelled": ("queued", "running"),
}

# Append-only: step k takes the job tables from schema version k to k + 1 (app.db.migrate).
MIGRATIONS: tuple[str, ...] = (
    """
    CREATE TABLE job (
        id TEXT PRIMARY KEY,
        kind TEXT NOT NULL CHECK (kind IN ('train', 'eval')),
        state TEXT NOT NULL
            CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
        name TEXT NOT NULL,              -- run name (train) or evaluation name (eval)
        config TEXT NOT NULL,            -- the TrainConfig / EvalConfig as JSON (configio.to_dict)
        out_dir TEXT NOT NULL,           -- what it writes: the run / evaluation folder (runs-relative)
        log_path TEXT NOT NULL,          -- stdout + stderr of its process (runs-relative)
        metrics_path TEXT,               -- metrics.jsonl (train) or summary.json (eval), runs-relative
        outputs TEXT NOT NULL DEFAULT '{}',  -- JSON: checkpoints, evaluation, final progress
        created_at REAL NOT NULL,        -- unix seconds
        started_at REAL,
        finished_at REAL,
        exit_code INTEGER,               -- negative: killed by that signal; NULL: unknown
        pid INTEGER,
        pid_start INTEGER,               -- the process' start time (/proc), against pid reuse
        cancel_requested INTEGER NOT NULL DEFAULT 0,
        error TEXT,                      -- one line: why it failed
        note TEXT,                       -- one line: what else happened (adopted after a restart)
        resumed_from TEXT REFERENCES job (id)
    );
    CREATE INDEX job_state_created ON job (state, created_at);
    CREATE INDEX job_out_dir ON job (out_dir);
    """,
    # 1 -> 2: audit jobs. SQLite cannot change a CHECK: the table is copied into a new one whose
    # kind the store checks (KINDS) instead; the old table is renamed first so that the copy's
    # resumed_from references land on the new table, and checked at the commit.
    """
    PRAGMA defer_foreign_keys = ON;
    ALTER TABLE job RENAME TO job_v1;
    CREATE TABLE job (
        id TEXT PRIMARY KEY,
        kind TEXT NOT NULL,              -- train | eval | audit (KINDS)
        state TEXT NOT NULL
            CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
        name TEXT NOT NULL,              -- run name (train), evaluation name (eval), job name (audit)
        config TEXT NOT NULL,            -- TrainConfig / EvalConfig as JSON; audit: its recording + AuditConfig
        out_dir TEXT NOT NULL,           -- what it writes (runs-relative); audit: audits/<recording>, a key
        log_path TEXT NOT NULL,
        metrics_path TEXT,
        outputs TEXT NOT NULL DEFAULT '{}',
        created_at REAL NOT NULL,
        started_at REAL,
        finished_at REAL,
        exit_code INTEGER,
        pid INTEGER,
        pid_start INTEGER,
        cancel_requested INTEGER NOT NULL DEFAULT 0,
        error TEXT,
        note TEXT,
        resumed_from TEXT REFERENCES job (id)
    );
    INSERT INTO job SELECT id, kind, state, name, config, out_dir, log_path, metrics_path,
        outputs, created_at, started_at, finished_at, exit_code, pid, pid_start,
        cancel_requested, error, note, resumed_from FROM job_v1 ORDER BY created_at;
    DROP TABLE job_v1;
    CREATE INDEX job_state_created ON job (state, created_at);
    CREATE INDEX job_out_dir ON job (out_dir);
    """,
)


class JobNotFound(LookupError):
    """No job with this id (HTTP 404)."""


class JobStateError(RuntimeError):
    """The job's state does not allow what was asked (HTTP 409)."""


@dataclass(frozen=True)
class JobRecord:
    id: str
    kind: Kind
    state: State
    name: str
    config: dict[str, Any]
    out_dir: str
    log_path: str
    metrics_path: str | None
    created_at: float
    outputs: dict[str, Any] = field(default_factory=dict)
    started_at: float | None = None
    finished_at: float | None = None
    exit_code: int | None = None
    pid: int | None = None
    pid_start: int | None = None
    cancel_requested: bool = False
    error: str | None = None
    note: str | None = None
    resumed_from: str | None = None

    @property
    def active(self) -> bool:
        return self.state in ACTIVE

    @classmethod
    def from_row(cls, row: sqlite3.Row) -> JobRecord:
        data = dict(row)
        data["config"] = json.loads(data["config"])
        data["outputs"] = json.loads(data["outputs"] or "{}")
        data["cancel_requested"] = bool(data["cancel_requested"])
        return cls(**data)


class JobStore:
    """Jobs in the `job` table of one SQLite file; a connection per call (threads share none)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        with opened(self.path) as conn:
            migrate(conn, "job", MIGRATIONS)
        # An idle connection for the store's lifetime: SQLite removes the WAL and shared-memory
        # files when its last connection closes, and a reader that must create them again fails
        # on a full disk; with this one open, listing jobs works whatever the disk holds.
        self._keeper = sqlite3.connect(self.path, check_same_thread=False)
        self._keeper.execute("SELECT count(*) FROM sqlite_master").fetchall()

    def close(self) -> None:
        """Close the idle connection (the store stays usable, a connection per call)."""
        self._keeper.close()

    def create(
        self,
        kind: Kind,
        name: str,
        config: dict[str, Any],
        out_dir: str,
        log_path: str,
        metrics_path: str | None,
        resumed_from: str | None = None,
        job_id: str | None = None,
    ) -> JobRecord:
        if kind not in KINDS:
            raise ValueError(f"unknown job kind {kind!r}; kinds: {', '.join(KINDS)}")
        job_id = job_id or new_job_id()
        with opened(self.path) as conn:
            conn.execute(
                "INSERT INTO job (id, kind, state, name, config, out_dir, log_path, metrics_path,"
                " created_at, resumed_from) VALUES (?, ?, 'queued', ?, ?, ?, ?, ?, ?, ?)",
                (job_id, kind, name, json.dumps(config), out_dir, log_path, metrics_path,
                 time.time(), resumed_from),
            )  # fmt: skip
        return self.get(job_id)

    def get(self, job_id: str) -> JobRecord:
        with opened(self.path) as conn:
            row = conn.execute("SELECT * FROM job WHERE id = ?", (job_id,)).fetchone()
        if row is None:
            raise JobNotFound(f"unknown job {job_id!r}")
        return JobRecord.from_row(row)

    def list(
        self, states: Iterable[str] | None = None, limit: int = 500, oldest_first: bool = False
    ) -> list[JobRecord]:
        query, args = "SELECT * FROM job", []
        if states is not None:
            wanted = list(states)
            query += f" WHERE state IN ({', '.join('?' * len(wanted))})"
            args += wanted
        order = "ASC" if oldest_first else "DESC"
        query += f" ORDER BY created_at {order}, rowid {order} LIMIT ?"
        with opened(self.path) as conn:
            rows = conn.execute(query, (*args, limit)).fetchall()
        return [JobRecord.from_row(r) for r in rows]

    def active_for(self, out_dir: str) -> list[JobRecord]:
        """Queued or running jobs that write to `out_dir`."""
        with opened(self.path) as conn:
            rows = conn.execute(
                "SELECT * FROM job WHERE out_dir = ? AND state IN ('queued', 'running')",
                (out_dir,),
            ).fetchall()
        return [JobRecord.from_row(r) for r in rows]

    # --- transitions ---

    def claim(self, job_id: str) -> bool:
        """queued -> running, if nobody else claimed it first; the process is started after."""
        return self.transition(job_id, "running", started_at=time.time(), strict=False)

    def set_process(self, job_id: str, pid: int, pid_start: int | None) -> None:
        with opened(self.path) as conn:
            conn.execute(
                "UPDATE job SET pid = ?, pid_start = ? WHERE id = ? AND state = 'running'",
                (pid, pid_start, job_id),
            )

    def finish(
        self,
        job_id: str,
        state: State,
        exit_code: int | None = None,
        error: str | None = None,
        outputs: dict[str, Any] | None = None,
        note: str | None = None,
    ) -> bool:
        """Enter a terminal state; False when the job already is in one (someone else finished
        it first), which callers take as "nothing left to do"."""
        if state not in TERMINAL:
            raise ValueError(f"{state!r} is not a terminal state")
        fields: dict[str, Any] = {"finished_at": time.time(), "exit_code": exit_code}
        if error is not None:
            fields["error"] = error
        if outputs is not None:
            fields["outputs"] = json.dumps(outputs)
        if note is not None:
            fields["note"] = note
        return self.transition(job_id, state, strict=False, **fields)

    def request_cancel(self, job_id: str) -> JobRecord:
        """A queued job is cancelled at once; a running one is flagged (the runner signals it)."""
        job = self.get(job_id)
        if job.state in TERMINAL:
            raise JobStateError(f"job {job_id} is already {job.state}; nothing to cancel")
        if job.state == "queued" and self.transition(
            job_id, "cancelled", strict=False, finished_at=time.time()
        ):
            return self.get(job_id)
        with opened(self.path) as conn:
            conn.execute(
                "UPDATE job SET cancel_requested = 1 WHERE id = ? AND state = 'running'", (job_id,)
            )
        return self.get(job_id)

    def set_note(self, job_id: str, note: str) -> None:
        with opened(self.path) as conn:
            conn.execute("UPDATE job SET note = ? WHERE id = ?", (note, job_id))

    def transition(self, job_id: str, to: str, strict: bool = True, **fields: Any) -> bool:
        sources: Sequence[str] = ENTERED_FROM[to]
        sets = ", ".join(["state = ?", *(f"{k} = ?" for k in fields)])
        with opened(self.path) as conn:
            cursor = conn.execute(
                f"UPDATE job SET {sets} WHERE id = ? AND state IN ({', '.join('?' * len(sources))})",
                (to, *fields.values(), job_id, *sources),
            )
        if cursor.rowcount:
            return True
        current = self.get(job_id)  # raises JobNotFound for an unknown id
        if strict:
            raise JobStateError(f"job {job_id} is {current.state}; it cannot become {to}")
        return False


def new_job_id() -> str:
    return uuid.uuid4().hex[:12]
