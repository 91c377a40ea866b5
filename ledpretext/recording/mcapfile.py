"""Low-level MCAP reading with byte offsets: summary, chunks, messages, metadata.

We parse the records ourselves (https://mcap.dev/spec) instead of going through `mcap.reader`
because the frame index needs the absolute file offset of every image payload, because a
recorder that crashed leaves files that must still be read, and because every malformed byte
must end in one clear `RecordingError`, never in a traceback or a loop.

Two ways through a file:
- indexed: footer -> summary (schemas, channels, chunk indexes, statistics, metadata indexes);
  each chunk is read once, CRC-checked and walked record by record.
- linear scan: record after record from the start, for files without a usable summary (unfinished,
  truncated or written without one). Every complete message is kept; the reason is reported in
  `McapFile.notes` for the caller to warn about. Valid files laid out otherwise (unchunked, as the
  Foxglove SDK writes with `use_chunks=False`, or with no statistics record) are scanned too;
  `McapFile.layout` says what they are, with no fault in `notes`.
"""

from __future__ import annotations

import os
import stat
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ledpretext.errors import RecordingError

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_MESSAGE_INDEX = 0x07
OP_CHUNK_INDEX = 0x08
OP_STATISTICS = 0x0B
OP_METADATA = 0x0C
OP_METADATA_INDEX = 0x0D
OP_DATA_END = 0x0F

FOOTER_RECORD_SIZE = 1 + 8 + 8 + 8 + 4
MESSAGE_HEADER_SIZE = 2 + 4 + 8 + 8  # channel_id, sequence, log_time, publish_time
MAX_CHUNK_UNCOMPRESSED = 1 << 32  # refuse to inflate more than this (corrupt sizes)
MAX_LOG_TIME = (1 << 63) - 1  # times are int64 nanoseconds downstream (up to the year 2262)

_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")


class Corrupt(Exception):
    """A record does not parse; the caller turns it into a RecordingError with context."""


class IndexIncomplete(Exception):
    """The summary does not account for every message: read the file linearly instead."""


@dataclass(frozen=True)
class SchemaRecord:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class ChannelRecord:
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


@dataclass(frozen=True)
class ChunkRef:
    offset: int  # absolute offset of the chunk record (its opcode byte)
    length: int  # whole record, opcode and length prefix included
    message_index_offsets: dict[int, int]  # channel id -> absolute offset of its MessageIndex
    message_index_length: int  # bytes of all the chunk's MessageIndex records


@dataclass
class Statistics:
    message_count: int
    chunk_count: int
    metadata_count: int
    message_start_time: int
    message_end_time: int
    channel_message_counts: dict[int, int]


class MessageView(NamedTuple):
    """One message: its payload is buf[start:end].

    `file_offset` is the absolute file offset of the payload when `buf` holds file bytes as they
    are on disk (uncompressed chunk or a message outside chunks), else -1 (compressed chunk).
    `chunk_offset` is the absolute offset of the enclosing chunk record (-1 outside chunks) and
    `chunk_payload_offset` the payload's offset inside the chunk's decompressed records.
    """

    channel_id: int
    log_time: int
    buf: bytes
    start: int
    end: int
    file_offset: int
    chunk_offset: int
    chunk_payload_offset: int


@dataclass
class Summary:
    schemas: dict[int, SchemaRecord] = field(default_factory=dict)
    channels: dict[int, ChannelRecord] = field(default_factory=dict)
    chunks: list[ChunkRef] = field(default_factory=list)
    metadata_offsets: list[tuple[int, int]] = field(default_factory=list)
    statistics: Statistics | None = None


