"""``gsc-replay replay --mcap-out``: the replay file read back with rosbags and with the mcap ROS 2 decoder,
every topic, count and value against the replay's own trace and twin states, on an MCAP log and on real
ROS 1 and ROS 2 bags (their topics carried as ROS 2 messages); bad input."""

from __future__ import annotations

import dataclasses
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.convert.converter import LATCH
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer as Rosbag1Writer
from rosbags.rosbag2 import Writer as Rosbag2Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from gsc_replay import robot
from gsc_replay.cli import main
from gsc_replay.env import ReplayConfig
from gsc_replay.logs import topics as T
from gsc_replay.logs.trajectory import load_trajectory
from gsc_replay.replay import replay
from gsc_replay.sim.features import FS_PHASES
from gsc_replay.study import replay_mcap as RM
from tests.fixtures.robot_logs import smooth_motion, write_rosbag1, write_rosbag2

LOG = Path(__file__).resolve().parents[1] / "datasets/default/push_pull_seed0.mcap"
N = 300
VARIANTS = ("wired", "wireless", "fs")
SEED = 3


def _read_all(path: Path, stop_ns: int | None = None) -> dict[str, list]:
    """topic -> [(log_time_ns, message, raw bytes)] through rosbags (log times before ``stop_ns``)."""
    out: dict[str, list] = defaultdict(list)
    with AnyReader([path]) as r:
        for con, t, raw in r.messages(stop=stop_ns):
            out[con.topic].append((t, r.deserialize(raw, con.msgtype), bytes(raw)))
    return out


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("mcap") / "replay.mcap"
    res = CliRunner().invoke(main, ["replay", str(LOG), "--variant", ",".join(VARIANTS), "--seeds", "0-3",
                                    "--mcap-seed", str(SEED), "--threads", "1", "--max-slots", str(N),
                                    "--mcap-out", str(out)])
    assert res.exit_code == 0, res.output
    assert f"wrote {out}" in res.output
    traj = load_trajectory(LOG).head(N)
    return out, traj, _expect(traj), _read_all(out)


def _expect(traj, variants=VARIANTS, seeds=(0, 1, 2, 3), seed=SEED) -> dict[str, dict[str, np.ndarray]]:
    """The replay's own numbers per variant, from the same call the command makes, captured independently of
    the writer (``obj_err`` only where the replay models the object)."""
    states: dict[str, dict[str, list]] = {}
    rows: list = []

    def on_slot(res_, st):
        for k, r in enumerate(rows):
            if r.kind == "wired" or r.seed == seed:
                d = states.setdefault(r.variant, defaultdict(list))
                d["q"].append(st.q[k])
                d["dq"].append(st.dq[k])
                d["closed"].append(st.gripper_closed[k])
                d["obj"].append(st.obj_pos[k])
                if res_.obj_err is not None:
                    d["obj_err"].append(res_.obj_err[k])

    result = replay(traj, variants, list(seeds), ReplayConfig(threads=1), trace=True, on_slot=on_slot,
                    on_start=rows.extend)
    plain = replay(traj, variants, list(seeds), ReplayConfig(threads=1))
    assert plain["variants"] == result["variants"]  # watching a replay changes none of its numbers
    tr = result["trace"]
    expect = {}
    for v in variants:
        k = next(i for i, (var, s) in enumerate(zip(tr["rows"]["variant"], tr["rows"]["seed"], strict=True))
                 if var == v and (v == "wired" or s == seed))
        expect[v] = {**{key: np.array(val) for key, val in states[v].items()},
                     **{key: tr[key][k] for key in ("bytes", "features", "delivered", "e_q", "e_dq", "fs_phase")}}
    return expect


