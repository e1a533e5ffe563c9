"""A replay as ROS 2 messages: the log's own topics and, per variant, its digital twin (for Foxglove).

What a replay file holds (``gsc-replay replay LOG --mcap-out OUT.mcap``; ``gsc-replay serve`` streams the same
messages live): every topic of the log whose type has a standard ROS 2 form, message for message (an MCAP log's
copied, a ROS 1 or ROS 2 bag's carried as ROS 2 CDR under the same topics and log times); per variant ``v`` the
topics ``/twin/v/...`` of :data:`gsc_replay.logs.topics.TWIN_TOPIC_TYPES` (its joint states, the gripper state it
believes, its object, what was sent and delivered, its errors, FS's phase); its links on ``/tf`` as the frames
``v/panda_link0`` ... under ``world``; a metadata record ``gsc_replay.replay``. Every message is a standard ROS 2
type in the profile of our logs.

The messages are built from :func:`gsc_replay.replay.replay`'s per-slot callbacks (:class:`TwinRecorder`); this
module runs no slot loop of its own and changes no number of the replay. It writes files only through
:func:`gsc_replay.fsutil.atomic_write`.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gsc_replay import __version__, robot
from gsc_replay.env import RowSpec, StepResult, TwinState
from gsc_replay.errors import GscError
from gsc_replay.fsutil import atomic_write
from gsc_replay.logs import bags, cdr
from gsc_replay.logs import mcap_reader as R
from gsc_replay.logs import topics as T
from gsc_replay.logs.trajectory import Trajectory, log_kind
from gsc_replay.logs.writer import Stream, ros2msg_definition, write_streams
from gsc_replay.sim.features import FS_PHASES

REPLAY_FORMAT_VERSION = 1
"""Version of the replay file's layout (the ``gsc_replay.replay`` metadata record says which)."""


def variant_slug(name: str) -> str:
    """A variant's name as a ROS name component (``fs_periodic@4`` -> ``fs_periodic_4``)."""
    slug = re.sub(r"[^A-Za-z0-9_]", "_", name)
    return slug if slug and not slug[0].isdigit() else f"v_{slug}"


@dataclass
class TwinBlock:
    """Consecutive slots of one variant's twin: what the replay did and the twin's state after each slot."""

    variant: str
    slots: np.ndarray
    """``(k,)`` slot indices."""
    q: np.ndarray
    """``(k, 7)`` rad."""
    dq: np.ndarray
    """``(k, 7)`` rad/s."""
    closed: np.ndarray
    """``bool (k,)``: the gripper state the twin believes."""
    obj_pos: np.ndarray
    """``(k, 3)`` m."""
    nbytes: np.ndarray
    features: np.ndarray
    delivered: np.ndarray
    e_q: np.ndarray
    e_dq: np.ndarray
    obj_err: np.ndarray | None
    fs_phase: np.ndarray | None
    """int8 indices into ``FS_PHASES`` on variants that run FS, else None."""


