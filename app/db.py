"""The dashboard's SQLite file in the runs folder (`ledpretext.sqlite`), shared by its components.

Each component (jobs, label audits, ...) owns tables named after it and migrates them itself with
`migrate(conn, component, steps)`; `schema_version` records how far each component got. One
connection per use (`connect`), in WAL mode, so the server's threads and a second process can
read while one writes.
"""

from __future__ import annotations

import errno
import sqlite3
from collections.abc import Iterator, Sequence
from contextlib import closing, contextmanager
from pathlib import Path

from app.paths import within

DB_NAME = "ledpretext.sqlite"  # in the runs folder
BUSY_TIMEOUT_MS = 10_000  # wait this long for another writer before "database is locked"


def db_path(runs_dir: Path) -> Path:
    """The database file of a runs folder; OSError when it is a symlink that leads out of it
    (every write to it would land elsewhere)."""
    path = Path(runs_dir) / DB_NAME
    if within(runs_dir, path) is None:
        raise OSError(errno.EPERM, "leads out of the runs folder (a symlink); refused", DB_NAME)
    return path


def connect(path: Path) -> sqlite3.Connection:
    """A connection with rows as `sqlite3.Row`, WAL journal, foreign keys and a busy timeout.

    Autocommit mode (`isolation_level=None`): each statement commits on its own unless wrapped
    in `transaction(conn)`, so no connection holds a write lock by accident.
    """
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    conn = sqlite3.connect(path, timeout=BUSY_TIMEOUT_MS / 1000, isolation_level=None)
    conn.row_factory = sqlite3.Row
    conn.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
    conn.execute("PRAGMA journal_mode = WAL")  # persistent: stored in the file once set
    conn.execute("PRAGMA synchronous = NORMAL")  # WAL + NORMAL: durable except on power loss
    conn.execute("PRAGMA foreign_keys = ON")
    return conn


@contextmanager
def opened(path: Path) -> Iterator[sqlite3.Connection]:
    """`connect(path)`, closed after the block."""
    with closing(connect(path)) as conn:
        yield conn


@contextmanager
def transaction(conn: sqlite3.Connection) -> Iterator[sqlite3.Connection]:
    """BEGIN IMMEDIATE ... COMMIT (ROLLBACK on error): takes the write lock up front, so a
    read-then-write inside cannot be overtaken by another writer."""
    conn.execute("BEGIN IMMEDIATE")
    try:
        yield conn
    except BaseException:
        conn.execute("ROLLBACK")
        raise
    conn.execute("COMMIT")


def migrate(conn: sqlite3.Connection, component: str, steps: Sequence[str]) -> int:
    """Run `steps[v:]` (SQL scripts) for a component at schema version v; returns the new version.

    Steps are append-only: step k takes the component's tables from version k to k + 1. Each runs
    in one transaction with its version bump, so a crash mid-migration leaves the old version.
    """
    conn.execute(
        "CREATE TABLE IF NOT EXISTS schema_version ("
        "component TEXT PRIMARY KEY, version INTEGER NOT NULL)"
    )
    with transaction(conn):
        row = conn.execute(
            "SELECT version FROM schema_version WHERE component = ?", (component,)
        ).fetchone()
        version = int(row["version"]) if row else 0
        if version > len(steps):
            raise RuntimeError(
                f"{component} tables are at schema version {version}, newer than this code "
                f"knows ({len(steps)}): update ledpretext"
            )
        for number, script in enumerate(steps[version:], start=version + 1):
            for statement in _statements(script):
                conn.execute(statement)
            conn.execute(
                "INSERT INTO schema_version (component, version) VALUES (?, ?) "
                "ON CONFLICT (component) DO UPDATE SET version = excluded.version",
                (component, number),
            )
    return len(steps)


def _statements(script: str) -> list[str]:
    """Split a script into statements (executescript would COMMIT the open transaction)."""
    out, current = [], ""
    for piece in script.split(";"):
        current += piece + ";"
        if sqlite3.complete_statement(current):  # not a ';' inside a string or a trigger
            if _has_code(current):
                out.append(current.strip())
            current = ""
    if _has_code(current):
        out.append(current.strip())
    return out


def _has_code(text: str) -> bool:
    code = [line for line in text.splitlines() if not line.strip().startswith("--")]
    return bool("".join(code).strip(" \t;"))