def test_every_topic_and_count(written):
    out, traj, _, msgs = written
    t_end = int(traj.t_ns[-1])
    src = _read_all(LOG, t_end + 1)
    twin = {T.twin_topic(v, s) for v in VARIANTS for s in T.TWIN_TOPIC_TYPES if s != T.TWIN_FS_PHASE or v == "fs"}
    assert set(msgs) == set(src) | twin
    for topic in twin:
        assert len(msgs[topic]) == N, topic
    for topic, items in src.items():
        if topic in (T.TOPIC_TF, T.TOPIC_TF_STATIC):
            continue
        assert [(t, raw) for t, _, raw in msgs[topic]] == [(t, raw) for t, _, raw in items], topic
    log_tf = src[T.TOPIC_TF]
    assert len(msgs[T.TOPIC_TF]) == len(log_tf) * (1 + len(VARIANTS))  # the log's frames and each twin's, 100 Hz
    assert len(log_tf) == N // T.TF_PERIOD_SLOTS
    with open(out, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert json.loads(meta[T.REPLAY_METADATA_NAME]["variants"]) == list(VARIANTS)
    assert meta[T.REPLAY_METADATA_NAME]["seed"] == str(SEED)
    assert meta[T.METADATA_NAME]["task"] == "push_pull"  # the log's own episode record is kept


def test_twin_values_against_the_replay(written):
    _, traj, expect, msgs = written
    _check_twin_values(traj, expect, msgs, with_object=True)
    # the seed matters: wireless lost packets under it, Wired none
    assert expect["wired"]["delivered"].all() and not expect["wireless"]["delivered"].all()
    assert (expect["fs"]["bytes"] < expect["wireless"]["bytes"]).any()


def _check_twin_values(traj, expect, msgs, with_object: bool) -> None:
    """Every twin topic's values equal the replay's own numbers (``expect``), slot for slot."""
    for v, e in expect.items():
        js = [m for _, m, _ in msgs[T.twin_topic(v, T.TWIN_JOINT_STATES)]]
        assert [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in js] == traj.t_ns.tolist()
        assert list(js[0].name) == list(robot.ALL_JOINTS)
        np.testing.assert_array_equal(np.array([m.position[:7] for m in js]), e["q"])
        np.testing.assert_array_equal(np.array([m.velocity[:7] for m in js]), e["dq"])

        def data(suffix, v=v):
            return np.array([m.data for _, m, _ in msgs[T.twin_topic(v, suffix)]])

        np.testing.assert_array_equal(data(T.TWIN_SENT_BYTES), e["bytes"])
        np.testing.assert_array_equal(data(T.TWIN_SENT_FEATURES), e["features"])
        np.testing.assert_array_equal(data(T.TWIN_DELIVERED), e["delivered"])
        np.testing.assert_array_equal(data(T.TWIN_ERROR_ANGLE), e["e_q"])
        np.testing.assert_array_equal(data(T.TWIN_ERROR_VELOCITY), e["e_dq"])
        np.testing.assert_array_equal(data(T.TWIN_GRIPPER_CLOSED), e["closed"])
        if with_object:
            np.testing.assert_array_equal(data(T.TWIN_ERROR_OBJECT), e["obj_err"])
            pose = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z]
                             for _, m, _ in msgs[T.twin_topic(v, T.TWIN_OBJECT_POSE)]])
            np.testing.assert_array_equal(pose, e["obj"])
        if v == "fs":
            phases = [m.data for _, m, _ in msgs[T.twin_topic("fs", T.TWIN_FS_PHASE)]]
            assert phases == [FS_PHASES[i] for i in e["fs_phase"]]


def test_twin_frames(written):
    _, traj, expect, msgs = written
    static = {(tf.header.frame_id, tf.child_frame_id) for _, m, _ in msgs[T.TOPIC_TF_STATIC] for tf in m.transforms}
    for v in VARIANTS:
        assert (T.WORLD_FRAME, f"{v}/{robot.BASE_FRAME}") in static
        assert (f"{v}/panda_link8", f"{v}/panda_hand") in static
    by_time: dict[int, dict[tuple[str, str], object]] = defaultdict(dict)
    for t, m, _ in msgs[T.TOPIC_TF]:
        for tf in m.transforms:
            by_time[t][(tf.header.frame_id, tf.child_frame_id)] = tf.transform
    joint1 = next(j for j in robot.urdf_joints() if j["name"] == "panda_joint1")
    for k, t in enumerate(traj.t_ns[:: T.TF_PERIOD_SLOTS].tolist()):
        frames = by_time[t]
        for v in VARIANTS:
            tr = frames[(f"{v}/panda_link0", f"{v}/panda_link1")]
            q1 = expect[v]["q"][k * T.TF_PERIOD_SLOTS, 0]
            want_t, want_R = robot.joint_transforms(joint1, np.array([q1]))
            want_q = robot.matrix_to_quaternion_xyzw(want_R)[0]
            np.testing.assert_allclose([tr.translation.x, tr.translation.y, tr.translation.z], want_t[0], atol=1e-12)
            np.testing.assert_allclose([tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w], want_q,
                                       atol=1e-12)
        # the Wired twin follows the logged (noisy, ~1e-5 rad) angles: its link frames are the physical arm's
        for child in ("panda_link4", "panda_link7"):
            parent = {"panda_link4": "panda_link3", "panda_link7": "panda_link6"}[child]
            a = frames[(parent, child)].rotation
            b = frames[(f"wired/{parent}", f"wired/{child}")].rotation
            np.testing.assert_allclose([a.x, a.y, a.z, a.w], [b.x, b.y, b.z, b.w], atol=1e-4)


