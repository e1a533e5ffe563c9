"""Write an episode to one MCAP file in the ROS 2 profile (``ros2msg`` schemas, ``cdr`` encoding).

The file is written under a temporary name in the target directory and
renamed only once complete, so an interrupted recording never leaves a
half-written file under the final name.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from itertools import chain
from pathlib import Path

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import CompressionType, Writer
from rosbags.typesys import Stores, get_typestore

from gsc_replay import __version__
from gsc_replay.errors import GscError, OutputExistsError
from gsc_replay.fsutil import atomic_write, check_output_target, probe_writable
from gsc_replay.logs import cdr
from gsc_replay.logs import topics as T
from gsc_replay.logs.episode import EpisodeData
from gsc_replay.logs.mcap_adapter import writer_internals
from gsc_replay.robot import HAND_FRAME

CHUNK_SIZE = 1 << 20
BLOCK_SLOTS = 1000
"""Messages of one topic in one block of 1000 slots (1 s) form one chunk."""


@functools.cache
def ros2msg_definition(msgtype: str) -> bytes:
    """The concatenated ``.msg`` text of a standard type, as ``ros2 bag record`` stores it."""
    text, _ = get_typestore(Stores.ROS2_HUMBLE).generate_msgdef(msgtype, ros_version=2)
    return text.encode()


def _rows_to_list(rows: np.ndarray) -> list[bytes]:
    blob = rows.tobytes()
    width = rows.shape[1]
    return [blob[i : i + width] for i in range(0, len(blob), width)]


Payloads = np.ndarray | list[bytes]
"""One payload per message: the rows of a ``uint8`` array ``(N, width)`` where every message has the same
length, else a list of bytes."""


def encode_topics(ep: EpisodeData) -> dict[str, Payloads]:
    """Encode every per-slot topic of an episode in bulk: topic -> one payload per message (the rows of
    one ``uint8`` array for the fixed-length messages, a list of bytes for /phase)."""
    n = ep.n_slots
    stamps = cdr.split_stamps(ep.t_ns)
    js = cdr.encode_joint_state(0, "", ep.joint_names, np.zeros(9), np.zeros(9), np.zeros(9))
    k = joint_state_slots(ep)
    out = {
        T.TOPIC_JOINT_STATES: cdr.bulk_encode(
            js, {**cdr.split_stamps(ep.t_ns[k]), "position": ep.position[k], "velocity": ep.velocity[k],
                 "effort": ep.effort[k]}
        )
    }
    wr = cdr.encode_wrench_stamped(0, HAND_FRAME, (0, 0, 0), (0, 0, 0))
    out[T.TOPIC_CONTACT_FORCE] = cdr.bulk_encode(
        wr, {**stamps, "force": ep.contact_force, "torque": np.zeros((n, 3))}
    )
    out[T.TOPIC_OBJECT_WRENCH] = cdr.bulk_encode(
        wr, {**stamps, "force": ep.object_wrench[:, :3], "torque": ep.object_wrench[:, 3:]}
    )
    out[T.TOPIC_GRIPPER_CLOSED] = cdr.bulk_encode(
        cdr.encode_bool(False), {"data": ep.gripper_closed.astype(np.uint8)}
    )
    out[T.TOPIC_GRIPPER_WIDTH] = cdr.bulk_encode(cdr.encode_float64(0.0), {"data": ep.gripper_width})
    ps = cdr.encode_pose_stamped(0, T.WORLD_FRAME, (0, 0, 0), (0, 0, 0, 1))
    out[T.TOPIC_OBJECT_POSE] = cdr.bulk_encode(
        ps, {**stamps, "position": ep.object_position, "orientation": ep.object_orientation}
    )
    if ep.truth_position is not None and ep.truth_velocity is not None and ep.truth_effort is not None:
        out[T.TOPIC_TRUTH_JOINT_STATES] = cdr.bulk_encode(
            js, {**stamps, "position": ep.truth_position, "velocity": ep.truth_velocity, "effort": ep.truth_effort}
        )
    payloads: dict[str, Payloads] = dict(out)
    phase_bytes = [cdr.encode_string(p) for p in ep.phase_names]
    payloads[T.TOPIC_PHASE] = [phase_bytes[i] for i in ep.phase]
    tf = cdr.encode_tf_message(
        0, [(p, c, (0, 0, 0), (0, 0, 0, 1)) for p, c in ep.tf_edges]
    )
    tf_rows = cdr.bulk_encode(
        tf,
        {
            **cdr.split_stamps(ep.t_ns[ep.tf_slots]),
            "translation": ep.tf_translation,
            "rotation": ep.tf_rotation,
        },
    )
    payloads[T.TOPIC_TF] = tf_rows
    return payloads


def joint_state_slots(ep: EpisodeData) -> np.ndarray:
    """The slots whose JointState is logged."""
    if ep.joint_state_slots is None:
        return np.arange(ep.n_slots, dtype=np.int64)
    k = np.asarray(ep.joint_state_slots, dtype=np.int64)
    if k.ndim != 1 or (len(k) and (k[0] < 0 or k[-1] >= ep.n_slots)) or np.any(np.diff(k) <= 0):
        raise ValueError("joint_state_slots must be increasing slot indices")
    return k


def check_output(path: Path, force: bool) -> None:
    """Refuse an existing file (unless ``force``), a symlink, FIFO or device (``force`` or not: the output would
    replace it; :func:`gsc_replay.fsutil.check_output_target`) and an unwritable directory, before any work."""
    if not path.is_dir():
        check_output_target(path)
    if path.exists() and not force:
        raise OutputExistsError(f"{path} exists; pass --force to overwrite it")
    if path.is_dir():
        raise GscError(f"{path} is a directory; give an .mcap file name")
    parent = path.parent if str(path.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise GscError(f"cannot create output directory {parent}: {exc.strerror}") from None
    if not os.access(parent, os.W_OK):
        raise GscError(f"output directory {parent} is not writable")
    probe_writable(parent, path)  # root passes os.access on /proc and read-only mounts; a file says the truth


def write_episode(path: str | os.PathLike, ep: EpisodeData, force: bool = False) -> Path:
    """Write ``ep`` to ``path`` atomically.

    Args:
        path: the ``.mcap`` file to create.
        ep: the episode.
        force: overwrite an existing file.

    Returns:
        The path written.

    Raises:
        OutputExistsError: the file exists and ``force`` is False.
        GscError: the directory cannot be created or written.
    """
    path = Path(path)
    check_output(path, force)
    payloads = encode_topics(ep)
    atomic_write(path, lambda f: _write_mcap(f, ep, payloads))
    return path


def _write_mcap(f, ep: EpisodeData, payloads: dict[str, Payloads]) -> None:
    w = Writer(f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD, enable_data_crcs=True)
    w.start(profile="ros2", library=f"gsc-replay {__version__}")
    schema_ids: dict[str, int] = {}
    chan: dict[str, int] = {}
    for topic, msgtype in T.TOPIC_TYPES.items():
        if topic not in payloads and topic in T.OPTIONAL_TOPICS:
            continue
        if msgtype not in schema_ids:
            schema_ids[msgtype] = w.register_schema(
                name=msgtype, encoding="ros2msg", data=ros2msg_definition(msgtype)
            )
        chan[topic] = w.register_channel(
            topic=topic,
            message_encoding="cdr",
            schema_id=schema_ids[msgtype],
            metadata={"offered_qos_profiles": T.qos_profile_yaml(topic in T.LATCHED_TOPICS)},
        )
    w.add_metadata(T.METADATA_NAME, dict(ep.metadata))

    t0 = int(ep.t_ns[0])
    static = cdr.encode_tf_message(t0, [(p, c, tr, rot) for p, c, tr, rot in ep.tf_static])
    w.add_message(chan[T.TOPIC_TF_STATIC], t0, static.template, t0, 0)
    w.add_message(chan[T.TOPIC_ROBOT_DESCRIPTION], t0, cdr.encode_string(ep.robot_description), t0, 0)

    per_slot = [
        T.TOPIC_JOINT_STATES,
        *([T.TOPIC_TRUTH_JOINT_STATES] if T.TOPIC_TRUTH_JOINT_STATES in payloads else []),
        T.TOPIC_CONTACT_FORCE,
        T.TOPIC_OBJECT_WRENCH,
        T.TOPIC_GRIPPER_CLOSED,
        T.TOPIC_GRIPPER_WIDTH,
        T.TOPIC_OBJECT_POSE,
        T.TOPIC_PHASE,
    ]
    # Chunks hold one topic for one block of slots: a reader of one topic decompresses only
    # that topic, and a cut file still holds every topic up to its last whole block.
    n = len(ep.t_ns)
    t_ns = np.asarray(ep.t_ns, dtype=np.int64)
    seq = np.arange(n, dtype=np.int64)
    tf_slots = np.asarray(ep.tf_slots, dtype=np.int64)
    js_slots = joint_state_slots(ep)
    tf_rows = payloads[T.TOPIC_TF]
    assert isinstance(tf_rows, np.ndarray)  # encode_topics: /tf messages are of one length
    for b0 in range(0, n, BLOCK_SLOTS):
        b1 = min(b0 + BLOCK_SLOTS, n)
        for topic in per_slot:
            if topic == T.TOPIC_JOINT_STATES:  # a subset of the slots, in order; sequence = slot
                k0, k1 = np.searchsorted(js_slots, [b0, b1]).tolist()
                ks = js_slots[k0:k1]
                _add_messages(w, chan[topic], t_ns[ks], payloads[topic][k0:k1], ks)
            else:
                _add_messages(w, chan[topic], t_ns[b0:b1], payloads[topic][b0:b1], seq[b0:b1])
            w.flush()
        ks = np.flatnonzero((tf_slots >= b0) & (tf_slots < b1))
        ks = ks[np.argsort(tf_slots[ks], kind="stable")]  # in slot order
        _add_messages(w, chan[T.TOPIC_TF], t_ns[tf_slots[ks]], tf_rows[ks], ks)
        w.flush()
    w.finish()


@dataclass
class Stream:
    """All messages of one topic for :func:`write_streams`: log times (increasing), payloads, sequences."""

    topic: str
    msgtype: str
    """A standard ROS 2 type (``pkg/msg/Type``); its ``ros2msg`` definition is the channel's schema."""
    log_time_ns: np.ndarray
    payloads: list[bytes]
    sequence: np.ndarray | None = None
    """Per-message sequence numbers (None: 0, 1, 2, ...)."""
    latched: bool = False
    """Transient-local durability in ``offered_qos_profiles`` (as ``/tf_static`` and ``/robot_description``)."""

    def __post_init__(self) -> None:
        self.log_time_ns = np.asarray(self.log_time_ns, dtype=np.int64)
        if len(self.payloads) != len(self.log_time_ns):
            raise ValueError(f"{self.topic}: {len(self.payloads)} payloads for {len(self.log_time_ns)} times")
        if np.any(np.diff(self.log_time_ns) < 0):
            raise ValueError(f"{self.topic}: log times must not decrease")
        if self.sequence is None:
            self.sequence = np.arange(len(self.payloads), dtype=np.int64)