class _Cursor:
    """Bounds-checked little-endian reads from buf[pos:end]."""

    __slots__ = ("buf", "pos", "end")

    def __init__(self, buf: bytes, pos: int = 0, end: int | None = None) -> None:
        self.buf = buf
        self.pos = pos
        self.end = len(buf) if end is None else end

    def _take(self, n: int) -> int:
        pos = self.pos
        if n < 0 or pos + n > self.end:
            raise Corrupt("a field runs past the end of its record")
        self.pos = pos + n
        return pos

    def u16(self) -> int:
        return _U16.unpack_from(self.buf, self._take(2))[0]

    def u32(self) -> int:
        return _U32.unpack_from(self.buf, self._take(4))[0]

    def u64(self) -> int:
        return _U64.unpack_from(self.buf, self._take(8))[0]

    def raw(self, n: int) -> bytes:
        pos = self._take(n)
        return bytes(self.buf[pos : pos + n])

    def string(self) -> str:
        data = self.raw(self.u32())
        try:
            return data.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise Corrupt("a string is not valid UTF-8") from exc

    def string_map(self) -> dict[str, str]:
        size = self.u32()
        stop = self.pos + size
        if stop > self.end:
            raise Corrupt("a map runs past the end of its record")
        out: dict[str, str] = {}
        while self.pos < stop:
            key = self.string()
            out[key] = self.string()
        if self.pos != stop:
            raise Corrupt("a map's length does not match its entries")
        return out

    def int_map(self, key_size: int) -> dict[int, int]:
        size = self.u32()
        entry = key_size + 8
        if size % entry:
            raise Corrupt("an index map has a length that is not a whole number of entries")
        out: dict[int, int] = {}
        for _ in range(size // entry):
            key = self.u16() if key_size == 2 else self.u32()
            out[key] = self.u64()
        return out


def parse_schema(c: _Cursor) -> SchemaRecord:
    schema_id = c.u16()
    name = c.string()
    encoding = c.string()
    data = c.raw(c.u32())
    return SchemaRecord(schema_id, name, encoding, data)


def parse_channel(c: _Cursor) -> ChannelRecord:
    channel_id = c.u16()
    schema_id = c.u16()
    topic = c.string()
    encoding = c.string()
    metadata = c.string_map()
    return ChannelRecord(channel_id, schema_id, topic, encoding, metadata)


def parse_statistics(c: _Cursor) -> Statistics:
    message_count = c.u64()
    c.u16()  # schema_count
    c.u32()  # channel_count
    c.u32()  # attachment_count
    metadata_count = c.u32()
    chunk_count = c.u32()
    start, end = c.u64(), c.u64()
    counts = c.int_map(2)
    return Statistics(message_count, chunk_count, metadata_count, start, end, counts)


def parse_metadata(c: _Cursor) -> tuple[str, dict[str, str]]:
    name = c.string()
    return name, c.string_map()


# What `messages(select)` does with a channel's messages: count them only, yield each one as a
# MessageView, or (where message indexes allow) yield each chunk's messages as one MessageBatch.
SKIP, EACH, BULK = 0, 1, 2


class MessageBatch(NamedTuple):
    """A chunk's messages of one channel, located through its message index (file order).

    Payload k is buf[starts[k]:ends[k]]; `file_offsets` as in MessageView (-1: compressed).
    """

    channel_id: int
    log_times: np.ndarray  # int64
    buf: bytes
    starts: np.ndarray  # int64
    ends: np.ndarray  # int64
    file_offsets: np.ndarray  # int64
    chunk_offset: int


def _select_all(channel: ChannelRecord) -> int:
    return EACH


def _gather(u8: np.ndarray, at: np.ndarray, size: int, dtype: str) -> np.ndarray:
    """Little-endian integers of `size` bytes at byte offsets `at` of a uint8 buffer."""
    raw = u8[at[:, None] + np.arange(size)]
    return raw.view(dtype).reshape(-1)


class McapFile:
    """An open MCAP file. `messages()` walks every message once, in file order.

    After `messages()` is exhausted, `schemas`, `channels`, `metadata` and `statistics` hold
    what the file declares, `counts` the messages per channel id, `start_ns`/`end_ns` the span of
    log times, and `notes` the reasons it was read linearly or only in part.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self._fd = os.open(self.path, os.O_RDONLY)
        except OSError as exc:
            raise RecordingError(f"cannot open: {exc.strerror}", self.path) from exc
        try:
            st = os.fstat(self._fd)
            if not stat.S_ISREG(st.st_mode):
                raise RecordingError("cannot open: not a regular file", self.path)
            self.size = st.st_size
            self._init()
        except BaseException:
            self.close()
            raise

    def _init(self) -> None:
        head = self._read(0, 64)
        if head.startswith(b"version https://git-lfs"):
            raise RecordingError(
                "not an MCAP file: it is a Git LFS pointer (fetch the content with git lfs pull)",
                self.path,
            )
        if not head.startswith(MAGIC):
            raise RecordingError("not an MCAP file (bad magic at the start)", self.path)
        self.schemas: dict[int, SchemaRecord] = {}
        self.channels: dict[int, ChannelRecord] = {}
        self.metadata: list[tuple[str, dict[str, str]]] = []
        self.statistics: Statistics | None = None
        self.notes: list[str] = []
        # What a valid file that is read by scanning is (unchunked, no statistics), not a fault.
        self.layout = ""
        self.compressions: set[str] = set()
        self.counts: dict[int, int] = {}
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self.library = ""
        self._select: Callable[[ChannelRecord], int] = _select_all
        self._selected: dict[int, int] = {}
        self._summary, why = self._read_summary()
        self.indexed = self._summary is not None
        if why:
            self.notes.append(why)

    # --- raw access ---

    def _read(self, offset: int, length: int) -> bytes:
        if self._fd < 0:
            raise RecordingError("the recording is closed", self.path)
        try:
            return os.pread(self._fd, length, offset)
        except OSError as exc:
            raise RecordingError(f"cannot read: {exc.strerror}", self.path) from exc

    def pread(self, offset: int, length: int) -> bytes:
        data = self._read(offset, length)
        if len(data) != length:
            raise RecordingError(
                f"file ends at {self.size} bytes, expected {length} bytes at offset {offset}",
                self.path,
            )
        return data

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __del__(self) -> None:
        fd = getattr(self, "_fd", -1)
        if fd >= 0:
            os.close(fd)

    def chunk_records(self, chunk_offset: int) -> bytes:
        """The decompressed records of the chunk whose record starts at `chunk_offset`."""
        head = self.pread(chunk_offset, 9)
        opcode, length = _RECORD_HEAD.unpack(head)
        if opcode != OP_CHUNK:
            raise RecordingError(f"no chunk record at offset {chunk_offset}", self.path)
        cut = chunk_offset + 9 + length > self.size  # the last chunk of a truncated file
        body = self.pread(chunk_offset + 9, min(length, self.size - chunk_offset - 9))
        return self._decode_chunk(body, chunk_offset, partial=cut)[0]

    # --- summary ---

    def _read_summary(self) -> tuple[Summary | None, str]:
        """(summary, "") when the index is usable, else (None, why the file is read linearly)."""
        footer_at = self.size - len(MAGIC) - FOOTER_RECORD_SIZE
        if footer_at < len(MAGIC) or self.pread(self.size - len(MAGIC), len(MAGIC)) != MAGIC:
            return None, "the file does not end with the MCAP magic (an unfinished recording?)"
        footer = self.pread(footer_at, FOOTER_RECORD_SIZE)
        opcode, length = _RECORD_HEAD.unpack_from(footer)
        if opcode != OP_FOOTER or length != FOOTER_RECORD_SIZE - 9:
            return None, "the file has no footer record before its closing magic"
        summary_start, _, summary_crc = struct.unpack_from("<QQI", footer, 9)
        if summary_start == 0:
            return None, "the file has no summary section"
        if not len(MAGIC) <= summary_start <= footer_at:
            return (
                None,
                f"the footer points to a summary at offset {summary_start}, outside the file",
            )
        data = self.pread(summary_start, footer_at - summary_start)
        if summary_crc and zlib.crc32(footer[:25], zlib.crc32(data)) != summary_crc:
            return None, "the summary section fails its CRC check"
        summary = Summary()
        try:
            pos = 0
            while pos < len(data):
                if pos + 9 > len(data):
                    raise Corrupt("a record header runs past the summary's end")
                opcode, length = _RECORD_HEAD.unpack_from(data, pos)
                stop = pos + 9 + length
                if stop > len(data):
                    raise Corrupt("a record runs past the summary's end")
                c = _Cursor(data, pos + 9, stop)
                if opcode == OP_SCHEMA:
                    schema = parse_schema(c)
                    summary.schemas[schema.id] = schema
                elif opcode == OP_CHANNEL:
                    channel = parse_channel(c)
                    summary.channels[channel.id] = channel
                elif opcode == OP_CHUNK_INDEX:
                    c.u64(), c.u64()  # message start / end time
                    offset, chunk_length = c.u64(), c.u64()
                    index_offsets = c.int_map(2)
                    summary.chunks.append(ChunkRef(offset, chunk_length, index_offsets, c.u64()))
                elif opcode == OP_STATISTICS:
                    summary.statistics = parse_statistics(c)
                elif opcode == OP_METADATA_INDEX:
                    summary.metadata_offsets.append((c.u64(), c.u64()))
                pos = stop
        except Corrupt as exc:
            return None, f"the summary section is unreadable ({exc})"
        stats = summary.statistics
        if stats is None:  # optional in the spec: without counts the index cannot be checked
            self.layout = "has no statistics record"
            return None, ""
        if stats.chunk_count == 0 and not summary.chunks and stats.message_count:
            self.layout = "is unchunked"  # messages at the top level
            return None, ""
        if stats.chunk_count != len(summary.chunks):
            return None, (
                f"the summary indexes {len(summary.chunks)} of {stats.chunk_count} chunks"
            )
        if stats.metadata_count != len(summary.metadata_offsets):
            return None, (
                f"the summary indexes {len(summary.metadata_offsets)} of "
                f"{stats.metadata_count} metadata records"
            )
        for ref in summary.chunks:
            if ref.offset < len(MAGIC) or ref.offset + ref.length > summary_start:
                return None, f"a chunk index points outside the data section ({ref.offset})"
        return summary, ""

    # --- messages ---

    def messages(
        self, select: Callable[[ChannelRecord], int] = _select_all
    ) -> Iterator[MessageView | MessageBatch]:
        """Messages in file order, as `select` (SKIP, EACH or BULK) asks per channel.

        Every message is counted. BULK channels come as MessageBatch where the chunk has message
        indexes, else as MessageView like EACH.

        Raises IndexIncomplete when the summary does not account for every message.
        """
        self._select = select
        self._selected = {}
        self._read_header()
        if self._summary is None:
            yield from self._scan()
            return
        summary = self._summary
        self.schemas.update(summary.schemas)
        self.channels.update(summary.channels)
        self.statistics = summary.statistics
        for offset, length in summary.metadata_offsets:
            self.metadata.append(self._metadata_at(offset, length))
        for ref in summary.chunks:
            head = self.pread(ref.offset, 9)
            opcode, length = _RECORD_HEAD.unpack(head)
            if opcode != OP_CHUNK or 9 + length != ref.length:
                raise RecordingError(
                    f"corrupt chunk index: no chunk record of {ref.length} bytes at offset "
                    f"{ref.offset}",
                    self.path,
                )
            body = self.pread(ref.offset + 9, length)
            records, base = self._decode_chunk(body, ref.offset, partial=False)
            self._chunk_times(body)
            located = self._message_index(ref, len(records))
            if located is None:
                yield from self._walk_chunk(records, ref.offset, base, partial=False)
            else:
                yield from self._indexed_chunk(records, ref.offset, base, located)
        assert summary.statistics is not None
        count = sum(self.counts.values())
        if count != summary.statistics.message_count:
            raise IndexIncomplete(
                f"the summary counts {summary.statistics.message_count} messages, its chunks "
                f"hold {count}"
            )

    def linear(self) -> None:
        """Ignore the summary: the next `messages()` reads record after record."""
        if self._summary is not None:
            self._summary = None
            self.indexed = False
        self.schemas.clear()
        self.channels.clear()
        self.metadata.clear()
        self.statistics = None
        self.counts.clear()
        self.start_ns = self.end_ns = None

    def _read_header(self) -> None:
        if self.size < len(MAGIC) + 9:
            raise RecordingError("truncated: the file ends inside its header record", self.path)
        opcode, length = _RECORD_HEAD.unpack(self.pread(len(MAGIC), 9))
        if opcode != OP_HEADER:
            raise RecordingError(
                f"corrupt: the first record has opcode {opcode:#04x}, expected a header", self.path
            )
        if len(MAGIC) + 9 + length > self.size:
            raise RecordingError("truncated: the file ends inside its header record", self.path)
        try:
            c = _Cursor(self.pread(len(MAGIC) + 9, length))
            c.string()  # profile
            self.library = c.string()
        except Corrupt as exc:
            raise RecordingError(f"corrupt header record: {exc}", self.path) from exc

    def _metadata_at(self, offset: int, length: int) -> tuple[str, dict[str, str]]:
        if offset + length > self.size or length < 9:
            raise RecordingError(f"corrupt metadata index (offset {offset})", self.path)
        data = self.pread(offset, length)
        opcode, body_length = _RECORD_HEAD.unpack_from(data)
        if opcode != OP_METADATA or 9 + body_length > length:
            raise RecordingError(f"corrupt metadata index: no metadata at {offset}", self.path)
        try:
            return parse_metadata(_Cursor(data, 9, 9 + body_length))
        except Corrupt as exc:
            raise RecordingError(
                f"corrupt metadata record at offset {offset}: {exc}", self.path
            ) from exc

    def _scan(self) -> Iterator[MessageView]:
        """Record after record from the start; stops cleanly where the file is cut off."""
        pos = len(MAGIC)
        while True:
            if pos == self.size:
                self.notes.append("the file ends without a footer (an unfinished recording?)")
                return
            if pos + 9 > self.size:
                self.notes.append(f"the file is truncated inside a record header at offset {pos}")
                return
            opcode, length = _RECORD_HEAD.unpack(self.pread(pos, 9))
            stop = pos + 9 + length
            truncated = stop > self.size
            if truncated and opcode != OP_CHUNK:
                self.notes.append(f"the file is truncated inside a record at offset {pos}")
                return
            if opcode == OP_CHUNK:
                body = self.pread(pos + 9, min(length, self.size - pos - 9))
                records, base = self._decode_chunk(body, pos, partial=truncated)
                before = sum(self.counts.values())
                if not truncated:
                    self._chunk_times(body)
                yield from self._walk_chunk(records, pos, base, partial=truncated)
                if truncated:
                    kept = sum(self.counts.values()) - before
                    self.notes.append(
                        f"the file is truncated inside the chunk at offset {pos}; "
                        f"kept its {kept} complete messages"
                    )
                    return
            elif opcode == OP_FOOTER:
                return
            elif opcode in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_METADATA, OP_STATISTICS):
                body = self.pread(pos + 9, length)
                try:
                    view = self._top_level(opcode, body, pos)
                except Corrupt as exc:
                    raise RecordingError(
                        f"corrupt record at offset {pos}: {exc}", self.path
                    ) from exc
                if view is not None and self._wanted(view.channel_id):
                    if view.log_time > MAX_LOG_TIME:
                        raise self._bad_time(view.log_time, pos)
                    yield view
            pos = stop

    def _top_level(self, opcode: int, body: bytes, pos: int) -> MessageView | None:
        c = _Cursor(body)
        if opcode == OP_SCHEMA:
            schema = parse_schema(c)
            self.schemas[schema.id] = schema
        elif opcode == OP_CHANNEL:
            channel = parse_channel(c)
            self._check_schema(channel)
            self.channels[channel.id] = channel
        elif opcode == OP_METADATA:
            self.metadata.append(parse_metadata(c))
        elif opcode == OP_STATISTICS:
            self.statistics = parse_statistics(c)
        elif opcode == OP_MESSAGE:
            if len(body) < MESSAGE_HEADER_SIZE:
                raise Corrupt("a message record is shorter than its header")
            channel_id, _, log_time, _ = _MESSAGE_HEAD.unpack_from(body)
            if channel_id not in self.channels:
                raise Corrupt(f"a message refers to channel {channel_id}, never declared")
            self.counts[channel_id] = self.counts.get(channel_id, 0) + 1
            self._times(log_time, log_time)
            return MessageView(
                channel_id, log_time, body, MESSAGE_HEADER_SIZE, len(body),
                pos + 9 + MESSAGE_HEADER_SIZE, -1, -1,
            )  # fmt: skip
        return None

    def _wanted(self, channel_id: int) -> int:
        wanted = self._selected.get(channel_id)
        if wanted is None:
            wanted = self._selected[channel_id] = int(self._select(self.channels[channel_id]))
        return wanted

    def _times(self, start: int, end: int) -> None:
        if self.start_ns is None or start < self.start_ns:
            self.start_ns = start
        if self.end_ns is None or end > self.end_ns:
            self.end_ns = end

    def _chunk_times(self, body: bytes) -> None:
        start, end = struct.unpack_from("<QQ", body)
        if end >= start:  # an empty chunk has zeros
            self._times(start, end)

    def _check_schema(self, channel: ChannelRecord) -> None:
        if channel.schema_id != 0 and channel.schema_id not in self.schemas:
            raise Corrupt(
                f"channel {channel.topic!r} refers to schema {channel.schema_id}, never declared"
            )

    # --- chunks ---

    def _decode_chunk(self, body: bytes, offset: int, partial: bool) -> tuple[bytes, int]:
        """(records, absolute offset of records[0] or -1 when they were decompressed)."""
        try:
            c = _Cursor(body)
            c.u64(), c.u64()  # message start / end time
            uncompressed_size = c.u64()
            crc = c.u32()
            compression = c.string()
            records_length = c.u64()
        except Corrupt as exc:
            if partial:
                return b"", -1
            raise RecordingError(f"corrupt chunk at offset {offset}: {exc}", self.path) from exc
        start = c.pos
        available = len(body) - start
        if records_length > available and not partial:
            raise RecordingError(
                f"corrupt chunk at offset {offset}: its records run past the chunk's end", self.path
            )
        records = body[start : start + min(records_length, available)]
        self.compressions.add(compression or "none")
        if compression == "":
            if not partial and len(records) != uncompressed_size:
                raise RecordingError(
                    f"corrupt chunk at offset {offset}: {len(records)} bytes of records, the "
                    f"chunk says {uncompressed_size}",
                    self.path,
                )
            data, base = records, offset + 9 + start
        else:
            if uncompressed_size > MAX_CHUNK_UNCOMPRESSED:
                raise RecordingError(
                    f"corrupt chunk at offset {offset}: it claims {uncompressed_size} bytes",
                    self.path,
                )
            data = self._decompress(compression, records, uncompressed_size, offset, partial)
            base = -1
        if not partial and crc and zlib.crc32(data) != crc:
            raise RecordingError(f"corrupt chunk at offset {offset}: CRC mismatch", self.path)
        return data, base

    def _decompress(
        self, compression: str, data: bytes, size: int, offset: int, partial: bool
    ) -> bytes:
        try:
            if compression == "lz4":
                import lz4.frame

                if partial:
                    return lz4.frame.LZ4FrameDecompressor().decompress(data)
                out = lz4.frame.decompress(data)
            elif compression == "zstd":
                try:
                    import zstandard
                except ImportError:
                    raise RecordingError(
                        f"the chunk at offset {offset} is zstd-compressed; "
                        "install the 'zstandard' package to read it",
                        self.path,
                    ) from None
                if partial:
                    return zstandard.ZstdDecompressor().decompressobj().decompress(data)
                out = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
            else:
                raise RecordingError(
                    f"the chunk at offset {offset} uses unsupported compression {compression!r}",
                    self.path,
                )
        except RecordingError:
            raise
        except Exception as exc:  # the codecs raise RuntimeError, ZstdError, ...
            if partial:
                return b""
            raise RecordingError(
                f"corrupt chunk at offset {offset}: its {compression} data does not decompress",
                self.path,
            ) from exc
        if len(out) != size:
            raise RecordingError(
                f"corrupt chunk at offset {offset}: it inflates to {len(out)} bytes, not {size}",
                self.path,
            )
        return out

    def _message_index(self, ref: ChunkRef, records_size: int) -> dict[int, np.ndarray] | None:
        """Per channel, the (log_time, offset) pairs of a chunk's messages; None when unusable.

        With message indexes, messages of channels nobody reads are counted without being
        visited. Anything odd (a channel or schema only declared inside the chunk, offsets out of
        range) falls back to walking the chunk record by record.
        """
        offsets = ref.message_index_offsets
        channels, schemas = self.channels, self.schemas
        if not offsets or any(
            cid not in channels
            or (channels[cid].schema_id and channels[cid].schema_id not in schemas)
            for cid in offsets
        ):
            return None  # declarations still to be found in the chunk: walk it
        start = min(offsets.values())
        stop = start + ref.message_index_length
        if stop > self.size or max(offsets.values()) >= stop:
            return None
        blob = self.pread(start, stop - start)
        out: dict[int, np.ndarray] = {}
        for cid, offset in offsets.items():
            pos = offset - start
            if pos + 15 > len(blob):
                return None
            opcode, length = _RECORD_HEAD.unpack_from(blob, pos)
            channel_id, size = struct.unpack_from("<HI", blob, pos + 9)
            if opcode != OP_MESSAGE_INDEX or channel_id != cid or size % 16 or 6 + size > length:
                return None
            if pos + 15 + size > len(blob):
                return None
            pairs = np.frombuffer(blob, dtype="<u8", count=size // 8, offset=pos + 15).reshape(
                -1, 2
            )
            if len(pairs) and int(pairs[:, 1].max()) + 9 + MESSAGE_HEADER_SIZE > records_size:
                return None
            out[cid] = pairs
        return out

    def _indexed_chunk(
        self, records: bytes, chunk_offset: int, base: int, located: dict[int, np.ndarray]
    ) -> Iterator[MessageView | MessageBatch]:
        counts = self.counts
        each, owners = [], []
        u8 = np.frombuffer(records, dtype=np.uint8)
        for cid, pairs in located.items():
            counts[cid] = counts.get(cid, 0) + len(pairs)
            mode = self._wanted(cid)
            if mode == EACH:
                each.append(pairs[:, 1].astype(np.int64))
                owners.append(np.full(len(pairs), cid, dtype=np.int64))
            elif mode == BULK and len(pairs):
                yield self._batch(u8, records, cid, pairs, chunk_offset, base)
        if not each:
            return
        positions, channel_ids = np.concatenate(each), np.concatenate(owners)
        order = np.argsort(positions, kind="stable")  # file order
        unpack_head = _RECORD_HEAD.unpack_from
        unpack_message = _MESSAGE_HEAD.unpack_from
        n = len(records)
        for pos, owner in zip(positions[order].tolist(), channel_ids[order].tolist(), strict=True):
            opcode, length = unpack_head(records, pos)
            stop = pos + 9 + length
            if opcode != OP_MESSAGE or length < MESSAGE_HEADER_SIZE or stop > n:
                raise self._bad_message_index(chunk_offset)
            channel_id, _, log_time, _ = unpack_message(records, pos + 9)
            if channel_id != owner:
                raise self._bad_message_index(chunk_offset)
            if log_time > MAX_LOG_TIME:
                raise self._bad_time(log_time, chunk_offset)
            start = pos + 9 + MESSAGE_HEADER_SIZE
            yield MessageView(
                channel_id, log_time, records, start, stop,
                base + start if base >= 0 else -1, chunk_offset, start,
            )  # fmt: skip

    def _batch(
        self,
        u8: np.ndarray,
        records: bytes,
        channel_id: int,
        pairs: np.ndarray,
        chunk_offset: int,
        base: int,
    ) -> MessageBatch:
        """Locate a channel's messages in a chunk with numpy, checking each record header."""
        pos = np.sort(pairs[:, 1].astype(np.int64))
        n = len(records)
        if int(pos[-1]) + 9 + MESSAGE_HEADER_SIZE > n:
            raise self._bad_message_index(chunk_offset)
        length = _gather(u8, pos + 1, 8, "<u8").astype(np.int64)
        stop = pos + 9 + length
        ok = (
            (u8[pos] == OP_MESSAGE)
            & (length >= MESSAGE_HEADER_SIZE)
            & (stop <= n)
            & (_gather(u8, pos + 9, 2, "<u2") == channel_id)
        )
        if not ok.all():
            raise self._bad_message_index(chunk_offset)
        raw_times = _gather(u8, pos + 15, 8, "<u8")
        if int(raw_times.max()) > MAX_LOG_TIME:
            raise self._bad_time(int(raw_times.max()), chunk_offset)
        log_times = raw_times.astype(np.int64)
        start = pos + 9 + MESSAGE_HEADER_SIZE
        file_offsets = base + start if base >= 0 else np.full(len(pos), -1, dtype=np.int64)
        return MessageBatch(channel_id, log_times, records, start, stop, file_offsets, chunk_offset)

    def _bad_time(self, log_time: int, offset: int) -> RecordingError:
        return RecordingError(
            f"corrupt message near offset {offset}: log time {log_time} ns does not fit int64",
            self.path,
        )

    def _bad_message_index(self, chunk_offset: int) -> RecordingError:
        return RecordingError(
            f"corrupt message index of the chunk at offset {chunk_offset}: it points at no "
            "message record",
            self.path,
        )

    def _walk_chunk(
        self, records: bytes, chunk_offset: int, base: int, partial: bool
    ) -> Iterator[MessageView]:
        pos, n = 0, len(records)
        channels = self.channels
        counts = self.counts
        selected = self._selected
        unpack_head = _RECORD_HEAD.unpack_from
        unpack_message = _MESSAGE_HEAD.unpack_from
        while pos < n:
            if pos + 9 > n:
                if partial:
                    return
                raise RecordingError(
                    f"corrupt chunk at offset {chunk_offset}: a record header is cut off", self.path
                )
            opcode, length = unpack_head(records, pos)
            stop = pos + 9 + length
            if stop > n:
                if partial:
                    return
                raise RecordingError(
                    f"corrupt chunk at offset {chunk_offset}: a record runs past its end", self.path
                )
            if opcode == OP_MESSAGE:
                if length < MESSAGE_HEADER_SIZE:
                    raise RecordingError(
                        f"corrupt chunk at offset {chunk_offset}: a message is too short", self.path
                    )
                channel_id, _, log_time, _ = unpack_message(records, pos + 9)
                wanted = selected.get(channel_id)
                if wanted is None:
                    if channel_id not in channels:
                        raise RecordingError(
                            f"corrupt chunk at offset {chunk_offset}: a message refers to "
                            f"channel {channel_id}, never declared",
                            self.path,
                        )
                    wanted = self._wanted(channel_id)
                    counts.setdefault(channel_id, 0)
                counts[channel_id] += 1
                if partial:  # a cut-off chunk's header times are not there
                    self._times(log_time, log_time)
                if wanted:
                    if log_time > MAX_LOG_TIME:
                        raise self._bad_time(log_time, chunk_offset)
                    start = pos + 9 + MESSAGE_HEADER_SIZE
                    yield MessageView(
                        channel_id, log_time, records, start, stop,
                        base + start if base >= 0 else -1, chunk_offset, start,
                    )  # fmt: skip
            elif opcode in (OP_SCHEMA, OP_CHANNEL):
                try:
                    c = _Cursor(records, pos + 9, stop)
                    if opcode == OP_SCHEMA:
                        schema = parse_schema(c)
                        self.schemas[schema.id] = schema
                    else:
                        channel = parse_channel(c)
                        self._check_schema(channel)
                        channels[channel.id] = channel
                except Corrupt as exc:
                    raise RecordingError(
                        f"corrupt chunk at offset {chunk_offset}: {exc}", self.path
                    ) from exc
            pos = stop
