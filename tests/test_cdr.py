"""The bulk CDR encoders against rosbags' own serializer, byte for byte."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore

from gsc_replay.errors import LogFormatError
from gsc_replay.logs import cdr

TS = get_typestore(Stores.ROS2_HUMBLE)
Time = TS.types["builtin_interfaces/msg/Time"]
Header = TS.types["std_msgs/msg/Header"]


def header(stamp_ns, frame):
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return Header(stamp=Time(sec=sec, nanosec=nsec), frame_id=frame)


def test_joint_state_matches_rosbags():
    names = ["panda_joint1", "a", "panda_finger_joint2"]
    pos, vel, eff = [0.1, -2.5, 3e-9], [1.0, 2.0, 3.0], [-87.0, 0.0, 12.5]
    ours = cdr.encode_joint_state(1_700_000_000_123_456_789, "base", names, pos, vel, eff).template
    JS = TS.types["sensor_msgs/msg/JointState"]
    msg = JS(header=header(1_700_000_000_123_456_789, "base"), name=names,
             position=np.array(pos), velocity=np.array(vel), effort=np.array(eff))
    assert ours == bytes(TS.serialize_cdr(msg, JS.__msgtype__))


def test_empty_effort_matches_rosbags():
    JS = TS.types["sensor_msgs/msg/JointState"]
    ours = cdr.encode_joint_state(5, "", ["j"], [1.0], [2.0], []).template
    msg = JS(header=header(5, ""), name=["j"], position=np.array([1.0]), velocity=np.array([2.0]),
             effort=np.array([], dtype=np.float64))
    assert ours == bytes(TS.serialize_cdr(msg, JS.__msgtype__))


def test_wrench_pose_bool_float_string_match_rosbags():
    V3 = TS.types["geometry_msgs/msg/Vector3"]
    W = TS.types["geometry_msgs/msg/Wrench"]
    WS = TS.types["geometry_msgs/msg/WrenchStamped"]
    msg = WS(header=header(42, "panda_hand"),
             wrench=W(force=V3(x=1.0, y=-2.0, z=3.5), torque=V3(x=0.0, y=0.25, z=-9.0)))
    assert cdr.encode_wrench_stamped(42, "panda_hand", (1, -2, 3.5), (0, 0.25, -9)).template == bytes(
        TS.serialize_cdr(msg, WS.__msgtype__))

    P = TS.types["geometry_msgs/msg/Point"]
    Q = TS.types["geometry_msgs/msg/Quaternion"]
    Pose = TS.types["geometry_msgs/msg/Pose"]
    PS = TS.types["geometry_msgs/msg/PoseStamped"]
    msg = PS(header=header(7, "world"),
             pose=Pose(position=P(x=0.5, y=0.1, z=0.025), orientation=Q(x=0.0, y=0.0, z=0.6, w=0.8)))
    assert cdr.encode_pose_stamped(7, "world", (0.5, 0.1, 0.025), (0, 0, 0.6, 0.8)).template == bytes(
        TS.serialize_cdr(msg, PS.__msgtype__))

    B = TS.types["std_msgs/msg/Bool"]
    assert cdr.encode_bool(True).template == bytes(TS.serialize_cdr(B(data=True), B.__msgtype__))
    F = TS.types["std_msgs/msg/Float64"]
    assert cdr.encode_float64(0.0375).template == bytes(TS.serialize_cdr(F(data=0.0375), F.__msgtype__))
    S = TS.types["std_msgs/msg/String"]
    assert cdr.encode_string("pre_release") == bytes(TS.serialize_cdr(S(data="pre_release"), S.__msgtype__))


def test_tf_message_matches_rosbags():
    TFM = TS.types["tf2_msgs/msg/TFMessage"]
    TrS = TS.types["geometry_msgs/msg/TransformStamped"]
    Tr = TS.types["geometry_msgs/msg/Transform"]
    V3 = TS.types["geometry_msgs/msg/Vector3"]
    Q = TS.types["geometry_msgs/msg/Quaternion"]
    edges = [("world", "panda_link0", (0, 0, 0), (0, 0, 0, 1)),
             ("panda_link0", "panda_link1", (0, 0, 0.333), (0, 0, 0.3826834, 0.9238795))]
    ours = cdr.encode_tf_message(10**18 + 3, edges).template
    msg = TFM(transforms=[
        TrS(header=header(10**18 + 3, p), child_frame_id=c,
            transform=Tr(translation=V3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                         rotation=Q(x=float(r[0]), y=float(r[1]), z=float(r[2]), w=float(r[3]))))
        for p, c, t, r in edges])
    assert ours == bytes(TS.serialize_cdr(msg, TFM.__msgtype__))


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(1, 30),
    names=st.lists(st.text(alphabet="abcxyz_0123456789", min_size=1, max_size=12), min_size=1, max_size=9),
    seed=st.integers(0, 2**32 - 1),
)
def test_bulk_round_trip_equals_rosbags(n, names, seed):
    """Bulk-encoded rows decode (in bulk) to the same values, and rosbags reads every row the same."""
    rng = np.random.default_rng(seed)
    j = len(names)
    stamps = rng.integers(0, (2**31 - 1) * 10**9, n)
    pos, vel, eff = (rng.normal(size=(n, j)) for _ in range(3))
    layout = cdr.encode_joint_state(0, "f", names, np.zeros(j), np.zeros(j), np.zeros(j))
    rows = cdr.bulk_encode(layout, {**cdr.split_stamps(stamps), "position": pos, "velocity": vel, "effort": eff})
    d = cdr.bulk_decode(layout, rows, ["sec", "nanosec", "position", "velocity", "effort"])
    assert (np.array_equal(d["position"], pos) and np.array_equal(d["velocity"], vel)
            and np.array_equal(d["effort"], eff))
    back = d["sec"].ravel().astype(np.int64) * 10**9 + d["nanosec"].ravel()
    assert np.array_equal(back, stamps)
    k = int(rng.integers(n))
    msg = TS.deserialize_cdr(bytes(rows[k]), "sensor_msgs/msg/JointState")
    assert msg.name == names
    assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == stamps[k]
    assert np.array_equal(msg.effort, eff[k])


def test_bulk_decode_refuses_rows_of_another_structure():
    layout = cdr.encode_joint_state(0, "", ["a", "b"], [0, 0], [0, 0], [0, 0])
    other = cdr.encode_joint_state(0, "", ["a", "c"], [0, 0], [0, 0], [0, 0])
    rows = np.stack([np.frombuffer(layout.template, np.uint8), np.frombuffer(other.template, np.uint8)])
    with pytest.raises(LogFormatError):
        cdr.bulk_decode(layout, rows, ["position"])


def test_reader_rejects_big_endian_and_short_messages():
    with pytest.raises(LogFormatError):
        cdr.decode_joint_state(b"\x00\x00\x00\x00" + b"\x00" * 20)
    good = cdr.encode_joint_state(0, "", ["a"], [1.0], [2.0], [3.0]).template
    with pytest.raises(LogFormatError):
        cdr.decode_joint_state(good[:-4])