def _decode_with_mcap(out, picks):
    """Read a replay file with the mcap ROS 2 decoder (checking profile and encodings): per-topic message counts
    and, for each topic of ``picks`` (topic -> function of the decoded message), the picked values in order."""
    counts: dict[str, int] = defaultdict(int)
    values: dict[str, list] = {topic: [] for topic in picks}
    with open(out, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for schema, ch, _, dec in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and ch.message_encoding == "cdr"
            counts[ch.topic] += 1
            if ch.topic in picks:
                values[ch.topic].append(picks[ch.topic](dec))
    return dict(counts), values


def test_mcap_ros2_decoder_agrees(written):
    out, _, expect, msgs = written
    angle_topic, fs_topic = T.twin_topic("wireless", T.TWIN_ERROR_ANGLE), T.twin_topic("fs", T.TWIN_JOINT_STATES)
    counts, values = _decode_with_mcap(out, {angle_topic: lambda m: m.data,
                                             fs_topic: lambda m: list(m.position[:7])})
    angle, positions = values[angle_topic], values[fs_topic]
    assert counts == {topic: len(items) for topic, items in msgs.items()}
    np.testing.assert_array_equal(angle, expect["wireless"]["e_q"])
    np.testing.assert_array_equal(positions, expect["fs"]["q"])


def _run(*args):
    return CliRunner().invoke(main, ["replay", str(LOG), "--seeds", "0", "--threads", "1", "--max-slots", "50",
                                     *args])


def test_bad_input_is_one_line(tmp_path):
    out = tmp_path / "r.mcap"
    out.write_bytes(b"keep")
    res = _run("--variant", "wired", "--mcap-out", str(out))
    assert res.exit_code == 1 and "exists; pass --force" in res.output and len(res.output.strip().splitlines()) == 1
    assert out.read_bytes() == b"keep"
    assert _run("--variant", "wired", "--mcap-out", str(out), "--force").exit_code == 0
    assert out.read_bytes()[:8] == b"\x89MCAP0\r\n"
    blocker = tmp_path / "file"
    blocker.write_text("")
    res = _run("--variant", "wired", "--mcap-out", str(blocker / "r.mcap"))
    assert res.exit_code == 1 and "is a file, not a directory" in res.output
    assert len(res.output.strip().splitlines()) == 1
    res = _run("--variant", "wired,nope", "--mcap-out", str(tmp_path / "x.mcap"))
    assert res.exit_code == 2 and "unknown variant 'nope'" in res.output
    res = _run("--variant", "wired", "--mcap-seed", "7", "--mcap-out", str(tmp_path / "x.mcap"))
    assert res.exit_code == 1 and "--mcap-seed 7 is not one of the replayed --seeds" in res.output
    assert not (tmp_path / "x.mcap").exists()


def test_no_partial_file(tmp_path, monkeypatch):
    def broken(f, streams, metadata):
        f.write(b"\x89MCAP0\r\n half")
        raise OSError("disk full")

    monkeypatch.setattr(RM, "write_streams", broken)
    out = tmp_path / "r.mcap"
    res = _run("--variant", "wired", "--mcap-out", str(out))
    assert res.exit_code != 0
    assert list(tmp_path.iterdir()) == []


# --- a robot's bag as the log: its topics carried as ROS 2 messages --------------------------------------------

BLOB = "gsc_test/msg/Blob"
BLOB_DEF = "uint8[] data\nstring note\n"
"""A type no standard store has: its topic is left out of the replay file, and a warning says so."""
BAG_SLOTS = 400
"""The bags hold more than the replayed N slots: the replay file keeps the bag's messages up to the last slot."""
BAG_VARIANTS = ("wired", "wireless")
"""A bag says nothing of its task, which FS needs: the replay runs Wired and Wireless on it."""


def _plain(x):
    """A rosbags message as plain values, without ROS 1's ``Header.seq`` (ROS 2's Header has none)."""
    if dataclasses.is_dataclass(x):
        return {f.name: _plain(getattr(x, f.name)) for f in dataclasses.fields(x) if f.name != "__msgtype__"
                and not (f.name == "seq" and x.__msgtype__ == "std_msgs/msg/Header")}
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, list):
        return [_plain(v) for v in x]
    return x


