"""Episode files: written by us, read back by rosbags (independent), mcap-ros2 and our bulk reader."""

from __future__ import annotations

import os

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from gsc_replay.errors import LogFormatError, OutputExistsError, TopicError
from gsc_replay.logs import cdr, mcap_adapter
from gsc_replay.logs import mcap_reader as R
from gsc_replay.logs import topics as T
from gsc_replay.logs import writer as W
from tests.fixtures.episodes import make_episode


def _stamp(msg):
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def read_all_with_rosbags(path):
    """topic -> list of (log_time, message), through rosbags' AnyReader."""
    out = {}
    with AnyReader([path]) as r:
        for conn, t, raw in r.messages():
            out.setdefault(conn.topic, []).append((t, r.deserialize(raw, conn.msgtype)))
        types = {c.topic: c.msgtype for c in r.connections}
    return out, types


def check_against_episode(path, ep):
    """Every topic, count and value of the file equals what was written."""
    msgs, types = read_all_with_rosbags(path)
    expected = {k: v for k, v in T.TOPIC_TYPES.items() if k not in T.OPTIONAL_TOPICS or ep.has_truth}
    assert types == expected
    if ep.has_truth:
        truth = [m for _, m in msgs[T.TOPIC_TRUTH_JOINT_STATES]]
        assert [t for t, _ in msgs[T.TOPIC_TRUTH_JOINT_STATES]] == ep.t_ns.tolist()  # every slot
        assert [_stamp(m) for m in truth] == ep.t_ns.tolist()
        assert all(list(m.name) == list(ep.joint_names) for m in truth)
        for field, want in (("position", ep.truth_position), ("velocity", ep.truth_velocity),
                            ("effort", ep.truth_effort)):
            assert np.array_equal(np.array([getattr(m, field) for m in truth]), want), field
    n = ep.n_slots
    js_slots = np.arange(n) if ep.joint_state_slots is None else np.asarray(ep.joint_state_slots)
    for topic in (T.TOPIC_JOINT_STATES, T.TOPIC_CONTACT_FORCE, T.TOPIC_OBJECT_WRENCH, T.TOPIC_GRIPPER_CLOSED,
                  T.TOPIC_GRIPPER_WIDTH, T.TOPIC_OBJECT_POSE, T.TOPIC_PHASE):
        slots = js_slots if topic == T.TOPIC_JOINT_STATES else np.arange(n)  # a real arm's stream misses samples
        assert len(msgs[topic]) == len(slots), topic
        assert [t for t, _ in msgs[topic]] == ep.t_ns[slots].tolist(), topic
    js = [m for _, m in msgs[T.TOPIC_JOINT_STATES]]
    assert all(list(m.name) == list(ep.joint_names) for m in js)
    assert [_stamp(m) for m in js] == ep.t_ns[js_slots].tolist()  # header.stamp equals log time
    assert np.array_equal(np.array([m.position for m in js]), ep.position[js_slots])
    assert np.array_equal(np.array([m.velocity for m in js]), ep.velocity[js_slots])
    assert np.array_equal(np.array([m.effort for m in js]), ep.effort[js_slots])
    cf = [m for _, m in msgs[T.TOPIC_CONTACT_FORCE]]
    assert all(m.header.frame_id == "panda_hand" for m in cf)
    forces = np.array([[m.wrench.force.x, m.wrench.force.y, m.wrench.force.z] for m in cf])
    assert np.array_equal(forces, ep.contact_force)
    ow = [m for _, m in msgs[T.TOPIC_OBJECT_WRENCH]]
    got = np.array([[m.wrench.force.x, m.wrench.force.y, m.wrench.force.z, m.wrench.torque.x, m.wrench.torque.y,
                     m.wrench.torque.z] for m in ow])
    assert np.array_equal(got, ep.object_wrench)
    assert [m.data for _, m in msgs[T.TOPIC_GRIPPER_CLOSED]] == ep.gripper_closed.tolist()
    assert np.array_equal([m.data for _, m in msgs[T.TOPIC_GRIPPER_WIDTH]], ep.gripper_width)
    pose = [m for _, m in msgs[T.TOPIC_OBJECT_POSE]]
    assert np.array_equal([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for m in pose], ep.object_position)
    assert np.array_equal([[m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w]
                           for m in pose], ep.object_orientation)
    assert [m.data for _, m in msgs[T.TOPIC_PHASE]] == [ep.phase_names[i] for i in ep.phase]
    tf = msgs[T.TOPIC_TF]
    assert [t for t, _ in tf] == ep.t_ns[ep.tf_slots].tolist()
    for k, (_, m) in enumerate(tf):
        assert [(x.header.frame_id, x.child_frame_id) for x in m.transforms] == list(ep.tf_edges)
        assert all(_stamp(x) == ep.t_ns[ep.tf_slots[k]] for x in m.transforms)
        tr = np.array([[x.transform.translation.x, x.transform.translation.y, x.transform.translation.z]
                       for x in m.transforms])
        rot = np.array([[x.transform.rotation.x, x.transform.rotation.y, x.transform.rotation.z, x.transform.rotation.w]
                        for x in m.transforms])
        assert np.array_equal(tr, ep.tf_translation[k]) and np.array_equal(rot, ep.tf_rotation[k])
    (_, static), = msgs[T.TOPIC_TF_STATIC]
    assert [(x.header.frame_id, x.child_frame_id) for x in static.transforms] == [(a, b) for a, b, _, _ in ep.tf_static]
    (_, desc), = msgs[T.TOPIC_ROBOT_DESCRIPTION]
    assert desc.data == ep.robot_description


