"""The one robot description both twins share: the Franka Panda of example-robot-data.

The physical twin (PyBullet, ``recorders/``) and the digital twin (Pinocchio)
load the same URDF file, so their kinematics and inertias agree by
construction; ``tests/test_robot.py`` checks that they do.

This module reads files of the installed example-robot-data package only; it
never writes except in :func:`write_resolved_urdf`, which the recorder calls
with a temporary directory.
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import os
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gsc_replay.errors import GscError, RobotDescriptionError

URDF_SUBPATH = "panda_description/urdf/panda.urdf"
PACKAGE_PREFIX = "package://example-robot-data/"

ARM_JOINTS: tuple[str, ...] = tuple(f"panda_joint{i}" for i in range(1, 8))
"""The seven arm joints, in kinematic order (N_j = 7 in the paper)."""
FINGER_JOINTS: tuple[str, ...] = ("panda_finger_joint1", "panda_finger_joint2")
ALL_JOINTS: tuple[str, ...] = ARM_JOINTS + FINGER_JOINTS
N_JOINTS = len(ARM_JOINTS)

BASE_FRAME = "panda_link0"
HAND_FRAME = "panda_hand"
"""Frame of the hand; the contact force f_t is expressed in it."""
EE_FRAME = "panda_hand_tcp"
"""Tool centre point between the fingertips: the end effector of Eq. (ee)."""
LEFT_FINGER_LINK = "panda_leftfinger"
RIGHT_FINGER_LINK = "panda_rightfinger"

FINGER_MAX_M = 0.04
"""Travel of one finger (URDF limit); the gripper width r_t is the sum of both fingers."""


@functools.lru_cache(maxsize=1)
def panda_urdf_path() -> Path:
    """Path of the Panda URDF shipped by example-robot-data.

    """
    import example_robot_data  # noqa: PLC0415 - heavy (about 0.1 s): `gsc-replay --help` does not load it

    robots = Path(os.path.realpath(example_robot_data.getModelPath(URDF_SUBPATH)))
    return robots / URDF_SUBPATH


def share_dir() -> Path:
    """The ``share/example-robot-data`` directory that ``package://example-robot-data/`` names."""
    return panda_urdf_path().parents[3]


@functools.lru_cache(maxsize=1)
def urdf_text() -> str:
    """The URDF exactly as shipped (meshes as ``package://`` URIs).

    This is what a log's ``/robot_description`` carries, so a file's bytes do
    not depend on where the package is installed.
    """
    return panda_urdf_path().read_text()


def resolved_urdf_text() -> str:
    """The URDF with ``package://`` mesh URIs replaced by absolute paths (for PyBullet)."""
    return urdf_text().replace(PACKAGE_PREFIX, str(share_dir()) + "/")


def write_resolved_urdf(directory: str | os.PathLike, visuals: bool = True) -> Path:
    """Write the mesh-resolved URDF into ``directory`` and return its path.

    Args:
        visuals: keep the ``<visual>`` elements. A simulation without a renderer
            does not need them, and parsing their COLLADA meshes is most of the
            time PyBullet takes to load the arm (0.4 s of 0.4 s); collision
            shapes and inertias are untouched.
    """
    text = resolved_urdf_text()
    if not visuals:
        text = re.sub(r"<visual>.*?</visual>", "", text, flags=re.S)
    path = Path(directory) / ("panda_resolved.urdf" if visuals else "panda_resolved_novisual.urdf")
    path.write_text(text)
    return path


@functools.lru_cache(maxsize=2)
def _full_model():
    import pinocchio as pin  # noqa: PLC0415 - heavy (about 0.1 s): `gsc-replay --help` does not load it

    return pin.buildModelFromXML(urdf_text())


@functools.lru_cache(maxsize=4)
def _model_of_text(text: str):
    import pinocchio as pin  # noqa: PLC0415 - heavy (about 0.1 s): `gsc-replay --help` does not load it

    return pin.buildModelFromXML(text)


