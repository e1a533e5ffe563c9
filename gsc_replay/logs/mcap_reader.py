"""Read MCAP logs: the episode metadata, whole topics as numpy arrays, and a tolerant scan.

The fast path reads a topic without touching its messages one by one in
Python: the summary's chunk indexes and each chunk's message index give the
byte offset of every message of the topic, so after one zstd decompression
per chunk all payloads are gathered with numpy fancy indexing, and a
fixed-layout topic (JointState with the same names in every message) is
decoded in bulk by :mod:`gsc_replay.logs.cdr`.

A complete file whose messages the summary does not index (an MCAP written without chunking, or with chunks
but without message indexes) is read message by message instead: one pass over its records through the mcap
library's stream reader (:func:`unchunked_messages`), giving the same :class:`RawTopic` arrays, so every
reader below (and every caller) treats it as a chunked file, only more slowly.

A file without a valid summary (a truncated recording) is read by the
streaming path instead, which yields what is readable and says where it stopped.

Every size and offset a file declares is checked against the file's size and
against :data:`MAX_CHUNK_BYTES` before anything is allocated or decompressed,
decompression never produces more than the chunk declares, and the CRCs the
file carries (chunk records, the data section, the summary) are verified: a
damaged or hostile file is refused with a :class:`LogFormatError` (naming the
chunk and its time range where one is at fault), never with another exception
or an allocation the file's size does not justify.
"""

from __future__ import annotations

import functools
import io
import math
import os
import struct
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, cast

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)
from mcap.stream_reader import StreamReader

from gsc_replay.errors import LogFormatError, TopicError
from gsc_replay.logs import cdr
from gsc_replay.logs import topics as T

MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_CHUNK = 0x06
_OP_MESSAGE_INDEX = 0x07
_OP_MESSAGE = 0x05
_OP_DATA_END = 0x0F
_MSG_HEADER = 1 + 8 + 2 + 4 + 8 + 8  # opcode, length, channel, sequence, log_time, publish_time
_CHUNK_HEAD = 1 + 8 + 8 + 8 + 8 + 4 + 4  # opcode, length, start/end time, uncompressed size, crc, name length
_MSG_INDEX_HEAD = 1 + 8 + 2 + 4  # opcode, length, channel, records length
_FOOTER_RECORD = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, summary_crc
_DATA_END_RECORD = 1 + 8 + 4  # opcode, length, data_section_crc

MAX_CHUNK_BYTES = 256 * 2**20
"""The largest decompressed chunk the reader accepts (bytes). MCAP writers cut chunks of about a megabyte
(this toolkit's writer: one second of one topic, under 1 MB); a chunk declaring more is refused before it is
decompressed, so no small file can make the reader allocate much more than this."""
MAX_BATCH_BYTES = 2 * MAX_CHUNK_BYTES
"""Decompressed bytes :func:`iter_topic` holds at once at most (a batch is cut short before it would exceed
this, though it always holds at least one chunk)."""


@dataclass
class ChannelInfo:
    """A channel (topic) of a log."""

    id: int
    topic: str
    msgtype: str
    encoding: str
    metadata: dict[str, str]
    count: int = 0


@dataclass
class LogIndex:
    """What a log's summary says: channels, chunks, statistics and metadata."""

    path: Path
    channels: dict[int, ChannelInfo]
    chunk_indexes: list
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    profile: str = ""
    size_bytes: int = 0
    """The file's size when the index was read (every offset in the index lies within it)."""
    chunked: bool = True
    """Whether the chunk and message indexes list every message (the fast path reads by them); if not (an MCAP
    written without chunking), the messages are read record by record: :func:`unchunked_messages`."""
    message_count: int | None = None
    """The statistics' count of the file's messages (None: the summary has no statistics)."""
    _unchunked: dict[int, RawTopic] | None = field(default=None, repr=False, compare=False)
    """The messages of an unchunked file, per channel id, once read (:func:`unchunked_messages`)."""

    def channel_for(self, topic: str) -> ChannelInfo:
        for ch in self.channels.values():
            if ch.topic == topic:
                return ch
        have = ", ".join(sorted(c.topic for c in self.channels.values())) or "none"
        raise TopicError(f"{self.path.name} has no topic {topic}; topics: {have}")

    @property
    def topics(self) -> dict[str, ChannelInfo]:
        return {c.topic: c for c in self.channels.values()}


def check_magic(path: Path) -> None:
    """Raise a clear error if ``path`` is missing, empty or not an MCAP file."""
    if not path.exists():
        raise LogFormatError(f"{path}: no such file")
    if path.is_dir():
        raise LogFormatError(f"{path} is a directory, not an MCAP file")
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        raise LogFormatError(f"{path} is not an MCAP file (bad magic bytes)")


def read_index(path: str | os.PathLike) -> LogIndex:
    """Read a complete log's summary.

    The summary section is read in one piece (its bounds checked against the file) and its CRC verified,
    as is the data section's where the file carries one; every chunk index is checked to point inside
    the file at a chunk of at most :data:`MAX_CHUNK_BYTES`.

    Raises:
        LogFormatError: not an MCAP file, or no readable summary (truncated or
            corrupt: use :func:`scan_log` for what is readable), or a CRC that does not match.
    """
    path = Path(path)
    check_magic(path)
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        summary_start, summary = _read_summary_bytes(path, f, size)
        try:
            profile = _read_profile(f, size)
            records = list(StreamReader(io.BytesIO(summary), skip_magic=True, record_size_limit=len(summary)).records)
        except Exception as exc:  # noqa: BLE001 - the mcap library raises many types for damaged records
            raise LogFormatError(
                f"{path} has no readable summary (truncated or corrupt MCAP: {_one_line(exc)})"
            ) from None
        _check_data_crc(path, f, summary_start)
        schemas = {r.id: r for r in records if isinstance(r, Schema)}
        stats = [r for r in records if isinstance(r, Statistics)]
        chunk_indexes = [r for r in records if isinstance(r, ChunkIndex)]
        metadata = dict(_read_metadata(f, size, [r for r in records if isinstance(r, MetadataIndex)]))
    _check_chunk_indexes(path, chunk_indexes, size)
    total = int(stats[-1].message_count) if stats else None
    counts = stats[-1].channel_message_counts if stats else {}
    channels = {
        ch.id: ChannelInfo(
            ch.id,
            ch.topic,
            schemas[ch.schema_id].name if ch.schema_id in schemas else "",
            ch.message_encoding,
            dict(ch.metadata),
            int(counts.get(ch.id, 0)),
        )
        for ch in records if isinstance(ch, Channel)
    }
    chunks = sorted(chunk_indexes, key=lambda c: (c.message_start_time, c.chunk_start_offset))
    return LogIndex(path, channels, chunks, metadata, profile, size, chunked=_indexes_every_message(chunks, total),
                    message_count=total)


