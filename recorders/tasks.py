"""Scripted controllers of the three tasks and their success criteria.

Each task is a sequence of segments of :class:`recorders.planner.Plan`; the
segment's phase label is the ground truth FS is later scored against (paper
Fig. "Phases of different robot tasks"). All controllers start from the
Franka ready pose and know where the object is (as a perception system would).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gsc_replay.config import TASKS
from gsc_replay.errors import InfeasibleSeedError
from gsc_replay.recorders import scene as S
from gsc_replay.recorders.planner import Q_READY, Plan, PlanError, down_pose

GRASP_Z_M = S.CUBE_SIZE_M / 2 + 0.002
HOVER_Z_M = 0.15

TOSS_WINDUP = np.array([0.0, -0.58, 0.0, -1.26, 0.0, 2.37, np.pi / 4])
TOSS_FOLLOW = np.array([0.0, 0.47, 0.0, -1.29, 0.0, 3.14, np.pi / 4])
TOSS_DURATION_S = 1.0
TOSS_RELEASE_FRACTION = 0.5
"""The toss swings shoulder and elbow forward with a minimum-jerk profile and opens
the gripper at the middle of the swing, where the joint speed peaks."""

TOSS_TARGET_MIN_BEYOND_M = 0.30
"""The target area starts 0.30 m beyond the release point (in x) ..."""
TOSS_TARGET_DEPTH_M = 0.60
"""... and is 0.60 m deep in x and 0.40 m wide in y, centred on the throw's line."""
TOSS_TARGET_HALF_WIDTH_M = 0.20


@dataclass(frozen=True)
class Variation:
    """How a seed changes its task's script, beyond the object's start (:func:`recorders.scene.object_offset`)
    and the cube's yaw (:func:`recorders.scene.cube_yaw`). Drawn by :func:`variation`."""

    duration_scale: tuple[float, ...]
    """One factor per segment of the script, uniform in [0.7, 1.3] (the toss swing: [0.85, 1.0], because its
    speed sets how far the cube flies, and the target area is 0.3-0.9 m beyond the release)."""
    hover_z_m: float
    """Height of the approach above the object (pick tasks, m): uniform in [0.10, 0.22]."""
    via_m: tuple[float, float, float]
    """Offset of the reach's via point from the point above the object (m): x, y in [-0.15, 0.15], z in
    [0.05, 0.20]."""
    lift_z_m: float
    """Height of pick_place's transport above the floor (m): [0.12, 0.30]; of push_pull's approach above the
    handle: [0.08, 0.18]."""
    pull_m: float
    """How far push_pull pulls the drawer out (m): [0.17, 0.23] (success needs 0.15)."""
    toss_offset_rad: tuple[float, ...]
    """Offsets of the toss's wind-up and follow-through poses per joint (rad): joint 1 in [-0.15, 0.15]
    (the throw's direction), joints 5 and 7 in [-0.4, 0.4], the rest 0."""
    elbow_rad: float = 0.0
    """Offset of joint 3 in the preferred posture (the elbow's redundancy, :attr:`Plan.posture`): one of
    :data:`ELBOW_LEVELS_RAD` by ``seed % 4``, plus up to +-0.05."""
    hand_flip: bool = False
    """push_pull: grasp the bar with the hand turned by pi (the gripper is symmetric), by ``seed // 4 % 2``."""

    def as_metadata(self) -> dict[str, str]:
        def fmt(v) -> str:
            return ",".join(f"{x:.6f}" for x in v)
        return {
            "variation_duration_scale": fmt(self.duration_scale),
            "variation_hover_z_m": f"{self.hover_z_m:.6f}",
            "variation_via_m": fmt(self.via_m),
            "variation_lift_z_m": f"{self.lift_z_m:.6f}",
            "variation_pull_m": f"{self.pull_m:.6f}",
            "variation_toss_offset_rad": fmt(self.toss_offset_rad),
            "variation_elbow_rad": f"{self.elbow_rad:.6f}",
            "variation_hand_flip": str(self.hand_flip).lower(),
        }


N_SEGMENTS_MAX = 16


