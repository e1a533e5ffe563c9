"""Record one episode of a task with the PyBullet physical twin, sampled every 1 ms slot.

The loop only steps the simulation and copies sensor readings into
preallocated arrays; the sensor noise, the transforms for /tf and the
message encoding are done afterwards, in bulk.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib import metadata
from pathlib import Path

import numpy as np
import pinocchio as pin

from gsc_replay import __version__, robot
from gsc_replay.config import SLOT_NS, TASKS
from gsc_replay.errors import ConfigError
from gsc_replay.logs import topics as T
from gsc_replay.logs.episode import EpisodeData
from gsc_replay.logs.writer import check_output, write_episode
from gsc_replay.recorders import scene as S
from gsc_replay.recorders._pybullet import p
from gsc_replay.recorders.sensors import ForceSensorModel
from gsc_replay.recorders.tasks import Outcome, judge, plan_task

T0_NS = 1_700_000_000 * 1_000_000_000
"""Log time of slot 0. Fixed, so that a seed always gives the same bytes."""

POSITION_GAIN = 0.6
VELOCITY_GAIN = 1.0
"""PyBullet position-motor gains of the arm joints (motors capped at the URDF torque limits)."""
GRIP_FORCE_N = 40.0
"""Force of each finger motor when closing (the Franka Hand holds 70 N continuously)."""
FINGER_SPEED_M_S = 0.1
FINGER_OPEN_M = robot.FINGER_MAX_M
MAX_SEED = 2**32 - 1


def check_task_seed(task: str, seed: int) -> None:
    if task not in TASKS:
        raise ConfigError(f"unknown task {task!r}; valid tasks: {', '.join(TASKS)}")
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or not 0 <= seed <= MAX_SEED:
        raise ConfigError(f"bad seed {seed!r}; a seed is a whole number from 0 to {MAX_SEED}")


def record_episode(
    task: str,
    seed: int = 0,
    sensor: ForceSensorModel = ForceSensorModel(),
    progress: Callable[[int, int], None] | None = None,
) -> tuple[EpisodeData, Outcome]:
    """Simulate one episode of ``task`` and return its log content and whether it succeeded.

    Args:
        task: ``pick_place``, ``pick_toss`` or ``push_pull``.
        seed: moves the object's start (see :func:`recorders.scene.object_offset`) and
            seeds the force-sensor noise; the same seed gives the same episode.
        sensor: the force-sensor model.
        progress: called as ``progress(done_slots, total_slots)`` now and then.
    """
    check_task_seed(task, seed)
    client = p.connect(p.DIRECT)
    try:
        with S.new_workdir() as tmp:
            info = S.build_scene(client, task, seed, tmp)
            plan = plan_task(task, info.object_start_m)
            trace, extra = _simulate(client, info, plan, task, progress)
    finally:
        p.disconnect(client)
    outcome = judge(task, trace, extra)
    rng = np.random.default_rng([seed, 0xF0C])
    contact = sensor.measure(trace["pad_force"], rng)
    ep = _episode(task, seed, info, plan, trace, contact, sensor, outcome, extra)
    return ep, outcome


def _simulate(client, info: S.SceneInfo, plan, task: str, progress):
    q_ref, dq_ref, grip, phase = plan.arrays()
    n = len(q_ref)
    rid, obj = info.robot_id, info.object_id
    arm, fingers = info.movable[:7], info.movable[7:]
    tau_max = robot.arm_limits()["tau_max"].tolist()
    for j, q in zip(arm, plan.q0, strict=True):
        p.resetJointState(rid, j, float(q), physicsClientId=client)
    for j in fingers:
        p.resetJointState(rid, j, FINGER_OPEN_M, physicsClientId=client)
    finger_set = {info.left_finger, info.right_finger}

    states: list = []
    contact_sums = np.zeros((n, 9))  # world frame: f_left, f_net, sum of p x f about the origin
    obj_pose: list = []
    drawer = np.zeros(n)
    landing = None
    release_slot = plan.events.get("gripper_open", n)
    step = p.stepSimulation
    get_states = p.getJointStates
    contacts = p.getContactPoints
    movable = info.movable
    q_list, dq_list = q_ref.tolist(), dq_ref.tolist()
    kp, kd = [POSITION_GAIN] * 7, [VELOCITY_GAIN] * 7
    left = info.left_finger
    report_every = max(1, n // 50)
    grip_now = None
    for t in range(n):
        p.setJointMotorControlArray(
            rid, arm, p.POSITION_CONTROL, targetPositions=q_list[t], targetVelocities=dq_list[t],
            forces=tau_max, positionGains=kp, velocityGains=kd, physicsClientId=client,
        )
        if grip[t] != grip_now:  # PyBullet motors keep their settings until changed
            grip_now = grip[t]
            target = 0.0 if grip_now else FINGER_OPEN_M
            for j in fingers:
                p.setJointMotorControl2(rid, j, p.POSITION_CONTROL, targetPosition=target,
                                        force=GRIP_FORCE_N, maxVelocity=FINGER_SPEED_M_S,
                                        physicsClientId=client)
        step(physicsClientId=client)
        states.append([(s[0], s[1], s[3]) for s in get_states(rid, movable, physicsClientId=client)])
        row = contact_sums[t]
        for c in contacts(bodyA=rid, bodyB=obj, physicsClientId=client):
            if c[3] not in finger_set:
                continue
            # Force on the finger (body A) from the object (B): the normal points from B to A.
            nrm, d1, d2, x = c[7], c[11], c[13], c[5]
            fx = c[9] * nrm[0] + c[10] * d1[0] + c[12] * d2[0]
            fy = c[9] * nrm[1] + c[10] * d1[1] + c[12] * d2[1]
            fz = c[9] * nrm[2] + c[10] * d1[2] + c[12] * d2[2]
            if c[3] == left:
                row[0] += fx
                row[1] += fy
                row[2] += fz
            row[3] += fx
            row[4] += fy
            row[5] += fz
            row[6] += x[1] * fz - x[2] * fy
            row[7] += x[2] * fx - x[0] * fz
            row[8] += x[0] * fy - x[1] * fx
        if info.object_link < 0:
            bp, bq = p.getBasePositionAndOrientation(obj, physicsClientId=client)
        else:
            ls = p.getLinkState(obj, info.object_link, physicsClientId=client)
            bp, bq = ls[4], ls[5]
            drawer[t] = p.getJointState(obj, 0, physicsClientId=client)[0]
        obj_pose.append(bp + bq)
        if (task == "pick_toss" and landing is None and t > release_slot
                and p.getContactPoints(bodyA=obj, bodyB=0, physicsClientId=client)):
            landing = np.array(bp)
        if progress is not None and (t % report_every == 0 or t == n - 1):
            progress(t + 1, n)
    js = np.array(states)  # (n, 9, position / velocity / applied torque)
    pos, vel, eff = js[:, :, 0], js[:, :, 1], js[:, :, 2]
    pose = np.array(obj_pose)
    obj_pos, obj_quat = pose[:, :3], pose[:, 3:]
    pad, wrench = _to_hand_frame(pos, contact_sums)
    extra = {}
    if task == "pick_toss":
        extra["release_m"] = plan.fk(q_ref[release_slot]).translation.copy()
        extra["landing_m"] = landing
    trace = {
        "position": pos, "velocity": vel, "effort": eff, "pad_force": pad, "object_wrench": wrench,
        "object_position": obj_pos, "object_orientation": obj_quat, "drawer_opening_m": drawer,
        "gripper_closed": grip, "phase": phase,
    }
    return trace, extra


def _to_hand_frame(pos: np.ndarray, sums: np.ndarray):
    """World-frame contact sums -> pad force and net wrench (torque about the TCP) in the hand frame."""
    model = robot.load_model(with_fingers=True)
    data = model.createData()
    hand, tcp = model.getFrameId(robot.HAND_FRAME), model.getFrameId(robot.EE_FRAME)
    pad = np.zeros((len(pos), 3))
    wrench = np.zeros((len(pos), 6))
    for t in np.flatnonzero(np.any(sums != 0, axis=1)):
        pin.framesForwardKinematics(model, data, pos[t])
        Rt = data.oMf[hand].rotation.T
        c = data.oMf[tcp].translation
        f_net = sums[t, 3:6]
        pad[t] = Rt @ sums[t, :3]
        wrench[t, :3] = Rt @ f_net
        wrench[t, 3:] = Rt @ (sums[t, 6:9] - np.cross(c, f_net))
    return pad, wrench


def _tf(pos: np.ndarray, slots: np.ndarray, obj_pos, obj_quat, object_frame: str):
    joints = robot.urdf_joints()
    col = {name: i for i, name in enumerate(robot.ALL_JOINTS)}
    dynamic = [j for j in joints if j["type"] != "fixed"]
    static = [j for j in joints if j["type"] == "fixed"]
    edges = (*((j["parent"], j["child"]) for j in dynamic), (T.WORLD_FRAME, object_frame))
    k = len(slots)
    trans = np.empty((k, len(edges), 3))
    rot = np.empty((k, len(edges), 4))
    for e, j in enumerate(dynamic):
        t, R = robot.joint_transforms(j, pos[slots, col[j["name"]]])
        trans[:, e] = t
        rot[:, e] = robot.matrix_to_quaternion_xyzw(R)
    trans[:, -1] = obj_pos[slots]
    rot[:, -1] = obj_quat[slots]
    tf_static = [(T.WORLD_FRAME, robot.BASE_FRAME, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))]
    for j in static:
        t, R = robot.joint_transforms(j, np.zeros(1))
        tf_static.append((j["parent"], j["child"], tuple(t[0]), tuple(robot.matrix_to_quaternion_xyzw(R)[0])))
    return edges, trans, rot, tuple(tf_static)


def _episode(task, seed, info, plan, trace, contact, sensor, outcome, extra) -> EpisodeData:
    n = trace["position"].shape[0]
    t_ns = T0_NS + np.arange(n, dtype=np.int64) * SLOT_NS
    slots = np.arange(0, n, T.TF_PERIOD_SLOTS)
    edges, trans, rot, tf_static = _tf(trace["position"], slots, trace["object_position"],
                                       trace["object_orientation"], info.object_frame)
    width = trace["position"][:, 7] + trace["position"][:, 8]
    meta = {
        "format_version": str(T.FORMAT_VERSION),
        "task": task,
        "seed": str(int(seed)),
        "robot": "franka_panda (example-robot-data panda_description/urdf/panda.urdf)",
        "slot_ns": str(SLOT_NS),
        "n_slots": str(n),
        "start_time_ns": str(T0_NS),
        "phases": ",".join(TASKS[task].phases),
        "object": info.object_frame,
        "object_start_m": ",".join(f"{v:.6f}" for v in info.object_start_m),
        "object_range_m": repr(S.OBJECT_RANGE_M),
        "success": "true" if outcome.success else "false",
        "success_detail": ",".join(f"{k}={v:.4f}" for k, v in outcome.detail.items()),
        "gsc_replay_version": __version__,
        "pybullet_version": metadata.version("pybullet"),
        "recorder": "recorders.record_episode (PyBullet 1 ms step, position motors, scripted IK + minimum-jerk)",
        **sensor.as_metadata(),
    }
    for name, slot in sorted(plan.events.items()):
        meta[f"event_{name}_slot"] = str(slot)
    if task == "pick_place":
        meta["cube_goal_m"] = ",".join(f"{v:.6f}" for v in S.CUBE_B_M)
    return EpisodeData(
        t_ns=t_ns,
        joint_names=robot.ALL_JOINTS,
        position=trace["position"],
        velocity=trace["velocity"],
        effort=trace["effort"],
        contact_force=contact,
        object_wrench=trace["object_wrench"],
        gripper_closed=trace["gripper_closed"],
        gripper_width=width,
        object_position=trace["object_position"],
        object_orientation=trace["object_orientation"],
        object_frame=info.object_frame,
        phase=trace["phase"].astype(np.int64),
        phase_names=TASKS[task].phases,
        tf_edges=edges,
        tf_slots=slots,
        tf_translation=trans,
        tf_rotation=rot,
        tf_static=tf_static,
        robot_description=robot.urdf_text(),
        metadata=meta,
    )


def record_to_file(task: str, seed: int, out, force: bool = False, progress=None):
    """Record one episode and write it atomically to ``out``.

    Returns:
        ``(path, outcome, n_slots)``.
    """
    check_task_seed(task, seed)
    check_output(Path(out), force)  # refuse before spending the simulation time
    ep, outcome = record_episode(task, seed, progress=progress)
    path = write_episode(out, ep, force=force)
    return path, outcome, ep.n_slots