def _indexes_every_message(chunk_indexes: list, total: int | None) -> bool:
    """Whether the message indexes list as many messages as the statistics count (without statistics: whether
    there are chunks at all). A message index record is 15 bytes and 16 per message, so a chunk index's
    ``message_index_length`` gives its chunk's indexed messages exactly; a file written without chunking has
    none, one written without message indexes lists none."""
    if not chunk_indexes:
        return total == 0
    if total is None:
        return True
    indexed = sum((int(ci.message_index_length) - 15 * len(ci.message_index_offsets)) // 16 for ci in chunk_indexes)
    return indexed >= total


def _read_summary_bytes(path: Path, f: io.BufferedReader, size: int) -> tuple[int, bytes]:
    """The summary's start and the summary section with the footer and the closing magic after it.

    Raises:
        LogFormatError: no footer at the end (a truncated file), no summary section, a summary outside the
            file, or a summary whose CRC is not the footer's (zero means none, as the MCAP spec says).
    """
    footer_at = size - len(MCAP_MAGIC) - _FOOTER_RECORD
    footer = b""
    if footer_at >= len(MCAP_MAGIC):
        f.seek(footer_at)
        footer = f.read(_FOOTER_RECORD + len(MCAP_MAGIC))
    if len(footer) != _FOOTER_RECORD + len(MCAP_MAGIC) or footer[-len(MCAP_MAGIC):] != MCAP_MAGIC:
        raise LogFormatError(f"{path} has no readable summary (truncated or corrupt MCAP: no footer at the end)")
    opcode, length, summary_start, _offsets_start, summary_crc = struct.unpack_from("<BQQQI", footer)
    if opcode != 0x02 or length != 8 + 8 + 4:
        raise LogFormatError(f"{path} has no readable summary (truncated or corrupt MCAP: the footer is damaged)")
    if summary_start == 0:
        raise LogFormatError(f"{path} has no summary section (truncated or written without one)")
    if not len(MCAP_MAGIC) <= summary_start <= footer_at:
        raise LogFormatError(f"{path} has no readable summary (truncated or corrupt MCAP: the footer puts it at "
                             f"byte {summary_start}, outside the file's {size} bytes)")
    f.seek(summary_start)
    summary = f.read(footer_at - summary_start)
    if summary_crc:
        crc = zlib.crc32(footer[: 1 + 8 + 8 + 8], zlib.crc32(summary))
        if crc != summary_crc:
            raise LogFormatError(
                f"{path.name}: the summary section (bytes {summary_start}-{footer_at}: chunk indexes, channels, "
                f"statistics) is corrupt: its CRC32 is {crc:#010x} but the footer says {summary_crc:#010x}"
            )
    return summary_start, summary + footer


def _read_profile(f: io.BufferedReader, size: int) -> str:
    """The header record's profile (the first record after the magic)."""
    f.seek(len(MCAP_MAGIC))
    stream = StreamReader(cast("IO[bytes]", _ClampedFile(f, size)), skip_magic=True, record_size_limit=size)
    header = next(iter(stream.records))
    if not isinstance(header, Header):
        raise LogFormatError(f"the first record is a {type(header).__name__}, not a header")
    return header.profile


def _check_data_crc(path: Path, f: io.BufferedReader, summary_start: int) -> None:
    """Verify the data-end record's data section CRC, where the file has one (zero means none).

    The data-end record is the last of the data section, right before the summary. The CRC covers the
    bytes the chunk CRCs do not (the message indexes between chunks), so it costs one pass over the file:
    it is checked only for files that carry it.
    """
    data_end_at = summary_start - _DATA_END_RECORD
    if data_end_at < len(MCAP_MAGIC):
        return
    f.seek(data_end_at)
    opcode, length, data_crc = struct.unpack("<BQI", f.read(_DATA_END_RECORD))
    if opcode != _OP_DATA_END or length != 4 or not data_crc:
        return
    f.seek(0)
    crc, left = 0, data_end_at
    while left > 0:
        block = f.read(min(1 << 20, left))
        crc = zlib.crc32(block, crc)
        left -= len(block)
    if crc != data_crc:
        raise LogFormatError(
            f"{path.name}: the data section (bytes 0-{data_end_at}: chunks and message indexes) is corrupt: "
            f"its CRC32 is {crc:#010x} but the data-end record says {data_crc:#010x}"
        )


class _ClampedFile:
    """A binary file whose ``read(n)`` never asks for more than what is left of it.

    A buffered file's ``read(n)`` allocates ``n`` bytes before it reads, so a length field of 2**40 in a
    2 MB file would be a MemoryError (or gigabytes of address space); the mcap library reads such fields
    as they come, so every stream it is given is one of these.
    """

    def __init__(self, f: io.BufferedReader, size: int) -> None:
        self._f = f
        self._size = size
        self._pos = f.tell()  # kept here: the mcap library makes many small reads, and tell() is a call each

    def read(self, n: int | None = -1) -> bytes:
        left = self._size - self._pos
        data = self._f.read(n if n is not None and 0 <= n <= left else max(left, 0))
        self._pos += len(data)
        return data

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        self._pos = self._f.seek(offset, whence)
        return self._pos

    def tell(self) -> int:
        return self._pos

    def seekable(self) -> bool:
        return True


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _check_chunk_indexes(path: Path, chunk_indexes: list, size: int) -> None:
    """Every chunk and message index a chunk index points at lies inside the file, and no chunk is too big."""
    for k, ci in enumerate(chunk_indexes):
        where = f"{path.name}: chunk index {k + 1} of {len(chunk_indexes)}"
        start, length = int(ci.chunk_start_offset), int(ci.chunk_length)
        if start < len(MCAP_MAGIC) or length < _CHUNK_HEAD + 8 or start + length > size:
            raise LogFormatError(f"{where} puts its chunk at bytes {start}-{start + length}, outside the file's "
                                 f"{size} bytes; the index is corrupt")
        if ci.uncompressed_size > MAX_CHUNK_BYTES:
            raise LogFormatError(f"{where} declares a chunk of {ci.uncompressed_size} bytes uncompressed, more than "
                                 f"the reader's limit of {MAX_CHUNK_BYTES} bytes")
        for cid, off in ci.message_index_offsets.items():
            if not len(MCAP_MAGIC) <= off <= size - _MSG_INDEX_HEAD:
                raise LogFormatError(f"{where} puts the message index of channel {cid} at byte {off}, outside "
                                     f"the file's {size} bytes; the index is corrupt")


def _read_metadata(f: io.BufferedReader, size: int, indexes: list):
    """``(name, metadata)`` of every metadata record the summary indexes; a damaged one is skipped (the
    episode metadata is optional: a log without it is read as a foreign robot's)."""
    for mi in indexes:
        if not (len(MCAP_MAGIC) <= mi.offset and 9 <= mi.length <= size - mi.offset):
            continue
        f.seek(mi.offset)
        data = f.read(mi.length)
        try:
            rec = next(iter(StreamReader(io.BytesIO(data), skip_magic=True, record_size_limit=len(data)).records))
        except Exception:  # noqa: BLE001 - metadata is optional
            continue
        if isinstance(rec, Metadata):
            yield rec.name, dict(rec.metadata)


def episode_metadata(index: LogIndex | dict) -> dict[str, str]:
    """The episode description a recorder wrote, checked for a format version this reader knows.

    Returns an empty dict for a log gsc-replay did not write (a robot's bag).

    Raises:
        LogFormatError: the episode format version is not this reader's, or a field a replay reads as numbers
            (:data:`METADATA_POSITIONS`, :data:`METADATA_THRESHOLDS`) does not hold them.
    """
    records = index if isinstance(index, dict) else index.metadata
    meta = records.get(T.METADATA_NAME)
    if meta is None:
        return {}
    version = meta.get("format_version", "?")
    name = "this log" if isinstance(index, dict) else index.path.name
    if version != str(T.FORMAT_VERSION):
        raise LogFormatError(
            f"{name} uses episode format version {version}; this gsc-replay reads "
            f"version {T.FORMAT_VERSION} (use the gsc-replay release that wrote it)"
        )
    for key in METADATA_POSITIONS:
        if key in meta:
            _check_position(meta[key], key, name)
    for key in METADATA_THRESHOLDS:
        if key in meta:
            _check_threshold(meta[key], key, name)
    return meta


METADATA_POSITIONS = ("object_start_m", "cube_goal_m")
"""Episode metadata fields holding a position ``x,y,z`` in metres (the twin places the object at the first)."""
METADATA_THRESHOLDS = ("force_rho1_n", "force_rho2_n_per_slot")
"""Episode metadata fields holding FS's force thresholds (positive numbers), which a replay uses where its
config leaves them open."""
MAX_METADATA_POSITION_M = 10.0
"""A position in the metadata farther than this from the robot's base is not a tabletop object's."""


def _number(text: str) -> float | None:
    try:
        v = float(text)
    except ValueError:
        return None
    return v if math.isfinite(v) else None


def _check_position(text: str, key: str, name: str) -> None:
    values = [_number(v) for v in text.split(",")]
    if len(values) != 3 or any(v is None or abs(v) > MAX_METADATA_POSITION_M for v in values):
        raise LogFormatError(f"{name}: episode metadata field {key} is {text[:80]!r}; expected a position x,y,z "
                             f"of three numbers in metres, each within {MAX_METADATA_POSITION_M:g} m of the "
                             "robot's base")


def _check_threshold(text: str, key: str, name: str) -> None:
    v = _number(text)
    if v is None or not v > 0:
        raise LogFormatError(f"{name}: episode metadata field {key} is {text[:80]!r}; expected a positive number")


@dataclass
class _ChunkHead:
    """The header fields of one Chunk record and a view of its (compressed) records."""

    start_ns: int
    end_ns: int
    uncompressed_size: int
    uncompressed_crc: int
    compression: str
    data: memoryview


def _parse_chunk(raw: bytes) -> _ChunkHead:
    """The fields of one Chunk record (its bytes from the opcode on), every length checked against ``raw``.

    Raises:
        LogFormatError: ``raw`` is not a whole chunk record, or it declares more than
            :data:`MAX_CHUNK_BYTES` uncompressed or a compression gsc-replay does not read.
    """
    if len(raw) < _CHUNK_HEAD + 8 or raw[0] != _OP_CHUNK:
        raise LogFormatError("the chunk index points at something that is not a chunk")
    length, start, end, usize, crc, clen = struct.unpack_from("<QQQQII", raw, 1)
    stop = 9 + length
    if stop > len(raw):
        raise LogFormatError(f"its record is {length} bytes long, longer than the {len(raw) - 9} the index gives it")
    pos = _CHUNK_HEAD
    if pos + clen + 8 > stop:
        raise LogFormatError(f"its compression name is {clen} bytes long, longer than the record")
    try:
        compression = raw[pos : pos + clen].decode("ascii")
    except UnicodeDecodeError:
        raise LogFormatError(f"its compression name {bytes(raw[pos : pos + clen])!r} is not ASCII") from None
    pos += clen
    (rlen,) = struct.unpack_from("<Q", raw, pos)
    pos += 8
    if pos + rlen > stop:
        raise LogFormatError(f"its records are {rlen} bytes long, longer than the record")
    if compression not in ("zstd", "lz4", ""):
        raise LogFormatError(f"unsupported chunk compression {compression!r}")
    if usize > MAX_CHUNK_BYTES:
        raise LogFormatError(f"it declares {usize} bytes uncompressed, more than the reader's limit of "
                             f"{MAX_CHUNK_BYTES} bytes")
    return _ChunkHead(start, end, usize, crc, compression, memoryview(raw)[pos : pos + rlen])


def _decompress(head: _ChunkHead) -> bytes:
    """The chunk's records, decompressed to exactly the declared size (never more) and CRC-checked.

    Raises:
        LogFormatError: the data do not decompress to the declared size, or their CRC32 is not the
            chunk's (where the chunk has one: zero means none, as the MCAP spec says).
    """
    n, data = head.uncompressed_size, head.data
    try:
        if head.compression == "zstd":
            declared = zstandard.frame_content_size(data)
            if declared not in (-1, n):
                raise LogFormatError(f"its zstd frame holds {declared} bytes but the chunk declares {n}")
            # with the size in the frame header zstd allocates exactly that; without it, at most n
            records = zstandard.ZstdDecompressor().decompress(data, max_output_size=n)
        elif head.compression == "lz4":
            d = lz4.frame.LZ4FrameDecompressor()
            records = d.decompress(data, max_length=n) if n else b""
            if n and not d.eof:
                raise LogFormatError(f"its lz4 frame holds more than the {n} bytes the chunk declares")
        else:
            records = bytes(data)
    except LogFormatError:
        raise
    except Exception as exc:  # noqa: BLE001 - zstandard and lz4 raise their own types for damaged frames
        raise LogFormatError(f"its {head.compression} data do not decompress ({_one_line(exc)})") from None
    if len(records) != n:
        raise LogFormatError(f"its records are {len(records)} bytes uncompressed but the chunk declares {n}")
    if head.uncompressed_crc:
        crc = zlib.crc32(records)
        if crc != head.uncompressed_crc:
            raise LogFormatError(f"the CRC32 of its records is {crc:#010x} but the chunk says "
                                 f"{head.uncompressed_crc:#010x}")
    return records


def _decompress_chunk(raw: bytes) -> bytes:
    """The records of one Chunk record (its bytes from the opcode on), decompressed and verified."""
    return _decompress(_parse_chunk(raw))


def verify_chunks(index: LogIndex) -> int:
    """Decompress every chunk of the log once and check its CRC (one chunk held at a time), whichever topics
    it holds: a command that reads some topics checks only their chunks, ``inspect`` checks them all.

    Returns:
        The number of chunks checked.

    Raises:
        LogFormatError: a chunk that is damaged or whose CRC does not match (naming it and its time range).
    """
    if not index.chunked:  # read record by record: every chunk the file has is decompressed and checked
        unchunked_messages(index)
        return len(index.chunk_indexes)
    with open(index.path, "rb") as f:
        for ci in index.chunk_indexes:
            try:
                f.seek(ci.chunk_start_offset)
                _decompress(_parse_chunk(f.read(ci.chunk_length)))  # within the file: read_index checked it
            except LogFormatError as exc:
                raise LogFormatError(f"{describe_chunk(index, ci)} is corrupt: {exc}") from None
    return len(index.chunk_indexes)


def describe_chunk(index: LogIndex, ci) -> str:
    """How an error names a chunk: its place, byte offset, topics and time range.

    The time range is in seconds from the log's first message and in absolute log time (ns).
    """
    k = next((i for i, c in enumerate(index.chunk_indexes) if c is ci), 0)
    t0 = min((int(c.message_start_time) for c in index.chunk_indexes), default=0)
    topics = ", ".join(sorted(index.channels[c].topic for c in ci.message_index_offsets if c in index.channels))
    a, b = int(ci.message_start_time), int(ci.message_end_time)
    return (f"{index.path.name}: chunk {k + 1} of {len(index.chunk_indexes)} at byte {ci.chunk_start_offset} "
            f"({topics or 'no known topic'}; log time {(a - t0) / 1e9:.3f} s to {(b - t0) / 1e9:.3f} s, "
            f"{a} to {b} ns)")


def _message_index(f, offset: int, channel_id: int | None = None) -> np.ndarray:
    """The ``(log_time, offset in the chunk's records)`` pairs of one MessageIndex record.

    Raises:
        LogFormatError: the offset does not point at a message index (of ``channel_id``, if given), or
            the record's length runs past the end of the file.
    """
    size = os.fstat(f.fileno()).st_size
    if not 0 <= offset <= size - _MSG_INDEX_HEAD:
        raise LogFormatError(f"a message index offset ({offset}) lies outside the file's {size} bytes")
    f.seek(offset)
    head = f.read(_MSG_INDEX_HEAD)
    if head[0] != _OP_MESSAGE_INDEX:
        raise LogFormatError(f"the message index offset {offset} points at something else")
    length, cid, nbytes = struct.unpack_from("<QHI", head, 1)
    if channel_id is not None and cid != channel_id:
        raise LogFormatError(f"the message index at byte {offset} is channel {cid}'s, not channel {channel_id}'s")
    if nbytes % 16 or nbytes > length - 6 or offset + _MSG_INDEX_HEAD + nbytes > size:
        raise LogFormatError(f"the message index at byte {offset} declares {nbytes} bytes of entries, which its "
                             f"record (and the file's {size} bytes) cannot hold")
    pairs = np.frombuffer(f.read(nbytes), dtype="<u8").reshape(-1, 2)
    if pairs.size and int(pairs[:, 0].max()) >= 2**63:  # an int64 nanosecond time (ROS) ends in 2262
        raise LogFormatError(f"the message index at byte {offset} holds a log time past 2**63 ns (year 2262)")
    return pairs  # (log_time, offset in the chunk's records)


@dataclass
class RawTopic:
    """All messages of one topic: log times and payloads.

    ``rows`` is set (``uint8 (N, L)``) when every payload has the same length
    ``L``; otherwise ``payloads`` holds one ``bytes`` per message.
    """

    topic: str
    msgtype: str
    log_time_ns: np.ndarray
    rows: np.ndarray | None
    payloads: list[bytes] | None

    def __len__(self) -> int:
        return int(self.log_time_ns.shape[0])

    def payload(self, i: int) -> bytes:
        if self.rows is not None:
            return bytes(self.rows[i])
        assert self.payloads is not None  # one of the two is always set
        return self.payloads[i]

    def all_payloads(self) -> list[bytes]:
        if self.payloads is not None:
            return self.payloads
        assert self.rows is not None  # one of the two is always set
        return [bytes(r) for r in self.rows]


def iter_topic(index: LogIndex, topic: str, batch: int = 8):
    """Yield the messages of ``topic`` a few chunks at a time (each a :class:`RawTopic`), in chunk order.

    Only ``batch`` chunks (and at most :data:`MAX_BATCH_BYTES` decompressed) are held at once, so a long log
    is read in bounded memory; zstd and crc32 release the GIL, so a batch is decompressed on all cores.
    A file whose indexes do not list every message (``index.chunked`` false) gives the topic in one part,
    from :func:`unchunked_messages`.

    Raises:
        LogFormatError: a chunk or message index is damaged or does not match its chunk (the error names
            the chunk and its time range).
    """
    ch = index.channel_for(topic)
    if not index.chunked:  # no index lists every message: read record by record (once per index)
        whole = unchunked_messages(index)[ch.id]
        if len(whole):
            yield whole
        return
    todo = [ci for ci in index.chunk_indexes if ch.id in ci.message_index_offsets]
    with open(index.path, "rb") as f:
        pool = _pool() if len(todo) > 1 else None
        k = 0
        while k < len(todo):
            wanted: list[tuple[object, np.ndarray, _ChunkHead]] = []
            held = 0
            while k < len(todo) and len(wanted) < batch:
                ci = todo[k]
                try:
                    pairs = _message_index(f, ci.message_index_offsets[ch.id], ch.id)
                    if not pairs.size:
                        k += 1
                        continue
                    f.seek(ci.chunk_start_offset)
                    raw = f.read(ci.chunk_length)  # within the file: read_index checked it
                    head = _parse_chunk(raw)
                except LogFormatError as exc:
                    raise LogFormatError(f"{describe_chunk(index, ci)} is corrupt: {exc}") from None
                if wanted and held + head.uncompressed_size > MAX_BATCH_BYTES:
                    break
                wanted.append((ci, pairs, head))
                held += head.uncompressed_size
                k += 1
            def decompress(item, index=index):
                try:
                    return _decompress(item[2])
                except LogFormatError as exc:
                    raise LogFormatError(f"{describe_chunk(index, item[0])} is corrupt: {exc}") from None

            chunks = list(pool.map(decompress, wanted)) if pool and len(wanted) > 1 else [
                decompress(w) for w in wanted]
            for (ci, pairs, _), records in zip(wanted, chunks, strict=True):
                try:
                    part = _chunk_messages(topic, ch.msgtype, ch.id, pairs, records)
                except LogFormatError as exc:
                    raise LogFormatError(f"{describe_chunk(index, ci)} is corrupt: {exc}") from None
                yield part


@functools.cache
def _pool() -> ThreadPoolExecutor:
    """One thread pool for chunk decompression, made on first use and kept (creating one costs more than
    decompressing a short log's chunks)."""
    return ThreadPoolExecutor(max_workers=max(1, min(8, os.cpu_count() or 1)), thread_name_prefix="gsc-zstd")


def _chunk_messages(topic: str, msgtype: str, channel_id: int, pairs: np.ndarray, records: bytes) -> RawTopic:
    """The messages a message index lists, cut from their (decompressed, CRC-checked) chunk.

    Each entry must point at a whole Message record of the channel with the entry's log time: the message
    index lies outside the chunk and its CRC, so this is what makes its offsets and times trustworthy.
    """
    offs = pairs[:, 1].astype(np.int64)
    t = pairs[:, 0].astype(np.int64)
    if offs.size and (int(offs.min()) < 0 or int(offs.max()) > len(records) - _MSG_HEADER):
        raise LogFormatError("its message index points past the end of its records")
    lens = _column(records, offs, 1, "<u8").astype(np.int64) - (_MSG_HEADER - 9)
    if not (np.all(_column(records, offs, 0, "<u1") == _OP_MESSAGE)
            and np.all(_column(records, offs, 9, "<u2") == channel_id)
            and np.array_equal(_column(records, offs, 15, "<u8").astype(np.int64), t)):
        raise LogFormatError(f"its message index (channel {channel_id}) does not match the messages in it")
    if lens.size and (int(lens.min()) < 0 or int((offs + _MSG_HEADER + lens).max()) > len(records)):
        raise LogFormatError("a message in it is longer than its records")
    order = slice(None) if np.all(np.diff(t) >= 0) else np.argsort(t, kind="stable")
    if lens.size and np.all(lens == lens[0]):
        rows = _slices(records, offs + _MSG_HEADER, int(lens[0]))
        return RawTopic(topic, msgtype, t[order], rows[order], None)
    starts = (offs + _MSG_HEADER).tolist()
    payloads = [records[o : o + n] for o, n in zip(starts, lens.tolist(), strict=True)]
    if not isinstance(order, slice):
        payloads = [payloads[i] for i in order]
    return RawTopic(topic, msgtype, t[order], None, payloads)


def concat_raw(parts: list[RawTopic], topic: str, msgtype: str) -> RawTopic:
    """One RawTopic from per-chunk parts, in log-time order."""
    if not parts:
        return RawTopic(topic, msgtype, np.zeros(0, np.int64), np.zeros((0, 0), np.uint8), None)
    t = np.concatenate([p.log_time_ns for p in parts])
    order = np.argsort(t, kind="stable")
    widths = {p.rows.shape[1] for p in parts if p.rows is not None}
    if all(p.rows is not None for p in parts) and len(widths) == 1:
        return RawTopic(topic, msgtype, t[order], np.concatenate([p.rows for p in parts])[order], None)
    payloads = [x for p in parts for x in p.all_payloads()]
    return RawTopic(topic, msgtype, t[order], None, [payloads[i] for i in order])


def read_topic(index: LogIndex, topic: str) -> RawTopic:
    """Read every message of ``topic`` in log-time order, in bulk."""
    ch = index.channel_for(topic)
    return concat_raw(list(iter_topic(index, topic)), topic, ch.msgtype)


def _column(data: bytes, starts: np.ndarray, at: int, dtype: str) -> np.ndarray:
    """The ``dtype`` value at ``start + at`` for every start (all inside ``data``: the caller checked).

    Evenly spaced starts (a chunk of one fixed-layout topic) give a strided read-only view, others a gather.
    """
    n = len(starts)
    if n > 1:
        step = int(starts[1] - starts[0])
        if step > 0 and np.all(np.diff(starts) == step):
            return np.ndarray((n,), dtype=dtype, buffer=data, offset=int(starts[0]) + at, strides=(step,))
    size = np.dtype(dtype).itemsize
    buf = np.frombuffer(data, dtype=np.uint8)
    return buf[starts[:, None] + (at + np.arange(size))].view(dtype).ravel()


def _slices(data: bytes, starts: np.ndarray, width: int) -> np.ndarray:
    """``uint8 (N, width)`` array of ``data[s : s + width]`` for every start.

    Evenly spaced starts (a chunk of one fixed-layout topic) give a strided
    read-only view; others one C-level join.
    """
    if starts.size and (int(starts.max()) + width > len(data) or int(starts.min()) < 0):
        raise LogFormatError("message extends past the end of its chunk")
    if starts.size > 1:
        step = np.diff(starts)
        if step[0] >= width and np.all(step == step[0]):
            buf = np.frombuffer(data, dtype=np.uint8)
            # a read-only view into the decompressed chunk (which it keeps alive): no copy
            return np.lib.stride_tricks.as_strided(
                buf[int(starts[0]):], shape=(len(starts), width), strides=(int(step[0]), 1), writeable=False
            )
    mv = memoryview(data)
    blob = b"".join([mv[s : s + width] for s in starts.tolist()])
    return np.frombuffer(blob, dtype=np.uint8).reshape(len(starts), width)


@dataclass
class JointStates:
    """A JointState topic as arrays: ``position/velocity/effort (N, J)``; NaN where a field is empty."""

    names: tuple[str, ...]
    stamp_ns: np.ndarray
    log_time_ns: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray


def joint_state_layout(payload: bytes):
    """The bulk layout of a JointState message (None if a field's length differs from the names')."""
    first = cdr.decode_joint_state(payload)
    names = tuple(first["name"])
    nj = len(names)
    if not (len(first["position"]) == len(first["velocity"]) == len(first["effort"]) == nj):
        return None, names
    layout = cdr.encode_joint_state(first["stamp_ns"], first["frame_id"], names, first["position"],
                                    first["velocity"], first["effort"])
    return layout, names


def decode_joint_states(raw: RawTopic, layout=None) -> JointStates:
    """Decode a JointState topic, in bulk where every message has the same layout.

    Args:
        raw: the messages.
        layout: ``(Layout, names)`` from :func:`joint_state_layout` to reuse (else
            built from the first message).
    """
    if len(raw) == 0:
        raise TopicError(f"topic {raw.topic} has no messages")
    lay, names = layout if layout is not None else joint_state_layout(raw.payload(0))
    if lay is not None and raw.rows is not None and raw.rows.shape[1] == len(lay.template):
        try:
            d = cdr.bulk_decode(lay, raw.rows, ["sec", "nanosec", "position", "velocity", "effort"])
        except LogFormatError:
            d = None
        if d is not None:
            stamp = d["sec"].astype(np.int64).ravel() * 1_000_000_000 + d["nanosec"].astype(np.int64).ravel()
            return JointStates(names, stamp, raw.log_time_ns, d["position"], d["velocity"], d["effort"])
    if layout is not None:  # the cached layout does not fit this chunk: start afresh
        return decode_joint_states(raw)
    return _decode_joint_states_slow(raw)


def _decode_joint_states_slow(raw: RawTopic) -> JointStates:
    """Message-by-message decoding for topics whose names or lengths vary (real robots' bags).

    Joints are matched by name: the result's columns are the union of names
    in order of first appearance, NaN where a message lacks a joint or field.
    """
    msgs = [cdr.decode_joint_state(p) for p in raw.all_payloads()]
    names: dict[str, int] = {}
    for m in msgs:
        for n in m["name"]:
            names.setdefault(n, len(names))
    n, j = len(msgs), len(names)
    out = {k: np.full((n, j), np.nan) for k in ("position", "velocity", "effort")}
    stamps = np.empty(n, dtype=np.int64)
    for i, m in enumerate(msgs):
        stamps[i] = m["stamp_ns"]
        cols = [names[x] for x in m["name"]]
        for k, arr in out.items():
            vals = m[k]
            if len(vals) == len(cols):
                arr[i, cols] = vals
    return JointStates(tuple(names), stamps, raw.log_time_ns, out["position"], out["velocity"], out["effort"])


def read_joint_states(path: str | os.PathLike | LogIndex, topic: str = T.TOPIC_JOINT_STATES,
                      columns=None) -> JointStates:
    """Read a log's JointState topic into arrays, decoding a few chunks at a time.

    Args:
        path: the log, or its index.
        topic: the JointState topic.
        columns: optional ``names -> list of column indices`` choosing (and
            ordering) the joints to keep; only those are stored, straight into
            arrays sized from the summary's message count, so an hour-long log
            needs one copy of the kept numbers in memory.
    """
    index = path if isinstance(path, LogIndex) else read_index(path)
    ch = index.channel_for(topic)
    if ch.msgtype not in (T.JOINT_STATE, "sensor_msgs/JointState"):
        raise TopicError(f"topic {topic} is {ch.msgtype}, not {T.JOINT_STATE}")
    layout = None
    out: list[np.ndarray] = []  # position, velocity, effort (N, len(cols)); sized at the first chunk
    cols: list[int] = []
    filled = 0
    names: tuple[str, ...] | None = None
    stamps, times = [], []
    for raw in iter_topic(index, topic):
        if not len(raw):
            continue
        layout = layout or joint_state_layout(raw.payload(0))
        part = decode_joint_states(raw, layout)
        if names is None:
            names = part.names
            cols = list(columns(names)) if columns is not None else list(range(len(names)))
            # the statistics' count sizes the arrays, but no more messages than message indexes can list
            # (16 bytes of the file each): a count of 2**60 must not allocate
            listed = sum(int(ci.message_index_length) // 16 for ci in index.chunk_indexes
                         if ch.id in ci.message_index_offsets)
            bound = min(listed, index.size_bytes // 16) if listed else index.size_bytes // 16
            n_total = max(min(int(ch.count), bound), len(part.log_time_ns))
            out = [np.empty((n_total, len(cols))) for _ in range(3)]
        elif part.names != names:
            # joints differ between chunks (a robot's mixed topics): match every message by name
            js = decode_joint_states(read_topic(index, topic))
            return js if columns is None else _select(js, list(columns(js.names)))
        k = len(part.log_time_ns)
        if filled + k > out[0].shape[0]:  # the summary undercounted: grow
            out = [np.concatenate([o, np.empty((filled + k - o.shape[0], o.shape[1]))]) for o in out]
        for o, src in zip(out, (part.position, part.velocity, part.effort), strict=True):
            o[filled : filled + k] = src[:, cols]
        stamps.append(part.stamp_ns)
        times.append(part.log_time_ns)
        filled += k
    if names is None:
        raise TopicError(f"topic {topic} has no messages")
    out = [o[:filled] for o in out]
    t = np.concatenate(times)
    st = np.concatenate(stamps)
    if np.any(np.diff(t) < 0):  # chunks overlap in time: sort (rare)
        order = np.argsort(t, kind="stable")
        t, st, out = t[order], st[order], [o[order] for o in out]
    return JointStates(tuple(names[c] for c in cols), st, t, out[0], out[1], out[2])


def _select(js: JointStates, cols: list[int]) -> JointStates:
    return JointStates(tuple(js.names[c] for c in cols), js.stamp_ns, js.log_time_ns, js.position[:, cols],
                       js.velocity[:, cols], js.effort[:, cols])


# --- tolerant streaming scan ----------------------------------------------------


@dataclass
class ScanResult:
    """What a streaming pass over a possibly damaged file could read."""

    channels: dict[int, ChannelInfo]
    log_times: dict[int, list[int]]
    phase_payloads: list[tuple[int, bytes]]
    metadata: dict[str, dict[str, str]]
    complete: bool
    error: str | None


def scan_log(path: str | os.PathLike, keep_phase_topic: str = T.TOPIC_PHASE) -> ScanResult:
    """Stream through a file record by record, stopping cleanly at the first damage.

    Used for files whose summary cannot be read: it recovers every message in
    the intact chunks before the point of damage.
    """
    path = Path(path)
    check_magic(path)
    channels: dict[int, ChannelInfo] = {}
    schemas: dict[int, str] = {}
    times: dict[int, list[int]] = {}
    phases: list[tuple[int, bytes]] = []
    metadata: dict[str, dict[str, str]] = {}
    complete, error = False, None
    phase_id = None
    n_messages = 0
    with open(path, "rb") as raw_file:
        size = os.fstat(raw_file.fileno()).st_size
        try:
            for rec in _stream_records(raw_file, size):
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec.name
                elif isinstance(rec, Channel):
                    if rec.id not in channels:
                        channels[rec.id] = ChannelInfo(
                            rec.id, rec.topic, schemas.get(rec.schema_id, ""), rec.message_encoding,
                            dict(rec.metadata),
                        )
                        times[rec.id] = []
                        if rec.topic == keep_phase_topic:
                            phase_id = rec.id
                elif isinstance(rec, Message):
                    n_messages += 1
                    if n_messages > size:  # each message takes at least a byte of the file, even compressed
                        raise LogFormatError(f"the file holds more messages than its {size} bytes can (a bomb)")
                    times.setdefault(rec.channel_id, []).append(rec.log_time)
                    if rec.channel_id == phase_id:
                        phases.append((rec.log_time, rec.data))
                elif isinstance(rec, Metadata):
                    metadata[rec.name] = dict(rec.metadata)
                elif isinstance(rec, (DataEnd, Footer)):
                    complete = True
                    break
        except LogFormatError as exc:
            error = str(exc)
        except Exception as exc:  # noqa: BLE001 - any damage ends the scan
            error = _one_line(exc)
    for cid, ch in channels.items():
        ch.count = len(times.get(cid, []))
    return ScanResult(channels, times, phases, metadata, complete, error)


def _stream_records(raw_file: io.BufferedReader, size: int):
    """Every record of a file from its magic on, each chunk replaced by its records.

    Through the mcap library's stream reader, with record lengths capped by the file's size and chunks
    decompressed here, bounded and verified (the mcap library would decompress an lz4 chunk without bound);
    ``validate_crcs`` checks the data section's CRC at the data-end record where the file has one.
    """
    raw_file.seek(0)
    stream = StreamReader(cast("IO[bytes]", _ClampedFile(raw_file, size)), skip_magic=False, emit_chunks=True,
                          validate_crcs=True, record_size_limit=size)
    return _unchunked(stream.records)


def unchunked_messages(index: LogIndex) -> dict[int, RawTopic]:
    """Every message of a file whose indexes do not list them all (``index.chunked`` false: an MCAP written
    without chunking), per channel id, each channel's in log-time order (stably: file order among equal times,
    as the fast path keeps them).

    One pass over the file's records (:func:`_stream_records`), made once per index: an unchunked file is not
    compressed, so its messages take about its size in memory. Every record is read, so this also verifies
    the file as far as it can be (the data section's CRC where it has one, every chunk's).

    Raises:
        LogFormatError: a record that cannot be read (naming the message it follows), a log time past 2**63 ns,
            or another number of messages than the statistics count (damage the stream reader skipped over).
    """
    if index._unchunked is not None:
        return index._unchunked
    name = index.path.name
    times: dict[int, list[int]] = {cid: [] for cid in index.channels}
    payloads: dict[int, list[bytes]] = {cid: [] for cid in index.channels}
    n, last = 0, None
    with open(index.path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        try:
            for rec in _stream_records(f, size):
                if isinstance(rec, Message):
                    n += 1
                    if n > size:  # each message takes at least a byte of the file
                        raise LogFormatError(f"the file holds more messages than its {size} bytes can (a bomb)")
                    if not 0 <= rec.log_time < 2**63:  # an int64 nanosecond time (ROS) ends in 2262
                        raise LogFormatError(f"its log time {rec.log_time} ns is past 2**63 ns (year 2262)")
                    if rec.channel_id in times:  # a channel the summary lists (only those can be read by topic)
                        times[rec.channel_id].append(rec.log_time)
                        payloads[rec.channel_id].append(bytes(rec.data))
                    last = rec.log_time
                elif isinstance(rec, (DataEnd, Footer)):
                    break
        except Exception as exc:  # noqa: BLE001 - the mcap library raises many types for damaged records
            why = str(exc) if isinstance(exc, LogFormatError) else _one_line(exc)
            where = f"after message {n} (log time {last} ns" if last is not None else "before its first message ("
            raise LogFormatError(f"{name} is damaged {where}; read record by record, as its indexes do not list "
                                 f"every message): {why}") from None
    if index.message_count is not None and n != index.message_count:
        raise LogFormatError(f"{name} is damaged: it holds {n} messages but its statistics count "
                             f"{index.message_count} (read record by record, as its indexes do not list every "
                             "message)")
    out = {}
    for cid, ch in index.channels.items():
        t = np.array(times[cid], dtype=np.int64)
        order = np.argsort(t, kind="stable")
        ps = payloads[cid]
        if ps and all(len(p) == len(ps[0]) for p in ps):
            rows = np.frombuffer(b"".join(ps), dtype=np.uint8).reshape(len(ps), len(ps[0]))
            out[cid] = RawTopic(ch.topic, ch.msgtype, t[order], rows[order], None)
        else:
            out[cid] = RawTopic(ch.topic, ch.msgtype, t[order], None, [ps[i] for i in order.tolist()])
        times[cid], payloads[cid] = [], []  # let the lists go as the arrays are made
    index._unchunked = out
    return out


def _unchunked(records):
    """The records of a stream with each chunk replaced by its records, decompressed by :func:`_decompress`."""
    for rec in records:
        if not isinstance(rec, Chunk):
            yield rec
            continue
        if rec.compression not in ("zstd", "lz4", ""):
            raise LogFormatError(f"unsupported chunk compression {rec.compression!r}")
        if rec.uncompressed_size > MAX_CHUNK_BYTES:
            raise LogFormatError(f"a chunk declares {rec.uncompressed_size} bytes uncompressed, more than the "
                                 f"reader's limit of {MAX_CHUNK_BYTES} bytes")
        head = _ChunkHead(rec.message_start_time, rec.message_end_time, rec.uncompressed_size,
                          rec.uncompressed_crc, rec.compression, memoryview(rec.data))
        try:
            records_ = _decompress(head)
        except LogFormatError as exc:
            raise LogFormatError(f"the chunk of log time {rec.message_start_time} to {rec.message_end_time} ns "
                                 f"is corrupt: {exc}") from None
        yield from _records_of_chunk(records_, rec)


def _records_of_chunk(records: bytes, chunk: Chunk):
    """The schema, channel and message records in a chunk's (decompressed) records.

    Opcode 0 is no MCAP record: a run of zeros (a zeroed range, a bomb of zeros) is refused at its first
    record rather than walked nine bytes at a time.
    """
    pos, n = 0, len(records)
    while pos < n:
        if pos + 9 > n:
            raise LogFormatError(f"the chunk of log time {chunk.message_start_time} ns ends inside a record")
        op, length = struct.unpack_from("<BQ", records, pos)
        end = pos + 9 + length
        if op == 0 or end > n:
            raise LogFormatError(f"the chunk of log time {chunk.message_start_time} ns holds a damaged record at "
                                 f"byte {pos} of its records")
        if op in (0x03, 0x04, _OP_MESSAGE):
            body = ReadDataStream(io.BytesIO(records[pos + 9 : end]))
            yield Schema.read(body) if op == 0x03 else Channel.read(body) if op == 0x04 else Message.read(body, length)
        pos = end


def _header_layout(raw: RawTopic, encode):
    """Layout of a header-carrying fixed-size type from the topic's first message."""
    stamp, frame = cdr.CdrReader(raw.payload(0)).header()
    return encode(stamp, frame)


def read_vector_topic(index: LogIndex, topic: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """A WrenchStamped, PoseStamped, Bool or Float64 topic as arrays, decoded in bulk.

    Returns:
        ``(log_time_ns, fields)``; fields are ``force``/``torque`` (N, 3),
        ``position`` (N, 3)/``orientation`` (N, 4), or ``data`` (N, 1).
    """
    ch = index.channel_for(topic)
    raw = read_topic(index, topic)
    if len(raw) == 0:
        return raw.log_time_ns, {}
    base = ch.msgtype.replace("/msg/", "/")
    if base == "geometry_msgs/WrenchStamped":
        layout = _header_layout(raw, lambda s, f: cdr.encode_wrench_stamped(s, f, (0, 0, 0), (0, 0, 0)))
        keys = ["force", "torque"]
    elif base == "geometry_msgs/PoseStamped":
        layout = _header_layout(raw, lambda s, f: cdr.encode_pose_stamped(s, f, (0, 0, 0), (0, 0, 0, 1)))
        keys = ["position", "orientation"]
    elif base == "std_msgs/Bool":
        layout, keys = cdr.encode_bool(False), ["data"]
    elif base == "std_msgs/Float64":
        layout, keys = cdr.encode_float64(0.0), ["data"]
    else:
        raise TopicError(f"topic {topic} is {ch.msgtype}; expected a wrench, pose, Bool or Float64")
    if raw.rows is None:
        raise TopicError(f"messages of {topic} differ in size; cannot read them as one layout")
    return raw.log_time_ns, cdr.bulk_decode(layout, raw.rows, keys)


def read_string_topic(index: LogIndex, topic: str) -> tuple[np.ndarray, list[str]]:
    """A ``std_msgs/msg/String`` topic: log times and strings."""
    raw = read_topic(index, topic)
    payloads = raw.all_payloads()
    try:
        return raw.log_time_ns, [cdr.decode_string(p) for p in payloads]
    except LogFormatError as exc:
        i = next(i for i, p in enumerate(payloads) if not _decodes(p))
        raise LogFormatError(f"{index.path.name}: message {i} of {topic} (log time {raw.log_time_ns[i]} ns): "
                             f"{exc}") from None


def _decodes(payload: bytes) -> bool:
    try:
        cdr.decode_string(payload)
    except LogFormatError:
        return False
    return True
