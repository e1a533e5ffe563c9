"""Read a topic of a ROS 1 ``.bag`` or ROS 2 ``.db3`` bag (or bag directory) through rosbags.

These formats have no chunk index that allows bulk decoding, so messages are
deserialised one by one with rosbags; the result has the same shape as the
MCAP reader's so that :mod:`gsc_replay.trajectory` treats every source alike.
:func:`bag_as_ros2` gives every topic of a bag as ROS 2 CDR messages (for a replay file).
"""

from __future__ import annotations

import os
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import ConnectionExtRosbag1, ConnectionExtRosbag2, Nodetype, QosDurability
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from gsc_replay.errors import LogFormatError, TopicError
from gsc_replay.loaders import check_regular_file
from gsc_replay.logs.mcap_reader import JointStates


def _open(path: Path):
    if path.is_dir():  # rosbags would block on a FIFO in place of the bag's metadata or storage files
        for part in [path / "metadata.yaml", *sorted(path.glob("*.db3")), *sorted(path.glob("*.mcap"))]:
            check_regular_file(part, "bag file", error=LogFormatError)
    store = Stores.ROS1_NOETIC if path.suffix == ".bag" else Stores.ROS2_HUMBLE
    try:
        return AnyReader([path], default_typestore=get_typestore(store))
    except (AnyReaderError, Exception) as exc:  # noqa: BLE001 - rosbags raises several types
        raise LogFormatError(f"{path} is not a readable bag: {exc}") from None


def bag_topics(path: str | os.PathLike) -> dict[str, str]:
    """topic -> message type of a bag."""
    path = Path(path)
    reader = _open(path)
    try:
        with reader as r:
            return {c.topic: c.msgtype for c in r.connections}
    except Exception as exc:  # noqa: BLE001
        raise LogFormatError(f"{path} is not a readable bag: {exc}") from None


def _damaged(path: Path, topic: str, times: list[int], exc: Exception) -> LogFormatError:
    """The refusal of a bag that breaks off at one message: a replay of the messages before it would be a
    silently shorter one."""
    why = " ".join(str(exc).split())[:200] or type(exc).__name__
    if not times:
        return LogFormatError(f"{path} could not be read: {why}")
    return LogFormatError(f"{path}: message {len(times)} of {topic} (after log time {times[-1]} ns) cannot be read "
                          f"({why}); the bag is damaged there, and a replay of the {len(times)} messages before "
                          "it would be silently shorter: repair or re-record the bag")


def read_bag_topic(path: str | os.PathLike, topic: str) -> tuple[np.ndarray, list]:
    """Log times (ns) and deserialised messages of one topic.

    Raises:
        TopicError: the bag has no such topic.
        LogFormatError: the bag cannot be read, or one of the topic's messages cannot (naming it): every
            message is read, or none.
    """
    path = Path(path)
    times: list[int] = []
    msgs: list = []
    try:
        with _open(path) as r:
            conns = [c for c in r.connections if c.topic == topic]
            if not conns:
                have = ", ".join(sorted({c.topic for c in r.connections})) or "none"
                raise TopicError(f"{path.name} has no topic {topic}; topics: {have}")
            for conn, t, raw in r.messages(connections=conns):
                msgs.append(r.deserialize(raw, conn.msgtype))
                times.append(t)
    except (TopicError, LogFormatError):
        raise
    except Exception as exc:  # noqa: BLE001 - rosbags raises many types for a damaged bag or message
        raise _damaged(path, topic, times, exc) from None
    return np.array(times, dtype=np.int64), msgs


def _stamp(msg) -> int:
    h = getattr(msg, "header", None)
    if h is None:
        return 0
    st = h.stamp
    return int(getattr(st, "sec", 0)) * 1_000_000_000 + int(getattr(st, "nanosec", getattr(st, "nsec", 0)))


def joint_states_from_bag(path: str | os.PathLike, topic: str) -> JointStates:
    """A bag's JointState topic as arrays, joints matched by name (NaN where a message lacks one)."""
    times, msgs = read_bag_topic(path, topic)
    names: dict[str, int] = {}
    for m in msgs:
        for n in m.name:
            names.setdefault(n, len(names))
    n, j = len(msgs), len(names)
    out = {k: np.full((n, j), np.nan) for k in ("position", "velocity", "effort")}
    stamps = np.empty(n, dtype=np.int64)
    for i, m in enumerate(msgs):
        stamps[i] = _stamp(m)
        cols = [names[x] for x in m.name]
        for k, arr in out.items():
            vals = np.asarray(getattr(m, k))
            if len(vals) == len(cols):
                arr[i, cols] = vals
    return JointStates(tuple(names), stamps, times, out["position"], out["velocity"], out["effort"])


# --- a bag's topics as ROS 2 messages ----------------------------------------------------------------------

ROS2_STORE = Stores.ROS2_HUMBLE
"""The standard ROS 2 types a bag's topics are carried as (the store of our logs' schemas)."""
RENAMED_TYPES = {"tf/msg/tfMessage": "tf2_msgs/msg/TFMessage"}
"""ROS 1 types whose ROS 2 counterpart has another name (as ``rosbags-convert`` renames them)."""
_HEADER = "std_msgs/msg/Header"


