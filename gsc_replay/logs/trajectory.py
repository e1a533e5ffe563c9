"""One log as slot-aligned numpy arrays: the input of every replay.

:func:`load_trajectory` reads our MCAP episodes, any ROS 2 MCAP (chunked, or written without chunking: then
read message by message, to the same arrays), ROS 2 ``.db3`` bags and ROS 1 ``.bag`` files, matches the Panda's
joints by name, and puts every signal on the 1 ms slot grid:

- the grid starts at the first joint-state sample and ends at the last one;
- joint angles, velocities, torques, gripper width, contact force and object
  position are interpolated linearly between the two samples around each slot
  (first-order hold); a log whose samples already sit on the grid is taken
  as it is, exactly;
- binary and label signals (gripper command, phase) take the last sample at or
  before the slot (zero-order hold);
- where a log has no joint velocities they are estimated from the resampled
  angles by central differences;
- a step between samples longer than ``GAP_FACTOR`` times the median step is a
  gap: it is reported (start, length) and bridged by the same interpolation;
- the grid is bounded: a gap longer than :data:`MAX_GAP_S` (one stamp a day
  late would otherwise make 86 million slots) or a log longer than
  :data:`MAX_SLOTS` slots is an error naming the gap or the span, raised before
  any slot is allocated; split such a log at the gap (or pass ``max_gap_s``).

The topics are the toolkit's own (:mod:`gsc_replay.logs.topics`) unless a :class:`TopicMap` remaps them
(``--remap /gripper/width=/franka_gripper/joint_states``: :meth:`TopicMap.from_remaps`); every topic read is
checked against the message types its input takes (:data:`READ_TYPES`) before any message is read. A log
whose metadata does not name its task (a robot's bag) is given it with ``task`` (FS needs it).

Timestamps are the messages' ``header.stamp`` when every message has one,
otherwise the log times. Duplicate timestamps are dropped (and counted);
timestamps that go backwards are errors that name the message. The other topics
are placed by their log times, so a log whose joint-state stamps run on another
clock than its log times (:func:`check_clocks`) is refused: its topics would be
out of step. Values are checked before any work: a NaN, an infinity or a value
outside a physical range (:data:`LIMITS`) in a joint angle, velocity or torque,
the gripper width, the contact force or the object position is an error naming
the topic, the field and the message.
"""

from __future__ import annotations

import os
import re
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gsc_replay.config import GAP_FACTOR, SLOT_NS, TASKS
from gsc_replay.errors import ConfigError, LogFormatError, TopicError
from gsc_replay.fsutil import require_log_path
from gsc_replay.logs import bags, cdr
from gsc_replay.logs import mcap_reader as R
from gsc_replay.logs import topics as T
from gsc_replay.logs.mcap_reader import JointStates

MAX_GAP_S = 10.0
"""Longest step between two joint-state samples that is bridged by interpolation (longer: an error)."""
MAX_SLOTS = 7_200_000
"""Most slots of one trajectory: two hours at 1 ms (about 1.2 GB of resampled signals; a replay of it takes
hours). A longer log is refused before its grid is built."""

CLOCK_OFFSET_MAX_S = 1.0
"""The most a message's ``header.stamp`` may differ from its log time: more is another clock (a simulation's
time, an unsynchronised computer)."""
CLOCK_JITTER_MAX_S = 0.05
"""How much ``header.stamp - log time`` may vary over a log: the log time is when the recorder received the
message, so it lags the stamp by the transport's latency, tens of ms on a loaded machine; more is a clock that
runs at another rate or jumps."""
LIMITS = {
    "position": (100.0, "rad"),
    "velocity": (1000.0, "rad/s"),
    "effort": (1e5, "N m"),
    "gripper_width": (10.0, "m"),
    "force": (1e6, "N"),
    "object_position": (100.0, "m"),
}
"""Field -> the largest magnitude a value may have, and its unit: far beyond any arm's (a Panda's joints stay
within 3 rad, 2.6 rad/s and 87 N m), so a larger one is damage or a unit error, not motion."""

_ARM_RE = re.compile(r"^(?:.*[_/])?joint([1-7])$")
_FINGER_RE = re.compile(r"^(?:.*[_/])?finger_joint([12])$")


REMAPPABLE: dict[str, str] = {
    T.TOPIC_JOINT_STATES: "joints",
    T.TOPIC_GRIPPER_WIDTH: "gripper_width",
    T.TOPIC_GRIPPER_CLOSED: "gripper_closed",
    T.TOPIC_CONTACT_FORCE: "contact_force",
    T.TOPIC_OBJECT_POSE: "object_pose",
    T.TOPIC_PHASE: "phase",
    T.TOPIC_TRUTH_JOINT_STATES: "truth",
}
"""The toolkit's topic -> the :class:`TopicMap` field a remap of it sets."""
READ_TYPES: dict[str, tuple[str, ...]] = {
    "joints": (T.JOINT_STATE,),
    "gripper_width": (T.FLOAT64, T.JOINT_STATE),
    "gripper_closed": (T.BOOL,),
    "contact_force": (T.WRENCH_STAMPED,),
    "object_pose": (T.POSE_STAMPED,),
    "phase": (T.STRING,),
    "truth": (T.JOINT_STATE,),
}
"""A :class:`TopicMap` field -> the message types its topic may have. The gripper width is a Float64 (m), or
a JointState whose two finger joints (``*finger_joint1``, ``*finger_joint2``) it is the sum of (a Franka
gripper's ``/franka_gripper/joint_states``)."""


