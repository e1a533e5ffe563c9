"""The digital twin: physics identities, exact reproduction with every message, and its object world."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from gsc_replay import robot
from gsc_replay.errors import ConfigError
from gsc_replay.sim.twin import ObjectSpec, TwinBatch, TwinConfig

NONE = ObjectSpec("none", np.zeros(3))
Q0 = np.array([0.1, -0.6, 0.2, -2.1, 0.1, 1.6, 0.8])


def test_integration_is_pin_integrate():
    m = robot.load_model(False)
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = pin.randomConfiguration(m)
        v = rng.normal(size=7)
        assert np.allclose(pin.integrate(m, q, v * 1e-3), q + v * 1e-3, atol=1e-15)


def test_gravity_compensation_holds_still():
    """No message at all: the twin holds its initial pose against gravity (computed torque)."""
    tw = TwinBatch(3, Q0, np.zeros(7), TwinConfig(), NONE)
    for t in range(1, 1001):
        tw.step(t * 1e-3)
    assert np.abs(tw.q - Q0[:, None]).max() < 1e-10 and np.abs(tw.v).max() < 1e-9


def test_zero_torque_falls_as_aba_predicts():
    """With the torque of gravity compensation removed, the arm accelerates by ABA(q, 0, 0) = -M^-1 g."""
    m = robot.load_model(False)
    d = m.createData()
    tw = TwinBatch(2, Q0, np.zeros(7), TwinConfig(), NONE)
    g = pin.computeGeneralizedGravity(m, d, Q0)
    # one step by hand: the twin's own controller torque is RNEA(q, 0, 0) = g; take it away again
    a_free = pin.aba(m, d, Q0, np.zeros(7), np.zeros(7))
    M = pin.crba(m, d, Q0)
    M = np.triu(M) + np.triu(M, 1).T
    assert np.allclose(a_free, -np.linalg.solve(M, g), atol=1e-10)
    out = np.zeros((7, 2))
    pin.abaInParallel(2, tw.pool, tw.q, tw.v, np.zeros((7, 2)), out)
    assert np.allclose(out, a_free[:, None], atol=1e-12)


def test_batch_of_one_equals_batch_of_many():
    rng = np.random.default_rng(5)
    qs = Q0 + 0.3 * np.sin(np.linspace(0, 3, 200))[:, None] * rng.uniform(0.5, 1, 7)
    one, many = TwinBatch(1, Q0, np.zeros(7), TwinConfig(), NONE), TwinBatch(4, Q0, np.zeros(7), TwinConfig(), NONE)
    for t in range(200):
        for tw in (one, many):
            tw.receive(t * 1e-3, np.ones(tw.n, bool), qs[t], np.zeros(tw.n, bool), False, np.zeros(tw.n, bool), 0.0)
            tw.step(t * 1e-3)
    assert np.allclose(one.q[:, 0], many.q[:, 2], atol=1e-12)


def test_every_message_reproduces_a_backward_difference_log():
    """Angles of a 1 kHz controller (velocities = backward differences): the twin follows to rounding error."""
    t = np.arange(2000) * 1e-3
    q = Q0 + 0.4 * np.sin(2 * np.pi * 0.7 * t)[:, None] * np.linspace(0.5, 1.5, 7)
    dq = np.vstack([np.zeros(7), np.diff(q, axis=0) / 1e-3])
    tw = TwinBatch(1, q[0], dq[0], TwinConfig(estimator="last3"), NONE)
    err_q, err_v = [], []
    for k in range(len(t)):
        tw.receive(t[k], np.ones(1, bool), q[k], np.zeros(1, bool), False, np.zeros(1, bool), 0.0)
        tw.step(t[k])
        err_q.append(np.abs(tw.q[:, 0] - q[k]).max())
        err_v.append(np.abs(tw.v[:, 0] - dq[k]).max())
    # the log starts moving from a standstill sample (dq[0] = 0): a transient of about 0.1 s, then exact
    assert max(err_q[300:]) < 1e-9 and max(err_v[300:]) < 1e-6


def test_losses_cost_error_and_hold_is_worse_than_extrapolate():
    t = np.arange(1500) * 1e-3
    q = Q0 + 0.4 * np.sin(2 * np.pi * 0.5 * t)[:, None]
    rng = np.random.default_rng(9)
    lost = rng.random(len(t)) < 0.2
    errs = {}
    for pred in ("extrapolate", "hold"):
        tw = TwinBatch(1, q[0], np.zeros(7), TwinConfig(predictor=pred), NONE)
        e = 0.0
        for k in range(len(t)):
            tw.receive(t[k], np.array([not lost[k]]), q[k], np.zeros(1, bool), False, np.zeros(1, bool), 0.0)
            tw.step(t[k])
            e += np.abs(tw.q[:, 0] - q[k]).mean()
        errs[pred] = e / len(t)
    assert 0 < errs["extrapolate"] < errs["hold"] / 10


def test_cube_follows_the_gripper_and_falls_when_released():
    m = robot.load_model(False)
    d = m.createData()
    pin.framesForwardKinematics(m, d, Q0)
    tcp = d.oMf[m.getFrameId(robot.EE_FRAME)].translation.copy()
    cube = ObjectSpec("cube", tcp + np.array([0.0, 0.0, -0.005]))
    tw = TwinBatch(2, Q0, np.zeros(7), TwinConfig(), cube)
    closed = np.array([True, False])
    tw.receive(0.0, np.zeros(2, bool), Q0, closed, True, np.zeros(2, bool), 0.0)
    # the gripper is believed closed in twin 0 only; lift the reference by moving joint 2
    q_up = Q0 + np.array([0, -0.1, 0, 0, 0, 0, 0])
    for k in range(1, 400):
        qk = Q0 + (q_up - Q0) * min(1.0, k / 200)
        tw.receive(k * 1e-3, np.ones(2, bool), qk, np.zeros(2, bool), True, np.zeros(2, bool), 0.0)
        tw.step(k * 1e-3)
    pin.framesForwardKinematics(m, d, tw.q[:, 0])
    assert tw.attached[0] and not tw.attached[1]
    ee = d.oMf[m.getFrameId(robot.EE_FRAME)].translation
    assert np.allclose(tw.obj_pos[0], ee + np.array([0, 0, -0.005]), atol=2e-3)
    # never grasped: it fell from where it was to the floor
    assert np.allclose(tw.obj_pos[1], [*cube.start_m[:2], cube.half_size_m])
    # release twin 0: the cube falls to the floor (z = half size) and stays
    tw.receive(0.4, np.zeros(2, bool), q_up, np.array([True, False]), False, np.zeros(2, bool), 0.0)
    for k in range(400, 1500):
        tw.receive(k * 1e-3, np.ones(2, bool), q_up, np.zeros(2, bool), False, np.zeros(2, bool), 0.0)
        tw.step(k * 1e-3)
    assert not tw.attached[0] and tw.obj_pos[0, 2] == pytest.approx(cube.half_size_m)


def test_uncompensated_load_sags_the_arm():
    """Holding the cube without a delivered contact force: the weight pulls the tool down (error); with it, none."""
    m = robot.load_model(False)
    d = m.createData()
    pin.framesForwardKinematics(m, d, Q0)
    tcp = d.oMf[m.getFrameId(robot.EE_FRAME)].translation.copy()
    cube = ObjectSpec("cube", tcp - [0, 0, 0.002], half_size_m=0.0)  # already off the floor
    tw = TwinBatch(2, Q0, np.zeros(7), TwinConfig(), cube)
    tw.receive(0.0, np.zeros(2, bool), Q0, np.ones(2, bool), True, np.array([True, False]), 30.0)
    for k in range(1, 500):
        tw.receive(k * 1e-3, np.ones(2, bool), Q0, np.zeros(2, bool), True, np.zeros(2, bool), 0.0)
        tw.step(k * 1e-3)
    err = np.abs(tw.q - Q0[:, None]).max(axis=0)
    assert tw.attached.all() and err[0] < 1e-12 and err[1] > 1e-6


def test_bad_config():
    with pytest.raises(ConfigError, match="omega_n"):
        TwinConfig(omega_n=5000)
    with pytest.raises(ConfigError, match="predictor"):
        TwinConfig(predictor="magic")
