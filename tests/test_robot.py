"""Both twins load one URDF: PyBullet and Pinocchio agree on kinematics and inertia."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from gsc_replay import robot

pb = pytest.importorskip("pybullet")

MASS_MATRIX_RTOL = 1e-8
"""Tolerance on the joint-space mass matrix, relative to its largest entry (measured ~2e-10)."""


@pytest.fixture(scope="module")
def bullet(tmp_path_factory):
    from gsc_replay.recorders._pybullet import p  # noqa: PLC0415 - optional: the sim extra (PyBullet); skipped without it

    cid = p.connect(p.DIRECT)
    urdf = robot.write_resolved_urdf(tmp_path_factory.mktemp("urdf"))
    rid = p.loadURDF(str(urdf), useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
    info = [p.getJointInfo(rid, j, physicsClientId=cid) for j in range(p.getNumJoints(rid, physicsClientId=cid))]
    joints = {i[1].decode(): i[0] for i in info}
    links = {i[12].decode(): i[0] for i in info}
    yield p, cid, rid, [joints[n] for n in robot.ALL_JOINTS], links
    p.disconnect(cid)


def test_mesh_paths_resolve():
    text = robot.resolved_urdf_text()
    assert "package://" not in text
    meshes = [s.split('"')[1] for s in text.split('filename=')[1:]]
    assert meshes and all(__import__("os").path.exists(m) for m in meshes)


@pytest.mark.parametrize("frame", [robot.EE_FRAME, robot.HAND_FRAME, "panda_link4"])
def test_forward_kinematics_agree(bullet, frame):
    p, cid, rid, movable, links = bullet
    model = robot.load_model(with_fingers=True)
    data = model.createData()
    fid = model.getFrameId(frame)
    rng = np.random.default_rng(123)
    pos_err, rot_err = [], []
    for _ in range(60):
        q = rng.uniform(model.lowerPositionLimit, model.upperPositionLimit)
        for j, v in zip(movable, q, strict=True):
            p.resetJointState(rid, j, float(v), physicsClientId=cid)
        ls = p.getLinkState(rid, links[frame], computeForwardKinematics=True, physicsClientId=cid)
        R = np.array(p.getMatrixFromQuaternion(ls[5])).reshape(3, 3)
        pin.framesForwardKinematics(model, data, q)
        oM = data.oMf[fid]
        pos_err.append(np.abs(np.array(ls[4]) - oM.translation).max())
        rot_err.append(np.linalg.norm(pin.log3(R.T @ oM.rotation)))
    assert max(pos_err) <= 1e-6
    assert max(rot_err) <= 1e-6


def test_mass_matrix_agrees(bullet):
    p, cid, rid, _movable, _ = bullet
    model = robot.load_model(with_fingers=True)
    data = model.createData()
    rng = np.random.default_rng(7)
    for _ in range(50):
        q = rng.uniform(model.lowerPositionLimit, model.upperPositionLimit)
        M_pb = np.array(p.calculateMassMatrix(rid, q.tolist(), physicsClientId=cid))
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        assert np.abs(M_pb - M).max() <= MASS_MATRIX_RTOL * np.abs(M).max()


def test_arm_model_and_limits():
    m = robot.load_model(with_fingers=False)
    assert m.nq == 7 and tuple(m.names[1:]) == robot.ARM_JOINTS
    lim = robot.arm_limits()
    assert np.allclose(lim["v_max"], [2.175] * 4 + [2.61] * 3)
    assert np.allclose(lim["tau_max"], [87] * 4 + [12] * 3)
    assert np.all(lim["q_max"] > lim["q_min"])


def test_urdf_joint_transforms_match_pinocchio():
    """The /tf transforms computed from the URDF equal Pinocchio's link placements."""
    model = robot.load_model(with_fingers=True)
    data = model.createData()
    q = np.array([0.3, -0.7, 0.2, -2.0, 0.5, 1.8, -0.4, 0.01, 0.03])
    pin.framesForwardKinematics(model, data, q)
    world = {robot.BASE_FRAME: (np.zeros(3), np.eye(3))}
    col = {n: i for i, n in enumerate(robot.ALL_JOINTS)}
    for j in robot.urdf_joints():  # file order is parent before child
        t, R = robot.joint_transforms(j, np.array([q[col[j["name"]]] if j["name"] in col else 0.0]))
        pt, pR = world[j["parent"]]
        world[j["child"]] = (pt + pR @ t[0], pR @ R[0])
    for name, (t, R) in world.items():
        oM = data.oMf[model.getFrameId(name)]
        assert np.allclose(t, oM.translation, atol=1e-12) and np.allclose(R, oM.rotation, atol=1e-12)
    quat = robot.matrix_to_quaternion_xyzw(world[robot.EE_FRAME][1][None])[0]
    assert np.isclose(np.linalg.norm(quat), 1) and quat[3] >= 0


def test_matrix_to_quaternion_gives_pinocchios_numbers_bit_for_bit():
    """The vectorised conversion equals ``pin.Quaternion(m).coeffs()`` (w >= 0) in every bit: rotations of
    every angle, the half turns and ties on the diagonal (the branch without a positive trace), and
    matrices that are not rotations at all."""
    rng = np.random.default_rng(7)
    mats = [np.array([pin.exp3(rng.normal(size=3) * s) for s in rng.uniform(0, 4, 3000)])]
    for axis in ([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, 1, 1]):
        a = np.asarray(axis, float) / np.linalg.norm(axis)
        mats.append(np.array([pin.exp3(a * th) for th in np.linspace(-np.pi, np.pi, 201)]))
    mats.append(np.array([np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]))
    mats.append(rng.normal(size=(2000, 3, 3)))
    mats.append(np.round(rng.normal(size=(2000, 3, 3)), 1))
    R = np.concatenate(mats)
    want = np.array([pin.Quaternion(m).coeffs() for m in R])
    want[want[:, 3] < 0] *= -1
    with np.errstate(invalid="ignore"):  # a few of the non-rotations have no real quaternion (NaN either way)
        got = robot.matrix_to_quaternion_xyzw(R)
    assert np.array_equal(got.view(np.uint64), want.view(np.uint64))
    assert robot.matrix_to_quaternion_xyzw(R[:6].reshape(2, 3, 3, 3)).shape == (2, 3, 4)