def load_model(with_fingers: bool = True, desc: RobotDescription | None = None):
    """Build the Pinocchio model of the Panda (or of ``desc``, a ``--urdf`` robot).

    Args:
        with_fingers: keep the two prismatic finger joints (nq = 9). With False
            they are locked at their open position (nq = 7), which is the arm the
            digital twin simulates.
        desc: another robot's description (:func:`robot_description`); its fingers are locked at their upper
            limit (the open gripper).

    Returns:
        A fresh ``pinocchio.Model`` (callers make their own ``createData()``).
    """
    import pinocchio as pin  # noqa: PLC0415 - heavy (about 0.1 s): `gsc-replay --help` does not load it

    if desc is not None:
        other = _model_of_text(desc.text)
        if with_fingers:
            return pin.Model(other)
        q_open = pin.neutral(other)
        for name in desc.finger_joints:
            j = other.joints[other.getJointId(name)]
            q_open[j.idx_q] = other.upperPositionLimit[j.idx_q]
        return pin.buildReducedModel(other, [other.getJointId(n) for n in desc.finger_joints], q_open)
    full = _full_model()
    if with_fingers:
        return pin.Model(full)
    lock = [full.getJointId(name) for name in FINGER_JOINTS]
    q_ref = pin.neutral(full)
    q_ref[-2:] = FINGER_MAX_M
    return pin.buildReducedModel(full, lock, q_ref)


def arm_limits(desc: RobotDescription | None = None) -> dict[str, np.ndarray]:
    """Position, velocity and effort limits of the seven arm joints, from the URDF (the Panda's, or ``desc``'s).

    Returns:
        ``q_min``, ``q_max`` (rad), ``v_max`` (rad/s, symmetric so the
        velocity range is ``2 * v_max``), ``tau_max`` (N m), each shape ``(7,)``.
    """
    m = _full_model() if desc is None else _model_of_text(desc.text)
    names = ARM_JOINTS if desc is None else desc.arm_joints
    idx = [m.joints[m.getJointId(n)].idx_q for n in names]
    vidx = [m.joints[m.getJointId(n)].idx_v for n in names]
    return {
        "q_min": np.array(m.lowerPositionLimit[idx]),
        "q_max": np.array(m.upperPositionLimit[idx]),
        "v_max": np.array(m.velocityLimit[vidx]),
        "tau_max": np.array(m.effortLimit[vidx]),
    }


def urdf_joints(text: str | None = None) -> list[dict]:
    """The URDF's joints in file order: name, type, parent, child, origin ``xyz``/``rpy``, ``axis`` (of the
    Panda's URDF, or of ``text``)."""
    def numbers(text: str) -> np.ndarray:
        return np.array([float(v) for v in text.split()])

    def link(joint: ET.Element, tag: str) -> str | None:
        elem = joint.find(tag)
        if elem is None:
            raise GscError(f"URDF joint {joint.get('name')} has no <{tag}>")
        return elem.get("link")

    out = []
    for j in ET.fromstring(urdf_text() if text is None else text).iter("joint"):
        origin = j.find("origin")
        axis = j.find("axis")
        out.append({
            "name": j.get("name"),
            "type": j.get("type"),
            "parent": link(j, "parent"),
            "child": link(j, "child"),
            "xyz": numbers(origin.get("xyz", "0 0 0") if origin is not None else "0 0 0"),
            "rpy": numbers(origin.get("rpy", "0 0 0") if origin is not None else "0 0 0"),
            "axis": numbers(axis.get("xyz", "1 0 0") if axis is not None else "1 0 0"),
        })
    return out


def rpy_matrix(rpy: np.ndarray) -> np.ndarray:
    """URDF roll-pitch-yaw to a rotation matrix (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    r, p_, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p_), np.sin(p_), np.cos(y), np.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def joint_transforms(joint: dict, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Parent-to-child transforms of one URDF joint for many joint values.

    Args:
        joint: an entry of :func:`urdf_joints`.
        values: joint positions (rad or m), shape ``(K,)``.

    Returns:
        ``translation (K, 3)`` m and ``rotation (K, 3, 3)``.
    """
    values = np.asarray(values, dtype=float)
    R0 = rpy_matrix(joint["rpy"])
    k = values.shape[0]
    t = np.tile(joint["xyz"], (k, 1))
    if joint["type"] in ("revolute", "continuous"):
        a = joint["axis"] / np.linalg.norm(joint["axis"])
        K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        s, c = np.sin(values)[:, None, None], np.cos(values)[:, None, None]
        Rq = np.eye(3) + s * K + (1 - c) * (K @ K)
        return t, R0 @ Rq
    if joint["type"] == "prismatic":
        return t + values[:, None] * (R0 @ joint["axis"]), np.tile(R0, (k, 1, 1))
    return t, np.tile(R0, (k, 1, 1))


