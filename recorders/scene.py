"""PyBullet scenes of the three tasks: the Panda on the floor, a wooden cube, a drawer.

Dimensions are in metres, masses in kilograms. The seed moves the object's
start position within the ranges documented on :data:`OBJECT_RANGE_M`.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet_data

from gsc_replay import robot
from gsc_replay.recorders._pybullet import p

CUBE_SIZE_M = 0.05
CUBE_MASS_KG = 0.0875
"""A 5 cm wooden cube (density 700 kg/m^3)."""

CUBE_A_M = np.array([0.50, -0.15, CUBE_SIZE_M / 2])
"""Nominal start A of the cube (pick_place, pick_toss)."""
CUBE_B_M = np.array([0.45, 0.20, CUBE_SIZE_M / 2])
"""Goal B of the cube (pick_place)."""
DRAWER_FRONT_X_M = 0.62
"""Nominal x of the drawer's front face (push_pull)."""

OBJECT_RANGE_M = 0.08
"""The seed shifts the object's start by a uniform offset in [-8 cm, +8 cm] in x and in y."""
CUBE_YAW_LEVELS_RAD = (-0.6, -0.2, 0.2, 0.6)
"""The seed turns the cube about the vertical by one of these (by ``seed // 4 % 4``) plus up to +-0.05 rad
(every grasp of a cube is within +-pi/4 up to its symmetry); the controllers grasp it square."""

SOLVER_ITERATIONS = 20
"""Constraint-solver iterations per 1 ms step (PyBullet's default is 50; 20 holds every grasp
of the three tasks and steps faster)."""

DRAWER_TRAVEL_M = 0.30
DRAWER_DAMPING_N_S_PER_M = 8.0
DRAWER_FRICTION_N = 2.0
HANDLE_STANDOFF_M = 0.06
HANDLE_Z_M = 0.20
HANDLE_THICKNESS_M = 0.02


@dataclass
class SceneInfo:
    """Handles of the scene's bodies and the links the sensors look at."""

    robot_id: int
    object_id: int
    object_link: int
    """Link of ``object_id`` whose pose is logged (-1 = base)."""
    movable: list[int]
    """PyBullet joint indices of the 7 arm and 2 finger joints, in that order."""
    left_finger: int
    right_finger: int
    hand_link: int
    tcp_link: int
    object_start_m: np.ndarray
    object_frame: str


def _drawer_urdf(front_x: float, y: float) -> str:
    """A drawer on a prismatic rail (opening towards the robot, -x) with a bar handle."""
    body_len, body_w, body_h = 0.30, 0.30, 0.10
    body_z = HANDLE_Z_M - body_h / 2  # the handle sits level with the drawer's top
    base_h = body_z - body_h / 2
    hx = -HANDLE_STANDOFF_M
    post_len = HANDLE_STANDOFF_M
    return f"""<?xml version="1.0"?>
<robot name="drawer">
  <link name="cabinet">
    <inertial><mass value="0"/><inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial>
    <visual><origin xyz="{front_x + 0.2} {y} {base_h / 2}"/>
      <geometry><box size="0.40 0.40 {base_h}"/></geometry></visual>
    <collision><origin xyz="{front_x + 0.2} {y} {base_h / 2}"/>
      <geometry><box size="0.40 0.40 {base_h}"/></geometry></collision>
  </link>
  <joint name="drawer_joint" type="prismatic">
    <parent link="cabinet"/><child link="drawer"/>
    <origin xyz="{front_x} {y} {body_z}"/>
    <axis xyz="-1 0 0"/>
    <limit lower="0" upper="{DRAWER_TRAVEL_M}" effort="100" velocity="1"/>
    <dynamics damping="{DRAWER_DAMPING_N_S_PER_M}"/>
  </joint>
  <link name="drawer">
    <inertial><origin xyz="{body_len / 2} 0 0"/><mass value="1.5"/>
      <inertia ixx="0.02" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.02"/></inertial>
    <visual><origin xyz="{body_len / 2} 0 0"/>
      <geometry><box size="{body_len} {body_w} {body_h}"/></geometry></visual>
    <collision><origin xyz="{body_len / 2} 0 0"/>
      <geometry><box size="{body_len} {body_w} {body_h}"/></geometry></collision>
    <visual><origin xyz="{hx / 2} 0.07 {body_h / 2}"/>
      <geometry><box size="{post_len} 0.02 0.02"/></geometry></visual>
    <collision><origin xyz="{hx / 2} 0.07 {body_h / 2}"/>
      <geometry><box size="{post_len} 0.02 0.02"/></geometry></collision>
    <visual><origin xyz="{hx / 2} -0.07 {body_h / 2}"/>
      <geometry><box size="{post_len} 0.02 0.02"/></geometry></visual>
    <collision><origin xyz="{hx / 2} -0.07 {body_h / 2}"/>
      <geometry><box size="{post_len} 0.02 0.02"/></geometry></collision>
  </link>
  <joint name="handle_joint" type="fixed">
    <parent link="drawer"/><child link="handle"/>
    <origin xyz="{hx} 0 {body_h / 2}"/>
  </joint>
  <link name="handle">
    <inertial><mass value="0.05"/><inertia ixx="1e-5" ixy="0" ixz="0" iyy="1e-5" iyz="0" izz="1e-5"/></inertial>
    <visual><geometry><box size="{HANDLE_THICKNESS_M} 0.16 {HANDLE_THICKNESS_M}"/></geometry></visual>
    <collision><geometry><box size="{HANDLE_THICKNESS_M} 0.16 {HANDLE_THICKNESS_M}"/></geometry></collision>
  </link>
</robot>
"""