@dataclass(frozen=True)
class TopicMap:
    """Which topics hold what; defaults are the topics gsc-replay's recorder writes."""

    joints: str | None = None
    """JointState topic; None picks /joint_states, or the only JointState topic."""
    contact_force: str = T.TOPIC_CONTACT_FORCE
    gripper_closed: str = T.TOPIC_GRIPPER_CLOSED
    gripper_width: str = T.TOPIC_GRIPPER_WIDTH
    object_pose: str = T.TOPIC_OBJECT_POSE
    phase: str = T.TOPIC_PHASE
    truth: str = T.TOPIC_TRUTH_JOINT_STATES
    """JointState topic of the true joint state (a simulated log's); absent on a real robot's log."""
    joint_names: tuple[str, ...] | None = None
    """The 7 arm joints in chain order, then the 2 fingers, matched by these exact names (a ``--urdf`` robot's:
    :attr:`gsc_replay.robot.RobotDescription.joint_names`); None: by :func:`match_joints`'s patterns."""

    @classmethod
    def from_remaps(cls, remaps: Iterable[str] = (), joint_topic: str | None = None) -> TopicMap:
        """The map of ``--remap TOPIC=LOG_TOPIC`` options (TOPIC one of :data:`REMAPPABLE`) and ``--joint-topic``.

        Raises:
            ConfigError: a remap that is not ``TOPIC=LOG_TOPIC``, a TOPIC the toolkit does not read, a TOPIC
                remapped twice, or a joint topic that ``--joint-topic`` and ``--remap`` name differently.
        """
        chosen: dict[str, str] = {}
        for spec in remaps:
            ours, eq, theirs = str(spec).partition("=")
            ours, theirs = ours.strip(), theirs.strip()
            if not eq or not ours or not theirs:
                raise ConfigError(f"--remap {spec!r} is not TOPIC=LOG_TOPIC (e.g. "
                                  f"{T.TOPIC_GRIPPER_WIDTH}=/franka_gripper/joint_states)")
            if ours not in REMAPPABLE:
                raise ConfigError(f"--remap {spec}: {ours} is not a topic gsc-replay reads; remap one of "
                                  f"{', '.join(REMAPPABLE)}")
            if ours in chosen and chosen[ours] != theirs:
                raise ConfigError(f"--remap names {ours} twice ({chosen[ours]}, {theirs})")
            chosen[ours] = theirs
        given = chosen.get(T.TOPIC_JOINT_STATES)
        if joint_topic is not None and given is not None and given != joint_topic:
            raise ConfigError(f"--joint-topic {joint_topic} and --remap {T.TOPIC_JOINT_STATES}={given} name two "
                              "joint topics; give one")
        values: dict[str, Any] = {REMAPPABLE[ours]: theirs for ours, theirs in chosen.items()}
        if joint_topic is not None:
            values["joints"] = joint_topic
        return cls(**values)

    def remapped(self) -> dict[str, str]:
        """The toolkit's topic -> the log's, for every topic read under another name."""
        return {ours: getattr(self, f) for ours, f in REMAPPABLE.items() if getattr(self, f) not in (None, ours)}


def _base_type(msgtype: str) -> str:
    """``pkg/msg/Name`` and ``pkg/Name`` (a ROS 1 schema's spelling) alike."""
    return msgtype.replace("/msg/", "/")


def is_type(msgtype: str, *wanted: str) -> bool:
    """Whether a topic's type is one of ``wanted`` (ROS 1 and ROS 2 spellings alike)."""
    return _base_type(msgtype) in {_base_type(w) for w in wanted}


def check_topics(have: dict[str, str], topics: TopicMap, path: Path) -> None:
    """Refuse, before any message is read, a remapped topic the log lacks and a topic of a type its input does
    not take (:data:`READ_TYPES`), naming the log's topics or the type expected.

    Raises:
        TopicError: one line.
    """
    remapped = topics.remapped()
    for ours, f in REMAPPABLE.items():
        topic = getattr(topics, f)
        if topic is None:
            continue
        named = f" (remapped from {ours})" if ours in remapped else ""
        if topic not in have:
            if named:
                raise TopicError(f"{path.name} has no topic {topic}{named}; its topics: "
                                 f"{', '.join(sorted(have)) or 'none'}")
            continue
        want = READ_TYPES[f]
        if not is_type(have[topic], *want):
            raise TopicError(f"topic {topic}{named} is {have[topic]}, not {' or '.join(want)}")