def matrix_to_quaternion_xyzw(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` to unit quaternions ``(..., 4)`` as x, y, z, w (w >= 0).

    Eigen's conversion (``pin.Quaternion(R)``) for all matrices at once: the same operations in the same
    order on each matrix, the trace summed as Eigen's unrolled reduction sums three terms, ``R00 + (R11 +
    R22)``; no product is followed by a sum that a compiler could fuse. So the numbers are those of
    ``pin.Quaternion(m).coeffs()`` per matrix, which ``tests/test_robot.py`` checks bit for bit.
    """
    R = np.asarray(R, dtype=float)
    shape = R.shape[:-2]
    m = R.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    trace = m[:, 0, 0] + (m[:, 1, 1] + m[:, 2, 2])
    pos = trace > 0
    if pos.any():  # t = sqrt(trace + 1); w = t / 2; (x, y, z) = (R21 - R12, R02 - R20, R10 - R01) * (0.5 / t)
        a = m[pos]
        t = np.sqrt(trace[pos] + 1.0)
        out[pos, 3] = 0.5 * t
        t = 0.5 / t
        out[pos, 0] = (a[:, 2, 1] - a[:, 1, 2]) * t
        out[pos, 1] = (a[:, 0, 2] - a[:, 2, 0]) * t
        out[pos, 2] = (a[:, 1, 0] - a[:, 0, 1]) * t
    rest = ~pos  # (a NaN trace too, as in Eigen)
    if rest.any():  # from the largest diagonal element i (the first of equal ones), j = i + 1, k = j + 1 mod 3
        b = m[rest]
        r = np.arange(b.shape[0])
        i = np.where(b[:, 1, 1] > b[:, 0, 0], 1, 0)
        i = np.where(b[:, 2, 2] > b[r, i, i], 2, i)
        j = (i + 1) % 3
        k = (j + 1) % 3
        q = np.empty((b.shape[0], 4))
        t = np.sqrt(((b[r, i, i] - b[r, j, j]) - b[r, k, k]) + 1.0)
        q[r, i] = 0.5 * t
        t = 0.5 / t
        q[:, 3] = (b[r, k, j] - b[r, j, k]) * t
        q[r, j] = (b[r, j, i] + b[r, i, j]) * t
        q[r, k] = (b[r, k, i] + b[r, i, k]) * t
        out[rest] = q
    flip = out[:, 3] < 0
    out[flip] = -out[flip]
    return out.reshape(*shape, 4)


class BatchKinematics:
    """Tool position and translational Jacobian of many arm configurations at once, in numpy.

    The same URDF chain as Pinocchio (base -> joint1 ... joint7 -> tool frame),
    evaluated for ``(R, 7)`` configurations with batched matrix products;
    ``tests/test_robot.py`` checks it against ``pin.computeFrameJacobian``.
    """

    def __init__(self, frame: str = EE_FRAME, desc: RobotDescription | None = None):
        joints = {j["child"]: j for j in urdf_joints(None if desc is None else desc.text)}
        base = BASE_FRAME if desc is None else desc.base_frame
        chain = []
        link = frame
        while link in joints:
            chain.append(joints[link])
            link = joints[link]["parent"]
        if link != base:
            raise GscError(f"frame {frame} is not below {base}")
        self.chain = chain[::-1]
        col = {n: i for i, n in enumerate(ARM_JOINTS if desc is None else desc.arm_joints)}
        self.cols = [col.get(j["name"]) for j in self.chain]
        if sorted(c for c in self.cols if c is not None) != list(range(N_JOINTS)):
            raise GscError(f"the chain to {frame} does not hold the seven arm joints")
        self.origins = [(j["xyz"], rpy_matrix(j["rpy"])) for j in self.chain]
        axes = [j["axis"] / np.linalg.norm(j["axis"]) for j in self.chain]
        if not all(np.allclose(a, [0, 0, 1]) for a, c in zip(axes, self.cols, strict=True) if c is not None):
            raise GscError("BatchKinematics handles arm joints about their z axis only")
        # fold each fixed origin into one (translation, rotation) step
        self.steps = [(xyz, R0, c) for (xyz, R0), c in zip(self.origins, self.cols, strict=True)]

    def __call__(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Returns ``pos (R, 3)`` m and ``J (R, 3, 7)`` (d pos / d q) in the base frame."""
        q = np.atleast_2d(q)
        r = q.shape[0]
        R = np.zeros((r, 3, 3))  # identities (the values np.tile(np.eye(3), ...) gives)
        R[:, 0, 0] = R[:, 1, 1] = R[:, 2, 2] = 1.0
        p = np.zeros((r, 3))
        z = np.empty((r, N_JOINTS, 3))
        o = np.empty((r, N_JOINTS, 3))
        for xyz, R0, c in self.steps:
            p = p + R @ xyz
            R = R @ R0
            if c is not None:
                # every arm joint of the Panda turns about its local z axis: R <- R Rz(q), its columns written
                # into a new array (the array np.stack(..., axis=2) of them would make)
                cs, sn = np.cos(q[:, c])[:, None], np.sin(q[:, c])[:, None]
                c0, c1 = R[:, :, 0], R[:, :, 1]
                z[:, c] = R[:, :, 2]
                o[:, c] = p
                Rz = np.empty((r, 3, 3))
                Rz[:, :, 0] = cs * c0 + sn * c1
                Rz[:, :, 1] = cs * c1 - sn * c0
                Rz[:, :, 2] = R[:, :, 2]
                R = Rz
        d = p[:, None, :] - o
        J = np.empty((r, 3, N_JOINTS))  # z x d, row by row (what np.stack(..., axis=1) of the rows makes)
        J[:, 0] = z[..., 1] * d[..., 2] - z[..., 2] * d[..., 1]
        J[:, 1] = z[..., 2] * d[..., 0] - z[..., 0] * d[..., 2]
        J[:, 2] = z[..., 0] * d[..., 1] - z[..., 1] * d[..., 0]
        return p, J


# ------------------------------------------------------------------------------------ another robot (--urdf)

URDF_MAX_BYTES = 50_000_000
"""The largest robot description read (``--urdf``); a URDF of a 7-joint arm is tens of kB."""


@dataclass(frozen=True)
class RobotDescription:
    """Another robot's URDF (``--urdf``): a 7-joint arm with a two-finger gripper, its joints named as it likes.

    The arm's joints are its revolute joints in chain order (base to tool: the Panda's ``joint1 .. joint7``),
    the fingers its two prismatic joints in file order. The base frame is the chain's root link; the tool frame
    (the Panda's ``panda_hand_tcp``) is the end of the fixed joints below the fingers' parent link, while each
    link has one fixed child (the fingers' parent itself without one).
    """

    path: str
    text: str = field(repr=False)
    sha256: str
    name: str
    arm_joints: tuple[str, ...]
    finger_joints: tuple[str, ...]
    base_frame: str
    ee_frame: str

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The arm's joints then the fingers': the names a log's joint topic is matched by."""
        return self.arm_joints + self.finger_joints


def robot_description(path: str | os.PathLike) -> RobotDescription:
    """Read and check a ``--urdf`` file (once per path and content in a process).

    Raises:
        RobotDescriptionError: one line: a file that is missing, unreadable, not UTF-8 or not a URDF; one
            without exactly 7 revolute joints (saying how many it has) in one chain, or 2 prismatic finger
            joints; one Pinocchio cannot build, or whose arm joints do not all turn about their own z axis.
    """
    p = Path(path)
    try:
        if not p.exists():
            raise RobotDescriptionError(f"--urdf {path}: no such file")
        if not p.is_file():
            raise RobotDescriptionError(f"--urdf {path}: not a regular file")
        with open(p, "rb") as f:
            data = f.read(URDF_MAX_BYTES + 1)
    except OSError as exc:
        raise RobotDescriptionError(f"--urdf {path}: cannot read it ({exc.strerror or exc})") from None
    if len(data) > URDF_MAX_BYTES:
        raise RobotDescriptionError(f"--urdf {path}: larger than {URDF_MAX_BYTES // 1_000_000} MB; not a URDF")
    return _description(str(path), data)


@functools.lru_cache(maxsize=4)
def _description(path: str, data: bytes) -> RobotDescription:
    where = f"--urdf {path}"
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise RobotDescriptionError(f"{where} is not a URDF (not UTF-8 text)") from None
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise RobotDescriptionError(f"{where} is not a URDF (not XML: {exc})") from None
    if root.tag != "robot":
        raise RobotDescriptionError(f"{where} is not a URDF (its root element is <{root.tag}>, not <robot>)")
    try:
        joints = urdf_joints(text)
    except GscError as exc:
        raise RobotDescriptionError(f"{where} is not a usable URDF ({exc})") from None
    revolute = [j for j in joints if j["type"] == "revolute"]
    prismatic = [j for j in joints if j["type"] == "prismatic"]
    if len(revolute) != N_JOINTS:
        names = f" ({', '.join(str(j['name']) for j in revolute)})" if revolute else ""
        raise RobotDescriptionError(f"{where} has {len(revolute)} revolute joints{names}; the twin's arm needs "
                                    f"exactly {N_JOINTS}")
    if len(prismatic) != 2:
        raise RobotDescriptionError(f"{where} has {len(prismatic)} prismatic joints; the twin needs exactly 2 "
                                    "(the gripper's fingers)")
    by_child = {j["child"]: j for j in joints}

    def ancestors(link: str) -> list[str]:
        out, seen = [], {link}
        while link in by_child:
            j = by_child[link]
            out.append(j["name"])
            link = j["parent"]
            if link in seen:
                raise RobotDescriptionError(f"{where} is not a URDF tree (link {link} is its own ancestor)")
            seen.add(link)
        return out

    above = {j["name"]: ancestors(j["child"]) for j in revolute}
    arm = sorted(revolute, key=lambda j: len(above[j["name"]]))
    for prev, nxt in itertools.pairwise(arm):
        if prev["name"] not in above[nxt["name"]]:
            raise RobotDescriptionError(f"{where}: its revolute joints {prev['name']} and {nxt['name']} are not "
                                        "on one chain; the twin's arm is a serial chain of 7")
    base = arm[0]["parent"]
    while base in by_child:
        base = by_child[base]["parent"]
    hand = prismatic[0]["parent"]
    if prismatic[1]["parent"] != hand or arm[-1]["name"] not in ancestors(hand):
        raise RobotDescriptionError(f"{where}: its prismatic joints {prismatic[0]['name']} and "
                                    f"{prismatic[1]['name']} are not two fingers on one link below the arm")
    tool = hand
    while len(fixed := [j for j in joints if j["parent"] == tool and j["type"] == "fixed"]) == 1:
        tool = fixed[0]["child"]
    desc = RobotDescription(path=path, text=text, sha256=hashlib.sha256(data).hexdigest(),
                            name=root.get("name", ""), arm_joints=tuple(str(j["name"]) for j in arm),
                            finger_joints=tuple(str(j["name"]) for j in prismatic), base_frame=str(base),
                            ee_frame=str(tool))
    try:
        model = load_model(with_fingers=False, desc=desc)
    except (RuntimeError, ValueError, IndexError) as exc:  # Pinocchio's parser, in its own words
        raise RobotDescriptionError(f"{where}: Pinocchio cannot build a model of it "
                                    f"({' '.join(str(exc).split())})") from None
    if model.nq != N_JOINTS or not model.existFrame(desc.ee_frame):
        raise RobotDescriptionError(f"{where}: its arm model has {model.nq} coordinates, not {N_JOINTS}")
    if tuple(model.names[1:]) != desc.arm_joints:  # the twin's q is the log's columns, in chain order
        raise RobotDescriptionError(f"{where}: Pinocchio orders its joints {', '.join(model.names[1:])}, not in "
                                    f"chain order {', '.join(desc.arm_joints)}")
    try:
        BatchKinematics(desc.ee_frame, desc)
    except GscError as exc:
        raise RobotDescriptionError(f"{where}: {exc}") from None
    return desc
