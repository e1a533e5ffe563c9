"""Non-learning temporal-selection policies that gate FS's messages, and their automatic tuning.

Each policy has one parameter and plugs into the environment next to PPDQN
(a :class:`gsc_replay.env.TemporalPolicy`); it sees only a
:class:`gsc_replay.env.SenderView`: the robot's own state, the ACKs of its
earlier packets and so what the twin has been given.

- ``periodic`` (k, slots): send in every k-th slot.
- ``delta`` (send-on-delta, level crossing, as in haptic deadband coding;
  Delta in rad): send when any joint has moved more than Delta from the last
  delivered angle.
- ``weber`` (relative deadband, Weber's law as in perceptual haptic coding; k
  dimensionless): send when the joint-velocity vector has changed by more than
  k times its norm at the last delivery (plus an absolute floor of 1e-3 rad/s
  so that a resting arm does not send on noise).
- ``shadow`` (model-based event trigger, as in dead reckoning for networked
  simulation and threshold policies for remote estimation; theta
  dimensionless): with ideal ACKs the sender holds an exact copy of the twin;
  it predicts the twin's state one slot ahead if nothing arrives (the twin's
  own reference and tracking law, semi-implicit Euler, without the object's
  load) and sends when the predicted normalised angle or velocity error would
  exceed theta times the strict constraint's allowed increase (2e-5, 5e-5).
- ``petc`` (periodic event-triggered, ACK-timed; k, slots): the event
  condition is checked on a periodic grid, as in periodic event-triggered
  control (Heemels, Donkers and Teel, IEEE TAC 2013), with the grid timed
  from the last delivery the sender heard of: it sends once k slots have
  passed since that delivery (so a lost packet is sent again in the next
  slot instead of k slots later), unless the sender's copy of the twin
  predicts both errors below :data:`PETC_IDLE` strict units (a resting arm
  costs nothing).

``tune`` evaluates each family over a grid spanning its whole range and keeps, for each constraint, the grid
value with the highest load reduction whose runs on the tuning episodes and channel seeds all meet the
constraint; see its docstring.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from gsc_replay.env import ReplayConfig, SenderView, TemporalPolicy
from gsc_replay.errors import ConfigError
from gsc_replay.logs.trajectory import Trajectory
from gsc_replay.replay import replay_episodes
from gsc_replay.results import EPISODE_SEED_STRIDE, Constraint, constraint_met

SHADOW_UNITS = (2e-5, 5e-5)
"""The shadow trigger's error units: the strict constraint's allowed increases (0.002 %, 0.005 %)."""
WEBER_FLOOR = 1e-3
PETC_IDLE = 0.1
"""The PETC policy skips a due send while the predicted errors stay below this many strict units.

Why this value: decision record 0014 (docs/decisions/)."""
GRID_PER_DECADE = 4
"""Geometric grid values per decade of a non-integer family's range (:func:`grid`)."""


@dataclass(frozen=True)
class Family:
    name: str
    label: str
    param: str
    lo: float
    hi: float
    integer: bool
    """Range of the parameter (larger: less load) that :func:`grid` spans; integer parameters take integers."""


FAMILIES = {
    "periodic": Family("periodic", "FS&Periodic", "k (slots)", 1, 64, True),
    "delta": Family("delta", "FS&Send-on-delta", "Delta (rad)", 1e-6, 1e-1, False),
    "weber": Family("weber", "FS&Weber", "k (relative)", 1e-3, 10.0, False),
    "shadow": Family("shadow", "FS&Shadow-twin", "theta (x strict increase)", 1e-3, 1e3, False),
    "petc": Family("petc", "FS&PETC", "k (slots)", 1, 64, True),
}


def check_param(family: str, value: float) -> float:
    fam = FAMILIES.get(family)
    if fam is None:
        raise ConfigError(f"unknown policy family {family!r}; families: {', '.join(FAMILIES)}")
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{fam.label} parameter {fam.param} must be a positive number, got {value!r}")
    if fam.integer and (value != int(value) or value < 1):
        raise ConfigError(f"{fam.label} parameter {fam.param} must be an integer >= 1, got {value!r}")
    return value


def in_strict_units(e_q: np.ndarray, e_dq: np.ndarray) -> np.ndarray:
    """The larger of the two predicted errors, in units of the strict constraint's allowed increases."""
    return np.maximum(e_q / SHADOW_UNITS[0], e_dq / SHADOW_UNITS[1])


class _Baseline(TemporalPolicy):
    """A one-parameter policy; it keeps no state of its own (all it needs is in the view)."""

    name = "baseline"

    def __init__(self, value: float):
        self.value = float(value)

    def reset(self, view: SenderView, rows: np.ndarray) -> None:
        pass

    def decide(self, view: SenderView, rows: np.ndarray) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError


