"""Feature Selection: hand-computed branches of Algorithms 1-3, message sizes, and the default logs."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from gsc_replay import robot
from gsc_replay.errors import ConfigError
from gsc_replay.sim import features as F

TH = F.FSConfig().resolved({})  # v_th 1e-3 m/s, rho1 0.05 N, rho2 0.156 N/slot


def inputs(rows):
    """rows: (|v_ee|, v_z, |f|, d|f|, r', closed)."""
    a = np.array(rows, dtype=float)
    return F.FSInputs(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5].astype(bool))


def labels(task, rows):
    t = F.fs_tables(task, inputs(rows), TH)
    names = np.asarray(F.FS_PHASES)
    return [list(names[t.phase[m]]) for m in (0, 1)], [list(F.FEATURE_BYTES[t.features[m]]) for m in (0, 1)]


def test_message_sizes():
    assert F.BYTES_FULL == 44 and F.FEATURE_BYTES[F.FEAT_FULL] == 44
    assert F.FEATURE_BYTES[F.FEAT_Q] == 28 and F.FEATURE_BYTES[F.FEAT_G] == 4 and F.FEATURE_BYTES[F.FEAT_F] == 12
    assert F.FEATURE_BYTES[F.FEAT_Q | F.FEAT_F] == 40 and F.FEATURE_BYTES[F.FEAT_G | F.FEAT_F] == 16


def test_algorithm_1_pick_place():
    rows = [
        (0.3, 0.1, 0.0, 0.0, 0.0, 0),     # moving, no contact -> reach (Q)
        (0.3, 0.1, 30.0, 0.05, 0.0, 1),   # moving, steady contact -> transport (Q, f)
        (0.3, 0.1, 30.0, 2.0, 0.0, 1),    # moving, force jumps -> anomaly (full)
        (1e-5, 0.0, 5.0, 3.0, -0.1, 1),   # static, force rising -> grasp (g, f) if mismatch
        (1e-5, 0.0, 30.0, 0.0, 0.0, 0),   # static, holding -> pre-release (g) if mismatch
        (1e-5, 0.0, 0.0, -30.0, 0.2, 0),  # static, no contact, opening -> release (g) if mismatch
        (1e-5, 0.0, 0.0, 0.0, -0.1, 1),   # static, closing before contact -> anomaly if mismatch
    ]
    (no_mm, mm), (b0, b1) = labels("pick_place", rows)
    assert mm == ["reach", "transport", "anomaly", "grasp", "pre_release", "release", "anomaly"]
    assert b1 == [28, 40, 44, 16, 4, 4, 44]
    assert no_mm == ["reach", "transport", "anomaly", "pause", "pause", "pause", "pause"]
    assert b0 == [28, 40, 44, 0, 0, 0, 0]


def test_algorithm_3_push_pull_needs_horizontal_motion():
    rows = [(0.2, 0.0005, 30.0, 0.05, 0.0, 1), (0.2, 0.01, 30.0, 0.05, 0.0, 1)]
    (no_mm, _), (b0, _) = labels("push_pull", rows)
    assert no_mm == ["push/pull", "anomaly"] and b0 == [40, 44]


def test_algorithm_2_pick_toss():
    rows = [
        (0.5, 0.1, 0.0, 0.0, 0.0, 1),     # moving, no contact: reach, or toss while the gripper state differs
        (0.5, 0.1, 30.0, 0.0, 0.0, 1),    # moving, contact -> toss (Q, g)
        (1e-5, 0.0, 30.0, 0.0, 0.0, 1),   # static, contact -> pre-toss (Q)
        (1e-5, 0.0, 0.0, 3.0, 0.0, 1),    # static, force rising, mismatch -> grasp (g, f)
        (1e-5, 0.0, 0.0, 0.0, 0.0, 0),    # static, nothing -> pause
    ]
    (no_mm, mm), (b0, b1) = labels("pick_toss", rows)
    assert no_mm == ["reach", "toss", "pre_toss", "pause", "pause"] and b0 == [28, 32, 28, 0, 0]
    assert mm == ["toss", "toss", "pre_toss", "grasp", "pause"] and b1 == [32, 32, 28, 16, 0]
    literal = F.fs_tables("pick_toss", inputs(rows), F.FSConfig(toss_mismatch_first=False).resolved({}))
    assert F.FS_PHASES[literal.phase[1, 0]] == "reach"


def test_thresholds_come_from_the_log_metadata():
    th = F.FSConfig().resolved({"force_rho1_n": "0.2", "force_rho2_n_per_slot": "0.5"})
    assert th["rho1_n"] == 0.2 and th["rho2_n_per_slot"] == 0.5 and th["v_th_m_s"] == pytest.approx(1e-3)
    th = F.FSConfig(rho1_n=0.1).resolved({"force_rho1_n": "0.2"})
    assert th["rho1_n"] == 0.1


def test_bad_settings():
    with pytest.raises(ConfigError, match="ee_precision_m"):
        F.FSConfig(ee_precision_m=0)
    with pytest.raises(ConfigError, match="on_anomaly"):
        F.FSConfig(on_anomaly="crash")
    with pytest.raises(ConfigError, match="no algorithm for task 'stack'"):
        F.fs_tables("stack", inputs([(0, 0, 0, 0, 0, 0)]), TH)


def test_phase_accuracy_counts_push_pull_for_both():
    fs = np.array([F.FS_PHASES.index(x) for x in ["reach", "push/pull", "push/pull", "anomaly"]])
    acc = F.phase_accuracy(fs, np.array([0, 1, 2, 2]), ("reach", "pull", "push"))
    assert acc["accuracy"] == 0.75
    assert acc["per_phase"]["push"] == {"anomaly": 0.5, "push/pull": 0.5}


def test_end_effector_velocity_is_jacobian_times_qdot():
    rng = np.random.default_rng(0)
    m = robot.load_model(False)
    q = rng.uniform(m.lowerPositionLimit, m.upperPositionLimit, (5, 7))
    dq = rng.normal(size=(5, 7))
    v = F.end_effector_velocity(q, dq)
    d = m.createData()
    for i in range(5):
        J = pin.computeFrameJacobian(m, d, q[i], m.getFrameId(robot.EE_FRAME), pin.LOCAL_WORLD_ALIGNED)
        assert np.allclose(v[i], J[:3] @ dq[i], atol=1e-12)
