"""Summaries of a log for ``gsc-replay inspect``: topics, counts, rates, duration, gaps, phases.

A complete file is summarised from its index (message times come from the
chunks' message indexes, without decompressing the messages; a file written without chunking, whose
messages no index lists, from one pass over its records, as the replay reads it); a file whose
summary cannot be read is streamed up to its first damage and reported as
truncated, with how many messages and which time range are readable.

A ROS 1 ``.bag``, a ROS 2 ``.db3`` or a bag directory is summarised alike, from one pass over its messages'
log times (no message is decoded but the joint topic's first, for its joint names, and the phase labels).

With ``sensor_stats`` the summary also holds the JointState stream's noise, velocity and missing-sample
figures (:mod:`gsc_replay.logs.sensor_stats`).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from gsc_replay.config import GAP_FACTOR
from gsc_replay.errors import GscError, LogFormatError, TopicError
from gsc_replay.fsutil import require_log_path
from gsc_replay.logs import bags, cdr
from gsc_replay.logs import mcap_reader as R
from gsc_replay.logs import sensor_stats as S
from gsc_replay.logs import topics as T

JOINT_STATE_TYPES = (T.JOINT_STATE, "sensor_msgs/JointState")


def _time_stats(times_ns: np.ndarray) -> dict:
    times_ns = np.sort(np.asarray(times_ns, dtype=np.int64))
    n = int(times_ns.size)
    out: dict[str, int | float | None] = {"count": n}
    if n == 0:
        return out
    out["first_ns"] = int(times_ns[0])
    out["last_ns"] = int(times_ns[-1])
    if n >= 2:
        steps = np.diff(times_ns)
        span = (times_ns[-1] - times_ns[0]) / 1e9
        med = float(np.median(steps))
        big = steps > GAP_FACTOR * med if med > 0 else np.zeros_like(steps, dtype=bool)
        out.update({
            "rate_hz": (n - 1) / span if span > 0 else None,
            "median_step_ms": med / 1e6,
            "max_step_ms": float(steps.max()) / 1e6,
            "gaps": int(big.sum()),
            "largest_gap_ms": float(steps[big].max()) / 1e6 if big.any() else 0.0,
            "duplicate_stamps": int((steps == 0).sum()),
        })
    return out


def phase_segments(times_ns: np.ndarray, labels: list[str]) -> list[dict]:
    """Runs of equal phase labels: ``[{phase, start_s, end_s, duration_s, messages}]``.

    Times are in seconds from the first label.
    """
    if not labels:
        return []
    t = np.asarray(times_ns, dtype=np.int64)
    t0 = int(t[0])
    out = []
    start = 0
    for i in range(1, len(labels) + 1):
        if i == len(labels) or labels[i] != labels[start]:
            end_ns = int(t[i]) if i < len(labels) else int(t[-1]) + (int(np.median(np.diff(t))) if len(t) > 1 else 0)
            out.append({
                "phase": labels[start],
                "start_s": (int(t[start]) - t0) / 1e9,
                "end_s": (end_ns - t0) / 1e9,
                "duration_s": (end_ns - int(t[start])) / 1e9,
                "messages": i - start,
            })
            start = i
    return out


def _channel_times(index: R.LogIndex) -> dict[int, np.ndarray]:
    """Every channel's log times: from the message indexes, or for a file they do not cover (an MCAP written
    without chunking) from its messages, read record by record."""
    if not index.chunked:
        return {cid: raw.log_time_ns for cid, raw in R.unchunked_messages(index).items()}
    parts: dict[int, list[np.ndarray]] = {cid: [] for cid in index.channels}
    with open(index.path, "rb") as f:
        for ci in index.chunk_indexes:
            for cid, off in ci.message_index_offsets.items():
                pairs = R._message_index(f, off)
                parts.setdefault(cid, []).append(pairs[:, 0].astype(np.int64))
    return {cid: (np.concatenate(p) if p else np.zeros(0, np.int64)) for cid, p in parts.items()}


def inspect_log(path: str | os.PathLike, joint_topic: str | None = None, sensor_stats: bool = False) -> dict:
    """Summarise a log.

    Args:
        path: an MCAP file, a ROS 1 ``.bag``, a ROS 2 ``.db3`` or a bag directory.
        joint_topic: the JointState topic to require; by default the first
            topic of that type.
        sensor_stats: add ``"sensor_stats"``: the stream's figures as
            :meth:`SensorStats.to_dict` gives them; when the stream cannot be
            measured (a truncated file, joints that are not the Panda's) every
            figure is None with the reason.

    Raises:
        LogFormatError: neither an MCAP file nor a readable bag, or nothing readable.
        TopicError: the file has no joint-state topic.
    """
    path = require_log_path(path)
    if _is_bag(path):
        summary = _inspect_bag(path, joint_topic)
        if sensor_stats:
            summary["sensor_stats"] = _measure(path, summary["joint_topic"]).to_dict()
        return summary
    try:
        index = R.read_index(path)
    except LogFormatError as exc:
        R.check_magic(path)
        summary = _inspect_damaged(path, str(exc), joint_topic)
        if sensor_stats:
            why = "the log is truncated or damaged; sensor stats need a complete file"
            summary["sensor_stats"] = S.unavailable(why, {"joint_topic": summary["joint_topic"]}).to_dict()
        return summary
    R.verify_chunks(index)  # every chunk's CRC, also of topics nothing below reads
    meta = R.episode_metadata(index)
    times = _channel_times(index)
    topics = {}
    for cid, ch in sorted(index.channels.items(), key=lambda kv: kv[1].topic):
        topics[ch.topic] = {"type": ch.msgtype, **_time_stats(times.get(cid, np.zeros(0)))}
    joint = _pick_joint_topic(topics, joint_topic, path)
    phases = []
    if T.TOPIC_PHASE in topics and topics[T.TOPIC_PHASE]["count"]:
        raw = R.read_topic(index, T.TOPIC_PHASE)
        labels = [cdr.decode_string(b) for b in raw.all_payloads()]
        phases = phase_segments(raw.log_time_ns, labels)
    joint_names = list(R.decode_joint_states(R.read_topic(index, joint)).names) if topics[joint]["count"] else []
    summary = _summary(path, True, None, index.profile, meta, topics, joint, joint_names, phases)
    if sensor_stats:
        summary["sensor_stats"] = _measure(path, joint).to_dict()
    return summary


def _measure(path: Path, joint: str) -> S.SensorStats:
    try:
        return S.sensor_stats(path, joint)
    except GscError as exc:
        return S.unavailable(str(exc), {"joint_topic": joint})


def _is_bag(path: Path) -> bool:
    """A bag directory, a ``.bag`` or ``.db3`` file, or a file that starts as a ROS 1 bag does."""
    if path.is_dir():
        return (path / "metadata.yaml").exists()
    if not path.is_file():
        return False
    if path.suffix.lower() in (".bag", ".db3"):
        return True
    with open(path, "rb") as f:
        return f.read(13) == b"#ROSBAG V2.0\n"


def _inspect_bag(path: Path, joint_topic: str | None) -> dict:
    """A bag's summary as an MCAP's: every topic's type, count, rate, steps and gaps from its messages' log
    times, the joint names (of the joint topic's first message) and the phases. A bag whose messages break off
    is summarised up to there and marked incomplete, as a truncated MCAP is."""
    times: dict[str, list[int]] = {}
    types: dict[str, str] = {}
    error = None
    try:
        with bags._open(path) as r:
            for c in r.connections:
                types.setdefault(c.topic, c.msgtype)
                times.setdefault(c.topic, [])
            try:
                for c, t, _ in r.messages():
                    times[c.topic].append(int(t))
            except Exception as exc:  # noqa: BLE001 - rosbags raises several types for a damaged bag
                error = "damaged: " + (" ".join(str(exc).split())[:200] or type(exc).__name__)
    except GscError:
        raise
    except Exception as exc:  # noqa: BLE001 - rosbags raises several types
        raise LogFormatError(f"{path} is not a readable bag: {exc}") from None
    topics = {name: {"type": types[name], **_time_stats(np.array(times[name], dtype=np.int64))}
              for name in sorted(types)}
    joint = _pick_joint_topic(topics, joint_topic, path)
    joint_names: list[str] = []
    phases: list[dict] = []
    if error is None and topics[joint]["count"]:
        joint_names = list(_first_bag_message(path, joint).name)
    if error is None and topics.get(T.TOPIC_PHASE, {}).get("count") and types[T.TOPIC_PHASE].endswith("/String"):
        t_ph, msgs = bags.read_bag_topic(path, T.TOPIC_PHASE)
        phases = phase_segments(t_ph, [str(m.data) for m in msgs])
    return _summary(path, error is None, error, "", {}, topics, joint, joint_names, phases)


def _first_bag_message(path: Path, topic: str):
    """The first message of a bag's topic, deserialised."""
    try:
        with bags._open(path) as r:
            conns = [c for c in r.connections if c.topic == topic]
            for c, _, raw in r.messages(connections=conns):
                return r.deserialize(raw, c.msgtype)
    except GscError:
        raise
    except Exception as exc:  # noqa: BLE001 - rosbags raises several types
        raise LogFormatError(f"{path}: the first message of {topic} cannot be read ({exc})") from None
    raise TopicError(f"topic {topic} has no messages")


def _pick_joint_topic(topics: dict, wanted: str | None, path: Path) -> str:
    if wanted is not None:
        if wanted not in topics:
            raise TopicError(f"{path.name} has no topic {wanted}; topics: {', '.join(sorted(topics)) or 'none'}")
        if topics[wanted]["type"] not in JOINT_STATE_TYPES:
            raise TopicError(f"topic {wanted} is {topics[wanted]['type']}, not {T.JOINT_STATE}")
        return wanted
    readings = [name for name, info in topics.items()
                if info["type"] in JOINT_STATE_TYPES and name != T.TOPIC_TRUTH_JOINT_STATES]
    if T.TOPIC_JOINT_STATES in readings:
        return T.TOPIC_JOINT_STATES
    if readings:
        return readings[0]
    raise TopicError(
        f"{path.name} has no joint-state topic ({T.JOINT_STATE}); topics: {', '.join(sorted(topics)) or 'none'}"
    )


def _summary(path, complete, error, profile, meta, topics, joint, joint_names, phases) -> dict:
    firsts = [v["first_ns"] for v in topics.values() if v.get("count")]
    lasts = [v["last_ns"] for v in topics.values() if v.get("count")]
    start, end = (min(firsts), max(lasts)) if firsts else (None, None)
    return {
        "file": str(path),
        "size_bytes": sum(f.stat().st_size for f in path.iterdir()) if path.is_dir() else path.stat().st_size,
        "complete": complete,
        "error": error,
        "profile": profile,
        "episode": meta,
        "start_ns": start,
        "end_ns": end,
        "duration_s": (end - start) / 1e9 if start is not None and end is not None else 0.0,
        "messages": int(sum(v["count"] for v in topics.values())),
        "joint_topic": joint,
        "joint_names": joint_names,
        "truth_topic": T.TOPIC_TRUTH_JOINT_STATES if T.TOPIC_TRUTH_JOINT_STATES in topics else None,
        "topics": topics,
        "phases": phases,
    }


def _inspect_damaged(path: Path, why: str, joint_topic: str | None) -> dict:
    scan = R.scan_log(path)
    if not scan.channels:
        raise LogFormatError(f"{path}: no readable channel ({scan.error or why})")
    topics = {}
    for cid, ch in sorted(scan.channels.items(), key=lambda kv: kv[1].topic):
        topics[ch.topic] = {"type": ch.msgtype, **_time_stats(np.array(scan.log_times.get(cid, []), dtype=np.int64))}
    joint = _pick_joint_topic(topics, joint_topic, path)
    labels = [cdr.decode_string(b) for _, b in scan.phase_payloads]
    phases = phase_segments(np.array([t for t, _ in scan.phase_payloads]), labels)
    meta = R.episode_metadata(scan.metadata)
    error = "truncated or damaged: " + (scan.error or why) if not scan.complete else why
    return _summary(path, False, error, "", meta, topics, joint, [], phases)