def object_offset(seed: int, attempt: int = 0) -> np.ndarray:
    """The seed's start offset of the object (x, y) in metres, uniform in ±OBJECT_RANGE_M.

    Args:
        seed: the episode's seed.
        attempt: which draw of the seed (:func:`recorders.tasks.plan_episode`): 0 is the seed's own draw; a
            redraw (1, 2, ...) comes from a generator of its own, seeded from the seed and the attempt.

    Returns:
        ``(2,)``: the offset in x and y (m).
    """
    rng = np.random.default_rng([seed, 0x5CE] if attempt == 0 else [seed, 0x5CE, attempt])
    return rng.uniform(-OBJECT_RANGE_M, OBJECT_RANGE_M, size=2)


def cube_yaw(seed: int, attempt: int = 0) -> float:
    """The seed's turn of the cube about the vertical (rad): a level of CUBE_YAW_LEVELS_RAD plus jitter.

    Args:
        seed: the episode's seed; it alone sets the level.
        attempt: which draw of the seed (as in :func:`object_offset`); a redraw draws the jitter again.

    Returns:
        The yaw (rad).
    """
    rng = np.random.default_rng([seed, 0xCB] if attempt == 0 else [seed, 0xCB, attempt])
    return CUBE_YAW_LEVELS_RAD[(seed // 4) % 4] + float(rng.uniform(-0.05, 0.05))


def object_start(task: str, seed: int, attempt: int = 0) -> np.ndarray:
    """Where the task's object starts: the cube's centre (pick tasks) or the middle of the drawer's handle
    (push_pull), moved by :func:`object_offset`.

    Args:
        task: ``pick_place``, ``pick_toss`` or ``push_pull``.
        seed: the episode's seed.
        attempt: which draw of the seed (as in :func:`object_offset`).

    Returns:
        ``(3,)``: the position in the world (m).

    Raises:
        ValueError: an unknown task.
    """
    offset = object_offset(seed, attempt)
    if task in ("pick_place", "pick_toss"):
        return CUBE_A_M + np.r_[offset, 0.0]
    if task == "push_pull":
        return np.array([DRAWER_FRONT_X_M + offset[0] - HANDLE_STANDOFF_M, offset[1], HANDLE_Z_M])
    raise ValueError(task)


def build_scene(client: int, task: str, seed: int, workdir: str | Path, attempt: int = 0) -> SceneInfo:
    """Load the floor, the Panda and the task's object into a connected PyBullet client.

    Args:
        client: the PyBullet client.
        task: ``pick_place``, ``pick_toss`` or ``push_pull``.
        seed: the episode's seed.
        workdir: a directory for the URDF files written on the way.
        attempt: which draw of the seed places the object (:func:`object_offset`, :func:`cube_yaw`).

    Returns:
        The handles of the scene's bodies.

    Raises:
        ValueError: an unknown task.
    """
    p.resetSimulation(physicsClientId=client)
    p.setGravity(0, 0, -9.81, physicsClientId=client)
    p.setTimeStep(1e-3, physicsClientId=client)
    p.setPhysicsEngineParameter(numSolverIterations=SOLVER_ITERATIONS, deterministicOverlappingPairs=1,
                                physicsClientId=client)
    p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=client)
    plane = p.loadURDF("plane.urdf", physicsClientId=client)
    p.changeDynamics(plane, -1, lateralFriction=0.6, physicsClientId=client)

    urdf = robot.write_resolved_urdf(workdir, visuals=False)  # DIRECT mode renders nothing
    rid = p.loadURDF(str(urdf), useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE,
                     physicsClientId=client)
    names = {p.getJointInfo(rid, j, physicsClientId=client)[1].decode(): j
             for j in range(p.getNumJoints(rid, physicsClientId=client))}
    links = {p.getJointInfo(rid, j, physicsClientId=client)[12].decode(): j
             for j in range(p.getNumJoints(rid, physicsClientId=client))}
    movable = [names[n] for n in robot.ALL_JOINTS]
    # The scripted tasks never touch the floor with the arm: skip those collision checks
    # (the arm's mesh hulls against the plane are the most expensive narrow phase here).
    for link in range(-1, links[robot.HAND_FRAME]):
        p.setCollisionFilterPair(rid, plane, link, -1, 0, physicsClientId=client)
    for f in (links[robot.LEFT_FINGER_LINK], links[robot.RIGHT_FINGER_LINK]):
        p.changeDynamics(rid, f, lateralFriction=1.2, spinningFriction=0.002, frictionAnchor=1,
                         physicsClientId=client)
    start = object_start(task, seed, attempt)
    if task in ("pick_place", "pick_toss"):
        half = CUBE_SIZE_M / 2
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[half] * 3, physicsClientId=client)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[half] * 3, rgbaColor=[0.72, 0.53, 0.34, 1],
                                  physicsClientId=client)
        orn = p.getQuaternionFromEuler([0.0, 0.0, cube_yaw(seed, attempt)])
        obj = p.createMultiBody(CUBE_MASS_KG, col, vis, basePosition=start.tolist(), baseOrientation=orn,
                                physicsClientId=client)
        # Lateral friction only (no rolling or spinning friction). Why: decision record 0008 (docs/decisions/).
        p.changeDynamics(obj, -1, lateralFriction=0.8, physicsClientId=client)
        return SceneInfo(rid, obj, -1, movable, links[robot.LEFT_FINGER_LINK],
                         links[robot.RIGHT_FINGER_LINK], links[robot.HAND_FRAME], links[robot.EE_FRAME],
                         start, "cube")
    if task == "push_pull":
        offset = object_offset(seed, attempt)
        front_x = DRAWER_FRONT_X_M + offset[0]
        path = Path(workdir) / "drawer.urdf"
        path.write_text(_drawer_urdf(front_x, offset[1]))
        obj = p.loadURDF(str(path), useFixedBase=True, physicsClientId=client)
        # Coulomb friction on the rail: a velocity motor with zero target and a force cap.
        p.setJointMotorControl2(obj, 0, p.VELOCITY_CONTROL, targetVelocity=0, force=DRAWER_FRICTION_N,
                                physicsClientId=client)
        p.changeDynamics(obj, 1, lateralFriction=1.0, physicsClientId=client)
        return SceneInfo(rid, obj, 1, movable, links[robot.LEFT_FINGER_LINK],
                         links[robot.RIGHT_FINGER_LINK], links[robot.HAND_FRAME], links[robot.EE_FRAME],
                         start, "handle")
    raise ValueError(task)


def new_workdir() -> tempfile.TemporaryDirectory:
    return tempfile.TemporaryDirectory(prefix="gsc-replay-scene-")