def variation(task: str, seed: int, attempt: int = 0) -> Variation:
    """The script changes of ``seed`` (the same seed, the same variation).

    Args:
        task: ``pick_place``, ``pick_toss`` or ``push_pull``.
        seed: the episode's seed; it alone sets the discrete levels (elbow, hand flip, via side).
        attempt: which draw of the seed (:func:`plan_episode`): 0 is the seed's own draw; a redraw (1, 2, ...)
            draws the continuous factors again from a generator of its own, seeded from the seed and the attempt.

    Returns:
        The variation.
    """
    stream = [seed, 0x7A5, list(TASKS).index(task)]
    rng = np.random.default_rng(stream if attempt == 0 else [*stream, attempt])
    scale = rng.uniform(0.7, 1.3, size=N_SEGMENTS_MAX)
    hover = float(rng.uniform(0.10, 0.22))
    via = (float(rng.uniform(-0.15, 0.15)), float(rng.uniform(-0.15, 0.15)), float(rng.uniform(0.05, 0.20)))
    lift = float(rng.uniform(0.12, 0.30)) if task != "push_pull" else float(rng.uniform(0.08, 0.18))
    pull = float(rng.uniform(0.17, 0.23))
    toss = np.zeros(7)
    toss[0] = rng.uniform(-0.15, 0.15)
    toss[4] = rng.uniform(-0.4, 0.4)
    toss[6] = rng.uniform(-0.4, 0.4)
    swing = float(rng.uniform(0.85, 1.0))
    scale_list = [float(x) for x in scale]
    scale_list[TOSS_SEGMENT] = swing
    elbow = ELBOW_LEVELS_RAD[seed % 4] + float(rng.uniform(-0.05, 0.05))
    if task == "push_pull":  # no cube yaw here: the hand's flip and a via point on one side or the other
        via = (via[0], (0.2 if (seed // 8) % 2 else -0.2) + via[1] / 3, via[2])
    return Variation(tuple(scale_list), hover, via, lift, pull, tuple(float(x) for x in toss), elbow,
                     bool((seed // 4) % 2))


ELBOW_LEVELS_RAD = (-1.2, -0.4, 0.4, 1.2)
"""Levels of the elbow's offset by ``seed % 4``. With the cube's yaw levels (``seed // 4 % 4``, 0.4 rad apart) and
push_pull's hand flip and via side, any two of 16 consecutive seeds differ in a discrete variation, so that any
two episodes differ by 0.3 rad somewhere (the IK keeps about half of an elbow offset: hence 0.8 rad steps)."""


TOSS_SEGMENT = 6
"""Index of pick_toss's swing among its segments (its duration factor is drawn narrower)."""


def plan_task(task: str, start_m: np.ndarray, var: Variation | None = None, yaw: float = 0.0) -> Plan:
    """The reference trajectory for ``task`` with the object starting at ``start_m`` (turned by ``yaw``
    about the vertical), changed by ``var`` (None: the nominal script)."""
    if var is None:
        var = Variation((1.0,) * N_SEGMENTS_MAX, HOVER_Z_M, (0.0, 0.0, 0.05), HOVER_Z_M, PULL_M, (0.0,) * 7)
    posture = Q_READY.copy()
    posture[2] += var.elbow_rad
    plan = Plan(Q_READY.copy(), TASKS[task].phases, posture=posture)
    factors = iter(var.duration_scale)

    def d(seconds: float) -> float:  # the next segment's duration
        return seconds * next(factors)

    if task == "pick_place":
        _grasp_cube(plan, start_m, var, yaw, d)
        lift = var.lift_z_m
        plan.cartesian_move(down_pose([start_m[0], start_m[1], lift], yaw), d(0.5), "transport")
        plan.joint_move_to_pose(down_pose([S.CUBE_B_M[0], S.CUBE_B_M[1], lift], yaw), d(1.0), "transport")
        plan.cartesian_move(down_pose([S.CUBE_B_M[0], S.CUBE_B_M[1], GRASP_Z_M + 0.002], yaw), d(0.6), "transport")
        plan.hold(d(0.2), "pre_release")
        plan.set_gripper(False, d(0.3), "release")
        plan.hold(d(0.4), "pause")
    elif task == "pick_toss":
        _grasp_cube(plan, start_m, var, yaw, d)
        plan.cartesian_move(down_pose([start_m[0], start_m[1], var.hover_z_m], yaw), d(0.5), "pre_toss")
        offset = np.asarray(var.toss_offset_rad)
        plan.joint_move(TOSS_WINDUP + offset, d(1.2), "pre_toss")
        plan.joint_move(TOSS_FOLLOW + offset, d(TOSS_DURATION_S), "toss", open_at_fraction=TOSS_RELEASE_FRACTION)
        plan.hold(d(0.9), "pause")
    elif task == "push_pull":
        yaw = -np.pi / 2 if var.hand_flip else np.pi / 2  # fingers close along x, around the bar handle
        h = start_m
        vx, vy, vz = var.via_m
        plan.joint_move_to_pose(down_pose([h[0] + vx, h[1] + vy, h[2] + var.lift_z_m + vz], yaw), d(0.8), "reach")
        plan.joint_move_to_pose(down_pose([h[0], h[1], h[2] + var.lift_z_m], yaw), d(0.6), "reach")
        plan.cartesian_move(down_pose([h[0], h[1], h[2]], yaw), d(0.6), "reach")
        plan.set_gripper(True, d(0.4), "grasp")
        pulled = h - np.array([var.pull_m, 0.0, 0.0])
        plan.cartesian_move(down_pose(pulled, yaw), d(1.3), "pull")
        plan.cartesian_move(down_pose(h, yaw), d(1.3), "push")
        plan.hold(d(0.2), "pre_release")
        plan.set_gripper(False, d(0.3), "release")
        plan.hold(d(0.4), "pause")
    else:
        raise ValueError(task)
    return plan


PULL_M = 0.20
"""How far the controller pulls the drawer out (m)."""

MAX_ATTEMPTS = 64
"""Draws of one seed tried before it is given up (:func:`plan_episode`). Of seeds 0-999, the own draw is
infeasible for 114 push_pull seeds (a via point out of reach, or a pull too close to the base) and 2 pick_toss
seeds, and no seed needs more than 5 draws; the bound only limits the planning time spent on a seed with none."""


@dataclass
class EpisodePlan:
    """A seed's feasible draw and the reference trajectory planned from it."""

    attempt: int
    """Which draw of the seed (0: its own; more: a redraw, because the earlier ones were infeasible)."""
    start_m: np.ndarray
    """The object's start (:func:`recorders.scene.object_start`)."""
    yaw: float
    """The cube's yaw (:func:`recorders.scene.cube_yaw`; 0 for push_pull)."""
    variation: Variation
    plan: Plan


def draw_episode(task: str, seed: int, attempt: int = 0) -> tuple[np.ndarray, float, Variation]:
    """One draw of a seed's episode: the object's start, the cube's yaw and the script's variation.

    Args:
        task: ``pick_place``, ``pick_toss`` or ``push_pull``.
        seed: the episode's seed.
        attempt: which draw (0: the seed's own).

    Returns:
        ``(start_m, yaw, variation)``.
    """
    yaw = S.cube_yaw(seed, attempt) if task != "push_pull" else 0.0
    return S.object_start(task, seed, attempt), yaw, variation(task, seed, attempt)


def plan_episode(task: str, seed: int) -> EpisodePlan:
    """The plan of the seed's first feasible draw, found before anything is simulated.

    Draw 0 is the seed's own; when its plan is infeasible (:class:`recorders.planner.PlanError`: a waypoint
    the IK cannot reach, a segment over a velocity limit or out of the joint range), the seed is drawn again
    (:func:`draw_episode` with attempt 1, 2, ...), up to :data:`MAX_ATTEMPTS` draws. A seed whose own draw is
    feasible keeps it, and so the episode it always had.

    Args:
        task: ``pick_place``, ``pick_toss`` or ``push_pull``.
        seed: the episode's seed.

    Returns:
        The draw used and its plan.

    Raises:
        InfeasibleSeedError: none of the :data:`MAX_ATTEMPTS` draws has a feasible plan.
    """
    reason = ""
    for attempt in range(MAX_ATTEMPTS):
        start, yaw, var = draw_episode(task, seed, attempt)
        try:
            plan = plan_task(task, start, var, yaw)
        except PlanError as exc:
            reason = str(exc)
            continue
        return EpisodePlan(attempt, start, yaw, var, plan)
    raise InfeasibleSeedError(f"{task} seed {seed}: none of {MAX_ATTEMPTS} draws of the episode is feasible "
                              f"for the arm (the last: {reason})")


def _grasp_cube(plan: Plan, start_m: np.ndarray, var: Variation, yaw: float, d) -> None:
    """Reach the cube through a via point, come down square to it and close the gripper (3 + 1 segments)."""
    vx, vy, vz = var.via_m
    hover = var.hover_z_m
    plan.joint_move_to_pose(down_pose([start_m[0] + vx, start_m[1] + vy, hover + vz], yaw), d(0.7), "reach")
    plan.joint_move_to_pose(down_pose([start_m[0], start_m[1], hover], yaw), d(0.6), "reach")
    plan.cartesian_move(down_pose([start_m[0], start_m[1], GRASP_Z_M], yaw), d(0.6), "reach")
    plan.set_gripper(True, d(0.4), "grasp")


@dataclass
class Outcome:
    """Whether the episode did what the task asks, and the measure behind it."""

    success: bool
    detail: dict[str, float]


def judge(task: str, trace: dict[str, np.ndarray], plan_info: dict) -> Outcome:
    """Success criteria: pick_place cube at B within 2 cm; pick_toss cube's first floor
    contact inside the target area; push_pull drawer opened >= 0.15 m and closed to <= 0.02 m."""
    if task == "pick_place":
        final = trace["object_position"][-1]
        err = float(np.linalg.norm(final[:2] - S.CUBE_B_M[:2]))
        on_floor = abs(final[2] - S.CUBE_SIZE_M / 2) < 0.005
        return Outcome(err <= 0.02 and on_floor, {"distance_to_b_m": err, "final_z_m": float(final[2])})
    if task == "pick_toss":
        land = plan_info.get("landing_m")
        rel = plan_info["release_m"]
        if land is None:
            return Outcome(False, {"landed": 0.0})
        x0 = rel[0] + TOSS_TARGET_MIN_BEYOND_M
        inside = (x0 <= land[0] <= x0 + TOSS_TARGET_DEPTH_M) and abs(land[1] - rel[1]) <= TOSS_TARGET_HALF_WIDTH_M
        return Outcome(bool(inside), {
            "release_x_m": float(rel[0]), "landing_x_m": float(land[0]), "landing_y_m": float(land[1]),
            "beyond_release_m": float(land[0] - rel[0]),
        })
    if task == "push_pull":
        d = trace["drawer_opening_m"]
        opened, final = float(d.max()), float(d[-1])
        return Outcome(opened >= 0.15 and final <= 0.02, {"max_opening_m": opened, "final_opening_m": final})
    raise ValueError(task)