@dataclass
class Trajectory:
    """A log on the slot grid. ``T`` slots; optional signals are None when the log lacks them.

    Shapes and units: ``t_ns (T,)`` int64; ``q``, ``dq`` ``(T, 7)`` rad, rad/s;
    ``tau (T, 7)`` N m; ``gripper_width (T,)`` m; ``gripper_closed (T,)`` bool;
    ``force (T, 3)`` N (the contact force f_t); ``object_position (T, 3)`` m;
    ``phase (T,)`` int codes into ``phase_names``; ``q_true``, ``dq_true`` ``(T, 7)`` the true joint state
    (a simulated log's truth topic), None without one, or when it does not match the readings (then
    ``truth_problem`` says how).
    """

    t_ns: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    tau: np.ndarray | None = None
    gripper_width: np.ndarray | None = None
    gripper_closed: np.ndarray | None = None
    force: np.ndarray | None = None
    object_position: np.ndarray | None = None
    phase: np.ndarray | None = None
    phase_names: tuple[str, ...] = ()
    metadata: dict[str, str] = field(default_factory=dict)
    source: dict = field(default_factory=dict)
    q_true: np.ndarray | None = None
    dq_true: np.ndarray | None = None
    truth_problem: str | None = None

    @property
    def n_slots(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def task(self) -> str | None:
        return self.metadata.get("task")

    def missing_for_fs(self) -> list[str]:
        """The inputs Feature Selection needs that this log lacks."""
        need = {"contact force": self.force, "gripper state": self.gripper_closed, "gripper width": self.gripper_width}
        return [k for k, v in need.items() if v is None]

    def head(self, n: int | None) -> Trajectory:
        """The first ``n`` slots (the whole trajectory for None): for quick runs and smoke tests."""
        if n is None or n >= self.n_slots:
            return self
        arrays = ("t_ns", "q", "dq", "tau", "gripper_width", "gripper_closed", "force", "object_position", "phase",
                  "q_true", "dq_true")
        cut: dict[str, Any] = {k: (getattr(self, k)[:n] if getattr(self, k) is not None else None) for k in arrays}
        return Trajectory(**cut, phase_names=self.phase_names, metadata=self.metadata,
                          source={**self.source, "head_slots": n}, truth_problem=self.truth_problem)

    def phase_labels(self) -> np.ndarray | None:
        if self.phase is None:
            return None
        return np.asarray(self.phase_names, dtype=object)[self.phase]

    def to_pandas(self):
        """A DataFrame view, one row per slot (time in seconds from the first slot)."""
        import pandas as pd  # noqa: PLC0415 - heavy (~0.2-0.4 s), and only this view needs it

        cols = {"t_s": (self.t_ns - self.t_ns[0]) / 1e9}
        for k in range(7):
            cols[f"q{k + 1}"] = self.q[:, k]
        for k in range(7):
            cols[f"dq{k + 1}"] = self.dq[:, k]
        if self.tau is not None:
            for k in range(7):
                cols[f"tau{k + 1}"] = self.tau[:, k]
        if self.gripper_width is not None:
            cols["gripper_width"] = self.gripper_width
        if self.gripper_closed is not None:
            cols["gripper_closed"] = self.gripper_closed
        if self.force is not None:
            for k, a in enumerate("xyz"):
                cols[f"f{a}"] = self.force[:, k]
        if self.phase is not None:
            cols["phase"] = self.phase_labels()
        return pd.DataFrame(cols, index=pd.Index(np.arange(self.n_slots), name="slot"))


# --- resampling -----------------------------------------------------------------


def slot_grid(t_src: np.ndarray, slot_ns: int = SLOT_NS, max_slots: int = MAX_SLOTS) -> np.ndarray:
    """The slot times from the first to the last sample.

    Raises:
        LogFormatError: the grid would have more than ``max_slots`` slots (checked before allocating).
    """
    n = int((int(t_src[-1]) - int(t_src[0])) // slot_ns) + 1
    if n > max_slots:
        raise LogFormatError(f"the log spans {(n - 1) * slot_ns / 1e9:.3f} s, {n} slots of {slot_ns / 1e6:g} ms; "
                             f"at most {max_slots} slots are replayed: cut the log into shorter ones")
    return int(t_src[0]) + np.arange(n, dtype=np.int64) * slot_ns


def resample_linear(t_src: np.ndarray, values: np.ndarray, t_grid: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``values (N, ...)`` sampled at ``t_src`` onto ``t_grid`` (held at the ends)."""
    t_src = np.asarray(t_src, dtype=np.int64)
    values = np.asarray(values, dtype=float)
    if t_src.shape == t_grid.shape and np.array_equal(t_src, t_grid):
        return values  # already on the grid: no copy (long logs)
    i = np.clip(np.searchsorted(t_src, t_grid, side="right") - 1, 0, len(t_src) - 1)
    j = np.minimum(i + 1, len(t_src) - 1)
    span = (t_src[j] - t_src[i]).astype(float)
    w = np.where(span > 0, (t_grid - t_src[i]) / np.where(span > 0, span, 1.0), 0.0)
    w = np.clip(w, 0.0, 1.0).reshape((-1,) + (1,) * (values.ndim - 1))
    return values[i] * (1 - w) + values[j] * w


def resample_hold(t_src: np.ndarray, values: np.ndarray, t_grid: np.ndarray) -> np.ndarray:
    """Zero-order hold: the last sample at or before each slot (the first sample before the log starts)."""
    i = np.clip(np.searchsorted(np.asarray(t_src, dtype=np.int64), t_grid, side="right") - 1, 0, len(t_src) - 1)
    return np.asarray(values)[i]


def find_gaps(t_src: np.ndarray, factor: float = GAP_FACTOR) -> tuple[float, list[dict]]:
    """Median step (ms) and the steps longer than ``factor`` x the median."""
    steps = np.diff(np.asarray(t_src, dtype=np.int64))
    if steps.size == 0:
        return 0.0, []
    med = float(np.median(steps))
    big = np.flatnonzero(np.greater(steps, factor * med))
    t0 = int(t_src[0])
    return med / 1e6, [{"start_s": (int(t_src[k]) - t0) / 1e9, "length_ms": float(steps[k]) / 1e6} for k in big]


# --- reading ----------------------------------------------------------------------


def check_gaps(stamps: np.ndarray, topic: str, max_gap_s: float = MAX_GAP_S) -> None:
    """Refuse a step between samples longer than ``max_gap_s``, naming where it is and how long.

    Raises:
        LogFormatError: the first such gap, with the message number and its time from the first sample.
    """
    steps = np.diff(np.asarray(stamps, dtype=np.int64))
    long_ = np.flatnonzero(np.greater(steps, max_gap_s * 1e9))
    if long_.size:
        k = int(long_[0])
        t0 = int(stamps[0])
        raise LogFormatError(
            f"{topic} has a gap of {steps[k] / 1e9:.3f} s after message {k} (t = {(int(stamps[k]) - t0) / 1e9:.3f} s "
            f"to {(int(stamps[k + 1]) - t0) / 1e9:.3f} s); gaps longer than {max_gap_s:g} s are not bridged: split the "
            "log at the gap"
        )


def log_kind(path: str | os.PathLike) -> str:
    """``"mcap"``, ``"rosbag2"`` (a ``.db3`` or bag directory) or ``"ros1"`` (a ``.bag``), as the loader reads it.

    Raises:
        LogFormatError: not a log of these kinds.
    """
    return _kind(Path(path))


def _kind(path: Path) -> str:
    require_log_path(path)
    if path.is_dir():
        if (path / "metadata.yaml").exists():
            return "rosbag2"
        raise LogFormatError(f"{path} is a directory without metadata.yaml, not a rosbag2 bag")
    if not path.exists():
        raise LogFormatError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".mcap":
        return "mcap"
    if suffix == ".db3":
        return "rosbag2"
    if suffix == ".bag":
        return "ros1"
    with open(path, "rb") as f:
        head = f.read(13)
    if head.startswith(b"\x89MCAP"):
        return "mcap"
    if head.startswith(b"#ROSBAG V2.0"):
        return "ros1"
    raise LogFormatError(
        f"{path}: unsupported log type; give an .mcap file, a .db3 or rosbag2 directory, or a ROS 1 .bag"
    )


def log_topics(path: str | os.PathLike) -> dict[str, str]:
    """A log's topics and their types, from its index (MCAP) or connections (bags); no message is read."""
    path = Path(path)
    if _kind(path) == "mcap":
        return {c.topic: c.msgtype for c in R.read_index(path).channels.values()}
    return dict(bags.bag_topics(path))


def match_joints(names, expected: tuple[str, ...] | None = None) -> tuple[list[int], list[int]]:
    """Columns of the 7 arm joints (in order) and of the 2 fingers (may be empty), matched by name.

    Any prefix is accepted (``panda_joint1``, ``fr3_joint1``, ``arm/joint1``); with ``expected`` (a ``--urdf``
    robot's 7 arm joints then its 2 fingers) those exact names instead.

    Raises:
        TopicError: the arm joints cannot all be found, or one is found twice.
    """
    if expected is not None:
        return _match_exact(list(names), expected)
    arm: dict[int, list[int]] = {}
    fingers: dict[int, list[int]] = {}
    for col, name in enumerate(names):
        if m := _FINGER_RE.match(name):
            fingers.setdefault(int(m.group(1)), []).append(col)
        elif m := _ARM_RE.match(name):
            arm.setdefault(int(m.group(1)), []).append(col)
    missing = [k for k in range(1, 8) if k not in arm]
    twice = [k for k, v in arm.items() if len(v) > 1]
    if missing or twice:
        problem = f"no joint{missing[0]}" if missing else f"joint{twice[0]} appears {len(arm[twice[0]])} times"
        raise TopicError(
            f"the log's joints do not match the 7-joint Panda model ({problem}); joints in the log: "
            f"{', '.join(names) or 'none'}; expected names ending in joint1 ... joint7"
        )
    finger_cols = [fingers[k][0] for k in (1, 2) if k in fingers and len(fingers[k]) == 1]
    return [arm[k][0] for k in range(1, 8)], finger_cols if len(finger_cols) == 2 else []


def _match_exact(names: list[str], expected: tuple[str, ...]) -> tuple[list[int], list[int]]:
    """:func:`match_joints` by the exact names of a ``--urdf`` robot: every arm joint once, the fingers both
    once or left out."""
    arm, fingers = expected[:7], expected[7:]
    for name in arm:
        if names.count(name) != 1:
            problem = "is not among" if name not in names else f"appears {names.count(name)} times in"
            raise TopicError(f"joint {name} of the --urdf robot {problem} the log's joints: "
                             f"{', '.join(names) or 'none'}")
    finger_cols = [names.index(n) for n in fingers if names.count(n) == 1]
    return [names.index(n) for n in arm], finger_cols if len(finger_cols) == 2 else []


def check_task(task: str | None) -> None:
    """Refuse a task FS has no algorithm for.

    Raises:
        ConfigError: naming the tasks.
    """
    if task is not None and task not in TASKS:
        raise ConfigError(f"unknown task {task!r}; tasks: {', '.join(TASKS)}")


def load_trajectory(path: str | os.PathLike, topics: TopicMap = TopicMap(), slot_ns: int = SLOT_NS,
                    max_gap_s: float = MAX_GAP_S, task: str | None = None) -> Trajectory:
    """Read a log and put it on the slot grid (see the module docstring for the method).

    Args:
        topics: where the log keeps each input (see :meth:`TopicMap.from_remaps`).
        max_gap_s: the longest step between joint-state samples bridged by interpolation.
        task: the task the log records, for a log whose metadata does not say (a robot's bag).

    Raises:
        ConfigError: an unknown task, or one other than the log's metadata names.
        LogFormatError: unreadable file, bad timestamps, NaN/inf values, a gap longer than ``max_gap_s``, a
            log longer than :data:`MAX_SLOTS` slots.
        TopicError: no or ambiguous joint topic; joints that do not match the Panda; a remapped topic the log
            lacks; a topic of another type than its input takes.
    """
    check_task(task)
    path = Path(path)
    kind = _kind(path)
    src, own_task = _open_source(path, kind, topics, task)
    # a gripper's joint states read as its width are not the arm's, unless they are /joint_states itself
    joint_topic = _pick_joint_topic(src.topics, topics.joints, path,
                                    exclude={topics.truth, topics.gripper_width} - {T.TOPIC_JOINT_STATES})
    js = src.joint_states(joint_topic, topics.joint_names)
    if len(js.log_time_ns) == 0:
        raise TopicError(f"topic {joint_topic} has no messages")
    arm, fingers = match_joints(js.names, topics.joint_names)

    stamps, keep, dropped = _joint_stamps(js, joint_topic)
    pos = _rows(js.position, keep)
    q_src = _arm_angles(js, pos, arm, stamps, joint_topic)
    check_gaps(stamps, joint_topic, max_gap_s)
    grid = slot_grid(stamps, slot_ns)
    dt = slot_ns / 1e9
    q = resample_linear(stamps, q_src, grid)
    dq, velocity_source = _arm_velocities(js, keep, arm, stamps, q, grid, dt, joint_topic)
    tau = _arm_torques(js, keep, arm, stamps, grid, joint_topic)
    width = _own_finger_width(pos, fingers, stamps, grid, joint_topic)
    med_ms, gaps = find_gaps(stamps)
    metadata = src.metadata if task is None else {**src.metadata, "task": task}
    traj = Trajectory(t_ns=grid, q=q, dq=dq, tau=tau, gripper_width=width, metadata=metadata)
    src.fill_optional(traj, topics, grid)
    truth_topic = _fill_joint_topics(traj, src, topics, joint_topic, js, stamps, grid)
    traj.source = _source_info(path=path, kind=kind, src=src, topics=topics, traj=traj, own_task=own_task,
                               joint_topic=joint_topic, js=js, dropped=dropped, med_ms=med_ms, gaps=gaps,
                               on_grid=len(stamps) == len(grid) and np.array_equal(stamps, grid),
                               velocity_source=velocity_source, truth_topic=truth_topic)
    return traj


def _open_source(path: Path, kind: str, topics: TopicMap,
                 task: str | None) -> tuple[_McapSource | _BagSource, str | None]:
    """The opened log (topics checked, ``task`` checked against its own) and the task its metadata names."""
    src: _McapSource | _BagSource = _McapSource(path) if kind == "mcap" else _BagSource(path)
    own_task = src.metadata.get("task")
    if task is not None and own_task is not None and task != own_task:
        raise ConfigError(f"{path.name} records task {own_task}; --task {task} names another")
    check_topics(src.topics, topics, path)
    if topics.joint_names is not None and src.robot_note:  # replayed through the --urdf robot, not the Panda
        src.warnings.remove(src.robot_note)
    return src, own_task


def _joint_stamps(js: JointStates, joint_topic: str) -> tuple[np.ndarray, np.ndarray, int]:
    """The joint states' times (header.stamp, else log time) without duplicates, the kept mask, the dropped count."""
    use_stamps = bool(np.all(js.stamp_ns > 0))
    if use_stamps:
        check_clocks(js.stamp_ns, js.log_time_ns, joint_topic)
    stamps = js.stamp_ns if use_stamps else js.log_time_ns
    return _clean_times(stamps, joint_topic)


def _arm_angles(js: JointStates, pos: np.ndarray, arm: list[int], stamps: np.ndarray,
                joint_topic: str) -> np.ndarray:
    """The arm's joint angles of the kept messages, checked finite and within :data:`LIMITS`."""
    q_src = _cols(pos, arm)
    limit, unit = LIMITS["position"]
    bad = ~(np.abs(q_src) <= limit)  # NaN compares False: bad too
    if bad.any():
        i = int(np.argmax(bad.any(axis=1)))
        raise LogFormatError(
            f"joint angle of {js.names[arm[int(np.argmax(bad[i]))]]} is {q_src[i][bad[i]][0]} in message {i} "
            f"of {joint_topic} (t = {(stamps[i] - stamps[0]) / 1e9:.4f} s); values must be finite and within "
            f"±{limit:g} {unit}"
        )
    return q_src


def _arm_velocities(js: JointStates, keep: np.ndarray, arm: list[int], stamps: np.ndarray, q: np.ndarray,
                    grid: np.ndarray, dt: float, joint_topic: str) -> tuple[np.ndarray, str]:
    """The arm's joint velocities on the grid (checked against :data:`LIMITS`) and where they come from."""
    vel = _cols(_rows(js.velocity, keep), arm)
    velocity_source = "log"
    # NaN marks a value the log lacks (the velocities are then estimated, the torques left out); an infinity or
    # a value beyond the limits is damage
    check_values(stamps, np.nan_to_num(vel, nan=0.0, posinf=np.inf, neginf=-np.inf), joint_topic, "velocity",
                 [js.names[c] for c in arm])
    if np.all(np.isfinite(vel)):
        dq = resample_linear(stamps, vel, grid)
    else:
        dq = np.gradient(q, dt, axis=0) if len(grid) > 1 else np.zeros_like(q)
        velocity_source = "central differences of the resampled angles"
    return dq, velocity_source


def _arm_torques(js: JointStates, keep: np.ndarray, arm: list[int], stamps: np.ndarray, grid: np.ndarray,
                 joint_topic: str) -> np.ndarray | None:
    """The arm's joint torques on the grid (checked against :data:`LIMITS`), or None when the log lacks some."""
    eff = _cols(_rows(js.effort, keep), arm)
    check_values(stamps, np.nan_to_num(eff, nan=0.0, posinf=np.inf, neginf=-np.inf), joint_topic, "effort",
                 [js.names[c] for c in arm])
    return resample_linear(stamps, eff, grid) if np.all(np.isfinite(eff)) else None


def _own_finger_width(pos: np.ndarray, fingers: list[int], stamps: np.ndarray, grid: np.ndarray,
                      joint_topic: str) -> np.ndarray | None:
    """The gripper width on the grid from the joint topic's own finger positions, or None without them."""
    if fingers:
        fw = pos[:, fingers].sum(axis=1)
        if np.all(np.isfinite(fw)):
            check_values(stamps, fw, joint_topic, "gripper_width", ["finger positions (their sum)"])
            return resample_linear(stamps, fw, grid)
    return None


def _fill_joint_topics(traj: Trajectory, src: _McapSource | _BagSource, topics: TopicMap, joint_topic: str,
                       js: JointStates, stamps: np.ndarray, grid: np.ndarray) -> str | None:
    """The truth topic read into ``traj`` (None without one), after the width from a JointState width topic."""
    width_topic = topics.gripper_width
    if width_topic in src.topics and is_type(src.topics[width_topic], T.JOINT_STATE):
        if width_topic == joint_topic:
            # the joint topic's own fingers gave the width above; without them: refused
            _finger_columns(js.names, topics.joint_names)
        else:
            traj.gripper_width = _finger_width(src.finger_states(width_topic, topics.joint_names), width_topic,
                                               grid, topics.joint_names)
    truth_topic = topics.truth if topics.truth in src.topics and topics.truth != joint_topic else None
    if truth_topic is not None:
        _fill_truth(traj, src.joint_states(truth_topic, topics.joint_names), truth_topic, js.names, stamps, grid,
                    topics.joint_names)
    return truth_topic


def _source_info(*, path: Path, kind: str, src: _McapSource | _BagSource, topics: TopicMap, traj: Trajectory,
                 own_task: str | None, joint_topic: str, js: JointStates, dropped: int, med_ms: float,
                 gaps: list[dict], on_grid: bool, velocity_source: str, truth_topic: str | None) -> dict[str, Any]:
    """The ``Trajectory.source`` record: where the log came from and how it was put on the grid."""
    return {
        "path": str(path),
        "format": kind,
        "joint_topic": joint_topic,
        "remapped": topics.remapped(),
        "task": traj.task,
        "task_from": None if traj.task is None else "the log's metadata" if own_task is not None else "given",
        "joint_names": list(js.names),
        "messages": len(js.log_time_ns),
        "duplicates_dropped": dropped,
        "timestamps": "header.stamp" if np.all(js.stamp_ns > 0) else "log time",
        "median_step_ms": med_ms,
        "gaps": gaps,
        "resampled": not on_grid,
        "method": "on the slot grid already" if on_grid
        else "linear (angles, velocities, torques, force, width); zero-order hold (gripper, phase)",
        "velocity": velocity_source,
        "missing_for_fs": traj.missing_for_fs(),
        "truth_topic": truth_topic,
        "truth_problem": traj.truth_problem,
        "truncated": src.truncated,
        "warnings": src.warnings,
    }


def _fill_truth(traj: Trajectory, tjs: JointStates, topic: str, names, stamps: np.ndarray,
                grid: np.ndarray, expected: tuple[str, ...] | None = None) -> None:
    """Put the truth topic on the grid as ``traj.q_true``/``dq_true``, or say in ``traj.truth_problem`` why it
    cannot be the readings' reference: other joint names, other timestamps (a reading without its true state,
    which another length implies), values that are not finite."""
    problem = None
    t_stamps = tjs.stamp_ns if len(tjs.stamp_ns) and np.all(tjs.stamp_ns > 0) else tjs.log_time_ns
    if tuple(tjs.names) != tuple(names):
        problem = (f"truth topic {topic} names the joints {', '.join(tjs.names) or 'none'}; the readings name "
                   f"{', '.join(names)}")
    elif len(t_stamps) == 0 or np.any(np.diff(t_stamps) <= 0):
        problem = f"truth topic {topic} has {len(t_stamps)} messages whose timestamps do not increase"
    else:
        missing = ~np.isin(stamps, t_stamps)
        if missing.any():
            i = int(np.argmax(missing))
            problem = (f"truth topic {topic} has {len(t_stamps)} messages and lacks the true state of "
                       f"{int(missing.sum())} of the {len(stamps)} readings (the first at t = "
                       f"{(stamps[i] - stamps[0]) / 1e9:.3f} s); its timestamps must include every reading's")
    if problem is None:
        arm, _ = match_joints(tjs.names, expected)
        q_t, v_t = _cols(tjs.position, arm), _cols(tjs.velocity, arm)
        if not (np.all(np.isfinite(q_t)) and np.all(np.isfinite(v_t))):
            problem = f"truth topic {topic} has values that are not finite numbers"
        else:
            traj.q_true = resample_linear(t_stamps, q_t, grid)
            traj.dq_true = resample_linear(t_stamps, v_t, grid)
    traj.truth_problem = problem


def _finger_columns(names, expected: tuple[str, ...] | None = None) -> list[int]:
    """The two finger joints' columns of a JointState topic read for the gripper width (``expected``: a
    ``--urdf`` robot's joints, whose last two are its fingers, named exactly).

    Raises:
        TopicError: the topic has not exactly one ``*finger_joint1`` and one ``*finger_joint2`` (one of each of
            the ``--urdf`` robot's fingers).
    """
    if expected is not None:
        names = list(names)
        if any(names.count(n) != 1 for n in expected[7:]):
            raise TopicError(f"a JointState topic read as {T.TOPIC_GRIPPER_WIDTH} needs the --urdf robot's fingers "
                             f"{' and '.join(expected[7:])} once each (the width is their sum); its joints: "
                             f"{', '.join(names) or 'none'}")
        return [names.index(n) for n in expected[7:]]
    fingers: dict[int, list[int]] = {}
    for col, name in enumerate(names):
        if m := _FINGER_RE.match(name):
            fingers.setdefault(int(m.group(1)), []).append(col)
    if sorted(fingers) != [1, 2] or any(len(v) != 1 for v in fingers.values()):
        raise TopicError(f"a JointState topic read as {T.TOPIC_GRIPPER_WIDTH} needs one finger_joint1 and one "
                         f"finger_joint2 (the width is their sum); its joints: {', '.join(names) or 'none'}")
    return [fingers[1][0], fingers[2][0]]


def _finger_width(js: JointStates, topic: str, grid: np.ndarray,
                  expected: tuple[str, ...] | None = None) -> np.ndarray | None:
    """The gripper width (the sum of the two finger positions) of a JointState topic, placed by log time like
    every topic but the joint states; None without messages."""
    if not len(js.log_time_ns):
        return None
    cols = _finger_columns(js.names, expected)
    width = js.position[:, cols].sum(axis=1)
    check_values(js.log_time_ns, width, topic, "gripper_width", ["finger positions (their sum)"])
    return resample_linear(js.log_time_ns, width, grid)


def _rows(a: np.ndarray, keep: np.ndarray) -> np.ndarray:
    return a if keep.all() else a[keep]


def _cols(a: np.ndarray, cols: list[int]) -> np.ndarray:
    """Columns of ``a``; a view when they are consecutive (no copy of a long log)."""
    if cols == list(range(cols[0], cols[0] + len(cols))):
        return a[:, cols[0] : cols[0] + len(cols)]
    return a[:, cols]


def _joint_columns(names, expected: tuple[str, ...] | None = None) -> list[int]:
    """Arm joints in order, then the fingers: what a trajectory keeps of a JointState topic."""
    arm, fingers = match_joints(names, expected)
    return arm + fingers


def check_clocks(stamp_ns: np.ndarray, log_time_ns: np.ndarray, topic: str) -> None:
    """Refuse joint states whose ``header.stamp`` and log time run on different clocks: farther apart than
    :data:`CLOCK_OFFSET_MAX_S`, or an offset that varies by more than :data:`CLOCK_JITTER_MAX_S`.

    The joint states are placed by their stamps and every other topic by its log time (a Bool or a Float64 has
    no stamp), so two clocks would put them out of step (FS would see the gripper and the force at other slots
    than the arm's motion) and would stretch the replay file's time line.

    Raises:
        LogFormatError: one line giving the offset's range, both clocks and what a repair would use.
    """
    if not len(stamp_ns):
        return
    d = np.asarray(stamp_ns, dtype=np.int64) - np.asarray(log_time_ns, dtype=np.int64)
    lo, hi = int(d.min()), int(d.max())
    if max(abs(lo), abs(hi)) <= CLOCK_OFFSET_MAX_S * 1e9 and hi - lo <= CLOCK_JITTER_MAX_S * 1e9:
        return
    raise LogFormatError(
        f"{topic}: header.stamp and log time run on different clocks (stamp - log time goes from {lo / 1e9:+.3f} s "
        f"to {hi / 1e9:+.3f} s; they may differ by {CLOCK_OFFSET_MAX_S:g} s and vary by "
        f"{CLOCK_JITTER_MAX_S * 1e3:.0f} ms at most), so the joint states, placed by header.stamp, and the other "
        "topics, placed by log time, would be out of step; a repair would stamp every message with its log time, "
        "the clock every topic has")


def check_values(t_ns: np.ndarray, values: np.ndarray, topic: str, field: str, names: list[str] | None = None,
                 kind: str | None = None) -> None:
    """Refuse a NaN, an infinity or a magnitude beyond :data:`LIMITS` ``[kind]`` in one topic's values
    (``(N,)`` or ``(N, k)``, message by message).

    Args:
        t_ns: the messages' times.
        values: the field's values.
        topic: the topic, for the message.
        field: the message field, for the message (and the limit's key unless ``kind`` is given).
        names: what each column is (joint names).
        kind: the key of :data:`LIMITS` (default ``field``).

    Raises:
        LogFormatError: naming the topic, the field (and column), the message and its time.
    """
    limit, unit = LIMITS[kind or field]
    v = np.asarray(values, dtype=float)
    v2 = v.reshape(len(v), -1)
    bad = ~(np.abs(v2) <= limit)
    if not bad.any():
        return
    i = int(np.argmax(bad.any(axis=1)))
    col = int(np.argmax(bad[i]))
    which = f" ({names[col]})" if names and col < len(names) else f"[{col}]" if v2.shape[1] > 1 else ""
    t = np.asarray(t_ns, dtype=np.int64)
    raise LogFormatError(
        f"{topic}: field {field}{which} is {float(v2[i, col])!r} in message {i} (t = {(t[i] - t[0]) / 1e9:.4f} s); "
        f"values must be finite and within ±{limit:g} {unit}")


def _clean_times(stamps: np.ndarray, topic: str):
    stamps = np.asarray(stamps, dtype=np.int64)
    steps = np.diff(stamps)
    back = np.flatnonzero(steps < 0)
    if back.size:
        i = int(back[0]) + 1
        raise LogFormatError(
            f"timestamps of {topic} go backwards at message {i} ({stamps[i - 1]} then {stamps[i]} ns); "
            "a log's samples must be in time order"
        )
    keep = np.r_[True, steps > 0]
    return stamps[keep], keep, int((~keep).sum())


def _pick_joint_topic(topics: dict[str, str], wanted: str | None, path: Path,
                      exclude: Iterable[str] = (T.TOPIC_TRUTH_JOINT_STATES,)) -> str:
    """The JointState topic of the readings: ``wanted``, else /joint_states, else the only one not in
    ``exclude`` (the truth topic, a gripper's joint states read as its width)."""
    js_types = {T.JOINT_STATE, "sensor_msgs/JointState"}
    if wanted is not None:
        if wanted not in topics:
            raise TopicError(f"{path.name} has no topic {wanted}; topics: {', '.join(sorted(topics)) or 'none'}")
        if topics[wanted] not in js_types:
            raise TopicError(f"topic {wanted} is {topics[wanted]}, not {T.JOINT_STATE}")
        return wanted
    skip = set(exclude)
    candidates = [t for t, ty in topics.items() if ty in js_types and t not in skip]
    if T.TOPIC_JOINT_STATES in candidates:
        return T.TOPIC_JOINT_STATES
    if len(candidates) == 1:
        return candidates[0]
    if not candidates:
        raise TopicError(f"{path.name} has no {T.JOINT_STATE} topic; topics: {', '.join(sorted(topics)) or 'none'}")
    raise TopicError(
        f"{path.name} has several JointState topics ({', '.join(sorted(candidates))}); choose one with --joint-topic"
        f" (or --remap {T.TOPIC_JOINT_STATES}=TOPIC)"
    )


class _McapSource:
    def __init__(self, path: Path):
        self.R = R
        self.truncated = False
        try:
            self.index = R.read_index(path)  # an MCAP written without chunking too: read record by record
        except LogFormatError as exc:
            R.check_magic(path)
            raise LogFormatError(
                f"{path.name} is truncated or damaged ({exc}); replay needs a complete file: "
                f"`gsc-replay inspect {path}` shows what is readable"
            ) from None
        self.metadata = R.episode_metadata(self.index)
        self.topics = {c.topic: c.msgtype for c in self.index.channels.values()}
        self.warnings: list[str] = []
        self.robot_note: str | None = None  # a /robot_description that is not a Panda's
        if T.TOPIC_ROBOT_DESCRIPTION in self.topics:
            urdf = first_string(self.index, T.TOPIC_ROBOT_DESCRIPTION)
            self.robot_note = foreign_robot(urdf) if urdf is not None else None
            if self.robot_note:
                self.warnings.append(self.robot_note)

    def joint_states(self, topic: str, expected: tuple[str, ...] | None = None) -> JointStates:
        if expected is None:
            return self.R.read_joint_states(self.index, topic, columns=_joint_columns)
        return self.R.read_joint_states(self.index, topic, columns=lambda names: _joint_columns(names, expected))

    def finger_states(self, topic: str, expected: tuple[str, ...] | None = None) -> JointStates:
        """A JointState topic's two finger joints (a gripper's joint states, read as its width)."""
        if expected is None:
            return self.R.read_joint_states(self.index, topic, columns=_finger_columns)
        return self.R.read_joint_states(self.index, topic, columns=lambda names: _finger_columns(names, expected))

    # (TopicMap field, decoded field, Trajectory attribute, resampling)
    _VECTORS = (
        ("contact_force", "force", "force", "linear"),
        ("gripper_closed", "data", "gripper_closed", "hold"),
        ("gripper_width", "data", "gripper_width", "linear"),
        ("object_pose", "position", "object_position", "linear"),
    )

    def fill_optional(self, traj: Trajectory, topics: TopicMap, grid: np.ndarray) -> None:
        R = self.R
        have = self.topics
        for topic_field, key, attr, how in self._VECTORS:
            topic = getattr(topics, topic_field)
            if topic not in have or is_type(have[topic], T.JOINT_STATE):  # a gripper's joints: see load_trajectory
                continue
            t, d = R.read_vector_topic(self.index, topic)
            if not len(t):
                continue
            values = d[key]
            if key == "data":
                values = values.ravel()
            if how == "linear":
                check_values(t, values, topic, key, kind=attr)
            if how == "hold":
                setattr(traj, attr, resample_hold(t, values != 0, grid))
            else:
                setattr(traj, attr, resample_linear(t, values, grid))
        if topics.phase in have:
            t, labels = R.read_string_topic(self.index, topics.phase)
            _fill_phase(traj, t, labels, self.metadata, grid)


def _fill_phase(traj: Trajectory, t: np.ndarray, labels: list[str], metadata: dict[str, str],
                grid: np.ndarray) -> None:
    """The phase labels on the grid (zero-order hold), coded in the order the metadata lists them, else in the
    order they first occur; left out when a label is not among the metadata's."""
    if not len(t):
        return
    names = tuple(metadata.get("phases", "").split(",")) if metadata.get("phases") else ()
    names = names or tuple(dict.fromkeys(labels))
    codes = np.array([names.index(x) if x in names else -1 for x in labels])
    if np.all(codes >= 0):
        traj.phase = resample_hold(t, codes, grid)
        traj.phase_names = names


def first_string(index: R.LogIndex, topic: str) -> str | None:
    """The first message of a ``std_msgs/msg/String`` topic, decoding only the chunk that holds it: a log may
    carry a latched topic's message any number of times (thousands of copies of a large URDF take a few MB of
    zstd), and only the first is used.

    Returns:
        The string; None when the topic has no message.

    Raises:
        LogFormatError: the chunk is damaged, or the message is not a string of valid UTF-8 (naming it).
    """
    parts = R.iter_topic(index, topic, batch=1)
    try:
        part = next(parts, None)
    finally:
        parts.close()
    if part is None or not len(part):
        return None
    try:
        return cdr.decode_string(part.payload(0))
    except LogFormatError as exc:
        raise LogFormatError(f"{index.path.name}: message 0 of {topic} (log time {int(part.log_time_ns[0])} ns): "
                             f"{exc}") from None


_PANDA_RE = re.compile(r"panda|fr3|franka", re.I)


def foreign_robot(urdf: str) -> str | None:
    """A warning when a log's ``/robot_description`` is not a Franka Panda's (the robot the twin models), else
    None. The joints were matched by name, so a foreign 7-joint arm would otherwise replay without a word."""
    try:
        root = ET.fromstring(urdf[: 10_000_000])
    except ET.ParseError:
        return "the log's /robot_description is not a readable URDF; replayed as a Franka Panda"
    name = root.get("name", "")
    if root.tag == "robot" and _PANDA_RE.search(name):
        return None
    return (f"the log's /robot_description is robot {name!r}, not a Franka Panda: its joints were matched by name "
            "and replayed through the Panda's dynamics, so the errors are not that robot's")


class _BagSource:
    def __init__(self, path: Path):
        self.bags = bags
        self.path = path
        self.topics = bags.bag_topics(path)
        self.warnings: list[str] = []
        self.metadata: dict[str, str] = {}
        self.truncated = False
        self.robot_note: str | None = None

    def joint_states(self, topic: str, expected: tuple[str, ...] | None = None) -> JointStates:
        return self.bags.joint_states_from_bag(self.path, topic)

    def finger_states(self, topic: str, expected: tuple[str, ...] | None = None) -> JointStates:
        """A JointState topic with every joint it names (the caller picks the fingers by name)."""
        return self.bags.joint_states_from_bag(self.path, topic)

    def fill_optional(self, traj: Trajectory, topics: TopicMap, grid: np.ndarray) -> None:
        b = self.bags
        have = self.topics
        if topics.contact_force in have:
            t, msgs = b.read_bag_topic(self.path, topics.contact_force)
            if len(t):
                f = np.array([[m.wrench.force.x, m.wrench.force.y, m.wrench.force.z] for m in msgs])
                check_values(t, f, topics.contact_force, "force")
                traj.force = resample_linear(t, f, grid)
        if topics.gripper_closed in have:
            t, msgs = b.read_bag_topic(self.path, topics.gripper_closed)
            if len(t):
                traj.gripper_closed = resample_hold(t, np.array([bool(m.data) for m in msgs]), grid)
        if topics.gripper_width in have and not is_type(have[topics.gripper_width], T.JOINT_STATE):
            t, msgs = b.read_bag_topic(self.path, topics.gripper_width)
            if len(t):
                w = np.array([float(m.data) for m in msgs])
                check_values(t, w, topics.gripper_width, "gripper_width")
                traj.gripper_width = resample_linear(t, w, grid)
        if topics.object_pose in have:
            t, msgs = b.read_bag_topic(self.path, topics.object_pose)
            if len(t):
                pos = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for m in msgs])
                check_values(t, pos, topics.object_pose, "position", kind="object_position")
                traj.object_position = resample_linear(t, pos, grid)
        if topics.phase in have:
            t, msgs = b.read_bag_topic(self.path, topics.phase)
            _fill_phase(traj, t, [str(m.data) for m in msgs], self.metadata, grid)