class Periodic(_Baseline):
    name = "periodic"

    def decide(self, view: SenderView, rows: np.ndarray) -> np.ndarray:
        return np.full(len(rows), view.t % int(self.value) == 0)


class SendOnDelta(_Baseline):
    name = "delta"

    def decide(self, view: SenderView, rows: np.ndarray) -> np.ndarray:
        moved = np.abs(view.q[None, :] - view.delivered_q[rows]).max(axis=1)
        return moved > self.value


class Weber(_Baseline):
    name = "weber"

    def decide(self, view: SenderView, rows: np.ndarray) -> np.ndarray:
        ref = view.delivered_dq[rows]
        change = np.linalg.norm(view.dq[None, :] - ref, axis=1)
        return change > self.value * np.linalg.norm(ref, axis=1) + WEBER_FLOOR


class ShadowTwin(_Baseline):
    name = "shadow"

    def decide(self, view: SenderView, rows: np.ndarray) -> np.ndarray:
        return in_strict_units(*view.predicted_errors(rows)) > self.value


class PeriodicEventTriggered(_Baseline):
    name = "petc"

    def decide(self, view: SenderView, rows: np.ndarray) -> np.ndarray:
        # since_delivery counts the slots after the last ACK'd delivery before this one: k - 1 means k slots
        due = view.since_delivery[rows] >= int(self.value) - 1
        send = np.zeros(len(rows), dtype=bool)
        if due.any():  # the prediction only for the rows whose send is due
            send[due] = in_strict_units(*view.predicted_errors(rows[due])) > PETC_IDLE
        return send


CLASSES: dict[str, type[_Baseline]] = {"periodic": Periodic, "delta": SendOnDelta, "weber": Weber, "shadow": ShadowTwin,
           "petc": PeriodicEventTriggered}


def parse_policy_spec(spec: str) -> tuple[str, float]:
    """``FAMILY=VALUE`` (e.g. ``periodic=4``, ``shadow=2.5``) -> (family, value), checked."""
    fam, sep, val = spec.partition("=")
    fam = fam.strip()
    if not sep or fam not in FAMILIES:
        raise ConfigError(f"policy {spec!r} is not FAMILY=VALUE with FAMILY one of {', '.join(FAMILIES)}")
    try:
        value = float(val)
    except ValueError:
        raise ConfigError(f"policy {spec!r}: {val!r} is not a number") from None
    return fam, check_param(fam, value)


def make_policy(family: str, value: float) -> TemporalPolicy:
    value = check_param(family, value)
    return CLASSES[family](value)


def grid(family: str) -> list[float]:
    """The values :func:`tune_families` evaluates for ``family``, ascending, spanning its whole range.

    Integer families: every integer up to 16, then every second up to 32 and every fourth up to the family's
    largest (1..16, 18..32, 36..64: 32 values); the others: :data:`GRID_PER_DECADE` geometric steps per decade
    from ``lo`` to ``hi``, both ends included. Why this grid: decision record 0037 (docs/decisions/).
    """
    fam = FAMILIES[family]
    if fam.integer:
        lo, hi = int(fam.lo), int(fam.hi)
        vals = [*range(lo, 17), *range(18, 33, 2), *range(36, hi + 1, 4)]
        return [float(v) for v in sorted(set(vals) | {hi}) if lo <= v <= hi]
    n = round(GRID_PER_DECADE * math.log10(fam.hi / fam.lo)) + 1
    return [float(v) for v in np.geomspace(fam.lo, fam.hi, n)]


def tune(family: str, trajs: Sequence[Trajectory], constraints: Sequence[Constraint], seeds: Sequence[int],
         replay_cfg: ReplayConfig, rounds: int = 3, per_round: int = 8, max_slots: int | None = None,
         margin: float = 1.0, values: Sequence[float] | None = None, frontier: bool = False) -> dict:
    """For each constraint, the grid value of ``family`` with the highest load reduction whose every tuning run
    meets the constraint.

    ``margin`` < 1 asks the tuning runs to stay within that share of the allowed increase, leaving
    room for channel seeds the tuning did not see (as PPDQN's ``select_margin`` does).

    Every value of the family's :func:`grid` (or ``values``) is replayed on every tuning episode and channel
    seed, all in the same replays; nothing assumes that the error grows with the parameter. It need not: on
    the default dataset periodic's and PETC's velocity increase peaks near k = 8 and falls again at k = 12-20
    (the twin's Kalman estimate passes the most angle noise at deliveries 6-8 ms apart: decision record 0038
    (docs/decisions/) and ``python -m benchmarks.baseline_curve``). ``rounds`` and ``per_round`` are not used
    (the bisection this replaced took them); callers may still pass them.

    Returns:
        constraint name -> ``{"value": best or None, "met_fraction": on tuning runs,
        "training_load_reduction_pct", "evaluated": number of values tried}``;
        ``value`` None says no grid value met the constraint. With ``frontier``, also ``"frontier"``: the
        grid's means, see :func:`tune_families`.
    """
    return tune_families((family,), trajs, constraints, seeds, replay_cfg, rounds, per_round, max_slots,
                         margin, values={family: values} if values is not None else None,
                         frontier=frontier)[family]


