"""Named presets shared by the recorder and the replay pipeline.

Tasks and their phases follow the paper (Sec. IV-A, Fig. "Phases of different
robot tasks", Algorithms 1-3). This module holds data only.
"""

from __future__ import annotations

from dataclasses import dataclass

SLOT_NS = 1_000_000
"""Slot period: 1 ms (paper Sec. V-A, the Franka control rate of 1 kHz)."""

GAP_FACTOR = 3.0
"""A step between two messages longer than 3 x the median step is a gap (inspect and replay alike)."""


@dataclass(frozen=True)
class TaskSpec:
    """A task of the paper with its phase labels in execution order."""

    name: str
    """Short name used on the command line (``pick_place``)."""
    title: str
    """Human-readable name (``pick-and-place``)."""
    phases: tuple[str, ...]
    """Ground-truth phase labels the scripted controller passes through."""


TASKS: dict[str, TaskSpec] = {
    # Alg. 1, pick-and-place: six phases.
    "pick_place": TaskSpec(
        "pick_place",
        "pick-and-place",
        ("reach", "grasp", "transport", "pre_release", "release", "pause"),
    ),
    # Alg. 2, pick-and-toss: five phases.
    "pick_toss": TaskSpec(
        "pick_toss", "pick-and-toss", ("reach", "grasp", "pre_toss", "toss", "pause")
    ),
    # Alg. 3, push-and-pull: seven phases.
    "push_pull": TaskSpec(
        "push_pull",
        "push-and-pull",
        ("reach", "grasp", "pull", "push", "pre_release", "release", "pause"),
    ),
}

ALL_PHASES: tuple[str, ...] = tuple(
    dict.fromkeys(p for spec in TASKS.values() for p in spec.phases)
)
