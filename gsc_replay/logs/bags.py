"""Read a topic of a ROS 1 ``.bag`` or ROS 2 ``.db3`` bag (or bag directory) through rosbags.

These formats have no chunk index that allows bulk decoding, so messages are
deserialised one by one with rosbags; the result has the same shape as the
MCAP reader's so that :mod:`gsc_replay.trajectory` treats every source alike.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.typesys import Stores, get_typestore

from gsc_replay.errors import LogFormatError, TopicError
from gsc_replay.logs.mcap_reader import JointStates


def _open(path: Path):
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


def read_bag_topic(path: str | os.PathLike, topic: str) -> tuple[np.ndarray, list]:
    """Log times (ns) and deserialised messages of one topic."""
    path = Path(path)
    times, msgs = [], []
    try:
        with _open(path) as r:
            conns = [c for c in r.connections if c.topic == topic]
            if not conns:
                have = ", ".join(sorted({c.topic for c in r.connections})) or "none"
                raise TopicError(f"{path.name} has no topic {topic}; topics: {have}")
            for conn, t, raw in r.messages(connections=conns):
                times.append(t)
                msgs.append(r.deserialize(raw, conn.msgtype))
    except TopicError:
        raise
    except Exception as exc:  # noqa: BLE001 - a damaged bag
        if not msgs:
            raise LogFormatError(f"{path} could not be read: {exc}") from None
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