FRONTIER_METRICS = ("load_reduction_pct", "angle_error_increase_pct", "velocity_error_increase_pct",
                    "mean_angle_error", "mean_velocity_error")
"""The run means a frontier point holds, besides its value and its share of runs within each constraint."""


def frontier_points(seen: dict[float, list[dict]], constraints: Sequence[Constraint]) -> list[dict]:
    """One point per value of ``seen`` (value -> its tuning runs), in ascending order of the value: the means
    of :data:`FRONTIER_METRICS` over the runs and ``met_fraction``, constraint name -> share of the runs within
    it (the constraint itself, without the tuning margin)."""
    out = []
    for v in sorted(seen):
        runs = seen[v]
        point: dict = {"value": v}
        for m in FRONTIER_METRICS:
            point[m] = float(np.mean([x[m] for x in runs]))
        point["met_fraction"] = {c.name: float(np.mean([constraint_met(x, c) for x in runs])) for c in constraints}
        out.append(point)
    return out


def choose(seen: dict[float, list[dict]], constraints: Sequence[Constraint], margin: float = 1.0) -> dict:
    """Per constraint, of the values whose every run in ``seen`` meets it scaled by ``margin``, the one with
    the highest mean load reduction (the larger value on a tie); the result has :func:`tune`'s keys."""
    out = {}
    for c in constraints:
        tight = c.scaled(margin)
        ok = [(float(np.mean([x["load_reduction_pct"] for x in runs])), v) for v, runs in seen.items()
              if runs and all(constraint_met(x, tight) for x in runs)]
        best = max(ok)[1] if ok else None
        runs = seen[best] if best is not None else []
        out[c.name] = {
            "value": best,
            "met_fraction": float(np.mean([constraint_met(x, c) for x in runs])) if runs else 0.0,
            "training_load_reduction_pct": float(np.mean([x["load_reduction_pct"] for x in runs])) if runs
            else None,
            "evaluated": len(seen),
        }
    return out


def tune_families(families: Sequence[str], trajs: Sequence[Trajectory], constraints: Sequence[Constraint],
                  seeds: Sequence[int], replay_cfg: ReplayConfig, rounds: int = 3, per_round: int = 8,
                  max_slots: int | None = None, margin: float = 1.0,
                  values: dict[str, Sequence[float]] | None = None, frontier: bool = False) -> dict[str, dict]:
    """:func:`tune` for several families at once: family -> its :func:`tune` result, the same numbers.

    Every family's grid values are replayed together, one replay per episode with one Wireless reference,
    instead of one replay per family: the replay's cost per slot is mostly a fixed overhead (its rows are
    vectorised, and each row's twin, channel and errors depend on that row alone), so this costs little more
    than tuning one family. Each family's choice sees only its own runs.

    ``values``: family -> the values to evaluate in place of its :func:`grid`. ``frontier``: each family's
    result also holds ``"frontier"``, a list of ``{"value", "load_reduction_pct", "angle_error_increase_pct",
    "velocity_error_increase_pct", "mean_angle_error", "mean_velocity_error", "met_fraction": {constraint name:
    share of runs within it}}``, means over the tuning runs, in ascending order of the value
    (:func:`frontier_points`).
    """
    del rounds, per_round  # the bisection's settings; the grid has none
    fams = list(dict.fromkeys(families))
    grids = {f: sorted({float(check_param(f, v)) for v in (values or {}).get(f, grid(f))}) for f in fams}
    seen: dict[str, dict[float, list[dict]]] = {f: {v: [] for v in grids[f]} for f in fams}
    names = {f"{f}@{v:.6g}": (f, v) for f in fams for v in grids[f]}  # one policy per distinct (family, value)
    if names:
        # the episodes side by side (one twin batch for all: replay()'s records, see replay_episodes), each with
        # policies of its own; every (episode, seed) pair its own channel realisation (EPISODE_SEED_STRIDE)
        per_episode = [{name: make_policy(f, v) for name, (f, v) in names.items()} for _ in trajs]
        recs = replay_episodes([t.head(max_slots) for t in trajs], ("wireless", *names),
                               [[s + i * EPISODE_SEED_STRIDE for s in seeds] for i in range(len(trajs))],
                               replay_cfg, per_episode)
        for r in recs:
            for name, (f, v) in names.items():
                seen[f][v].extend(r[name])
    out = {}
    for f in fams:
        out[f] = choose(seen[f], constraints, margin)
        if frontier:
            out[f]["frontier"] = frontier_points(seen[f], constraints)
    return out