def _bag_of_log(path: Path, ros1: bool) -> Path:
    """The bundled log's first BAG_SLOTS slots as a real ROS 1 ``.bag`` or ROS 2 bag (rosbags' writers), with
    every topic of the log (latched ones latched) and one of a type no standard store has."""
    t_stop = int(load_trajectory(LOG).head(BAG_SLOTS).t_ns[-1]) + 1
    ts2 = get_typestore(Stores.ROS2_HUMBLE)
    ts2.register(get_types_from_msg(BLOB_DEF, BLOB))
    ts1 = get_typestore(Stores.ROS1_NOETIC)
    ts1.register(get_types_from_msg(BLOB_DEF, BLOB))
    # Noetic's store lacks the TF types: /tf as ROS 1's legacy tf/tfMessage, /tf_static as tf2_msgs/TFMessage
    tf_def = ts2.fielddefs["tf2_msgs/msg/TFMessage"]
    ts1.register({"tf2_msgs/msg/TFMessage": tf_def, "tf/msg/tfMessage": tf_def})
    with AnyReader([LOG]) as r:
        conns = [(c.topic, c.msgtype) for c in r.connections]
        msgs = [(c.topic, t, bytes(raw)) for c, t, raw in r.messages(stop=t_stop)]
    latched = {T.TOPIC_TF_STATIC, T.TOPIC_ROBOT_DESCRIPTION}
    blob_times = [t for topic, t, _ in msgs if topic == T.TOPIC_JOINT_STATES][::50]
    if ros1:
        legacy = {T.TOPIC_TF: "tf/msg/tfMessage"}
        with Rosbag1Writer(path) as w:
            wc = {topic: w.add_connection(topic, legacy.get(topic, mt), typestore=ts1,
                                          latching=1 if topic in latched else None)
                  for topic, mt in [*conns, ("/blob", BLOB)]}
            for topic, t, raw in msgs:
                w.write(wc[topic], t, ts2.cdr_to_ros1(raw, dict(conns)[topic]))
            for i, t in enumerate(blob_times):
                blob = ts1.types[BLOB](data=np.array([i, 1, 2], np.uint8), note=f"n{i}")
                w.write(wc["/blob"], t, ts1.serialize_ros1(blob, BLOB))
    else:
        with Rosbag2Writer(path, version=8) as w:
            wc = {topic: w.add_connection(topic, mt, typestore=ts2,
                                          offered_qos_profiles=LATCH if topic in latched else ())
                  for topic, mt in [*conns, ("/blob", BLOB)]}
            for topic, t, raw in msgs:
                w.write(wc[topic], t, raw)
            for i, t in enumerate(blob_times):
                blob = ts2.types[BLOB](data=np.array([i, 1, 2], np.uint8), note=f"n{i}")
                w.write(wc["/blob"], t, ts2.serialize_cdr(blob, BLOB))
    return path


@pytest.fixture(scope="module", params=["ros1", "ros2"])
def bag_written(request, tmp_path_factory):
    d = tmp_path_factory.mktemp(f"bag_{request.param}")
    bag = _bag_of_log(d / ("robot.bag" if request.param == "ros1" else "robot_bag"), request.param == "ros1")
    out = d / "replay.mcap"
    res = CliRunner().invoke(main, ["replay", str(bag), "--variant", ",".join(BAG_VARIANTS), "--seeds", "0-3",
                                    "--mcap-seed", str(SEED), "--threads", "1", "--max-slots", str(N),
                                    "--mcap-out", str(out)])
    assert res.exit_code == 0, res.output
    assert f"wrote {out}" in res.stdout
    traj = load_trajectory(bag).head(N)
    return bag, out, res, traj, _expect(traj, BAG_VARIANTS), _read_all(out)


