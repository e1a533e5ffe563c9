"""Physics of the physical twin that the digital twin does not know: joint friction, actuator limits, and the
torque controller a real Franka runs.

The digital twin (:mod:`gsc_replay.sim.twin`) keeps the nominal URDF model (example-robot-data's Panda, no
friction, no torque limits of its own). The physical twin's arm is torque controlled, as a Franka under
libfranka's joint impedance control: every 1 ms step the controller commands

    tau_c = ID(q_ref, dq_ref, ddq_ref) + K (q_ref - q) + D (dq_ref - dq)

(ID: the nominal model's inverse dynamics, Pinocchio RNEA, the feed-forward a user's controller computes from
the plan), clipped to the URDF torque limits and to a torque rate of ``torque_rate_max`` (the Panda's
1000 N m/s), and the joint feels ``tau = tau_c - tau_f(dq)`` with the friction

    tau_f(dq) = Fc tanh(dq / v_s) + Fv dq

that the controller does not know. ``tau`` (what the link-side torque sensors of a Panda measure) is the
logged effort before the sensor model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Gaz, Cognetti, Oliva, Robuffo Giordano, De Luca, "Dynamic Identification of the Franka Emika Panda Robot
# With Retrieval of Feasible Parameters Using Penalty-Based Optimization", IEEE RA-L 2019: the friction of
# joint i is the sigmoid A_i / (1 + exp(-alpha_i (dq + s_i))) - const. Its two saturation levels are about
# +-A_i / 2 apart from its centre and its slope at the centre is A_i alpha_i / 4; a tanh with Fc = A / 2
# and v_s = 2 / alpha has both.
_GAZ_A = (0.54615, 0.87224, 0.64068, 1.2794, 0.83904, 0.30301, 0.56489)
_GAZ_ALPHA = (5.1181, 9.0657, 10.136, 5.5903, 8.3469, 17.133, 10.336)


@dataclass(frozen=True)
class ArmPhysics:
    """The physical twin's joint friction and actuator limits, and its joint impedance gains."""

    coulomb_nm: tuple[float, ...] = tuple(a / 2 for a in _GAZ_A)
    """Fc per joint (N m): half the amplitude of Gaz et al.'s identified sigmoid."""
    stribeck_rad_s: tuple[float, ...] = tuple(2 / a for a in _GAZ_ALPHA)
    """v_s per joint (rad/s): the velocity scale of the Coulomb term's tanh (2 / alpha)."""
    viscous_nm_s: tuple[float, ...] = (0.1,) * 7
    """Fv per joint (N m s/rad). Gaz et al.'s model has no separate viscous term; 0.1 is the order of the
    viscous coefficients other Panda identifications report (see decision record 0011 (docs/decisions/))."""
    stiffness: tuple[float, ...] = (600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0)
    """K (N m/rad): libfranka's joint impedance example."""
    damping: tuple[float, ...] = (50.0, 50.0, 50.0, 50.0, 10.0, 10.0, 2.0)
    """D (N m s/rad): libfranka's joint impedance example for joints 1-4; lower for the wrist, whose links are
    light enough (no motor inertia in PyBullet) that 30, 25, 15 oscillate at the 1 ms step (decision record 0011
    (docs/decisions/))."""
    torque_rate_max: float = 1000.0
    """Largest change of the commanded torque per second (N m/s), the Panda's limit."""
    friction: bool = True
    """False: a frictionless arm (for comparison)."""

    def friction_torque(self, dq: np.ndarray) -> np.ndarray:
        if not self.friction:
            return np.zeros_like(dq)
        return (np.asarray(self.coulomb_nm) * np.tanh(dq / np.asarray(self.stribeck_rad_s))
                + np.asarray(self.viscous_nm_s) * dq)

    def as_metadata(self) -> dict[str, str]:
        def fmt(v) -> str:
            return ",".join(f"{x:.6g}" for x in v)
        return {
            "arm_control": "torque: RNEA feed-forward (nominal model) + joint impedance K, D; clipped to "
                           "the URDF torque limits and torque_rate_max",
            "arm_stiffness_nm_rad": fmt(self.stiffness),
            "arm_damping_nm_s_rad": fmt(self.damping),
            "arm_torque_rate_max_nm_s": repr(self.torque_rate_max),
            "arm_friction": "Fc tanh(dq / v_s) + Fv dq (unknown to the digital twin)" if self.friction else "none",
            "arm_friction_coulomb_nm": fmt(self.coulomb_nm if self.friction else (0.0,) * 7),
            "arm_friction_stribeck_rad_s": fmt(self.stribeck_rad_s),
            "arm_friction_viscous_nm_s_rad": fmt(self.viscous_nm_s if self.friction else (0.0,) * 7),
        }
