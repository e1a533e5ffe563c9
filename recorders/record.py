"""Record one episode of a task with the PyBullet physical twin, sampled every 1 ms slot.

The loop only steps the simulation and copies sensor readings into
preallocated arrays; the sensor noise, the transforms for /tf and the
message encoding are done afterwards, in bulk.
"""

from __future__ import annotations

import gc
from collections.abc import Callable
from contextlib import contextmanager
from importlib import metadata
from itertools import chain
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
from gsc_replay.recorders.physics import ArmPhysics
from gsc_replay.recorders.sensors import PROFILES, ForceSensorModel, JointSensorProfile
from gsc_replay.recorders.tasks import Outcome, judge, plan_episode

T0_NS = 1_700_000_000 * 1_000_000_000
"""Log time of slot 0. Fixed, so that a seed always gives the same bytes."""

GRIP_FORCE_N = 40.0
"""Force of each finger motor when closing (the Franka Hand holds 70 N continuously)."""
FINGER_SPEED_M_S = 0.1
FINGER_OPEN_M = robot.FINGER_MAX_M
MAX_SEED = 2**32 - 1
DEFAULT_PHYSICS = ArmPhysics()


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
    joint_sensor: JointSensorProfile = PROFILES["franka"],
    physics: ArmPhysics = DEFAULT_PHYSICS,
) -> tuple[EpisodeData, Outcome]:
    """Simulate one episode of ``task`` and return its log content and whether it succeeded.

    Args:
        task: ``pick_place``, ``pick_toss`` or ``push_pull``.
        seed: moves (and turns) the object's start (:func:`recorders.scene.object_offset`,
            :func:`recorders.scene.cube_yaw`), changes the script (:func:`recorders.tasks.variation`) and
            seeds the sensor noise; the same seed gives the same episode. A draw the arm cannot perform is
            drawn again from the seed (:func:`recorders.tasks.plan_episode`; metadata ``variation_attempt``).
        sensor: the force-sensor model.
        progress: called as ``progress(done_slots, total_slots)`` now and then.
        joint_sensor: what the arm's joint sensors report (:mod:`recorders.sensors`; default ``franka``).
        physics: the arm's friction, actuator limits and controller (:mod:`recorders.physics`).

    Returns:
        ``(episode, outcome)``.

    Raises:
        ConfigError: an unknown task or a bad seed.
        InfeasibleSeedError: no draw of the seed is feasible for the arm (:func:`recorders.tasks.plan_episode`).
    """
    check_task_seed(task, seed)
    with paused_gc():
        return _record(task, seed, sensor, progress, joint_sensor, physics)


@contextmanager
def paused_gc():
    """Pause Python's cyclic garbage collector inside the block (and restore its state after).

    An episode allocates a few hundred thousand small tuples (joint states, contact points) that
    reference counting frees or keeps; the collector finds no cycles among them, but its passes over
    every live object of the process cost a tenth of a recording. Nothing it would do changes a number.
    """
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def _record(task: str, seed: int, sensor: ForceSensorModel, progress: Callable[[int, int], None] | None,
            joint_sensor: JointSensorProfile, physics: ArmPhysics) -> tuple[EpisodeData, Outcome]:
    drawn = plan_episode(task, seed)  # before PyBullet starts: an infeasible seed costs no simulation
    plan, var, yaw = drawn.plan, drawn.variation, drawn.yaw
    client = p.connect(p.DIRECT)
    try:
        with S.new_workdir() as tmp:
            info = S.build_scene(client, task, seed, tmp, attempt=drawn.attempt)
            trace, extra = _simulate(client, info, plan, task, progress, physics)
    finally:
        p.disconnect(client)
    outcome = judge(task, trace, extra)
    rng = np.random.default_rng([seed, 0xF0C])
    contact = sensor.measure(trace["pad_force"], rng)
    # The judge saw the true state; the log gets what the joint sensors report.
    q_rep, v_rep, tau_rep, logged = joint_sensor.measure(
        trace["position"][:, :7], trace["velocity"][:, :7], trace["effort"][:, :7],
        np.random.default_rng([seed, 0x5E5]))
    truth = {key: trace[key].copy() for key in ("position", "velocity", "effort")}
    for key, rep in (("position", q_rep), ("velocity", v_rep), ("effort", tau_rep)):
        trace[key] = trace[key].copy()
        trace[key][:, :7] = rep
    ep = _episode(task, seed, info, plan, trace, contact, sensor, outcome, extra)
    ep.truth_position, ep.truth_velocity, ep.truth_effort = truth["position"], truth["velocity"], truth["effort"]
    ep.metadata.update(var.as_metadata())
    if drawn.attempt:  # only on a redraw, so that the episodes of the seeds' own draws keep their bytes
        ep.metadata["variation_attempt"] = str(drawn.attempt)
    if task != "push_pull":
        ep.metadata["cube_yaw_rad"] = f"{yaw:.6f}"
    ep.metadata.update(joint_sensor.as_metadata())
    ep.metadata.update(physics.as_metadata())
    ep.metadata["joint_states_missing"] = str(ep.n_slots - len(logged))
    if len(logged) < ep.n_slots:
        ep.joint_state_slots = logged
    return ep, outcome


