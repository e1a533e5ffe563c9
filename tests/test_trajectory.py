"""Logs of every supported kind onto the 1 ms slot grid: names matched, gaps reported, bad input refused."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gsc_replay.errors import LogFormatError, TopicError
from gsc_replay.logs.trajectory import (
    TopicMap,
    find_gaps,
    load_trajectory,
    match_joints,
    resample_hold,
    resample_linear,
    slot_grid,
)
from tests.conftest import DEFAULT_DATASET
from tests.fixtures.robot_logs import smooth_motion, write_mcap_joint_states, write_rosbag1, write_rosbag2

T0 = 1_600_000_000 * 10**9
FR3 = [f"fr3_joint{i}" for i in range(1, 8)]


def test_our_log_is_taken_as_it_is():
    tr = load_trajectory(DEFAULT_DATASET / "pick_place_seed0.mcap")
    # the grid runs from the first to the last sample; a Franka's missed samples are gaps, bridged linearly
    assert tr.n_slots == 5419 and tr.source["resampled"] and 0 < len(tr.source["gaps"]) < 40
    assert tr.missing_for_fs() == [] and tr.task == "pick_place"
    assert tr.phase_names == ("reach", "grasp", "transport", "pre_release", "release", "pause")
    df = tr.to_pandas()
    assert len(df) == tr.n_slots and {"q1", "dq7", "fx", "gripper_closed", "phase"} <= set(df.columns)
    assert np.array_equal(df["q3"].to_numpy(), tr.q[:, 2])


def test_30hz_log_with_fingers_mixed_in(tmp_path):
    """A 30 Hz /joint_states with the finger joints first and an fr3_ prefix: matched by name, resampled."""
    t = np.arange(0, 2.0, 1 / 30.0)
    stamps = T0 + np.round(t * 1e9).astype(np.int64)
    q = smooth_motion(t)
    names = ["fr3_finger_joint1", "fr3_finger_joint2", *FR3[::-1]]
    pos = np.hstack([np.full((len(t), 2), 0.03), q[:, ::-1]])
    path = write_mcap_joint_states(tmp_path / "robot.mcap", stamps, names, pos)
    tr = load_trajectory(path)
    assert tr.source["resampled"] and tr.source["median_step_ms"] == pytest.approx(1000 / 30, abs=1e-3)
    assert tr.n_slots == (stamps[-1] - stamps[0]) // 10**6 + 1
    # exact at the original samples, linear in between
    k = (stamps - stamps[0]) // 10**6
    on = (stamps - stamps[0]) % 10**6 == 0
    assert np.allclose(tr.q[k[on]], q[on], atol=1e-12)
    mid = (k[10] + k[11]) // 2
    w = (tr.t_ns[mid] - stamps[10]) / (stamps[11] - stamps[10])
    assert np.allclose(tr.q[mid], q[10] * (1 - w) + q[11] * w)
    assert np.allclose(tr.gripper_width, 0.06)
    assert tr.source["velocity"].startswith("central differences")
    assert set(tr.missing_for_fs()) == {"contact force", "gripper state"}


def test_jittered_1khz_log_reports_gaps(tmp_path):
    rng = np.random.default_rng(4)
    steps = rng.uniform(0.7e6, 1.3e6, 3000).astype(np.int64)
    steps[[500, 1800]] = [9_000_000, 6_000_000]  # two stalls
    stamps = T0 + np.r_[0, np.cumsum(steps)]
    q = smooth_motion((stamps - T0) / 1e9)
    path = write_mcap_joint_states(tmp_path / "jitter.mcap", stamps, FR3, q, velocity=np.gradient(q, axis=0))
    tr = load_trajectory(path)
    gaps = tr.source["gaps"]
    assert [round(g["length_ms"]) for g in gaps] == [9, 6]
    assert gaps[0]["start_s"] == pytest.approx((stamps[500] - T0) / 1e9)
    assert np.allclose(tr.q, resample_linear(stamps, q, tr.t_ns))
    assert tr.source["velocity"] == "log"


@pytest.mark.parametrize(("writer", "name"), [(write_rosbag2, "bag2"), (write_rosbag1, "bag1.bag")])
def test_ros_bags_read_like_mcap(tmp_path, writer, name):
    t = np.arange(0, 0.5, 0.002)
    stamps = T0 + np.round(t * 1e9).astype(np.int64)
    q = smooth_motion(t, seed=2)
    path = writer(tmp_path / name, stamps, [f"panda_joint{i}" for i in range(1, 8)], q, velocity=np.zeros_like(q))
    tr = load_trajectory(path)
    panda = [f"panda_joint{i}" for i in range(1, 8)]
    ref = load_trajectory(write_mcap_joint_states(tmp_path / "same.mcap", stamps, panda, q, velocity=np.zeros_like(q)))
    assert tr.source["format"] in ("rosbag2", "ros1")
    assert np.array_equal(tr.t_ns, ref.t_ns) and np.allclose(tr.q, ref.q, atol=0)


def test_bad_inputs(tmp_path):
    t = np.arange(0, 0.1, 0.001)
    stamps = T0 + np.round(t * 1e9).astype(np.int64)
    q = smooth_motion(t)
    bad = q.copy()
    bad[42, 3] = np.nan
    with pytest.raises(LogFormatError, match=r"fr3_joint4 is nan in message 42 .*t = 0\.0420 s"):
        load_trajectory(write_mcap_joint_states(tmp_path / "nan.mcap", stamps, FR3, bad))
    back = stamps.copy()
    back[[10, 11]] = back[[11, 10]]
    with pytest.raises(LogFormatError, match="go backwards at message 11"):
        # header stamps out of order in a file whose log times are in order
        load_trajectory(write_mcap_joint_states(tmp_path / "back.mcap", back, FR3, q, log_times_ns=stamps))
    dup = stamps.copy()
    dup[20] = dup[19]
    tr = load_trajectory(write_mcap_joint_states(tmp_path / "dup.mcap", dup, FR3, q))
    assert tr.source["duplicates_dropped"] == 1
    with pytest.raises(TopicError, match=r"dup\.mcap has no topic /arm/joints \(remapped from /joint_states\); "
                                         r"its topics: /joint_states"):
        load_trajectory(tmp_path / "dup.mcap", TopicMap(joints="/arm/joints"))
    ur5 = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
           "wrist_3_joint"]
    with pytest.raises(TopicError, match=r"do not match the 7-joint Panda model .*shoulder_pan_joint"):
        load_trajectory(write_mcap_joint_states(tmp_path / "ur5.mcap", stamps, ur5, q[:, :6]))
    (tmp_path / "x.csv").write_text("a,b\n")
    with pytest.raises(LogFormatError, match="unsupported log type"):
        load_trajectory(tmp_path / "x.csv")


def test_match_joints():
    arm, fingers = match_joints(["panda_finger_joint2", "panda_joint3", "panda_joint1", "panda_joint2", "panda_joint4",
                                 "panda_joint5", "panda_joint6", "panda_joint7", "panda_finger_joint1"])
    assert arm == [2, 3, 1, 4, 5, 6, 7] and fingers == [8, 0]
    with pytest.raises(TopicError, match="joint1 appears 2 times"):
        match_joints(["a/joint1", "b/joint1"] + [f"joint{i}" for i in range(2, 8)])


@settings(max_examples=60, deadline=None)
@given(steps=st.lists(st.integers(200_000, 40_000_000), min_size=2, max_size=60), a=st.floats(-5, 5),
       b=st.floats(-3, 3))
def test_resampling_is_exact_on_linear_signals(steps, a, b):
    t = T0 + np.r_[0, np.cumsum(steps)].astype(np.int64)
    grid = slot_grid(t)
    assert grid[0] == t[0] and grid[-1] <= t[-1] < grid[-1] + 10**6
    x = a + b * (t - t[0]) / 1e9
    y = resample_linear(t, x[:, None], grid)[:, 0]
    assert np.allclose(y, a + b * (grid - t[0]) / 1e9, atol=1e-9)
    held = resample_hold(t, np.arange(len(t)), grid)
    assert np.all(t[held] <= grid) and np.all(np.diff(held) >= 0)
    nxt = np.minimum(held + 1, len(t) - 1)
    assert np.all((t[nxt] > grid) | (held == len(t) - 1))


def test_find_gaps():
    t = np.array([0, 1, 2, 3, 10, 11, 12]) * 10**6
    med, gaps = find_gaps(t)
    assert med == 1.0 and gaps == [{"start_s": 0.003, "length_ms": 7.0}]



def test_a_day_long_gap_is_refused_in_bounded_memory(tmp_path):
    """One JointState stamp a day late would make an 86-million-slot grid (3.4 GB): refused, naming the gap,
    before any slot is allocated (peak memory measured around the calls)."""
    t = np.arange(0, 0.2, 0.001)
    stamps = T0 + np.round(t * 1e9).astype(np.int64)
    stamps[-1] += 86_400 * 10**9
    path = write_mcap_joint_states(tmp_path / "late.mcap", stamps, FR3, smooth_motion(t))
    tracemalloc.start()
    try:
        with pytest.raises(LogFormatError, match=r"^/joint_states has a gap of 86400\.001 s after message 198 "
                                                 r"\(t = 0\.198 s to 86400\.199 s\); gaps longer than 10 s are not "
                                                 r"bridged: split the log at the gap$"):
            load_trajectory(path)
        # a longer allowed gap still meets the bound on the whole grid
        with pytest.raises(LogFormatError, match=r"^the log spans 86400\.199 s, 86400200 slots of 1 ms; at most "
                                                 r"7200000 slots are replayed: cut the log into shorter ones$"):
            load_trajectory(path, max_gap_s=1e6)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 50e6, peak
    stamps[-1] -= 86_400 * 10**9 - 5 * 10**9  # a 5 s stall is bridged
    tr = load_trajectory(write_mcap_joint_states(tmp_path / "stall.mcap", stamps, FR3, smooth_motion(t)))
    assert tr.n_slots == 5200 and tr.source["gaps"][-1]["length_ms"] == pytest.approx(5001)