def test_round_trip_through_rosbags(synthetic_log):
    path, ep = synthetic_log
    check_against_episode(path, ep)


def test_file_is_ros2_profile_with_qos_and_metadata(synthetic_log):
    path, ep = synthetic_log
    idx = R.read_index(path)
    assert idx.profile == "ros2"
    for ch in idx.channels.values():
        assert ch.encoding == "cdr"
        qos = ch.metadata["offered_qos_profiles"]
        assert ("durability: 1" in qos) == (ch.topic in (T.TOPIC_TF_STATIC, T.TOPIC_ROBOT_DESCRIPTION))
    assert all(ci.compression == "zstd" for ci in idx.chunk_indexes)
    assert R.episode_metadata(idx) == ep.metadata


def test_mcap_ros2_decoder_reads_schemas(synthetic_log):
    """The mcap library's own ROS 2 decoder parses our ros2msg schemas and payloads."""
    path, ep = synthetic_log
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        js = [m for _, _, _, m in reader.iter_decoded_messages(topics=[T.TOPIC_JOINT_STATES])]
    assert len(js) == ep.n_slots
    assert np.allclose([list(m.position) for m in js], ep.position, rtol=0, atol=0)


def test_bulk_reader_equals_written(synthetic_log):
    path, ep = synthetic_log
    js = R.read_joint_states(path)
    assert js.names == ep.joint_names
    assert np.array_equal(js.stamp_ns, ep.t_ns) and np.array_equal(js.log_time_ns, ep.t_ns)
    assert np.array_equal(js.position, ep.position)
    assert np.array_equal(js.velocity, ep.velocity)
    assert np.array_equal(js.effort, ep.effort)


def test_slow_path_matches_names_and_fills_missing_joints(tmp_path):
    """Messages with varying joint sets (a real robot's mixed topics) are matched by name."""
    payloads = [
        cdr.encode_joint_state(1, "", ["a", "b"], [1.0, 2.0], [0.1, 0.2], []).template,
        cdr.encode_joint_state(2, "", ["b", "c"], [3.0, 4.0], [0.3, 0.4], []).template,
    ]
    raw = R.RawTopic("/j", T.JOINT_STATE, np.array([1, 2]), None, payloads)
    js = R.decode_joint_states(raw)
    assert js.names == ("a", "b", "c")
    np.testing.assert_array_equal(js.position, [[1.0, 2.0, np.nan], [np.nan, 3.0, 4.0]])
    assert np.isnan(js.effort).all()