def feed_forward(q_ref: np.ndarray, dq_ref: np.ndarray) -> np.ndarray:
    """The nominal model's inverse dynamics along the plan (N m, ``(T, 7)``), acceleration by central
    differences of the reference velocity."""
    model = robot.load_model(with_fingers=False)
    data = model.createData()
    ddq = np.gradient(dq_ref, 1e-3, axis=0)
    out = np.empty((len(q_ref), model.nv))
    rnea = pin.rnea
    for t, (q, dq, a) in enumerate(zip(q_ref, dq_ref, ddq, strict=True)):
        out[t] = rnea(model, data, q, dq, a)  # a view of data.tau, copied into the row
    return out


def _simulate(client, info: S.SceneInfo, plan, task: str, progress, physics: ArmPhysics):
    q_ref, dq_ref, grip, phase = plan.arrays()
    n = len(q_ref)
    rid, obj = info.robot_id, info.object_id
    arm, fingers = info.movable[:7], info.movable[7:]
    for j, q in zip(arm, plan.q0, strict=True):
        p.resetJointState(rid, j, float(q), physicsClientId=client)
    for j in fingers:
        p.resetJointState(rid, j, FINGER_OPEN_M, physicsClientId=client)

    # The contact points between the fingers and the object, one row per point (slot, finger link, position
    # on the finger, normal on the object, normal force, friction forces and directions): taken from
    # PyBullet's tuples as they come, so that those (about 30 objects a point) are freed at once.
    contact_rows = _Rows(None, 17)
    finger_contacts = contact_rows.rows
    fingers_set = {info.left_finger, info.right_finger}
    drawer = np.zeros(n)
    landing = None
    release_slot = plan.events.get("gripper_open", n)
    step = p.stepSimulation
    get_states = p.getJointStates
    contacts = p.getContactPoints
    set_arm = p.setJointMotorControlArray
    movable = info.movable
    # The arm is torque controlled (recorders.physics): PyBullet's default velocity motors go off, and
    # every step applies the impedance controller's torque less the friction the controller does not know.
    set_arm(rid, arm, p.VELOCITY_CONTROL, forces=[0.0] * 7, physicsClientId=client)
    torque_control = p.TORQUE_CONTROL
    ff = feed_forward(q_ref, dq_ref)
    # The controller runs on Python floats joint by joint: the same IEEE operations in the same order as
    # the array expressions of recorders.physics (so the same numbers), without numpy's per-call cost on
    # 7-element arrays. Only tanh stays numpy's, on the whole row.
    K, D = list(physics.stiffness), list(physics.damping)
    tau_max = robot.arm_limits()["tau_max"]
    hi_lim, lo_lim = tau_max.tolist(), (-tau_max).tolist()
    rate = physics.torque_rate_max * 1e-3
    with_friction = physics.friction
    coulomb, viscous = list(physics.coulomb_nm), list(physics.viscous_nm_s)
    stribeck = np.asarray(physics.stribeck_rad_s)
    tanh, as_array = np.tanh, np.array
    joints7 = range(7)
    q_now, dq_now = tuple(plan.q0.astype(float).tolist()), (0.0,) * 7
    tau_c = ff[0].tolist()
    ff_rows, q_rows, dq_rows = ff.tolist(), q_ref.tolist(), dq_ref.tolist()
    # Per slot, the joint angles and velocities (9 each), the fingers' applied torques, the controller's 7
    # torques and the object's pose. Only these tuples are kept, and only until the next flush into arrays:
    # a joint state's reaction wrench (and the tuples around it) is freed at once, so the loop reuses the
    # same memory instead of growing it by ~100 objects a slot.
    n_fingers = len(fingers)
    buffers = pos_rows, vel_rows, finger_eff_rows, applied_rows, pose_rows = (
        _Rows(n, len(movable)), _Rows(n, len(movable)), _Rows(n, n_fingers), _Rows(n, 7), _Rows(n, 7))
    positions, velocities, efforts, applied, obj_pose = (b.rows for b in buffers)
    position_control = p.POSITION_CONTROL
    report_every = max(1, n // 50)
    grip_list = grip.tolist()
    grip_now = None
    on_base = info.object_link < 0
    base_pose, link_state, joint_state = p.getBasePositionAndOrientation, p.getLinkState, p.getJointState
    toss = task == "pick_toss"
    for t in range(n):
        f_t, qr, dqr = ff_rows[t], q_rows[t], dq_rows[t]
        if with_friction:
            th = tanh(as_array(dq_now[:7]) / stribeck).tolist()
        tau = []
        for i in joints7:
            # want = ff + K (q_ref - q) + D (dq_ref - dq), clipped to the torque rate and limits
            w = f_t[i] + K[i] * (qr[i] - q_now[i]) + D[i] * (dqr[i] - dq_now[i])
            c = tau_c[i]
            lo = c - rate
            m = lo_lim[i]
            lo = lo if lo >= m else m
            hi = c + rate
            m = hi_lim[i]
            hi = hi if hi <= m else m
            w = w if w >= lo else lo
            c = w if w <= hi else hi
            tau_c[i] = c
            if with_friction:  # less the joint friction Fc tanh(dq / v_s) + Fv dq (without: less 0.0, a no-op)
                c = c - (coulomb[i] * th[i] + viscous[i] * dq_now[i])
            tau.append(c)
        applied.append(tau)
        set_arm(rid, arm, torque_control, forces=tau, physicsClientId=client)
        if grip_list[t] != grip_now:  # PyBullet motors keep their settings until changed
            grip_now = grip_list[t]
            target = 0.0 if grip_now else FINGER_OPEN_M
            for j in fingers:
                p.setJointMotorControl2(rid, j, position_control, targetPosition=target,
                                        force=GRIP_FORCE_N, maxVelocity=FINGER_SPEED_M_S,
                                        physicsClientId=client)
        # Positional arguments: PyBullet parses keywords at a cost comparable to a small query's.
        step(client)
        # A joint state is (q, dq, reaction wrench, applied torque): 9-tuples of the angles, velocities and
        # applied torques of the 9 joints (the arm's are the first 7, which the controller indexes).
        q_now, dq_now, _, eff_now = zip(*get_states(rid, movable, client), strict=True)
        positions.append(q_now)
        velocities.append(dq_now)
        efforts.append(eff_now[7:])
        touch = contacts(rid, obj, -2, -2, client)  # bodyA, bodyB, any link of either
        if touch:
            finger_contacts.extend([(t, c[3], *c[5], *c[7], c[9], c[10], *c[11], c[12], *c[13])
                                    for c in touch if c[3] in fingers_set])
        if on_base:
            bp, bq = base_pose(obj, client)
        else:
            ls = link_state(obj, info.object_link, 0, 0, client)  # no velocities, no new forward kinematics
            bp, bq = ls[4], ls[5]
            drawer[t] = joint_state(obj, 0, client)[0]
        obj_pose.append(bp + bq)
        if toss and landing is None and t > release_slot and contacts(obj, 0, -2, -2, client):  # the floor
            landing = np.array(bp)
        if progress is not None and (t % report_every == 0 or t == n - 1):
            progress(t + 1, n)
        if t % FLUSH_SLOTS == FLUSH_SLOTS - 1:
            for b in (*buffers, contact_rows):
                b.flush()
    for b in (*buffers, contact_rows):
        b.flush()
    contact_sums = _contact_sums(n, contact_rows.array, info.left_finger)
    pos, vel, pose = pos_rows.array, vel_rows.array, pose_rows.array
    # The joint torque: the controller's less friction for the arm (PyBullet reports the command), the motors'
    # applied force for the fingers.
    eff = np.concatenate([applied_rows.array, finger_eff_rows.array], axis=1)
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


FLUSH_SLOTS = 32
"""The step loop moves its rows into arrays every this many slots: the floats and tuples are read while still
in the cache and freed, and the next slots reuse their memory. Why this value: decision record 0009
(docs/decisions/)."""


class _Rows:
    """Rows of ``width`` floats appended to :attr:`rows`, moved into :attr:`array` by :meth:`flush`.

    ``n``: the number of rows in all (a preallocated array), or None for a number not known in advance.
    """

    def __init__(self, n: int | None, width: int) -> None:
        self.width = width
        self.rows: list = []
        self._array = np.empty((n if n is not None else 0, width))
        self._parts: list[np.ndarray] | None = None if n is not None else []
        self._done = 0

    def flush(self) -> None:
        k = len(self.rows)
        if not k:
            return
        # np.fromiter over the flattened rows: a fraction of np.array's cost on nested sequences
        block = np.fromiter(chain.from_iterable(self.rows), dtype=float, count=k * self.width).reshape(k, self.width)
        if self._parts is None:
            self._array[self._done : self._done + k] = block
        else:
            self._parts.append(block)
        self._done += k
        self.rows.clear()

    @property
    def array(self) -> np.ndarray:
        """The rows flushed so far, ``(rows, width)``."""
        if self._parts is not None:
            self._array = np.concatenate([self._array, *self._parts])
            self._parts.clear()
        return self._array[: self._done]


def _to_hand_frame(pos: np.ndarray, sums: np.ndarray):
    """World-frame contact sums -> pad force and net wrench (torque about the TCP) in the hand frame."""
    model = robot.load_model(with_fingers=True)
    data = model.createData()
    hand, tcp = model.getFrameId(robot.HAND_FRAME), model.getFrameId(robot.EE_FRAME)
    pad = np.zeros((len(pos), 3))
    wrench = np.zeros((len(pos), 6))
    slots = np.flatnonzero(np.any(sums != 0, axis=1))
    R = np.empty((len(slots), 3, 3))  # hand orientation in the world
    c = np.empty((len(slots), 3))  # TCP position in the world (m)
    # The joints' placements, then only the two frames used (framesForwardKinematics would place every frame
    # of the model, each by the same product oMi[parent] * placement that updateFramePlacement computes).
    fk, place = pin.forwardKinematics, pin.updateFramePlacement
    for k, q in enumerate(pos[slots]):
        fk(model, data, q)
        R[k] = place(model, data, hand).rotation
        c[k] = place(model, data, tcp).translation
    # The torque about the TCP, for all slots at once (np.cross is elementwise: same numbers per row).
    tau_tcp = sums[slots, 6:9] - np.cross(c, sums[slots, 3:6])
    # R^T v for every slot: one stacked matmul runs the same matrix-vector product per slot as a loop of
    # ``Rt @ v`` would (C-contiguous R^T, contiguous v), so the same numbers.
    Rt = np.ascontiguousarray(R.transpose(0, 2, 1))
    for out, v in ((pad, sums[slots, :3]), (wrench[:, :3], sums[slots, 3:6]), (wrench[:, 3:], tau_tcp)):
        out[slots] = np.matmul(Rt, v[:, :, None])[:, :, 0]
    return pad, wrench


def _contact_sums(n: int, a: np.ndarray, left: int) -> np.ndarray:
    """Per-slot sums of the contact forces between the fingers and the object, world frame.

    Args:
        a: ``(points, 17)``, one row per contact point between a finger and the object, in slot order and
            PyBullet's order within a slot: ``(slot, finger link, *positionOnA, *contactNormalOnB, normalForce,
            lateralFriction1, *lateralFrictionDir1, lateralFriction2, *lateralFrictionDir2)``.
        left: the left finger's link.

    Returns:
        ``(n, 9)``: force on the left finger, net force on both fingers (N), and the sum of
        ``x x f`` about the world origin (N m). The sums run in PyBullet's contact order
        (``np.add.at`` adds repeated rows one after the other), as a per-slot loop would.
    """
    sums = np.zeros((n, 9))
    if not len(a):
        return sums
    slot, link = a[:, 0].astype(np.int64), a[:, 1]
    x, nrm, fn, f1, d1, f2, d2 = a[:, 2:5], a[:, 5:8], a[:, 8:9], a[:, 9:10], a[:, 10:13], a[:, 13:14], a[:, 14:17]
    # Force on the finger (body A) from the object (B): the normal points from B to A.
    f = fn * nrm + f1 * d1 + f2 * d2
    fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
    per_contact = np.zeros((len(a), 9))
    is_left = link == left
    per_contact[is_left, :3] = f[is_left]
    per_contact[:, 3:6] = f
    per_contact[:, 6] = x[:, 1] * fz - x[:, 2] * fy
    per_contact[:, 7] = x[:, 2] * fx - x[:, 0] * fz
    per_contact[:, 8] = x[:, 0] * fy - x[:, 1] * fx
    # Only the left finger's contacts add to the first three columns (a right-finger row adds 0.0,
    # which leaves a sum unchanged except for -0.0; skip those rows to keep the exact bytes).
    np.add.at(sums[:, :3], slot[is_left], per_contact[is_left, :3])
    np.add.at(sums[:, 3:], slot, per_contact[:, 3:])
    return sums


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


def record_to_file(task: str, seed: int, out, force: bool = False, progress=None,
                   joint_sensor: JointSensorProfile = PROFILES["franka"]):
    """Record one episode and write it atomically to ``out``.

    Returns:
        ``(path, outcome, n_slots)``.
    """
    check_task_seed(task, seed)
    check_output(Path(out), force)  # refuse before spending the simulation time
    ep, outcome = record_episode(task, seed, progress=progress, joint_sensor=joint_sensor)
    path = write_episode(out, ep, force=force)
    return path, outcome, ep.n_slots