def _bag_messages(bag: Path, t_end: int) -> dict[str, list]:
    """topic -> [(log_time_ns, plain message)] of a bag: latched topics whole, the others up to ``t_end``."""
    out: dict[str, list] = defaultdict(list)
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
        for con, t, raw in r.messages():
            if t <= t_end or con.topic in (T.TOPIC_TF_STATIC, T.TOPIC_ROBOT_DESCRIPTION):
                out[con.topic].append((t, _plain(r.deserialize(raw, con.msgtype))))
    return out


def test_bag_topics_carried_as_ros2(bag_written):
    bag, out, res, traj, _, msgs = bag_written
    t_end = int(traj.t_ns[-1])
    src = _bag_messages(bag, t_end)
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
        in_bag = {topic: info.msgcount for topic, info in r.topics.items()}
    assert len(src["/blob"]) > 0 and in_bag[T.TOPIC_JOINT_STATES] > len(src[T.TOPIC_JOINT_STATES])  # more than N
    # the one topic whose type has no ROS 2 form is named on stderr, in one line, and left out
    assert res.stderr.strip().splitlines() == [
        f"warning: left out of the replay file, their types have no standard ROS 2 form: /blob ({BLOB})"]
    twin = {T.twin_topic(v, s) for v in BAG_VARIANTS for s in T.TWIN_TOPIC_TYPES
            if s not in (T.TWIN_FS_PHASE, T.TWIN_OBJECT_POSE, T.TWIN_ERROR_OBJECT)}
    assert set(msgs) == (set(src) - {"/blob"}) | twin  # a bag carries no object model: no twin object
    for topic in twin:
        assert len(msgs[topic]) == N, topic
    log_mcap = _read_all(LOG, t_end + 1)
    for topic, items in src.items():
        if topic in (T.TOPIC_TF, T.TOPIC_TF_STATIC, "/blob"):
            continue
        got = msgs[topic]
        assert [t for t, _, _ in got] == [t for t, _ in items], topic  # the bag's log times
        assert [_plain(m) for _, m, _ in got] == [m for _, m in items], topic  # and its values
        # the same bytes as the log the bag was made from (a ROS 1 bag's messages converted back to CDR)
        assert [raw for _, _, raw in got] == [raw for _, _, raw in log_mcap[topic]], topic
    # /tf: the bag's frames and each twin's, every 10 slots; /tf_static: the bag's and the twins'
    assert len(msgs[T.TOPIC_TF]) == len(src[T.TOPIC_TF]) * (1 + len(BAG_VARIANTS)) == N // T.TF_PERIOD_SLOTS * 3
    bag_tf = [m for t, m in [(t, _plain(m)) for t, m, _ in msgs[T.TOPIC_TF]] if not m["transforms"][0]
              ["child_frame_id"].startswith(tuple(f"{v}/" for v in BAG_VARIANTS))]
    assert bag_tf == [m for _, m in src[T.TOPIC_TF]]
    assert len(msgs[T.TOPIC_TF_STATIC]) == len(src[T.TOPIC_TF_STATIC]) + 1
    assert _plain(msgs[T.TOPIC_TF_STATIC][0][1]) in [m for _, m in src[T.TOPIC_TF_STATIC]]
    with AnyReader([out]) as r, AnyReader([LOG]) as r_log:
        log_types = {c.topic: c.msgtype for c in r_log.connections}
        assert {c.topic: c.msgtype for c in r.connections if c.topic in log_types} == log_types  # ROS 2 names
    with open(out, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert set(meta) == {T.REPLAY_METADATA_NAME}  # a bag has no metadata records of its own
    assert json.loads(meta[T.REPLAY_METADATA_NAME]["variants"]) == list(BAG_VARIANTS)


def test_bag_twin_values_and_mcap_decoder(bag_written):
    bag, out, _, traj, expect, msgs = bag_written
    _check_twin_values(traj, expect, msgs, with_object=False)
    counts, values = _decode_with_mcap(out, {T.TOPIC_JOINT_STATES: lambda m: list(m.position)})
    positions = values[T.TOPIC_JOINT_STATES]
    assert counts == {topic: len(items) for topic, items in msgs.items()}
    src = _bag_messages(bag, int(traj.t_ns[-1]))
    assert positions == [m["position"] for _, m in src[T.TOPIC_JOINT_STATES]]


@pytest.mark.parametrize("ros1", [True, False], ids=["ros1", "ros2"])
def test_joints_only_robot_bag(tmp_path, ros1):
    n = 250
    stamps = (1_700_000_000_000_000_000 + np.arange(n) * 1_000_000).astype(np.int64)
    q = smooth_motion(np.arange(n) * 1e-3, seed=5)
    names = [f"panda_joint{i}" for i in range(1, 8)]
    bag = (write_rosbag1(tmp_path / "arm.bag", stamps, names, q, velocity=np.zeros_like(q)) if ros1
           else write_rosbag2(tmp_path / "arm", stamps, names, q, velocity=np.zeros_like(q)))
    out = tmp_path / "replay.mcap"
    res = CliRunner().invoke(main, ["replay", str(bag), "--seeds", "0-1", "--mcap-seed", "1", "--threads", "1",
                                    "--mcap-out", str(out)])
    assert res.exit_code == 0, res.output
    assert "FS needs" in res.stdout and res.stderr == ""  # FS cannot run; every topic of the bag is carried
    msgs = _read_all(out)
    traj = load_trajectory(bag)
    twin = {T.twin_topic(v, s) for v in ("wired", "wireless") for s in T.TWIN_TOPIC_TYPES
            if s not in (T.TWIN_FS_PHASE, T.TWIN_OBJECT_POSE, T.TWIN_ERROR_OBJECT)}
    assert set(msgs) == {T.TOPIC_JOINT_STATES, T.TOPIC_ROBOT_DESCRIPTION, T.TOPIC_TF, T.TOPIC_TF_STATIC} | twin
    for topic in twin:
        assert len(msgs[topic]) == traj.n_slots, topic
    assert len(msgs[T.TOPIC_TF]) == 2 * -(-traj.n_slots // T.TF_PERIOD_SLOTS)  # each twin's frames, every 10 slots
    js = [m for _, m, _ in msgs[T.TOPIC_JOINT_STATES]]
    assert [t for t, _, _ in msgs[T.TOPIC_JOINT_STATES]] == stamps.tolist()
    assert [list(m.name) for m in js] == [names] * n
    np.testing.assert_array_equal(np.array([m.position for m in js]), q)
    _check_twin_values(traj, _expect(traj, ("wired", "wireless"), (0, 1), 1), msgs, with_object=False)


def test_bag_output_rules(tmp_path, monkeypatch):
    """On a bag as on an MCAP log: an existing file is kept without --force, replaced with it, and a write
    that fails leaves no partial file under the final name."""
    n = 60
    stamps = (1_700_000_000_000_000_000 + np.arange(n) * 1_000_000).astype(np.int64)
    bag = write_rosbag1(tmp_path / "arm.bag", stamps, [f"panda_joint{i}" for i in range(1, 8)],
                        smooth_motion(np.arange(n) * 1e-3))
    out = tmp_path / "out" / "r.mcap"
    out.parent.mkdir()
    out.write_bytes(b"keep")

    def run(*args):
        return CliRunner().invoke(main, ["replay", str(bag), "--seeds", "0", "--threads", "1", "--mcap-out",
                                         str(out), *args])

    res = run()
    assert res.exit_code == 1 and "exists; pass --force" in res.output and out.read_bytes() == b"keep"
    assert run("--force").exit_code == 0 and out.read_bytes()[:8] == b"\x89MCAP0\r\n"
    out.unlink()

    def broken(f, streams, metadata):
        f.write(b"\x89MCAP0\r\n half")
        raise OSError("disk full")

    monkeypatch.setattr(RM, "write_streams", broken)
    assert run().exit_code != 0
    assert list(out.parent.iterdir()) == []
