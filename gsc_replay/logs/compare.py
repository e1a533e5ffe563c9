"""Where two logs of the same episode differ: the first topic and message, the largest difference, and whether
it looks like floating-point drift (another CPU or numeric stack) or like damage.

``dataset verify`` uses it for an episode whose sha256 differs from its manifest, against a copy that matches.
It reads logs only; it never writes.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from gsc_replay.errors import GscError
from gsc_replay.logs.mcap_reader import LogIndex, RawTopic, read_index, read_topic

DRIFT_REL = 1e-9
"""A first difference within this share of the value's magnitude (or of 1, for values below 1) is rounding:
a value computed by another CPU's instructions differs from its twin in its last bits first, and the
difference grows from there through the simulation."""


@dataclass(frozen=True)
class LogDifference:
    """How a log (``b``) differs from its reference (``a``)."""

    kind: str
    """``identical``, ``drift`` (the same structure, numbers that part in their last bits and grow), ``damage``
    (unreadable, non-finite or large at once) or ``different`` (another structure: topics, counts, strings)."""
    topic: str = ""
    """The topic of the earliest differing message."""
    index: int = -1
    """That message's index in its topic (the slot, for a 1 kHz topic)."""
    time_s: float = math.nan
    """Its log time from the reference's first message (s)."""
    field: str = ""
    """The field that differs most in that message."""
    first_abs: float = math.nan
    """Its absolute difference there."""
    max_abs: float = math.nan
    """The largest absolute difference of any numeric field of that topic, over all its messages."""
    max_field: str = ""
    """Where that largest difference is."""
    detail: str = ""

    def describe(self) -> str:
        """One line for a user."""
        if self.kind == "identical":
            return "identical to the reference"
        where = ""
        if self.topic:
            where = (f"first differs on {self.topic} at message {self.index} ({self.time_s:.3f} s), {self.field} "
                     f"by {self.first_abs:.3g}; largest difference {self.max_abs:.3g} ({self.max_field})")
        what = {
            "drift": "looks like floating-point drift (recorded with another CPU's or numeric stack's rounding), "
                     "not damage",
            "damage": "looks like damage",
            "different": "is a different recording",
        }[self.kind]
        return "; ".join(p for p in (what, where, self.detail) if p)


def _flatten(x: Any, path: str = "") -> Iterator[tuple[str, Any]]:
    """(field path, leaf) of a decoded ROS message: numbers, strings and bytes, in field order."""
    if isinstance(x, bool | int | float | str):
        yield path, x
    elif isinstance(x, bytes | bytearray):
        yield path, bytes(x)
    elif isinstance(x, list | tuple | np.ndarray):
        for k, v in enumerate(x):
            yield from _flatten(v, f"{path}[{k}]")
    else:
        names = getattr(x, "__slots__", None) or list(vars(x))
        for name in names:
            yield from _flatten(getattr(x, name), f"{path}.{name}" if path else name)


def _decoded(path: Path, topic: str) -> list[list[tuple[str, Any]]]:
    """Every message of ``topic`` as flattened fields, through the mcap library's ROS 2 decoder."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [list(_flatten(msg)) for _, _, _, msg in reader.iter_decoded_messages(topics=[topic])]


def _first_difference(ra: RawTopic, rb: RawTopic) -> int:
    """The index of the first message whose payload or log time differs (-1: none)."""
    t = np.flatnonzero(ra.log_time_ns != rb.log_time_ns)
    first_t = int(t[0]) if t.size else len(ra)
    if ra.rows is not None and rb.rows is not None and ra.rows.shape == rb.rows.shape:
        rows = np.flatnonzero(np.any(ra.rows != rb.rows, axis=1))
        first = int(rows[0]) if rows.size else len(ra)
    else:
        pa, pb = ra.all_payloads(), rb.all_payloads()
        first = next((k for k in range(len(pa)) if pa[k] != pb[k]), len(pa))
    k = min(first, first_t)
    return -1 if k >= len(ra) else k


def compare_logs(a: str | os.PathLike, b: str | os.PathLike) -> LogDifference:
    """Compare log ``b`` with its reference ``a`` (a copy of the same episode that is known to be right)."""
    ia = read_index(a)
    try:
        ib = read_index(b)
    except GscError as exc:
        return LogDifference("damage", detail=f"does not read as a log ({exc})")
    ta = {t: c.count for t, c in ia.topics.items()}
    tb = {t: c.count for t, c in ib.topics.items()}
    if ta != tb:
        extra = sorted(set(tb) - set(ta))
        missing = sorted(set(ta) - set(tb))
        counts = [f"{t} {ta[t]} vs {tb[t]}" for t in sorted(set(ta) & set(tb)) if ta[t] != tb[t]]
        parts = [f"topics missing: {', '.join(missing)}"] if missing else []
        parts += [f"extra topics: {', '.join(extra)}"] if extra else []
        parts += [f"messages: {'; '.join(counts)}"] if counts else []
        return LogDifference("different", detail="; ".join(parts))
    earliest: tuple[int, str, int] | None = None  # (log time, topic, index)
    try:
        for topic in sorted(ta):
            ra, rb = read_topic(ia, topic), read_topic(ib, topic)
            k = _first_difference(ra, rb)
            if k >= 0 and (earliest is None or int(ra.log_time_ns[k]) < earliest[0]):
                earliest = (int(ra.log_time_ns[k]), topic, k)
    except GscError as exc:
        return LogDifference("damage", detail=f"a topic does not read ({exc})")
    if earliest is None:
        if ia.metadata != ib.metadata:
            return LogDifference("different", detail="the messages are identical; the metadata differ")
        return LogDifference("identical")
    return _describe_topic(ia, ib, earliest[1], earliest[2])


def _describe_topic(ia: LogIndex, ib: LogIndex, topic: str, k: int) -> LogDifference:
    t0 = min((int(ci.message_start_time) for ci in ia.chunk_indexes), default=0)
    ra = read_topic(ia, topic)
    time_s = (int(ra.log_time_ns[k]) - t0) * 1e-9
    try:
        da, db = _decoded(ia.path, topic), _decoded(ib.path, topic)
    except Exception as exc:  # noqa: BLE001 - any decoder failure of the differing log is its damage
        return LogDifference("damage", topic, k, time_s, detail=f"its messages do not decode ({exc})")
    first_field, first_abs, first_ref, non_numeric = "", 0.0, 0.0, ""
    max_abs, max_field = 0.0, ""
    non_finite = False
    for i, (ma, mb) in enumerate(zip(da, db, strict=True)):
        if len(ma) != len(mb):
            non_numeric = non_numeric or f"message {i} has another number of fields"
            continue
        for (name, va), (_, vb) in zip(ma, mb, strict=True):
            if va == vb:
                continue
            if not (isinstance(va, int | float) and isinstance(vb, int | float)) or isinstance(va, bool):
                non_numeric = non_numeric or f"{name} differs at message {i}"
                continue
            if not math.isfinite(vb) and math.isfinite(va):
                non_finite = True
            d = abs(float(vb) - float(va)) if math.isfinite(vb) else math.inf
            if i == k and d > first_abs:
                first_field, first_abs, first_ref = name, d, abs(float(va))
            if d > max_abs:
                max_abs, max_field = d, f"{name} at message {i}"
    if non_numeric:
        kind = "different"
    elif non_finite or first_abs > DRIFT_REL * max(1.0, first_ref):
        kind = "damage"
    else:
        kind = "drift"
    return LogDifference(kind, topic, k, time_s, first_field, first_abs, max_abs, max_field, non_numeric)