def test_many_chunks_read_in_order(tmp_path, monkeypatch):
    """A file with many small chunks reads back whole and in order."""
    monkeypatch.setattr(W, "BLOCK_SLOTS", 37)
    ep = make_episode(n_slots=400, seed=9)
    path = W.write_episode(tmp_path / "chunks.mcap", ep)
    idx = R.read_index(path)
    assert len(idx.chunk_indexes) > 10
    js = R.read_joint_states(path)
    assert np.array_equal(js.position, ep.position) and np.array_equal(js.log_time_ns, ep.t_ns)


def test_existing_output_is_refused_unless_forced(synthetic_log):
    path, _ep = synthetic_log
    before = path.read_bytes()
    with pytest.raises(OutputExistsError):
        W.write_episode(path, make_episode(n_slots=10, seed=1))
    assert path.read_bytes() == before
    W.write_episode(path, make_episode(n_slots=10, seed=1), force=True)
    assert R.read_joint_states(path).position.shape == (10, 9)


def test_interrupted_write_leaves_nothing_under_final_name(tmp_path, monkeypatch):
    ep = make_episode(n_slots=30)

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(W, "_write_mcap", boom)
    with pytest.raises(KeyboardInterrupt):
        W.write_episode(tmp_path / "x.mcap", ep)
    assert os.listdir(tmp_path) == []


def test_not_mcap_and_truncated_are_clear_errors(tmp_path, synthetic_log):
    bad = tmp_path / "notes.mcap"
    bad.write_text("hello")
    with pytest.raises(LogFormatError, match="not an MCAP file"):
        R.read_index(bad)
    path, _ = synthetic_log
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(LogFormatError, match="summary"):
        R.read_index(cut)
    with pytest.raises(LogFormatError, match="no such file"):
        R.read_index(tmp_path / "missing.mcap")


def test_other_format_version_is_named(tmp_path):
    ep = make_episode(n_slots=10)
    ep.metadata["format_version"] = "99"
    path = W.write_episode(tmp_path / "future.mcap", ep)
    with pytest.raises(LogFormatError, match=r"format version 99.*reads version 1"):
        R.episode_metadata(R.read_index(path))


def test_missing_topic_lists_topics(synthetic_log):
    path, _ = synthetic_log
    with pytest.raises(TopicError, match=r"no topic /nope; topics: .*/joint_states"):
        R.read_joint_states(path, topic="/nope")


def test_the_installed_mcap_is_one_the_writer_adapter_knows():
    """The bulk writer reaches into mcap.Writer's private state only on the releases it was checked against: a
    new mcap release fails here, loudly, until the bulk path is checked against it (and CHECKED_VERSIONS and the
    upper bound in pyproject.toml move)."""
    assert mcap_adapter.supported(), (
        f"mcap {'.'.join(map(str, mcap_adapter.mcap_version()))} is outside the releases the writer's bulk path "
        f"was checked against ({mcap_adapter.CHECKED_VERSIONS}): check gsc_replay/logs/mcap_adapter.py")


def test_the_public_add_message_path_writes_the_same_bytes(tmp_path, monkeypatch):
    """Without the adapter's internals (an unknown mcap release) the writer uses Writer.add_message for every
    message, and the file is byte for byte the bulk path's."""
    ep = make_episode(n_slots=1500, seed=4)
    bulk = W.write_episode(tmp_path / "bulk.mcap", ep).read_bytes()
    monkeypatch.setattr(W, "writer_internals", lambda w: None)
    public = W.write_episode(tmp_path / "public.mcap", ep).read_bytes()
    assert public == bulk