class TwinRecorder:
    """:func:`~gsc_replay.replay.replay`'s ``on_start`` / ``on_slot``: keeps the rows of one channel seed.

    Each variant has one twin under one seed (Wired's one row stands for every seed). Every ``capacity``
    slots (and after the last) the buffered slots go to ``on_block`` as one :class:`TwinBlock` per variant.
    """

    def __init__(self, n_slots: int, seed: int, capacity: int,
                 on_block: Callable[[dict[str, TwinBlock]], object]) -> None:
        self.n, self.seed, self.capacity, self.on_block = n_slots, int(seed), max(1, int(capacity)), on_block
        self.rows: list[int] = []
        self.names: list[str] = []
        self.fs: list[bool] = []
        self.start = 0

    def on_start(self, rows: list[RowSpec]) -> None:
        picked = [(k, r) for k, r in enumerate(rows) if r.kind == "wired" or r.seed == self.seed]
        if not picked or len({r.variant for _, r in picked}) != len(picked):
            raise GscError(f"the replay has no single twin per variant under channel seed {self.seed}")
        self.rows = [k for k, _ in picked]
        self.names = [r.variant for _, r in picked]
        self.fs = [r.kind == "fs" for _, r in picked]
        r, c = len(self.rows), self.capacity
        self.buf = {"q": np.zeros((r, c, 7)), "dq": np.zeros((r, c, 7)), "closed": np.zeros((r, c), bool),
                    "obj_pos": np.zeros((r, c, 3)), "nbytes": np.zeros((r, c), np.int64),
                    "features": np.zeros((r, c), np.int8), "delivered": np.zeros((r, c), bool),
                    "e_q": np.zeros((r, c)), "e_dq": np.zeros((r, c)), "obj_err": np.zeros((r, c)),
                    "fs_phase": np.zeros((r, c), np.int8)}
        self.have_obj_err = False

    def on_slot(self, res: StepResult, state: TwinState) -> None:
        i, rows, b = res.t - self.start, self.rows, self.buf
        b["q"][:, i] = state.q[rows]
        b["dq"][:, i] = state.dq[rows]
        b["closed"][:, i] = state.gripper_closed[rows]
        b["obj_pos"][:, i] = state.obj_pos[rows]
        b["nbytes"][:, i] = res.nbytes[rows]
        b["features"][:, i] = res.features[rows]
        b["delivered"][:, i] = res.delivered[rows]
        b["e_q"][:, i] = res.e_q[rows]
        b["e_dq"][:, i] = res.e_dq[rows]
        if res.obj_err is not None:
            self.have_obj_err = True
            b["obj_err"][:, i] = res.obj_err[rows]
        b["fs_phase"][:, i] = res.fs_phase[rows]
        if i + 1 == self.capacity or res.t == self.n - 1:
            k = i + 1
            slots = np.arange(self.start, self.start + k, dtype=np.int64)
            blocks = {}
            for j, name in enumerate(self.names):
                blocks[name] = TwinBlock(
                    name, slots, b["q"][j, :k].copy(), b["dq"][j, :k].copy(), b["closed"][j, :k].copy(),
                    b["obj_pos"][j, :k].copy(), b["nbytes"][j, :k].copy(), b["features"][j, :k].copy(),
                    b["delivered"][j, :k].copy(), b["e_q"][j, :k].copy(), b["e_dq"][j, :k].copy(),
                    b["obj_err"][j, :k].copy() if self.have_obj_err else None,
                    b["fs_phase"][j, :k].copy() if self.fs[j] else None)
            self.start = res.t + 1
            self.on_block(blocks)


# --- encoding ----------------------------------------------------------------------------------------------


def _rows(a: np.ndarray) -> list[bytes]:
    blob, w = a.tobytes(), a.shape[1]
    return [blob[i : i + w] for i in range(0, len(blob), w)]


@dataclass(frozen=True)
class TwinScene:
    """What every variant's twin messages share: the log's grid, its gripper, the object and the URDF."""

    t_ns: np.ndarray
    log_closed: np.ndarray
    finger_m: np.ndarray
    """``(T,)`` m: the log's finger position (half its gripper width); the open travel without a width topic."""
    object_frame: str | None
    """The object's TF child frame in the log (None: no object model in the replay)."""

    @classmethod
    def of(cls, traj: Trajectory, have_obj: bool) -> TwinScene:
        n = traj.n_slots
        closed = traj.gripper_closed if traj.gripper_closed is not None else np.zeros(n, dtype=bool)
        finger = traj.gripper_width / 2 if traj.gripper_width is not None else np.full(n, robot.FINGER_MAX_M)
        frame = traj.metadata.get("object", "object") if have_obj else None
        return cls(np.asarray(traj.t_ns, dtype=np.int64), np.asarray(closed, bool), np.asarray(finger, float),
                   frame)


_JOINTS = robot.urdf_joints()
_DYNAMIC = [j for j in _JOINTS if j["type"] != "fixed"]
_STATIC = [j for j in _JOINTS if j["type"] == "fixed"]
_COL = {name: i for i, name in enumerate(robot.ALL_JOINTS)}


def twin_positions(block: TwinBlock, scene: TwinScene) -> np.ndarray:
    """``(k, 9)``: the twin's 7 arm joints and its fingers as drawn (see ``TWIN_TOPIC_DOCS``)."""
    s = block.slots
    agree = block.closed == scene.log_closed[s]
    finger = np.where(agree, scene.finger_m[s], np.where(block.closed, 0.0, robot.FINGER_MAX_M))
    return np.hstack([block.q, finger[:, None], finger[:, None]])


