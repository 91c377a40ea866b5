"""The map cache: computed maps per (checkpoint, recording, row) on disk, bounded in size.

Files live in `<cache>/<checkpoint key>-<recording key>/<row>.npz`; a key is a hash of the file's
resolved path, size and modification time, so a retrained checkpoint or a rewritten recording
never serves stale maps. The least recently used files are deleted when the total passes the bound;
the hottest maps are also kept decoded in memory (a small LRU) for playback.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

from app.services.inference import FrameMaps
from ledpretext.fsio import OutputError, atomic_output

log = logging.getLogger(__name__)
# A temporary file older than this at start was left by a crash (a live writer takes milliseconds).
STALE_TEMP_S = 60.0


def file_key(path: Path) -> str:
    """16 hex digits naming a file's identity and version."""
    st = path.stat()
    text = f"{path.resolve()}|{st.st_size}|{st.st_mtime_ns}"
    return hashlib.sha1(text.encode()).hexdigest()[:16]


@dataclass
class CacheStats:
    files: int
    bytes: int
    max_bytes: int
    memory_items: int
    hits: int
    misses: int


class MapCache:
    def __init__(self, root: Path, max_bytes: int, memory_items: int = 256) -> None:
        self.root = Path(root)
        self.max_bytes = int(max_bytes)
        self.memory_items = int(memory_items)
        self._lock = threading.Lock()
        self._files: OrderedDict[Path, int] = OrderedDict()  # path -> size, oldest use first
        self._bytes = 0
        self._memory: OrderedDict[str, FrameMaps] = OrderedDict()
        self.hits = 0
        self.misses = 0
        self._write_lock = threading.Lock()  # one temporary file name per target and process
        self._scan()

    def _scan(self) -> None:
        """Adopt the files a previous run left, oldest use (mtime) first."""
        if not self.root.is_dir():
            return
        self._remove_stale_temps()
        found = []
        for path in self.root.glob("*/*.npz"):
            with contextlib.suppress(OSError):
                st = path.stat()
                found.append((st.st_mtime_ns, path, st.st_size))
        for _, path, size in sorted(found):
            self._files[path] = size
            self._bytes += size
        self._evict()

    def _remove_stale_temps(self) -> None:
        """Temporary files of writes that a crash (or a full disk) interrupted."""
        cutoff = time.time() - STALE_TEMP_S
        for pattern in ("*/.*.partial", "*/.*.tmp"):
            for path in self.root.glob(pattern):
                with contextlib.suppress(OSError):
                    if path.stat().st_mtime < cutoff:
                        path.unlink()

    def path(self, key: str) -> Path:
        group, _, row = key.rpartition("/")
        return self.root / group / f"{row}.npz"

    def get(self, key: str) -> FrameMaps | None:
        with self._lock:
            maps = self._memory.get(key)
            if maps is not None:
                self._memory.move_to_end(key)
                self._touch(self.path(key))
                self.hits += 1
                return maps
        path = self.path(key)
        try:
            data = path.read_bytes()
            maps = FrameMaps.from_bytes(data)
        except (OSError, ValueError, KeyError, EOFError):
            with self._lock:
                self.misses += 1
            return None
        with self._lock:
            self.hits += 1
            self._touch(path, size=len(data))
            self._remember(key, maps)
        return maps

    def put(self, key: str, maps: FrameMaps) -> bool:
        """Keep the maps in memory and write them to disk; False (logged) when the disk write
        failed: the maps were computed, so the caller answers with them all the same."""
        self.remember(key, maps)
        try:
            self.write(key, maps)
        except OutputError as exc:
            log.warning("map cache: %s", exc)
            return False
        return True

    def remember(self, key: str, maps: FrameMaps) -> None:
        """Keep the maps in memory only; `write` them later to keep them across restarts."""
        with self._lock:
            self._remember(key, maps)

    def write(self, key: str, maps: FrameMaps) -> None:
        """Write the maps to disk atomically (a reader never sees half a file, a failed write
        leaves no temporary file); OutputError when the disk is full or read-only."""
        data = maps.to_bytes()
        path = self.path(key)
        with self._write_lock, atomic_output(path, cache=True) as tmp:
            tmp.write_bytes(data)
        with self._lock:
            old = self._files.pop(path, 0)
            self._bytes += len(data) - old
            self._files[path] = len(data)
            self._evict()

    def _remember(self, key: str, maps: FrameMaps) -> None:
        self._memory[key] = maps
        self._memory.move_to_end(key)
        while len(self._memory) > self.memory_items:
            self._memory.popitem(last=False)

    def _touch(self, path: Path, size: int | None = None) -> None:
        """Mark a file as just used (also on disk, so a restart keeps the order)."""
        if path in self._files:
            self._files.move_to_end(path)
        elif size is not None:
            self._files[path] = size
            self._bytes += size
        with contextlib.suppress(OSError):
            os.utime(path)

    def _evict(self) -> None:
        while self._bytes > self.max_bytes and self._files:
            path, size = self._files.popitem(last=False)
            self._bytes -= size
            with contextlib.suppress(OSError):
                path.unlink()
            with contextlib.suppress(OSError):
                path.parent.rmdir()  # only when empty

    def stats(self) -> CacheStats:
        with self._lock:
            return CacheStats(
                files=len(self._files),
                bytes=self._bytes,
                max_bytes=self.max_bytes,
                memory_items=len(self._memory),
                hits=self.hits,
                misses=self.misses,
            )
