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
from gsc_replay.recorders import scene as S
from gsc_replay.recorders.planner import Q_READY, Plan, down_pose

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


def plan_task(task: str, start_m: np.ndarray) -> Plan:
    """The reference trajectory for ``task`` with the object starting at ``start_m``."""
    plan = Plan(Q_READY.copy(), TASKS[task].phases)
    if task == "pick_place":
        _grasp_cube(plan, start_m)
        plan.cartesian_move(down_pose([start_m[0], start_m[1], HOVER_Z_M]), 0.5, "transport")
        plan.joint_move_to_pose(down_pose([S.CUBE_B_M[0], S.CUBE_B_M[1], HOVER_Z_M]), 1.0, "transport")
        plan.cartesian_move(down_pose([S.CUBE_B_M[0], S.CUBE_B_M[1], GRASP_Z_M + 0.002]), 0.6, "transport")
        plan.hold(0.2, "pre_release")
        plan.set_gripper(False, 0.3, "release")
        plan.hold(0.4, "pause")
    elif task == "pick_toss":
        _grasp_cube(plan, start_m)
        plan.cartesian_move(down_pose([start_m[0], start_m[1], HOVER_Z_M]), 0.5, "pre_toss")
        plan.joint_move(TOSS_WINDUP, 1.2, "pre_toss")
        plan.joint_move(TOSS_FOLLOW, TOSS_DURATION_S, "toss", open_at_fraction=TOSS_RELEASE_FRACTION)
        plan.hold(0.9, "pause")
    elif task == "push_pull":
        yaw = np.pi / 2  # fingers close along x, around the bar handle
        h = start_m
        plan.joint_move_to_pose(down_pose([h[0], h[1], h[2] + 0.12], yaw), 1.2, "reach")
        plan.cartesian_move(down_pose([h[0], h[1], h[2]], yaw), 0.6, "reach")
        plan.set_gripper(True, 0.4, "grasp")
        pulled = h - np.array([PULL_M, 0.0, 0.0])
        plan.cartesian_move(down_pose(pulled, yaw), 1.3, "pull")
        plan.cartesian_move(down_pose(h, yaw), 1.3, "push")
        plan.hold(0.2, "pre_release")
        plan.set_gripper(False, 0.3, "release")
        plan.hold(0.4, "pause")
    else:
        raise ValueError(task)
    return plan


PULL_M = 0.20
"""How far the controller pulls the drawer out (m)."""


def _grasp_cube(plan: Plan, start_m: np.ndarray) -> None:
    plan.joint_move_to_pose(down_pose([start_m[0], start_m[1], HOVER_Z_M]), 1.2, "reach")
    plan.cartesian_move(down_pose([start_m[0], start_m[1], GRASP_Z_M]), 0.6, "reach")
    plan.set_gripper(True, 0.4, "grasp")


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