def encode_twin(block: TwinBlock, scene: TwinScene) -> dict[str, tuple[np.ndarray, list[bytes], np.ndarray]]:
    """Encode one variant's block: topic -> ``(log_time_ns, payloads, sequence)``; ``/tf`` every 10 slots."""
    v = variant_slug(block.variant)
    s = block.slots
    t = scene.t_ns[s]
    stamps = cdr.split_stamps(t)
    k = len(s)
    out: dict[str, tuple[np.ndarray, list[bytes], np.ndarray]] = {}

    def put(suffix: str, payloads: list[bytes]) -> None:
        out[T.twin_topic(v, suffix)] = (t, payloads, s)

    pos = twin_positions(block, scene)
    vel = np.hstack([block.dq, np.zeros((k, 2))])
    js = cdr.encode_joint_state(0, "", robot.ALL_JOINTS, np.zeros(9), np.zeros(9), [])
    put(T.TWIN_JOINT_STATES, _rows(cdr.bulk_encode(js, {**stamps, "position": pos, "velocity": vel})))
    put(T.TWIN_GRIPPER_CLOSED, _rows(cdr.bulk_encode(cdr.encode_bool(False),
                                                     {"data": block.closed.astype(np.uint8)})))
    put(T.TWIN_SENT_BYTES, _rows(cdr.bulk_encode(cdr.encode_uint32(0), {"data": block.nbytes})))
    put(T.TWIN_SENT_FEATURES, _rows(cdr.bulk_encode(cdr.encode_uint8(0), {"data": block.features.astype(np.uint8)})))
    put(T.TWIN_DELIVERED, _rows(cdr.bulk_encode(cdr.encode_bool(False), {"data": block.delivered.astype(np.uint8)})))
    put(T.TWIN_ERROR_ANGLE, _rows(cdr.bulk_encode(cdr.encode_float64(0.0), {"data": block.e_q})))
    put(T.TWIN_ERROR_VELOCITY, _rows(cdr.bulk_encode(cdr.encode_float64(0.0), {"data": block.e_dq})))
    if scene.object_frame is not None:
        ps = cdr.encode_pose_stamped(0, T.WORLD_FRAME, (0, 0, 0), (0, 0, 0, 1))
        put(T.TWIN_OBJECT_POSE, _rows(cdr.bulk_encode(ps, {**stamps, "position": block.obj_pos})))
        if block.obj_err is not None:
            put(T.TWIN_ERROR_OBJECT, _rows(cdr.bulk_encode(cdr.encode_float64(0.0), {"data": block.obj_err})))
    if block.fs_phase is not None:
        names = [cdr.encode_string(p) for p in FS_PHASES]
        put(T.TWIN_FS_PHASE, [names[i] for i in block.fs_phase.tolist()])

    tf_k = np.flatnonzero(s % T.TF_PERIOD_SLOTS == 0)
    if tf_k.size:
        edges = [(T.twin_frame(v, j["parent"]), T.twin_frame(v, j["child"])) for j in _DYNAMIC]
        trans = np.empty((tf_k.size, len(edges) + 1, 3))
        rot = np.empty((tf_k.size, len(edges) + 1, 4))
        for e, j in enumerate(_DYNAMIC):
            tr, Rm = robot.joint_transforms(j, pos[tf_k, _COL[j["name"]]])
            trans[:, e], rot[:, e] = tr, robot.matrix_to_quaternion_xyzw(Rm)
        n_tf = len(edges)
        if scene.object_frame is not None:
            edges.append((T.WORLD_FRAME, T.twin_frame(v, scene.object_frame)))
            trans[:, -1], rot[:, -1] = block.obj_pos[tf_k], (0.0, 0.0, 0.0, 1.0)
            n_tf += 1
        tf = cdr.encode_tf_message(0, [(p, c, (0, 0, 0), (0, 0, 0, 1)) for p, c in edges])
        rows = cdr.bulk_encode(tf, {**cdr.split_stamps(t[tf_k]), "translation": trans[:, :n_tf],
                                    "rotation": rot[:, :n_tf]})
        out[T.TOPIC_TF] = (t[tf_k], _rows(rows), s[tf_k] // T.TF_PERIOD_SLOTS)
    return out


def twin_static_tf(variants: Sequence[str], t0_ns: int) -> bytes:
    """One ``/tf_static`` message: ``world -> v/panda_link0`` (identity) and the URDF's fixed joints, per variant."""
    transforms = []
    for name in variants:
        v = variant_slug(name)
        transforms.append((T.WORLD_FRAME, T.twin_frame(v, robot.BASE_FRAME), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)))
        for j in _STATIC:
            tr, Rm = robot.joint_transforms(j, np.zeros(1))
            transforms.append((T.twin_frame(v, j["parent"]), T.twin_frame(v, j["child"]), tuple(tr[0]),
                               tuple(robot.matrix_to_quaternion_xyzw(Rm)[0])))
    return cdr.encode_tf_message(t0_ns, transforms).template


