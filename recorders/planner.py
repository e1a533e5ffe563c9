"""Reference trajectories for the scripted controllers: IK waypoints joined by minimum-jerk segments.

Everything here is computed with Pinocchio on the same Panda model the
digital twin uses, before the simulation starts: a plan is a slot-by-slot
joint reference ``q_ref (T, 7)`` (rad) with its velocity ``dq_ref (T, 7)``
(rad/s), the commanded gripper state and the ground-truth phase label.
Velocities are checked against the URDF limits.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from gsc_replay import robot

DT_S = 1e-3
Q_READY = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])
"""Franka's 'ready' configuration: hand pointing down, fingers closing along world y."""


_DAMPING = 1e-6 * np.eye(6)
"""Damping of the least-squares IK step (J J^T + 1e-6 I)."""
_EYE7 = np.eye(7)

try:  # numpy.linalg.solve's own kernel (LAPACK gesv), without the checks of its Python wrapper, which cost
    # more than the solve of a 6 x 6 system; the IK's systems (J J^T + 1e-6 I) are never singular.
    from numpy.linalg import _umath_linalg

    def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return _umath_linalg.solve1(a, b, signature="dd->d") if b.ndim == 1 else \
            _umath_linalg.solve(a, b, signature="dd->d")
except (ImportError, AttributeError):  # a numpy without it
    _solve = np.linalg.solve


SPEED_SHARE = 0.8
"""A segment is lengthened (never shortened) until no joint exceeds this share of its URDF velocity limit:
a seed's scaled durations and via points keep every move within the arm's limits."""


class PlanError(RuntimeError):
    """A waypoint is unreachable or a segment breaks a joint limit."""