@dataclass
class BagTopic:
    """One topic of a bag as ROS 2 messages: its ROS 2 type, whether it is latched, log times and CDR payloads."""

    topic: str
    msgtype: str
    latched: bool
    log_time_ns: np.ndarray
    payloads: list[bytes]


def _same_wire(src: Typestore, dst: Typestore, src_type: str, dst_type: str) -> bool:
    """Whether ``src_type`` of the bag is laid out field for field as the standard ``dst_type``.

    ``std_msgs/msg/Header`` matches its ROS 1 form (whose ``seq`` the conversion drops); field names may
    differ (ROS 1's ``K`` is ROS 2's ``k``), types and array sizes may not.
    """
    if src_type == _HEADER and dst_type == _HEADER:
        return True
    try:
        src_fields, dst_fields = src.fielddefs[src_type][1], dst.fielddefs[dst_type][1]
    except KeyError:
        return False
    return len(src_fields) == len(dst_fields) and all(
        _same_field(src, dst, a, b) for (_, a), (_, b) in zip(src_fields, dst_fields, strict=True))


def _same_field(src: Typestore, dst: Typestore, a: Any, b: Any) -> bool:
    """Two field descriptions ``(Nodetype, ...)`` of the same wire layout."""
    if a[0] != b[0]:
        return False
    if a[0] in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        return a[1][1] == b[1][1] and _same_field(src, dst, a[1][0], b[1][0])
    if a[0] == Nodetype.NAME:
        return RENAMED_TYPES.get(a[1], a[1]) == b[1] and _same_wire(src, dst, a[1], b[1])
    return bool(a == b)


def _latched(ext: object) -> bool:
    if isinstance(ext, ConnectionExtRosbag1):
        return bool(ext.latching)
    if isinstance(ext, ConnectionExtRosbag2):
        qos = ext.offered_qos_profiles
        if isinstance(qos, str):
            return "durability: 1" in qos or "transient_local" in qos
        return any(getattr(q, "durability", None) == QosDurability.TRANSIENT_LOCAL for q in qos)
    return False


def bag_as_ros2(path: str | os.PathLike, end_ns: int | None = None, latched_topics: Collection[str] = ()
                ) -> tuple[dict[str, BagTopic], dict[str, str]]:
    """Every topic of a bag whose type has a standard ROS 2 form, as ROS 2 CDR messages in log-time order.

    A ROS 2 bag's CDR messages are kept byte for byte; a ROS 1 bag's are converted with rosbags
    (``ros1_to_cdr``: the same fields, ``Header.seq`` dropped). A topic is carried when its type, under its
    ROS 2 name, is one of the standard store's with the same layout as the bag's. Topics up to log time
    ``end_ns`` (inclusive); latched ones (and ``latched_topics``) whole. A bag that breaks off part-way is
    refused, as :func:`read_bag_topic` refuses it.

    Returns:
        topic -> :class:`BagTopic`, and topic -> bag type of the topics left out.

    Raises:
        LogFormatError: the bag, or one of its messages, cannot be read (naming it).
    """
    path = Path(path)
    dst = get_typestore(ROS2_STORE)
    kept: dict[str, BagTopic] = {}
    skipped: dict[str, str] = {}
    times: dict[str, list[int]] = {}
    try:
        with _open(path) as r:
            by_topic: dict[str, list] = {}
            for c in r.connections:
                by_topic.setdefault(c.topic, []).append(c)
            conns: dict[str, list] = {}
            for topic, cs in by_topic.items():
                types = {c.msgtype for c in cs}
                msgtype = RENAMED_TYPES.get(cs[0].msgtype, cs[0].msgtype)
                cdr_ok = all(not isinstance(c.ext, ConnectionExtRosbag2) or c.ext.serialization_format == "cdr"
                             for c in cs)
                if (len(types) != 1 or not cdr_ok or msgtype not in dst.fielddefs
                        or not _same_wire(r.typestore, dst, cs[0].msgtype, msgtype)):
                    skipped[topic] = " | ".join(sorted(types))
                    continue
                latched = topic in latched_topics or any(_latched(c.ext) for c in cs)
                kept[topic] = BagTopic(topic, msgtype, latched, np.zeros(0, np.int64), [])
                conns[topic] = cs
            times = {t: [] for t in kept}
            stop = None if end_ns is None else int(end_ns) + 1
            for latched in (False, True):
                chosen = [c for t, cs in conns.items() if kept[t].latched == latched for c in cs]
                if not chosen:
                    continue
                for conn, t, raw in r.messages(connections=chosen, stop=None if latched else stop):
                    bt = kept[conn.topic]
                    if r.is2:
                        bt.payloads.append(bytes(raw))
                    else:
                        bt.payloads.append(bytes(dst.ros1_to_cdr(raw, bt.msgtype)))
                    times[conn.topic].append(t)
    except LogFormatError:
        raise
    except Exception as exc:  # noqa: BLE001 - rosbags raises several types for a damaged bag or message
        done = [t for ts in times.values() for t in ts]
        raise _damaged(path, "its topics", sorted(done), exc) from None
    for topic, bt in kept.items():
        bt.log_time_ns = np.array(times.get(topic, []), dtype=np.int64)
    return kept, skipped