# --- the log's own topics ----------------------------------------------------------------------------------


@dataclass
class LogTopic:
    """One topic of the log, copied: its type, whether it is latched, its messages."""

    topic: str
    msgtype: str
    latched: bool
    log_time_ns: np.ndarray
    payloads: list[bytes]


def read_log_topics(log: str | Path, end_ns: int | None = None
                    ) -> tuple[dict[str, LogTopic], dict[str, dict[str, str]], dict[str, str]]:
    """Every topic of a log whose type is a standard ROS 2 one, up to ``end_ns`` (latched ones whole), the
    log's metadata records, and the topics left out (topic -> type).

    An MCAP log's messages are copied as they are. A bag's (ROS 1 ``.bag``, ROS 2 ``.db3`` or bag directory)
    are carried as ROS 2 CDR messages under their ROS 2 type names, with the bag's log times
    (:func:`gsc_replay.logs.bags.bag_as_ros2`); a bag has no metadata records.

    Raises:
        StampRangeError: ``end_ns`` is later than a ROS 2 ``header.stamp`` holds (the twins' messages carry the
            log's times), before anything is read.
        LogFormatError: the log cannot be read.
    """
    path = Path(log)
    if end_ns is not None and int(end_ns) > cdr.STAMP_MAX_NS:
        when = np.datetime64(int(end_ns), "ns").astype("datetime64[s]")
        raise cdr.StampRangeError(
            f"{path.name} runs to {when} UTC ({int(end_ns)} ns), after 2038-01-19 03:14:07 UTC, the last time a ROS 2 "
            "header.stamp (int32 seconds) holds; the twins' messages of a replay file or a live stream carry the "
            "log's times: replay it without --mcap-out (it cannot be written as a replay file nor served)")
    out = {}
    skipped: dict[str, str] = {}
    if log_kind(path) != "mcap":
        topics, skipped = bags.bag_as_ros2(path, end_ns, T.LATCHED_TOPICS)
        for bt in topics.values():
            try:
                ros2msg_definition(bt.msgtype)
            except Exception:  # noqa: BLE001 - a type without a definition text is left out, not fatal
                skipped[bt.topic] = bt.msgtype
                continue
            out[bt.topic] = LogTopic(bt.topic, bt.msgtype, bt.latched, bt.log_time_ns, bt.payloads)
        return out, {}, skipped
    index = R.read_index(path)
    for ch in sorted(index.channels.values(), key=lambda c: c.id):
        try:
            ros2msg_definition(ch.msgtype)
        except Exception:  # noqa: BLE001 - a type the standard store lacks is left out, not fatal
            skipped[ch.topic] = ch.msgtype
            continue
        if ch.topic == T.TOPIC_ROBOT_DESCRIPTION:
            # only the first copy is used: a log may carry any number of them (thousands of copies of a large
            # URDF take a few MB of zstd), so only the chunk that holds the first is decoded
            parts = R.iter_topic(index, ch.topic, batch=1)
            try:
                first = next(parts, None)
            finally:
                parts.close()
            raw = R.read_topic(index, ch.topic) if first is None or not len(first) else R.RawTopic(
                first.topic, first.msgtype, first.log_time_ns[:1], None, [first.payload(0)])
        else:
            raw = R.read_topic(index, ch.topic)
        latched = ch.topic in T.LATCHED_TOPICS or "durability: 1" in ch.metadata.get("offered_qos_profiles", "")
        keep = slice(None) if end_ns is None or latched else slice(0, int(np.searchsorted(raw.log_time_ns, end_ns,
                                                                                          side="right")))
        out[ch.topic] = LogTopic(ch.topic, ch.msgtype, latched, raw.log_time_ns[keep].copy(),
                                 raw.all_payloads()[keep])
    return out, {k: dict(v) for k, v in index.metadata.items()}, skipped