def write_streams(f, streams: Sequence[Stream], metadata: Mapping[str, Mapping[str, str]],
                  block_ns: int = BLOCK_SLOTS * 1_000_000) -> None:
    """Write ``streams`` (one channel each, topics distinct) to the open binary file ``f`` as a ROS 2 MCAP.

    The layout of :func:`write_episode`'s files: one channel per topic with its ``ros2msg`` schema and
    ``offered_qos_profiles``, zstd chunks that hold one topic for one block of ``block_ns`` of log time.
    """
    topics = [s.topic for s in streams]
    if len(set(topics)) != len(topics):
        raise ValueError("write_streams needs one stream per topic")
    w = Writer(f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD, enable_data_crcs=True)
    w.start(profile="ros2", library=f"gsc-replay {__version__}")
    schema_ids: dict[str, int] = {}
    chan: list[int] = []
    for s in streams:
        if s.msgtype not in schema_ids:
            schema_ids[s.msgtype] = w.register_schema(name=s.msgtype, encoding="ros2msg",
                                                      data=ros2msg_definition(s.msgtype))
        chan.append(w.register_channel(topic=s.topic, message_encoding="cdr", schema_id=schema_ids[s.msgtype],
                                       metadata={"offered_qos_profiles": T.qos_profile_yaml(s.latched)}))
    for name, record in metadata.items():
        w.add_metadata(name, dict(record))
    starts = [int(s.log_time_ns[0]) for s in streams if len(s.log_time_ns)]
    ends = [int(s.log_time_ns[-1]) for s in streams if len(s.log_time_ns)]
    if starts:
        t0, t1 = min(starts), max(ends)
        for b0 in range(t0, t1 + 1, block_ns):
            for s, c in zip(streams, chan, strict=True):
                k0, k1 = np.searchsorted(s.log_time_ns, [b0, b0 + block_ns])
                if k1 > k0:
                    assert s.sequence is not None  # set in __post_init__
                    _add_messages(w, c, s.log_time_ns[k0:k1], s.payloads[k0:k1], s.sequence[k0:k1])
                    w.flush()
    w.finish()


