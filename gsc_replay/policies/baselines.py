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

``tune`` finds, for each constraint, the largest parameter (least load) whose
runs on the training episodes and channel seeds all meet the constraint; see
its docstring.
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


@dataclass(frozen=True)
class Family:
    name: str
    label: str
    param: str
    lo: float
    hi: float
    integer: bool
    """Search range of the parameter (larger: less load); integer parameters are searched on integers."""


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


def candidates(fam: Family, lo: float, hi: float, n: int) -> list[float]:
    """n parameter values spanning [lo, hi]: integers for integer families, geometric otherwise."""
    if fam.integer:
        vals = np.unique(np.round(np.geomspace(max(1, lo), max(1, hi), n)).astype(int))
        return [float(v) for v in vals]
    return [float(v) for v in np.geomspace(lo, hi, n)]


def tune(family: str, trajs: Sequence[Trajectory], constraints: Sequence[Constraint], seeds: Sequence[int],
         replay_cfg: ReplayConfig, rounds: int = 3, per_round: int = 8, max_slots: int | None = None,
         margin: float = 1.0) -> dict:
    """The largest parameter of ``family`` that meets each constraint on every training run.

    ``margin`` < 1 asks the training runs to stay within that share of the allowed increase, leaving
    room for channel seeds the tuning did not see (as PPDQN's ``select_margin`` does).

    A batched bisection: each round replays ``per_round`` candidate values at
    once (geometrically spaced between the current bracket) on every training
    episode and channel seed, then narrows each constraint's bracket to the
    two neighbouring candidates around its largest feasible one. Load falls with
    the parameter for every family here; where the error also grows with it,
    this converges like bisection, with ``per_round`` - 1 subintervals per round
    instead of 2. The error need not grow: on the default dataset periodic's and
    PETC's velocity increase peaks near k = 8 and falls again at k = 12-20 (the
    README's Pareto table), and a feasible value beyond an infeasible candidate
    is then found only if it is itself a candidate.

    Returns:
        constraint name -> ``{"value": best or None, "met_fraction": on training runs,
        "training_load_reduction_pct", "evaluated": number of values tried}``;
        ``value`` None says no candidate met the constraint (down to the family's smallest value).
    """
    return tune_families((family,), trajs, constraints, seeds, replay_cfg, rounds, per_round, max_slots,
                         margin)[family]


class _Bisection:
    """One family's state in :func:`tune_families`: the constraints' brackets, best values and the runs seen."""

    def __init__(self, family: str, constraints: Sequence[Constraint]):
        self.family, self.fam = family, FAMILIES[family]
        self.brackets = {c.name: (self.fam.lo, self.fam.hi) for c in constraints}
        self.best: dict[str, float | None] = {c.name: None for c in constraints}
        self.seen: dict[float, list[dict]] = {}

    def values(self, per_round: int) -> list[float]:
        """This round's candidates: ``per_round`` values in every constraint's bracket, not replayed yet."""
        return sorted({v for lo, hi in self.brackets.values() for v in candidates(self.fam, lo, hi, per_round)}
                      - set(self.seen))

    def narrow(self, constraints: Sequence[Constraint], margin: float) -> None:
        for c in constraints:
            tight = c.scaled(margin)
            lo, hi = self.brackets[c.name]
            grid = sorted(v for v in self.seen if lo <= v <= hi) or sorted(self.seen)
            ok = [v for v in grid if all(constraint_met(x, tight) for x in self.seen[v])]
            if not ok:
                self.brackets[c.name] = (self.fam.lo, min(grid))
                continue
            b = max(ok)
            prev = self.best[c.name]
            self.best[c.name] = b if prev is None else max(prev, b)
            above = [v for v in grid if v > b]
            self.brackets[c.name] = (b, above[0] if above else b)

    def result(self, constraints: Sequence[Constraint]) -> dict:
        out = {}
        for c in constraints:
            kept = self.best[c.name]
            runs = self.seen.get(kept, []) if kept is not None else []
            out[c.name] = {
                "value": kept,
                "met_fraction": float(np.mean([constraint_met(x, c) for x in runs])) if runs else 0.0,
                "training_load_reduction_pct": float(np.mean([x["load_reduction_pct"] for x in runs])) if runs
                else None,
                "evaluated": len(self.seen),
            }
        return out


def tune_families(families: Sequence[str], trajs: Sequence[Trajectory], constraints: Sequence[Constraint],
                  seeds: Sequence[int], replay_cfg: ReplayConfig, rounds: int = 3, per_round: int = 8,
                  max_slots: int | None = None, margin: float = 1.0) -> dict[str, dict]:
    """:func:`tune` for several families at once: family -> its :func:`tune` result, the same numbers.

    Each round replays every family's candidates together, one replay per episode with one Wireless
    reference, instead of one replay per family: the replay's cost per slot is mostly a fixed overhead
    (its rows are vectorised, and each row's twin, channel and errors depend on that row alone), so this
    costs little more than tuning one family. Each family's bisection sees only its own runs.
    """
    state = {f: _Bisection(f, constraints) for f in dict.fromkeys(families)}
    for _ in range(rounds):
        pols: dict[str, TemporalPolicy] = {}
        names: dict[str, tuple[str, float]] = {}
        for f, st in state.items():
            for v in st.values(per_round):  # one policy per distinct (family, value)
                pols[f"{f}@{v:.6g}"] = make_policy(f, v)
                names[f"{f}@{v:.6g}"] = (f, v)
        if pols:
            # the episodes side by side (one twin batch for all: replay()'s records, see replay_episodes), each
            # with policies of its own; every (episode, seed) pair its own channel realisation (EPISODE_SEED_STRIDE)
            per_episode = [pols] + [{name: make_policy(f, v) for name, (f, v) in names.items()} for _ in trajs[1:]]
            recs = replay_episodes([t.head(max_slots) for t in trajs], ("wireless", *pols),
                                   [[s + i * EPISODE_SEED_STRIDE for s in seeds] for i in range(len(trajs))],
                                   replay_cfg, per_episode)
            for r in recs:
                for name, (f, v) in names.items():
                    state[f].seen.setdefault(v, []).extend(r[name])
        for st in state.values():
            st.narrow(constraints, margin)
    return {f: st.result(constraints) for f, st in state.items()}