def skipped_note(skipped: Mapping[str, str]) -> str:
    """One line naming the log's topics a replay file leaves out."""
    names = ", ".join(f"{topic} ({msgtype})" for topic, msgtype in sorted(skipped.items()))
    return f"left out of the replay file, their types have no standard ROS 2 form: {names}"


def replay_metadata(log: str | Path, variants: Sequence[str], seed: int, config: Mapping, n_slots: int,
                    extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """The ``gsc_replay.replay`` metadata record."""
    return {
        "format_version": str(REPLAY_FORMAT_VERSION),
        "log": str(log),
        "seed": str(int(seed)),
        "n_slots": str(int(n_slots)),
        "variants": json.dumps(list(variants)),
        "topic_prefixes": json.dumps({v: f"{T.TWIN_NAMESPACE}/{variant_slug(v)}" for v in variants}),
        "frame_prefixes": json.dumps({v: f"{variant_slug(v)}/" for v in variants}),
        "config": json.dumps(config, sort_keys=True),
        "gsc_replay_version": __version__,
        **(extra or {}),
    }


class McapCollector:
    """Collects the twins' blocks of a replay and writes the replay file at the end."""

    def __init__(self, traj: Trajectory, have_obj: bool) -> None:
        self.scene = TwinScene.of(traj, have_obj)
        self.parts: dict[str, list[tuple[np.ndarray, list[bytes], np.ndarray]]] = {}
        self.variants: list[str] = []

    def on_block(self, blocks: dict[str, TwinBlock]) -> None:
        for name, block in blocks.items():
            if name not in self.variants:
                self.variants.append(name)
            for topic, part in encode_twin(block, self.scene).items():
                self.parts.setdefault(topic, []).append(part)

    def streams(self, log_topics: Mapping[str, LogTopic]) -> list[Stream]:
        """The file's streams: the log's topics (with the twins' frames merged into ``/tf`` and
        ``/tf_static``), then every twin topic in variant order."""
        t0 = int(self.scene.t_ns[0])
        extra: dict[str, list[tuple[np.ndarray, list[bytes]]]] = {
            T.TOPIC_TF_STATIC: [(np.array([t0]), [twin_static_tf(self.variants, t0)])]}
        for topic, parts in self.parts.items():
            if topic == T.TOPIC_TF:
                extra[T.TOPIC_TF] = [(p[0], p[1]) for p in parts]
        out = []
        seen = set()
        for lt in log_topics.values():
            times, payloads = [lt.log_time_ns], [lt.payloads]
            for t, p in extra.get(lt.topic, []):
                times.append(t)
                payloads.append(p)
            t_all = np.concatenate(times)
            order = np.argsort(t_all, kind="stable")
            flat = [x for p in payloads for x in p]
            out.append(Stream(lt.topic, lt.msgtype, t_all[order], [flat[i] for i in order], latched=lt.latched))
            seen.add(lt.topic)
        if T.TOPIC_ROBOT_DESCRIPTION not in seen:
            out.append(Stream(T.TOPIC_ROBOT_DESCRIPTION, T.STRING, np.array([t0]),
                              [cdr.encode_string(robot.urdf_text())], latched=True))
        for topic in (T.TOPIC_TF_STATIC, T.TOPIC_TF):
            if topic not in seen and extra.get(topic):
                t_all = np.concatenate([t for t, _ in extra[topic]])
                order = np.argsort(t_all, kind="stable")
                flat = [x for _, p in extra[topic] for x in p]
                out.append(Stream(topic, T.TF_MESSAGE, t_all[order], [flat[i] for i in order],
                                  latched=topic == T.TOPIC_TF_STATIC))
        for name in self.variants:
            v = variant_slug(name)
            for suffix, msgtype in T.TWIN_TOPIC_TYPES.items():
                got = self.parts.get(T.twin_topic(v, suffix))
                if got:
                    out.append(Stream(T.twin_topic(v, suffix), msgtype, np.concatenate([p[0] for p in got]),
                                      [x for p in got for x in p[1]], np.concatenate([p[2] for p in got])))
        return out

    def write(self, path: str | Path, log_topics: Mapping[str, LogTopic], metadata: Mapping[str, Mapping[str, str]]
              ) -> Path:
        """Write the replay file atomically (a partial file never stays under ``path``)."""
        streams = self.streams(log_topics)
        return atomic_write(path, lambda f: write_streams(f, streams, metadata))
