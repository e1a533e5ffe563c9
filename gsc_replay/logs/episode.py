"""The in-memory form of one recorded episode, as the recorder produces it and the writer stores it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class EpisodeData:
    """Everything one episode's log holds, as slot-aligned arrays (T slots).

    Shapes and units: ``t_ns (T,)`` int64 ns; ``joint_names`` 9 names;
    ``position/velocity/effort (T, 9)`` rad | m, rad/s | m/s, N m | N;
    ``contact_force (T, 3)`` N in the hand frame (sensor model applied);
    ``object_wrench (T, 6)`` force N and torque N m in the hand frame (ground truth);
    ``gripper_closed (T,)`` bool; ``gripper_width (T,)`` m;
    ``object_position (T, 3)`` m and ``object_orientation (T, 4)`` xyzw in world;
    ``phase (T,)`` int index into ``phase_names``;
    ``truth_position/velocity/effort (T, 9)`` the simulator's true joint state (None: a log without truth);
    ``tf_slots (K,)`` slot indices at which /tf is published and
    ``tf_translation (K, L, 3)``, ``tf_rotation (K, L, 4)`` for the L ``tf_edges``.
    """

    t_ns: np.ndarray
    joint_names: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray
    contact_force: np.ndarray
    object_wrench: np.ndarray
    gripper_closed: np.ndarray
    gripper_width: np.ndarray
    object_position: np.ndarray
    object_orientation: np.ndarray
    object_frame: str
    phase: np.ndarray
    phase_names: tuple[str, ...]
    tf_edges: tuple[tuple[str, str], ...]
    tf_slots: np.ndarray
    tf_translation: np.ndarray
    tf_rotation: np.ndarray
    tf_static: tuple[tuple[str, str, tuple, tuple], ...]
    robot_description: str
    metadata: dict[str, str] = field(default_factory=dict)
    joint_state_slots: np.ndarray | None = None
    """The slots whose JointState is logged (increasing), None: every slot. A real arm's state stream
    misses samples; the other topics are logged at every slot."""
    truth_position: np.ndarray | None = None
    truth_velocity: np.ndarray | None = None
    truth_effort: np.ndarray | None = None

    @property
    def has_truth(self) -> bool:
        return self.truth_position is not None

    @property
    def n_slots(self) -> int:
        return int(self.t_ns.shape[0])
