"""Typed records shared by every layer above the twin: constraints, and what a run measured.

Data only: this module imports nothing of gsc-replay but its errors, so that policies (which train and are
tuned under a :class:`Constraint`) and the study layer (which stores results) can both use it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from gsc_replay.errors import ConfigError

METRICS = ("cumulative_load_bytes", "load_reduction_pct", "mean_angle_error", "angle_error_increase_pct",
           "mean_velocity_error", "velocity_error_increase_pct", "packets_sent", "packets_delivered")
"""The per-run metrics every evaluation summarises (the paper's table columns, Table "Overall performance")."""


@dataclass(frozen=True)
class Constraint:
    """Allowed increase of the average normalised errors over Wireless, in percent (paper Sec. V-A)."""

    name: str
    angle_pct: float
    velocity_pct: float

    def __post_init__(self) -> None:
        if not (self.angle_pct > 0 and self.velocity_pct > 0 and math.isfinite(self.angle_pct)
                and math.isfinite(self.velocity_pct)):
            raise ConfigError(f"constraint {self.name!r}: increases must be positive numbers (percent)")

    @property
    def delta_q(self) -> float:
        return self.angle_pct / 100.0

    @property
    def delta_dq(self) -> float:
        return self.velocity_pct / 100.0


CONSTRAINTS = {
    "strict": Constraint("strict", 0.002, 0.005),
    "relaxed": Constraint("relaxed", 0.02, 0.05),
}


def parse_constraint(text: str) -> Constraint:
    """``strict``, ``relaxed`` or ``ANGLE_PCT:VELOCITY_PCT``, the allowed increases in percent (``0.01:0.02``).

    The one syntax of every command (``train --constraint``, ``sweep --constraints``, config files); a
    custom constraint keeps the name ``custom(A,B)`` that results stores and stage keys already carry.

    Raises:
        ConfigError: not one of those forms, or increases that are not positive.
    """
    text = text.strip()
    if text in CONSTRAINTS:
        return CONSTRAINTS[text]
    try:
        a, b = (float(x) for x in text.split(":"))
    except ValueError:
        raise ConfigError(
            f"constraint {text!r} is not 'strict', 'relaxed' or two numbers 'ANGLE_PCT:VELOCITY_PCT' "
            "in percent (e.g. 0.01:0.02)"
        ) from None
    return Constraint(f"custom({a:g},{b:g})", a, b)


def constraint_met(rec: dict, c: Constraint) -> bool:
    """Whether a run record (or a summary of means) stays within both allowed increases of ``c``."""
    return rec["angle_error_increase_pct"] <= c.angle_pct and rec["velocity_error_increase_pct"] <= c.velocity_pct
