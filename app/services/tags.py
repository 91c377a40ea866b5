"""Per-sample tags of the error browser (good / bad / review and a free-text note), kept in the
runs folder's SQLite store (`app/db.py`, component "sample_tag"), so they survive a restart and
every evaluation of the same frame shows them.

A sample is a recording's index row: the recording by its id in the data folder, as the pages
and exclusion lists name it.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from app.db import migrate, opened, transaction

TAGS = ("good", "bad", "review")
MIGRATIONS: tuple[str, ...] = (
    """
    CREATE TABLE IF NOT EXISTS sample_tag (
        recording TEXT NOT NULL,          -- recording id (path relative to the data folder)
        row INTEGER NOT NULL,             -- index row of that recording
        tag TEXT CHECK (tag IS NULL OR tag IN ('good', 'bad', 'review')),
        note TEXT NOT NULL DEFAULT '',
        updated_at REAL NOT NULL,         -- Unix time of the last change
        PRIMARY KEY (recording, row)
    );
    CREATE INDEX IF NOT EXISTS sample_tag_by_tag ON sample_tag (tag);
    """,
)


@dataclass(frozen=True)
class Tag:
    recording: str
    row: int
    tag: str | None
    note: str
    updated_at: float


class TagStore:
    """The tag table of one SQLite file; created (migrated) on first use, next to the other
    components' tables, which it never touches."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._ready = False

    def _prepare(self) -> None:
        if not self._ready:
            with opened(self.path) as conn:
                migrate(conn, "sample_tag", MIGRATIONS)
            self._ready = True

    def set(self, recording: str, row: int, tag: str | None, note: str) -> Tag | None:
        """Tag a sample; no tag and an empty note remove it (answer None)."""
        if tag is not None and tag not in TAGS:
            raise ValueError(f"tag must be one of {', '.join(TAGS)} or null, got {tag!r}")
        self._prepare()
        note = note.strip()
        now = time.time()
        with opened(self.path) as conn, transaction(conn):
            if tag is None and not note:
                conn.execute(
                    "DELETE FROM sample_tag WHERE recording = ? AND row = ?", (recording, row)
                )
                return None
            conn.execute(
                "INSERT INTO sample_tag (recording, row, tag, note, updated_at) "
                "VALUES (?, ?, ?, ?, ?) ON CONFLICT (recording, row) DO UPDATE SET "
                "tag = excluded.tag, note = excluded.note, updated_at = excluded.updated_at",
                (recording, row, tag, note, now),
            )
        return Tag(recording, row, tag, note, now)

    def of(self, recordings: Iterable[str]) -> dict[tuple[str, int], Tag]:
        """Every tag of these recordings, by (recording, row)."""
        wanted = sorted(set(recordings))
        if not wanted or not self.path.is_file():
            return {}
        self._prepare()
        marks = ",".join("?" * len(wanted))
        with opened(self.path) as conn:
            rows = conn.execute(
                "SELECT recording, row, tag, note, updated_at FROM sample_tag "
                f"WHERE recording IN ({marks})",
                wanted,
            ).fetchall()
        return {(r["recording"], int(r["row"])): Tag(**dict(r)) for r in rows}

    def with_tags(self, tags: Iterable[str], recording: str | None = None) -> list[Tag]:
        """Samples carrying one of `tags` (of one recording, if given), by recording and row."""
        wanted = sorted(set(tags))
        if not wanted or not self.path.is_file():
            return []
        self._prepare()
        marks = ",".join("?" * len(wanted))
        query = (
            f"SELECT recording, row, tag, note, updated_at FROM sample_tag WHERE tag IN ({marks})"
        )
        params: list[object] = list(wanted)
        if recording is not None:
            query += " AND recording = ?"
            params.append(recording)
        with opened(self.path) as conn:
            rows = conn.execute(query + " ORDER BY recording, row", params).fetchall()
        return [Tag(**dict(r)) for r in rows]
