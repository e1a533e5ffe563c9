"""CDR (little-endian, ROS 2) encoding of the few standard messages a log holds, in bulk.

A log's high-rate topics carry messages whose layout never changes within a
topic: the joint names, frame ids and array lengths are the same in every
message, only the numbers differ. So one message is encoded by a small
field-by-field writer that also records where each number sits (a
:class:`Layout`), and then a whole topic is written or read as one numpy
array of shape ``(N, message_length)``: no per-message Python work.

The field order and alignment follow the OMG CDR rules rosbags and rclcpp
use; ``tests/test_cdr.py`` checks every encoder byte for byte against rosbags'
own serializer and every bulk decoder against its deserializer.

This module does no I/O.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

from gsc_replay.errors import GscError, LogFormatError

CDR_LE_HEADER = b"\x00\x01\x00\x00"
"""Encapsulation header: CDR, little endian."""
_ENCAP = len(CDR_LE_HEADER)


@dataclass
class Layout:
    """Where the numbers of a fixed-layout message sit in its bytes.

    Attributes:
        template: one encoded message (its numbers are whatever was encoded).
        fields: key -> list of ``(offset, dtype, count)``; a key may occur
            several times (a TFMessage has one stamp per transform).
    """

    template: bytes
    fields: dict[str, list[tuple[int, str, int]]] = field(default_factory=dict)

    def fixed_segments(self) -> list[tuple[int, int]]:
        """``(start, stop)`` byte ranges that hold fixed structure (not numbers)."""
        mask = self.numeric_mask()
        edges = np.flatnonzero(np.diff(np.r_[1, mask.astype(np.int8), 1]))  # starts/stops of runs of False
        return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]

    def numeric_mask(self) -> np.ndarray:
        """Boolean mask of the bytes that hold numbers (True) rather than fixed structure."""
        mask = np.zeros(len(self.template), dtype=bool)
        for occurrences in self.fields.values():
            for off, dtype, count in occurrences:
                mask[off : off + np.dtype(dtype).itemsize * count] = True
        return mask


class CdrWriter:
    """Field-by-field CDR encoder that records the layout of what it writes."""

    def __init__(self) -> None:
        self.buf = bytearray(CDR_LE_HEADER)
        self.layout: dict[str, list[tuple[int, str, int]]] = {}

    def _align(self, n: int) -> None:
        pad = (-(len(self.buf) - _ENCAP)) % n
        self.buf += b"\x00" * pad

    def _note(self, key: str | None, dtype: str, count: int) -> None:
        if key is not None:
            self.layout.setdefault(key, []).append((len(self.buf), dtype, count))

    def uint8(self, v: int, key: str | None = None) -> None:
        self._note(key, "<u1", 1)
        self.buf += struct.pack("<B", v)

    def int32(self, v: int, key: str | None = None) -> None:
        self._align(4)
        self._note(key, "<i4", 1)
        self.buf += struct.pack("<i", v)

    def uint32(self, v: int, key: str | None = None) -> None:
        self._align(4)
        self._note(key, "<u4", 1)
        self.buf += struct.pack("<I", v)

    def float64s(self, values, key: str | None = None) -> None:
        """A fixed group of doubles (a Vector3, a Quaternion, one float64)."""
        values = [float(x) for x in values]
        self._align(8)
        self._note(key, "<f8", len(values))
        self.buf += struct.pack(f"<{len(values)}d", *values)

    def float64_sequence(self, values, key: str | None = None) -> None:
        """An unbounded ``float64[]``: uint32 length, then the doubles aligned to 8."""
        values = [float(x) for x in values]
        self.uint32(len(values))
        if values:
            self._align(8)
        self._note(key, "<f8", len(values))
        self.buf += struct.pack(f"<{len(values)}d", *values)

    def string(self, s: str) -> None:
        data = s.encode()
        self.uint32(len(data) + 1)
        self.buf += data + b"\x00"

    def header(self, stamp_ns: int, frame_id: str) -> None:
        check_stamps(int(stamp_ns), "a message")
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        self.int32(sec, "sec")
        self.uint32(nsec, "nanosec")
        self.string(frame_id)

    def result(self) -> Layout:
        return Layout(bytes(self.buf), self.layout)


# --- one message of each type -------------------------------------------------


def encode_joint_state(stamp_ns, frame_id, names, position, velocity, effort) -> Layout:
    """``sensor_msgs/msg/JointState``."""
    w = CdrWriter()
    w.header(stamp_ns, frame_id)
    w.uint32(len(names))
    for n in names:
        w.string(n)
    w.float64_sequence(position, "position")
    w.float64_sequence(velocity, "velocity")
    w.float64_sequence(effort, "effort")
    return w.result()


def encode_wrench_stamped(stamp_ns, frame_id, force, torque) -> Layout:
    """``geometry_msgs/msg/WrenchStamped``."""
    w = CdrWriter()
    w.header(stamp_ns, frame_id)
    w.float64s(force, "force")
    w.float64s(torque, "torque")
    return w.result()


def encode_pose_stamped(stamp_ns, frame_id, position, orientation_xyzw) -> Layout:
    """``geometry_msgs/msg/PoseStamped``."""
    w = CdrWriter()
    w.header(stamp_ns, frame_id)
    w.float64s(position, "position")
    w.float64s(orientation_xyzw, "orientation")
    return w.result()


def encode_bool(value: bool) -> Layout:
    """``std_msgs/msg/Bool``."""
    w = CdrWriter()
    w.uint8(1 if value else 0, "data")
    return w.result()


def encode_uint8(value: int) -> Layout:
    """``std_msgs/msg/UInt8``."""
    w = CdrWriter()
    w.uint8(int(value), "data")
    return w.result()


def encode_uint32(value: int) -> Layout:
    """``std_msgs/msg/UInt32``."""
    w = CdrWriter()
    w.uint32(int(value), "data")
    return w.result()


def encode_float64(value: float) -> Layout:
    """``std_msgs/msg/Float64``."""
    w = CdrWriter()
    w.float64s([value], "data")
    return w.result()


def encode_string(value: str) -> bytes:
    """``std_msgs/msg/String`` (variable length, so bytes rather than a layout)."""
    w = CdrWriter()
    w.string(value)
    return bytes(w.buf)


def encode_tf_message(stamp_ns, transforms) -> Layout:
    """``tf2_msgs/msg/TFMessage``.

    Args:
        stamp_ns: the stamp of every transform.
        transforms: sequence of ``(parent, child, translation_xyz, rotation_xyzw)``.
    """
    w = CdrWriter()
    w.uint32(len(transforms))
    for parent, child, trans, rot in transforms:
        w.header(stamp_ns, parent)
        w.string(child)
        w.float64s(trans, "translation")
        w.float64s(rot, "rotation")
    return w.result()


# --- bulk ----------------------------------------------------------------------


STAMP_MIN_NS = -(2**31) * 1_000_000_000
"""The earliest time a ``builtin_interfaces/Time`` holds (int32 seconds: 1901-12-13 20:45:52 UTC)."""
STAMP_MAX_NS = (2**31 - 1) * 1_000_000_000 + 999_999_999
"""The latest time a ``builtin_interfaces/Time`` holds (int32 seconds: 2038-01-19 03:14:07.999999999 UTC)."""


class StampRangeError(GscError):
    """A time (int64 ns) that a ROS 2 ``header.stamp`` cannot hold."""


def check_stamps(stamps_ns: np.ndarray | int, what: str) -> None:
    """Refuse times outside what a ROS 2 ``builtin_interfaces/Time`` holds (int32 seconds).

    Raises:
        StampRangeError: one line naming ``what``, the first such time and the limit.
    """
    t = np.atleast_1d(np.asarray(stamps_ns, dtype=np.int64))
    bad = np.flatnonzero((t < STAMP_MIN_NS) | (t > STAMP_MAX_NS))
    if bad.size:
        v = int(t[bad[0]])
        when = np.datetime64(v, "ns").astype("datetime64[s]")
        raise StampRangeError(f"{what}: the time {v} ns ({when} UTC) is outside what a ROS 2 header.stamp (int32 "
                              "seconds) holds, 1901-12-13 20:45:52 to 2038-01-19 03:14:07 UTC")


def split_stamps(stamps_ns: np.ndarray) -> dict[str, np.ndarray]:
    """Integer nanoseconds -> the ``sec``/``nanosec`` fields of a ``builtin_interfaces/Time``.

    Raises:
        StampRangeError: a time outside the int32 seconds of ``builtin_interfaces/Time``.
    """
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    check_stamps(stamps_ns, "a message")
    sec, nsec = np.divmod(stamps_ns, 1_000_000_000)
    return {"sec": sec.astype("<i4"), "nanosec": nsec.astype("<u4")}


def bulk_encode(layout: Layout, values: dict[str, np.ndarray]) -> np.ndarray:
    """Encode N messages of one layout at once.

    Args:
        layout: the layout of the topic's messages.
        values: key -> array of shape ``(N,)``, ``(N, count)`` or, for a key
            that occurs k times, ``(N, k, count)``; a key left out keeps the
            template's value; a ``(N, count)`` value for a key that occurs k
            times is written at every occurrence (one stamp for all transforms).

    Returns:
        ``uint8`` array of shape ``(N, len(layout.template))``; row i is message i.
    """
    n = len(next(iter(values.values())))
    out = np.tile(np.frombuffer(layout.template, dtype=np.uint8), (n, 1))
    for key, val in values.items():
        occurrences = layout.fields[key]
        _, dtype, _ = occurrences[0]
        arr = np.asarray(val, dtype=dtype)
        if arr.ndim == 1:
            arr = arr[:, None]
        for k, (off, _, cnt) in enumerate(occurrences):
            part = arr[:, k, :] if arr.ndim == 3 else arr
            if part.shape != (n, cnt):
                raise ValueError(f"field {key!r}: expected shape {(n, cnt)}, got {part.shape}")
            size = np.dtype(dtype).itemsize * cnt
            out[:, off : off + size] = np.ascontiguousarray(part).view(np.uint8).reshape(n, size)
    return out


def bulk_decode(layout: Layout, rows: np.ndarray, keys) -> dict[str, np.ndarray]:
    """Decode N messages of one layout at once (the inverse of :func:`bulk_encode`).

    Args:
        layout: layout built from the first message of the topic.
        rows: ``uint8`` array ``(N, len(layout.template))``.
        keys: which fields to return.

    Returns:
        key -> ``(N, count)`` array (``(N, k, count)`` for a key occurring k times).

    Raises:
        LogFormatError: a row's fixed structure (names, frame ids, lengths)
            differs from the template, so the topic is not of one layout.
    """
    template = np.frombuffer(layout.template, dtype=np.uint8)
    if rows.shape[1] != len(template) or not all(
        (rows[:, a:b] == template[a:b]).all() for a, b in layout.fixed_segments()
    ):
        raise LogFormatError("messages of this topic differ in structure; cannot decode in bulk")
    out = {}
    for key in keys:
        parts = []
        for off, dtype, count in layout.fields[key]:
            size = np.dtype(dtype).itemsize * count
            parts.append(np.ascontiguousarray(rows[:, off : off + size]).view(dtype))
        out[key] = parts[0] if len(parts) == 1 else np.stack(parts, axis=1)
    return out


# --- one message, decoded (for layouts the bulk path cannot take) ---------------


class CdrReader:
    """Minimal field-by-field CDR decoder, the mirror of :class:`CdrWriter`."""

    def __init__(self, data: bytes) -> None:
        if data[:2] != CDR_LE_HEADER[:2]:
            raise LogFormatError("message is not little-endian CDR")
        self.data = data
        self.pos = _ENCAP

    def _align(self, n: int) -> None:
        self.pos += (-(self.pos - _ENCAP)) % n

    def _take(self, fmt: str, size: int, align: int):
        self._align(align)
        if self.pos + size > len(self.data):
            raise LogFormatError("message is shorter than its type says")
        vals = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return vals

    def uint8(self) -> int:
        return self._take("<B", 1, 1)[0]

    def int32(self) -> int:
        return self._take("<i", 4, 4)[0]

    def uint32(self) -> int:
        return self._take("<I", 4, 4)[0]

    def float64s(self, n: int) -> tuple[float, ...]:
        return self._take(f"<{n}d", 8 * n, 8) if n else ()

    def float64_sequence(self) -> tuple[float, ...]:
        return self.float64s(self.uint32())

    def string(self) -> str:
        n = self.uint32()
        if n == 0 or self.pos + n > len(self.data):
            raise LogFormatError("bad string in message")
        raw = self.data[self.pos : self.pos + n - 1]
        try:
            s = raw.decode()
        except UnicodeDecodeError as exc:
            shown = bytes(raw[:40]) + (b"..." if len(raw) > 40 else b"")
            raise LogFormatError(
                f"a string in a message is not valid UTF-8 ({exc.reason} at byte {exc.start} of {shown!r})"
            ) from None
        self.pos += n
        return s

    def header(self) -> tuple[int, str]:
        sec = self.int32()
        nsec = self.uint32()
        return sec * 1_000_000_000 + nsec, self.string()


def decode_joint_state(data: bytes) -> dict:
    """One ``sensor_msgs/msg/JointState`` as a dict."""
    r = CdrReader(data)
    stamp, frame = r.header()
    names = [r.string() for _ in range(r.uint32())]
    return {
        "stamp_ns": stamp,
        "frame_id": frame,
        "name": names,
        "position": r.float64_sequence(),
        "velocity": r.float64_sequence(),
        "effort": r.float64_sequence(),
    }


def decode_string(data: bytes) -> str:
    """One ``std_msgs/msg/String``."""
    return CdrReader(data).string()