def min_jerk(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-jerk time scaling s(t) in [0, 1] over ``n`` slots, and ds/dt (1/s)."""
    T = n * DT_S
    t = (np.arange(1, n + 1)) * DT_S
    tau = t / T
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    ds = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / T
    return s, ds


@dataclass
class Plan:
    """A slot-by-slot reference being built segment by segment."""

    q0: np.ndarray
    phase_names: tuple[str, ...]
    q: list[np.ndarray] = field(default_factory=list)
    dq: list[np.ndarray] = field(default_factory=list)
    grip: list[np.ndarray] = field(default_factory=list)
    phase: list[np.ndarray] = field(default_factory=list)
    events: dict[str, int] = field(default_factory=dict)
    posture: np.ndarray | None = None
    """The arm's preferred posture: joint moves to a pose start their IK from it and pull towards it in the
    null space (the Panda's one redundant degree of freedom, its elbow). None: the ready pose."""

    def __post_init__(self) -> None:
        self.model = robot.load_model(with_fingers=False)
        self.data = self.model.createData()
        self.ee = self.model.getFrameId(robot.EE_FRAME)
        self.limits = robot.arm_limits()
        self._ik_bounds = (self.limits["q_min"] + 1e-3, self.limits["q_max"] - 1e-3)
        self.gripper_closed = False
        self.posture = Q_READY.copy() if self.posture is None else np.asarray(self.posture, dtype=float)

    # -- state ---------------------------------------------------------------
    @property
    def q_last(self) -> np.ndarray:
        return self.q[-1][-1] if self.q else self.q0

    @property
    def n_slots(self) -> int:
        return sum(len(x) for x in self.q)

    def fk(self, q: np.ndarray) -> pin.SE3:
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[self.ee].copy()

    def _append(self, q, dq, phase: str, grip: np.ndarray | None = None) -> None:
        n = len(q)
        if np.any(np.abs(dq) > self.limits["v_max"] * 0.98):
            j = int(np.argmax(np.max(np.abs(dq), axis=0) / self.limits["v_max"]))
            raise PlanError(f"segment {phase!r} exceeds the velocity limit of joint {j + 1}")
        if np.any(q < self.limits["q_min"]) or np.any(q > self.limits["q_max"]):
            raise PlanError(f"segment {phase!r} leaves the joint range")
        self.q.append(np.asarray(q))
        self.dq.append(np.asarray(dq))
        self.grip.append(np.full(n, self.gripper_closed) if grip is None else grip)
        self.phase.append(np.full(n, self.phase_names.index(phase), dtype=np.int16))

    # -- segments --------------------------------------------------------------
    def hold(self, duration_s: float, phase: str) -> None:
        n = round(duration_s / DT_S)
        self._append(np.tile(self.q_last, (n, 1)), np.zeros((n, 7)), phase)

    def set_gripper(self, closed: bool, duration_s: float, phase: str) -> None:
        """Command the gripper and hold the arm still while it moves."""
        self.gripper_closed = closed
        self.events[f"gripper_{'close' if closed else 'open'}"] = self.n_slots
        self.hold(duration_s, phase)

    def joint_move(self, q_goal: np.ndarray, duration_s: float, phase: str,
                   open_at_fraction: float | None = None) -> None:
        """Minimum-jerk joint-space move; optionally open the gripper part-way (a toss).

        The duration is at least the one at which the peak speed (1.875 |dq| / T) of every joint is
        ``SPEED_SHARE`` of its limit."""
        q_start = self.q_last
        dqv = np.asarray(q_goal) - q_start
        t_min = float(np.max(1.875 * np.abs(dqv) / (SPEED_SHARE * self.limits["v_max"])))
        n = round(max(duration_s, t_min) / DT_S)
        s, ds = min_jerk(n)
        q = q_start + s[:, None] * dqv
        dq = ds[:, None] * dqv
        grip = None
        if open_at_fraction is not None:
            k = round(open_at_fraction * n)
            grip = np.r_[np.full(k, self.gripper_closed), np.zeros(n - k, dtype=bool)]
            self.events["gripper_open"] = self.n_slots + k
            self._append(q, dq, phase, grip)
            self.gripper_closed = False
            return
        self._append(q, dq, phase)

    def cartesian_move(self, target: pin.SE3, duration_s: float, phase: str) -> None:
        """Straight-line (and slerp) tool motion with minimum-jerk timing, IK at every slot; lengthened (once,
        by the ratio found) where a joint would exceed ``SPEED_SHARE`` of its velocity limit."""
        n = round(duration_s / DT_S)
        qs, dq = self._cartesian(target, n)
        ratio = float(np.max(np.abs(dq) / self.limits["v_max"])) / SPEED_SHARE
        if ratio > 1:
            qs, dq = self._cartesian(target, int(np.ceil(n * ratio * 1.05)))
        self._append(qs, dq, phase)

    def _cartesian(self, target: pin.SE3, n: int) -> tuple[np.ndarray, np.ndarray]:
        s, _ = min_jerk(n)
        start = self.fk(self.q_last)
        dp = target.translation - start.translation
        R0, p0 = start.rotation, start.translation  # each access of these makes a new array
        dr = pin.log3(R0.T @ target.rotation)
        # The goals of all slots at once: the same elementwise products and sums as per slot, and one stacked
        # matmul, which runs the same 3 x 3 product per slot as ``R0 @ exp3`` would (so the same numbers).
        turns = np.matmul(R0, np.array([pin.exp3(v) for v in s[:, None] * dr]))
        places = p0 + s[:, None] * dp
        qs = np.empty((n, 7))
        q = self.q_last.copy()
        for i in range(n):
            q = self.ik(pin.SE3(turns[i], places[i]), q, iters=20, tol=1e-12, null_gain=0.0)
            qs[i] = q
        dq = np.gradient(np.vstack([self.q_last, qs]), DT_S, axis=0)[1:]
        return qs, dq

    def ik(self, goal: pin.SE3, q_init: np.ndarray, iters: int = 300, tol: float = 1e-12,
           null_gain: float = 0.05) -> np.ndarray:
        """Damped least-squares IK of the tool frame, pulled towards the preferred posture in the null space."""
        q = q_init.copy()
        q_lo, q_hi = self._ik_bounds
        model, data, ee = self.model, self.data, self.ee
        for _ in range(iters):
            # The joints' placements and the tool frame's only (framesForwardKinematics places every frame, the
            # tool's by the same product).
            pin.forwardKinematics(model, data, q)
            err = pin.log6(pin.updateFramePlacement(model, data, ee).actInv(goal)).vector
            if err @ err < tol:
                return q
            J = pin.computeFrameJacobian(model, data, q, ee, pin.LOCAL)
            JJt = J @ J.T + _DAMPING
            step = J.T @ _solve(JJt, err)
            if null_gain != 0.0:  # the Cartesian moves track without a null-space pull
                null = _EYE7 - J.T @ _solve(JJt, J)
                step += null @ (null_gain * (self.posture - q))
            q = np.minimum(np.maximum(q + step, q_lo), q_hi)  # np.clip without its Python wrapper
        pin.framesForwardKinematics(self.model, self.data, q)
        err = pin.log6(self.data.oMf[self.ee].actInv(goal)).vector
        if err @ err > 1e-8:
            raise PlanError(f"IK did not converge for target {goal.translation.round(3).tolist()}")
        return q

    def joint_move_to_pose(self, target: pin.SE3, duration_s: float, phase: str) -> None:
        """A joint move to the IK solution nearest the preferred posture (from it, or else from the last angles)."""
        assert self.posture is not None  # set in __post_init__
        try:
            q = self.ik(target, self.posture)
        except PlanError:
            q = self.ik(target, self.q_last)
        self.joint_move(q, duration_s, phase)

    # -- result ------------------------------------------------------------------
    def arrays(self):
        return (
            np.concatenate(self.q),
            np.concatenate(self.dq),
            np.concatenate(self.grip).astype(bool),
            np.concatenate(self.phase),
        )


def down_pose(xyz, yaw: float = 0.0) -> pin.SE3:
    """Tool pose at ``xyz`` pointing straight down, rotated by ``yaw`` (rad) about world z
    from the ready pose's orientation (yaw 0: fingers close along world y)."""
    model = robot.load_model(with_fingers=False)
    data = model.createData()
    pin.framesForwardKinematics(model, data, Q_READY)
    R0 = data.oMf[model.getFrameId(robot.EE_FRAME)].rotation
    Rz = pin.exp3(np.array([0.0, 0.0, yaw]))
    return pin.SE3(Rz @ R0, np.asarray(xyz, dtype=float))
