"""``gsc-replay replay --mcap-out``: the replay file read back with rosbags and with the mcap ROS 2 decoder,
every topic, count and value against the replay's own trace and twin states; bad input."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from gsc_replay import robot
from gsc_replay.cli import main
from gsc_replay.env import ReplayConfig
from gsc_replay.logs import topics as T
from gsc_replay.logs.trajectory import load_trajectory
from gsc_replay.replay import replay
from gsc_replay.sim.features import FS_PHASES
from gsc_replay.study import replay_mcap as RM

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
                                    "--seed", str(SEED), "--threads", "1", "--max-slots", str(N),
                                    "--mcap-out", str(out)])
    assert res.exit_code == 0, res.output
    assert f"wrote {out}" in res.output
    # the replay's own numbers, from the same call the command makes, captured independently of the writer
    traj = load_trajectory(LOG).head(N)
    states: dict[str, dict[str, list]] = {}
    rows: list = []

    def on_slot(res_, st):
        for k, r in enumerate(rows):
            if r.kind == "wired" or r.seed == SEED:
                d = states.setdefault(r.variant, defaultdict(list))
                d["q"].append(st.q[k])
                d["dq"].append(st.dq[k])
                d["closed"].append(st.gripper_closed[k])
                d["obj"].append(st.obj_pos[k])
                d["obj_err"].append(res_.obj_err[k])

    result = replay(traj, VARIANTS, [0, 1, 2, 3], ReplayConfig(threads=1), trace=True, on_slot=on_slot,
                    on_start=rows.extend)
    plain = replay(traj, VARIANTS, [0, 1, 2, 3], ReplayConfig(threads=1))
    assert plain["variants"] == result["variants"]  # watching a replay changes none of its numbers
    tr = result["trace"]
    expect = {}
    for v in VARIANTS:
        k = next(i for i, (var, s) in enumerate(zip(tr["rows"]["variant"], tr["rows"]["seed"], strict=True))
                 if var == v and (v == "wired" or s == SEED))
        expect[v] = {**{key: np.array(val) for key, val in states[v].items()},
                     **{key: tr[key][k] for key in ("bytes", "features", "delivered", "e_q", "e_dq", "fs_phase")}}
    return out, traj, expect, _read_all(out)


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
    for v in VARIANTS:
        e = expect[v]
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
        np.testing.assert_array_equal(data(T.TWIN_ERROR_OBJECT), e["obj_err"])
        np.testing.assert_array_equal(data(T.TWIN_GRIPPER_CLOSED), e["closed"])
        pose = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z]
                         for _, m, _ in msgs[T.twin_topic(v, T.TWIN_OBJECT_POSE)]])
        np.testing.assert_array_equal(pose, e["obj"])
    phases = [m.data for _, m, _ in msgs[T.twin_topic("fs", T.TWIN_FS_PHASE)]]
    assert phases == [FS_PHASES[i] for i in expect["fs"]["fs_phase"]]
    # the seed matters: wireless lost packets under it, Wired none
    assert expect["wired"]["delivered"].all() and not expect["wireless"]["delivered"].all()
    assert (expect["fs"]["bytes"] < expect["wireless"]["bytes"]).any()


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


def test_mcap_ros2_decoder_agrees(written):
    out, _, expect, msgs = written
    counts: dict[str, int] = defaultdict(int)
    angle: list[float] = []
    positions: list[list[float]] = []
    with open(out, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for schema, ch, _, dec in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and ch.message_encoding == "cdr"
            counts[ch.topic] += 1
            if ch.topic == T.twin_topic("wireless", T.TWIN_ERROR_ANGLE):
                angle.append(dec.data)
            if ch.topic == T.twin_topic("fs", T.TWIN_JOINT_STATES):
                positions.append(list(dec.position[:7]))
    assert dict(counts) == {topic: len(items) for topic, items in msgs.items()}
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
    res = _run("--variant", "wired", "--seed", "7", "--mcap-out", str(tmp_path / "x.mcap"))
    assert res.exit_code == 1 and "--seed 7 is not one of the replayed --seeds" in res.output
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