_MESSAGE_HEADER = np.dtype([
    ("opcode", "u1"), ("length", "<u8"), ("channel_id", "<u2"), ("sequence", "<u4"),
    ("log_time", "<u8"), ("publish_time", "<u8"),
])
"""An MCAP Message record before its data (31 bytes, packed)."""


@functools.cache
def _record_dtype(width: int) -> np.dtype:
    """An MCAP Message record with a payload of ``width`` bytes (packed)."""
    return np.dtype([*_MESSAGE_HEADER.descr, ("data", f"V{width}")])


class _BulkMessageIndex(MessageIndex):
    """A MessageIndex whose entries are numpy arrays, written in one piece (same bytes)."""

    def __init__(self, channel_id: int, log_time: np.ndarray, offset: np.ndarray) -> None:
        super().__init__(channel_id=channel_id, records=[])
        self.entries = np.empty((len(log_time), 2), dtype="<u8")
        self.entries[:, 0] = log_time
        self.entries[:, 1] = offset

    def write(self, stream: RecordBuilder) -> None:
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(self.entries.size * 8)
        stream.write(self.entries.tobytes())
        stream.finish_record()


def _add_messages(w: Writer, channel_id: int, log_time: np.ndarray, data: Payloads, seq: np.ndarray) -> None:
    """``w.add_message(channel_id, t, d, t, s)`` for every message of one channel, in bulk.

    Writes the bytes the mcap library's per-message path writes (records, message index,
    statistics), which a test checks; it falls back to that path where it would finish a
    chunk part-way (a block larger than the chunk size), where the channel already has messages
    in the open chunk, and on an mcap release :mod:`gsc_replay.logs.mcap_adapter` was not checked against.
    ``data``: a list of payloads, or a ``uint8`` array whose rows are the payloads (the records are then laid
    out in one array, header and payload side by side).
    """
    k = len(data)
    if k == 0:
        return
    internals = writer_internals(w)
    builder = internals.chunk_builder if internals else None
    if isinstance(data, np.ndarray):
        sizes = np.full(k, data.shape[1], dtype=np.int64)
    else:
        sizes = np.fromiter(map(len, data), dtype=np.int64, count=k)
    ends = (builder.count if builder else 0) + np.cumsum(sizes + _MESSAGE_HEADER.itemsize)
    if internals is None or not builder or (k > 1 and ends[-2] > CHUNK_SIZE) or channel_id in builder.message_indices:
        messages = _rows_to_list(data) if isinstance(data, np.ndarray) else data
        for t, d, s in zip(log_time.tolist(), messages, seq.tolist(), strict=True):
            w.add_message(channel_id, t, d, t, s)
        return
    stats = internals.statistics
    step = _MESSAGE_HEADER.itemsize
    if isinstance(data, np.ndarray):
        width = data.shape[1]
        head = np.empty(k, dtype=_record_dtype(width))
        head["data"] = np.ascontiguousarray(data).view(f"V{width}")[:, 0]
    else:
        head = np.empty(k, dtype=_MESSAGE_HEADER)
    head["opcode"] = Opcode.MESSAGE
    head["length"] = sizes + (_MESSAGE_HEADER.itemsize - 9)
    head["channel_id"] = channel_id
    head["sequence"] = seq
    head["log_time"] = log_time
    head["publish_time"] = log_time
    offsets = ends - sizes - step
    t_min, t_max = int(log_time.min()), int(log_time.max())
    if stats.message_count == 0:
        stats.message_start_time = t_min
    else:
        stats.message_start_time = min(t_min, stats.message_start_time)
    stats.message_end_time = max(t_max, stats.message_end_time)
    stats.channel_message_counts[channel_id] += k
    stats.message_count += k
    if builder.num_messages == 0:
        builder.message_start_time = t_min
    else:
        builder.message_start_time = min(builder.message_start_time, t_min)
    builder.message_end_time = max(builder.message_end_time, t_max)
    builder.message_indices[channel_id] = _BulkMessageIndex(channel_id, log_time, offsets)
    builder.num_messages += k
    raw = head.tobytes()
    if isinstance(data, np.ndarray):
        builder.record_writer.write(raw)
    else:
        heads = [raw[i : i + step] for i in range(0, len(raw), step)]
        builder.record_writer.write(b"".join(chain.from_iterable(zip(heads, data, strict=True))))
    internals.finish_chunk_if_full()
