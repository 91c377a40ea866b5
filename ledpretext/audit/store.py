"""The audit tables of the project's SQLite store (`runs/ledpretext.sqlite`, shared with the job
tables): audit runs, their findings, and reviews.

Every table is prefixed `audit_`. Each use opens its own connection (WAL journal, busy timeout),
so the CLI, the dashboard and the job runner can write the same file. A review belongs to a
finding's identity (recording file name, row, kind, subject, camera), not to one run's finding id:
it still holds after the audit is run again.
"""

from __future__ import annotations

import datetime
import json
import math
import sqlite3
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ledpretext.audit.findings import KINDS, LED_LABEL, LED_LAG, Finding
from ledpretext.errors import ConfigError

Verdict = Literal["bad_label", "fine", "unsure"]
VERDICTS: tuple[str, ...] = ("bad_label", "fine", "unsure")
SCHEMA_VERSION = "1"
SORTABLE = ("score", "row", "t_ns", "kind", "id")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS audit_meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS audit_run (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    recording TEXT NOT NULL,
    recording_path TEXT NOT NULL,
    started_at TEXT NOT NULL,
    finished_at TEXT NOT NULL,
    checkpoints TEXT NOT NULL,
    config TEXT NOT NULL,
    summary TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS audit_finding (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    run_id INTEGER NOT NULL REFERENCES audit_run(id) ON DELETE CASCADE,
    recording TEXT NOT NULL,
    row INTEGER,
    frame INTEGER,
    camera TEXT NOT NULL DEFAULT '',
    peer TEXT NOT NULL DEFAULT '',
    t_ns INTEGER,
    kind TEXT NOT NULL,
    subject TEXT NOT NULL DEFAULT '',
    score REAL NOT NULL,
    explanation TEXT NOT NULL,
    data TEXT NOT NULL DEFAULT '{}'
);
CREATE INDEX IF NOT EXISTS audit_finding_run ON audit_finding (run_id, kind, score);
CREATE TABLE IF NOT EXISTS audit_review (
    recording TEXT NOT NULL,
    row INTEGER NOT NULL,
    kind TEXT NOT NULL,
    subject TEXT NOT NULL,
    camera TEXT NOT NULL,
    verdict TEXT NOT NULL CHECK (verdict IN ('bad_label', 'fine', 'unsure')),
    reviewed_at TEXT NOT NULL,
    reviewer TEXT NOT NULL DEFAULT '',
    PRIMARY KEY (recording, row, kind, subject, camera)
);
"""

# A finding joined with its review (row -1 and '' stand for "none" in review keys).
# Findings about one LED's label (their subject is the LED): `per_led` exclusions.
LED_KINDS = (LED_LABEL, LED_LAG)

_JOINED = """
SELECT f.*, r.verdict AS verdict, r.reviewed_at AS reviewed_at
FROM audit_finding AS f
LEFT JOIN audit_review AS r
  ON r.recording = f.recording AND r.row = COALESCE(f.row, -1) AND r.kind = f.kind
 AND r.subject = f.subject AND r.camera = f.camera
"""


def now_utc() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


@dataclass(frozen=True)
class RunRecord:
    id: int
    recording: str  # file name: what exclusion lists name
    recording_path: str
    started_at: str
    finished_at: str
    checkpoints: list[str]
    config: dict[str, Any]
    summary: dict[str, Any]


@dataclass(frozen=True)
class StoredFinding:
    id: int
    run_id: int
    recording: str
    kind: str
    score: float
    explanation: str
    row: int | None
    frame: int | None
    camera: str
    peer: str
    t_ns: int | None
    subject: str
    data: dict[str, Any]
    verdict: str | None
    reviewed_at: str | None


@dataclass(frozen=True)
class FindingPage:
    total: int
    findings: list[StoredFinding]


@dataclass(frozen=True)
class ExclusionRule:
    """Which rows an exclusion list takes from a recording's audit.

    "reviewed": rows a reviewer marked "bad label" (and "unsure" with include_unsure), from every
    review of the recording. "score": rows with a finding of the latest run scoring at least
    min_score, except those reviewed "fine", plus the reviewed-bad ones. With `per_led`, a
    finding about one LED's label (`led_label`, `led_lag`) takes out that label only, not the
    frame: the frame's image, position and other LEDs are still right.
    """

    mode: Literal["reviewed", "score"] = "reviewed"
    min_score: float = 0.5
    kinds: tuple[str, ...] = ()  # only findings of these kinds (empty: all)
    include_unsure: bool = False
    per_led: bool = True

    def describe(self) -> str:
        kinds = f" of kinds {', '.join(self.kinds)}" if self.kinds else ""
        labels = "; LED findings as that LED's label" if self.per_led else ""
        if self.mode == "reviewed":
            also = " or 'unsure'" if self.include_unsure else ""
            return f"rows reviewed 'bad label'{also}{kinds}{labels}"
        return (
            f"rows with a finding{kinds} scoring >= {self.min_score:g}, unless reviewed "
            f"'fine'{labels}"
        )

    def validate(self) -> None:
        if self.mode not in ("reviewed", "score"):
            raise ConfigError(f"must be 'reviewed' or 'score', got {self.mode!r}", field="mode")
        unknown = [k for k in self.kinds if k not in KINDS]
        if unknown:
            raise ConfigError(f"unknown kinds {unknown}; kinds: {', '.join(KINDS)}", field="kinds")
        if not 0.0 <= self.min_score <= 1.0:
            raise ConfigError(f"must be in [0, 1], got {self.min_score}", field="min_score")


@dataclass
class AuditStore:
    """The audit tables of one SQLite file (created on first use, unless `read_only`).

    Every SQLite failure (not a database, corrupt, disk full, locked too long) becomes one
    ConfigError line naming the file; a read-only store is never created or changed.
    """

    path: Path
    timeout_s: float = 10.0
    # Open for reading only (`audit-export`): a missing, empty or foreign file is an error, and
    # neither the schema nor the WAL journal mode is written into it.
    read_only: bool = False
    _ready: bool = field(default=False, init=False, repr=False)

    def __post_init__(self) -> None:
        self.path = Path(self.path)

    @contextmanager
    def connect(self) -> Iterator[sqlite3.Connection]:
        """One connection for one use: committed on success, rolled back on error, then closed."""
        conn = self._open()
        try:
            self._prepare(conn)
            yield conn
            conn.commit()
        except sqlite3.Error as exc:
            _rollback(conn)
            raise store_error(exc, self.path) from exc
        except BaseException:
            _rollback(conn)
            raise
        finally:
            conn.close()

    def check(self) -> None:
        """StoreError now if an existing, non-empty file is not SQLite; writes nothing (a
        missing or empty store is created on first use, as ever)."""
        if not self.path.is_file() or self.path.stat().st_size == 0:
            return
        reader = AuditStore(self.path, self.timeout_s, read_only=True)
        conn = reader._open()
        try:
            conn.execute("SELECT name FROM sqlite_master").fetchall()
        except sqlite3.Error as exc:
            raise store_error(exc, self.path) from exc
        finally:
            conn.close()

    def _open(self) -> sqlite3.Connection:
        try:
            if self.read_only:
                if not self.path.is_file():
                    raise StoreError("no audit store at this path", path=self.path)
                uri = f"{self.path.resolve().as_uri()}?mode=ro"
                conn = sqlite3.connect(uri, timeout=self.timeout_s, uri=True)
            else:
                if self.path.exists() and not self.path.is_file():
                    # a device or a folder: SQLite would put its journal beside it (/dev/null)
                    raise StoreError("not a regular file", path=self.path)
                self.path.parent.mkdir(parents=True, exist_ok=True)
                conn = sqlite3.connect(self.path, timeout=self.timeout_s)
        except OSError as exc:
            raise StoreError(
                f"cannot open the store: {exc.strerror or exc}", path=self.path
            ) from exc
        except sqlite3.Error as exc:
            raise store_error(exc, self.path) from exc
        conn.row_factory = sqlite3.Row
        return conn

    def _prepare(self, conn: sqlite3.Connection) -> None:
        """The connection's settings, and the schema on first use; a read-only store must
        already hold the tables."""
        conn.execute(f"PRAGMA busy_timeout = {int(self.timeout_s * 1000)}")
        if self.read_only:
            if self._ready:
                return
            names = {
                row[0]
                for row in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")
            }
            if "audit_run" not in names:  # also an empty file: SQLite reads it as no tables
                raise StoreError(
                    "not an audit store (no audit tables): run `ledpretext audit` first",
                    path=self.path,
                )
            self._ready = True
            return
        conn.execute("PRAGMA journal_mode = WAL")
        conn.execute("PRAGMA foreign_keys = ON")  # per connection: ON DELETE CASCADE needs it
        if not self._ready:
            conn.executescript(_SCHEMA)
            conn.execute(
                "INSERT OR IGNORE INTO audit_meta (key, value) VALUES ('schema_version', ?)",
                (SCHEMA_VERSION,),
            )
            self._ready = True

    # --- runs ---

    def save_run(
        self,
        recording_path: Path,
        findings: Sequence[Finding],
        *,
        started_at: str,
        checkpoints: Sequence[str] = (),
        config: dict[str, Any] | None = None,
        summary: dict[str, Any] | None = None,
    ) -> int:
        """Store one audit of a recording with its findings (one transaction); returns its id."""
        name = Path(recording_path).name
        with self.connect() as conn:
            cur = conn.execute(
                "INSERT INTO audit_run (recording, recording_path, started_at, finished_at, "
                "checkpoints, config, summary) VALUES (?, ?, ?, ?, ?, ?, ?)",
                (
                    name,
                    str(Path(recording_path).resolve()),
                    started_at,
                    now_utc(),
                    _dumps(list(checkpoints)),
                    _dumps(config or {}),
                    _dumps(summary or {}),
                ),
            )
            run_id = int(cur.lastrowid or 0)
            conn.executemany(
                "INSERT INTO audit_finding (run_id, recording, row, frame, camera, peer, t_ns, "
                "kind, subject, score, explanation, data) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [
                    (
                        run_id,
                        name,
                        f.row,
                        f.frame,
                        f.camera or "",
                        f.peer or "",
                        f.t_ns,
                        f.kind,
                        f.subject or "",
                        float(f.score),
                        f.explanation,
                        _dumps(f.data),
                    )
                    for f in findings
                ],
            )
        return run_id

    def runs(self, recording: str | None = None) -> list[RunRecord]:
        """Audit runs, newest first; of one recording (file name) when given."""
        query = "SELECT * FROM audit_run"
        args: tuple[Any, ...] = ()
        if recording is not None:
            query += " WHERE recording = ?"
            args = (recording,)
        with self.connect() as conn:
            rows = conn.execute(query + " ORDER BY id DESC", args).fetchall()
        return [_run(r) for r in rows]

    def run(self, run_id: int) -> RunRecord:
        with self.connect() as conn:
            row = conn.execute("SELECT * FROM audit_run WHERE id = ?", (run_id,)).fetchone()
        if row is None:
            raise LookupError(f"no audit run {run_id} in {self.path}")
        return _run(row)

    def latest_run(self, recording_path: Path) -> RunRecord | None:
        """The newest run of this file; else the newest of a recording with its file name."""
        runs = self.runs(Path(recording_path).name)
        resolved = str(Path(recording_path).resolve())
        same = [r for r in runs if r.recording_path == resolved]
        if same:
            return same[0]
        return runs[0] if runs else None

    # --- findings ---

    def findings(
        self,
        run_id: int,
        *,
        kinds: Sequence[str] = (),
        min_score: float | None = None,
        verdict: str | None = None,
        sort: str = "score",
        descending: bool = True,
        offset: int = 0,
        limit: int = 100,
    ) -> FindingPage:
        """One page of a run's findings with their reviews. `verdict` filters by review:
        a verdict name, or "unreviewed"."""
        if sort not in SORTABLE:
            raise ConfigError(f"cannot sort by {sort!r}; columns: {', '.join(SORTABLE)}", "sort")
        where: list[str] = ["f.run_id = ?"]
        args: list[Any] = [run_id]
        if kinds:
            where.append(f"f.kind IN ({', '.join('?' * len(kinds))})")
            args += list(kinds)
        if min_score is not None:
            where.append("f.score >= ?")
            args.append(min_score)
        if verdict == "unreviewed":
            where.append("r.verdict IS NULL")
        elif verdict is not None:
            if verdict not in VERDICTS:
                raise ConfigError(
                    f"must be one of {', '.join(VERDICTS)} or 'unreviewed', got {verdict!r}",
                    "verdict",
                )
            where.append("r.verdict = ?")
            args.append(verdict)
        clause = " WHERE " + " AND ".join(where)
        direction = "DESC" if descending else "ASC"
        order = f" ORDER BY f.{sort} {direction}, f.id ASC LIMIT ? OFFSET ?"
        with self.connect() as conn:
            total = conn.execute(
                "SELECT COUNT(*) FROM (" + _JOINED + clause + ")", args
            ).fetchone()[0]
            rows = conn.execute(_JOINED + clause + order, [*args, limit, offset]).fetchall()
        return FindingPage(int(total), [_finding(r) for r in rows])

    def finding(self, finding_id: int) -> StoredFinding:
        with self.connect() as conn:
            row = conn.execute(_JOINED + " WHERE f.id = ?", (finding_id,)).fetchone()
        if row is None:
            raise LookupError(f"no audit finding {finding_id} in {self.path}")
        return _finding(row)

    def counts(self, run_id: int) -> dict[str, dict[str, int]]:
        """Per kind: total findings and how many have each verdict (and none)."""
        with self.connect() as conn:
            rows = conn.execute(
                "SELECT kind, COALESCE(verdict, 'unreviewed') AS v, COUNT(*) AS n FROM ("
                + _JOINED
                + " WHERE f.run_id = ?) GROUP BY kind, v",
                (run_id,),
            ).fetchall()
        out: dict[str, dict[str, int]] = {}
        for r in rows:
            entry = out.setdefault(
                r["kind"], {"total": 0, "unreviewed": 0, **dict.fromkeys(VERDICTS, 0)}
            )
            entry[r["v"]] = int(r["n"])
            entry["total"] += int(r["n"])
        return out

    # --- reviews ---

    def review(self, finding_ids: Sequence[int], verdict: str | None, reviewer: str = "") -> int:
        """Set (or with None clear) the verdict of these findings; returns how many were found."""
        if verdict is not None and verdict not in VERDICTS:
            raise ConfigError(f"must be one of {', '.join(VERDICTS)}, got {verdict!r}", "verdict")
        ids = [int(i) for i in finding_ids]
        if not ids:
            return 0
        stamp = now_utc()
        with self.connect() as conn:
            rows = conn.execute(
                "SELECT recording, COALESCE(row, -1) AS row, kind, subject, camera "
                f"FROM audit_finding WHERE id IN ({', '.join('?' * len(ids))})",
                ids,
            ).fetchall()
            keys = [(r["recording"], r["row"], r["kind"], r["subject"], r["camera"]) for r in rows]
            if verdict is None:
                conn.executemany(
                    "DELETE FROM audit_review WHERE recording = ? AND row = ? AND kind = ? "
                    "AND subject = ? AND camera = ?",
                    keys,
                )
            else:
                conn.executemany(
                    "INSERT INTO audit_review (recording, row, kind, subject, camera, verdict, "
                    "reviewed_at, reviewer) VALUES (?, ?, ?, ?, ?, ?, ?, ?) "
                    "ON CONFLICT (recording, row, kind, subject, camera) DO UPDATE SET "
                    "verdict = excluded.verdict, reviewed_at = excluded.reviewed_at, "
                    "reviewer = excluded.reviewer",
                    [(*k, verdict, stamp, reviewer) for k in keys],
                )
        return len(keys)

    # --- exclusions ---

    def excluded_rows(self, recording: str, rule: ExclusionRule) -> list[int]:
        """Index rows of one recording (file name) with anything `rule` leaves out."""
        return sorted({row for row, _ in self.exclusion_entries(recording, rule)})

    def exclusion_entries(self, recording: str, rule: ExclusionRule) -> list[tuple[int, str]]:
        """(row, LED) pairs `rule` leaves out of one recording (file name): LED "" for the whole
        frame, an LED name for that LED's label only (`rule.per_led`)."""
        rule.validate()
        kinds = list(rule.kinds)
        kind_clause = f" AND kind IN ({', '.join('?' * len(kinds))})" if kinds else ""
        bad = ["bad_label", "unsure"] if rule.include_unsure else ["bad_label"]
        with self.connect() as conn:
            hits = conn.execute(
                "SELECT DISTINCT row, kind, subject FROM audit_review WHERE recording = ? "
                f"AND row >= 0 AND verdict IN ({', '.join('?' * len(bad))})" + kind_clause,
                [recording, *bad, *kinds],
            ).fetchall()
            if rule.mode == "score":
                latest = conn.execute(
                    "SELECT MAX(id) FROM audit_run WHERE recording = ?", (recording,)
                ).fetchone()[0]
                if latest is not None:
                    hits += conn.execute(
                        "SELECT DISTINCT row, kind, subject FROM ("
                        + _JOINED
                        + " WHERE f.run_id = ? AND f.row IS NOT NULL AND f.score >= ? "
                        "AND (r.verdict IS NULL OR r.verdict != 'fine')"
                        + kind_clause.replace("kind", "f.kind")
                        + ")",
                        [latest, rule.min_score, *kinds],
                    ).fetchall()
        entries = set()
        for hit in hits:
            label = rule.per_led and hit["kind"] in LED_KINDS
            entries.add((int(hit["row"]), str(hit["subject"]) if label else ""))
        frames = {row for row, led in entries if not led}
        return sorted(e for e in entries if not e[1] or e[0] not in frames)


class StoreError(ConfigError):
    """The store's file cannot be used: not SQLite, corrupt, full disk, locked too long. A
    ConfigError (the CLI's --store is at fault), its own class so a server can tell it apart."""


def store_error(exc: sqlite3.Error, path: Path) -> StoreError:
    """One line for an SQLite failure on the store at `path`."""
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    if isinstance(exc, sqlite3.DatabaseError) and "not a database" in text:
        return StoreError("not an SQLite database (file is not a database)", path=path)
    if "disk is full" in text:
        return StoreError("no space left on device writing it", path=path)
    if "malformed" in text:
        return StoreError(f"the SQLite store is corrupt ({text})", path=path)
    return StoreError(f"SQLite error: {text}", path=path)


def _rollback(conn: sqlite3.Connection) -> None:
    """Roll back what can be; a connection to a broken file may not even do that."""
    with suppress(sqlite3.Error):
        conn.rollback()


def _run(row: sqlite3.Row) -> RunRecord:
    return RunRecord(
        id=int(row["id"]),
        recording=row["recording"],
        recording_path=row["recording_path"],
        started_at=row["started_at"],
        finished_at=row["finished_at"],
        checkpoints=json.loads(row["checkpoints"]),
        config=json.loads(row["config"]),
        summary=json.loads(row["summary"]),
    )


def _finding(row: sqlite3.Row) -> StoredFinding:
    return StoredFinding(
        id=int(row["id"]),
        run_id=int(row["run_id"]),
        recording=row["recording"],
        kind=row["kind"],
        score=float(row["score"]),
        explanation=row["explanation"],
        row=row["row"],
        frame=row["frame"],
        camera=row["camera"],
        peer=row["peer"],
        t_ns=row["t_ns"],
        subject=row["subject"],
        data=json.loads(row["data"]),
        verdict=row["verdict"],
        reviewed_at=row["reviewed_at"],
    )


def jsonable(value: Any) -> Any:
    """Plain JSON values: numpy scalars and arrays unwrapped, NaN and infinities as None (browsers
    reject NaN in JSON), paths and other objects as strings."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple | np.ndarray):
        return [jsonable(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, bool | int | str):
        return value
    return str(value)


def _dumps(value: Any) -> str:
    return json.dumps(jsonable(value), allow_nan=False)
