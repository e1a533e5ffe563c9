"""Read MCAP logs: the episode metadata, whole topics as numpy arrays, and a tolerant scan.

The fast path reads a topic without touching its messages one by one in
Python: the summary's chunk indexes and each chunk's message index give the
byte offset of every message of the topic, so after one zstd decompression
per chunk all payloads are gathered with numpy fancy indexing, and a
fixed-layout topic (JointState with the same names in every message) is
decoded in bulk by :mod:`gsc_replay.logs.cdr`.

A file without a valid summary (a truncated recording) is read by the
streaming path instead, which yields what is readable and says where it stopped.
"""

from __future__ import annotations

import functools
import os
import struct
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import lz4.frame
import numpy as np
import zstandard
from mcap.reader import make_reader
from mcap.records import Channel, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from gsc_replay.errors import LogFormatError, TopicError
from gsc_replay.logs import cdr
from gsc_replay.logs import topics as T

MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_CHUNK = 0x06
_OP_MESSAGE_INDEX = 0x07
_OP_MESSAGE = 0x05
_MSG_HEADER = 1 + 8 + 2 + 4 + 8 + 8  # opcode, length, channel, sequence, log_time, publish_time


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

    Raises:
        LogFormatError: not an MCAP file, or no readable summary (truncated or
            corrupt: use :func:`scan_log` for what is readable).
    """
    path = Path(path)
    check_magic(path)
    with open(path, "rb") as f:
        try:
            reader = make_reader(f)
            header = reader.get_header()
            summary = reader.get_summary()
            metadata = dict(_read_metadata(reader))
        except Exception as exc:  # noqa: BLE001 - the mcap library raises many types here
            raise LogFormatError(
                f"{path} has no readable summary (truncated or corrupt MCAP: {exc})"
            ) from None
    if summary is None:
        raise LogFormatError(f"{path} has no summary section (truncated or written without one)")
    counts = summary.statistics.channel_message_counts if summary.statistics else {}
    channels = {
        cid: ChannelInfo(
            cid,
            ch.topic,
            summary.schemas[ch.schema_id].name if ch.schema_id in summary.schemas else "",
            ch.message_encoding,
            dict(ch.metadata),
            int(counts.get(cid, 0)),
        )
        for cid, ch in summary.channels.items()
    }
    chunks = sorted(summary.chunk_indexes, key=lambda c: (c.message_start_time, c.chunk_start_offset))
    return LogIndex(path, channels, chunks, metadata, header.profile)


def _read_metadata(reader):
    try:
        for rec in reader.iter_metadata():
            yield rec.name, dict(rec.metadata)
    except Exception:  # noqa: BLE001 - metadata is optional
        return


def episode_metadata(index: LogIndex | dict) -> dict[str, str]:
    """The episode description a recorder wrote, checked for a format version this reader knows.

    Returns an empty dict for a log gsc-replay did not write (a robot's bag).

    Raises:
        LogFormatError: the episode format version is not this reader's.
    """
    records = index if isinstance(index, dict) else index.metadata
    meta = records.get(T.METADATA_NAME)
    if meta is None:
        return {}
    version = meta.get("format_version", "?")
    if version != str(T.FORMAT_VERSION):
        name = "this log" if isinstance(index, dict) else index.path.name
        raise LogFormatError(
            f"{name} uses episode format version {version}; this gsc-replay reads "
            f"version {T.FORMAT_VERSION} (use the gsc-replay release that wrote it)"
        )
    return meta


def _decompress_chunk(raw: bytes) -> bytes:
    """The records of one Chunk record (its bytes from the opcode on), decompressed."""
    if len(raw) < 9 or raw[0] != _OP_CHUNK:
        raise LogFormatError("chunk index points at something that is not a chunk")
    pos = 9 + 8 + 8
    (uncompressed_size,) = struct.unpack_from("<Q", raw, pos)
    pos += 8 + 4
    (clen,) = struct.unpack_from("<I", raw, pos)
    pos += 4
    compression = raw[pos : pos + clen].decode()
    pos += clen
    (rlen,) = struct.unpack_from("<Q", raw, pos)
    pos += 8
    data = raw[pos : pos + rlen]
    if compression == "zstd":
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=uncompressed_size)
    if compression == "":
        return data
    if compression == "lz4":
        return lz4.frame.decompress(data)
    raise LogFormatError(f"unsupported chunk compression {compression!r}")


def _message_index(f, offset: int) -> np.ndarray:
    f.seek(offset)
    head = f.read(1 + 8 + 2 + 4)
    if head[0] != _OP_MESSAGE_INDEX:
        raise LogFormatError("message index offset points at something else")
    (nbytes,) = struct.unpack_from("<I", head, 11)
    pairs = np.frombuffer(f.read(nbytes), dtype="<u8").reshape(-1, 2)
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

    Only ``batch`` chunks are held at once, so a long log is read in bounded
    memory; zstd releases the GIL, so a batch is decompressed on all cores.
    """
    ch = index.channel_for(topic)
    todo = [ci for ci in index.chunk_indexes if ch.id in ci.message_index_offsets]
    with open(index.path, "rb") as f:
        pool = _pool() if len(todo) > 1 else None
        for b0 in range(0, len(todo), batch):
            wanted = []
            for ci in todo[b0 : b0 + batch]:
                pairs = _message_index(f, ci.message_index_offsets[ch.id])
                if pairs.size:
                    f.seek(ci.chunk_start_offset)
                    wanted.append((pairs, f.read(ci.chunk_length)))
            raws = [raw for _, raw in wanted]
            chunks = list(pool.map(_decompress_chunk, raws)) if pool and len(raws) > 1 else [
                _decompress_chunk(r) for r in raws]
            for (pairs, _), records in zip(wanted, chunks, strict=True):
                yield _chunk_messages(topic, ch.msgtype, pairs, records)


@functools.cache
def _pool() -> ThreadPoolExecutor:
    """One thread pool for chunk decompression, made on first use and kept (creating one costs more than
    decompressing a short log's chunks)."""
    return ThreadPoolExecutor(max_workers=max(1, min(8, os.cpu_count() or 1)), thread_name_prefix="gsc-zstd")


def _chunk_messages(topic: str, msgtype: str, pairs: np.ndarray, records: bytes) -> RawTopic:
    offs = pairs[:, 1].astype(np.int64)
    t = pairs[:, 0].astype(np.int64)
    lens = np.ascontiguousarray(_slices(records, offs + 1, 8)).view("<u8").ravel().astype(np.int64) - (_MSG_HEADER - 9)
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
            n_total = max(int(ch.count), len(part.log_time_ns))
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
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False).records:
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
                    times.setdefault(rec.channel_id, []).append(rec.log_time)
                    if rec.channel_id == phase_id:
                        phases.append((rec.log_time, rec.data))
                elif isinstance(rec, Metadata):
                    metadata[rec.name] = dict(rec.metadata)
                elif isinstance(rec, (DataEnd, Footer)):
                    complete = True
                    break
        except Exception as exc:  # noqa: BLE001 - any damage ends the scan
            error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    for cid, ch in channels.items():
        ch.count = len(times.get(cid, []))
    return ScanResult(channels, times, phases, metadata, complete, error)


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
    return raw.log_time_ns, [cdr.decode_string(p) for p in raw.all_payloads()]
