"""Typed records shared by every layer above the twin: constraints, what a run measured, the results store.

Data only: this module imports nothing of gsc-replay but its errors, so that policies (which train and are
tuned under a :class:`Constraint`) and the study layer (which stores results) can both use it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gsc_replay.errors import ConfigError, GscError
from gsc_replay.loaders import json_text, load_json

METRICS = ("cumulative_load_bytes", "load_reduction_pct", "mean_angle_error", "angle_error_increase_pct",
           "mean_velocity_error", "velocity_error_increase_pct", "packets_sent", "packets_delivered")
"""The per-run metrics every evaluation summarises (the paper's table columns, Table "Overall performance")."""


@dataclass(frozen=True)
class Constraint:
    """Allowed increase of the average normalised errors over Wireless under the same channel realisation.

    Absolute (the paper, Sec. V-A): ``angle_pct`` and ``velocity_pct`` are percentage points of the normalised
    error (strict: 0.002 and 0.005). Relative (``relative``): they are percent *of the Wireless twin's own error*
    in the same run (``strict-rel``: 1 % and 1 %), which puts a constraint on the scale of the errors of the log at
    hand; the paper's absolute strict allowance is about 1 % of its Wireless error.
    """

    name: str
    angle_pct: float
    velocity_pct: float
    relative: bool = False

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

    def scaled(self, k: float, name: str | None = None) -> Constraint:
        """The same kind of constraint with both allowances times ``k`` (a tuning or selection margin)."""
        return Constraint(self.name if name is None else name, self.angle_pct * k, self.velocity_pct * k,
                          self.relative)

    def allowed(self, rec: Mapping[str, float] | RunRecord) -> tuple[float, float]:
        """The allowed angle and velocity increases (in the records' unit, percentage points) for one run (or a
        mapping of means): the constraint's own for an absolute one; A % and V % of that run's Wireless error
        (its error minus its increase) for a relative one."""
        if not self.relative:
            return self.angle_pct, self.velocity_pct
        wl_q = rec["mean_angle_error"] - rec["angle_error_increase_pct"] / 100.0
        wl_dq = rec["mean_velocity_error"] - rec["velocity_error_increase_pct"] / 100.0
        return self.angle_pct * wl_q, self.velocity_pct * wl_dq


CONSTRAINTS = {
    "strict": Constraint("strict", 0.002, 0.005),
    "relaxed": Constraint("relaxed", 0.02, 0.05),
    "strict-rel": Constraint("strict-rel", 1.0, 1.0, relative=True),
    "relaxed-rel": Constraint("relaxed-rel", 10.0, 10.0, relative=True),
}
"""The presets: the paper's absolute ones (Sec. V-A) and relative ones on about the paper's own ratio of
allowance to Wireless error (1 % strict, 10 % relaxed)."""


def parse_constraint(text: str) -> Constraint:
    """A preset (:data:`CONSTRAINTS`), ``ANGLE_PCT:VELOCITY_PCT`` (absolute allowed increases in percentage points,
    ``0.01:0.02``) or ``rel:A:V`` (A % of Wireless's angle error, V % of its velocity error; ``rel:A,V`` too, outside
    a comma-separated list).

    The one syntax of every command (``train --constraint``, ``sweep --constraints``, config files); a
    custom constraint keeps the name ``custom(A,B)`` (or ``rel(A,V)``) that results stores and stage keys carry.

    Raises:
        ConfigError: not one of those forms, or increases that are not positive.
    """
    text = text.strip()
    if text in CONSTRAINTS:
        return CONSTRAINTS[text]
    if text.startswith("rel:"):
        try:
            a, b = (float(x) for x in text[4:].replace(",", ":").split(":"))
        except ValueError:
            raise ConfigError(f"constraint {text!r} is not 'rel:A:V' with two numbers in percent of the Wireless "
                              "error (e.g. rel:1:10)") from None
        return Constraint(f"rel({a:g},{b:g})", a, b, relative=True)
    try:
        a, b = (float(x) for x in text.split(":"))
    except ValueError:
        raise ConfigError(
            f"constraint {text!r} is not one of {', '.join(CONSTRAINTS)}, two numbers 'ANGLE_PCT:VELOCITY_PCT' "
            "in percent (e.g. 0.01:0.02) or 'rel:A:V' (e.g. rel:1:10)"
        ) from None
    return Constraint(f"custom({a:g},{b:g})", a, b)


def split_constraints(text: str) -> list[str]:
    """A comma-separated list of constraints as its items: ``strict,rel:1,10,0.01:0.02`` gives ``strict``,
    ``rel:1,10`` and ``0.01:0.02`` (a ``rel:A`` item takes the number after its comma as its V)."""
    out: list[str] = []
    for part in (p.strip() for p in text.split(",")):
        if out and out[-1].startswith("rel:") and ":" not in out[-1][4:] and "," not in out[-1]:
            out[-1] += "," + part
        elif part:
            out.append(part)
    return out


def constraint_met(rec: Mapping[str, float] | RunRecord, c: Constraint) -> bool:
    """Whether a run record (or a mapping of means) stays within both allowed increases of ``c``."""
    a, v = c.allowed(rec)
    return rec["angle_error_increase_pct"] <= a and rec["velocity_error_increase_pct"] <= v


def worst_share(rec: Mapping[str, float] | RunRecord, c: Constraint) -> float:
    """The larger of a run's two increases as a share of what ``c`` allows it (<= 1: met)."""
    a, v = c.allowed(rec)
    return max(rec["angle_error_increase_pct"] / a, rec["velocity_error_increase_pct"] / v)


# --- typed records of a results store -------------------------------------------------------------------------
#
# Each record's ``to_json`` writes exactly the dict the sweep wrote before records were typed (the same keys in
# the same order: results.json is byte-for-byte the same apart from wall times and provenance); ``from_json``
# reads it back and names the offending field when the shape is wrong.

RESULTS_VERSION = 1
"""Format version of ``results.json``; :meth:`ResultsStore.from_json` reads this version (and refuses others)."""

Json = dict[str, Any]


class RecordError(GscError):
    """A stored record does not have the expected shape; ``field`` is the JSON path of the offending field."""

    def __init__(self, field: str, problem: str) -> None:
        super().__init__(f"field {field or '/'}: {problem}")
        self.field = field
        self.problem = problem


def _obj(d: object, where: str) -> Mapping[str, Any]:
    if not isinstance(d, Mapping):
        raise RecordError(where, f"expected an object, found {type(d).__name__}")
    return d


def _req(d: Mapping[str, Any], key: str, where: str, *types: type) -> Any:
    if key not in d:
        raise RecordError(f"{where}/{key}", "missing")
    return _check(d[key], f"{where}/{key}", *types)


def _opt(d: Mapping[str, Any], key: str, where: str, *types: type) -> Any:
    return _check(d[key], f"{where}/{key}", *types) if key in d else None


def _check(x: Any, where: str, *types: type) -> Any:
    if types and not isinstance(x, types):
        raise RecordError(where, f"expected {' or '.join(t.__name__ for t in types)}, found {type(x).__name__}")
    return x


def _only(d: Mapping[str, Any], allowed: Iterable[str], where: str) -> None:
    extra = [k for k in d if k not in set(allowed)]
    if extra:
        raise RecordError(f"{where}/{extra[0]}", "unknown field")


_NUM = (int, float)
_NUM_OR_NONE = (int, float, type(None))


def constraint_to_json(c: Constraint) -> Json:
    out: Json = {"name": c.name, "angle_pct": c.angle_pct, "velocity_pct": c.velocity_pct}
    if c.relative:
        out["relative"] = True
    return out


def constraint_from_json(d: object, where: str = "") -> Constraint:
    d = _obj(d, where)
    _only(d, ("name", "angle_pct", "velocity_pct", "relative"), where)
    try:
        return Constraint(_req(d, "name", where, str), _req(d, "angle_pct", where, *_NUM),
                          _req(d, "velocity_pct", where, *_NUM), bool(_opt(d, "relative", where, bool)))
    except ConfigError as exc:
        raise RecordError(where, str(exc)) from None


@dataclass(frozen=True)
class RunRecord:
    """One (episode, channel seed) run's metrics, as the replay measured them."""

    seed: int
    """Channel seed of the run."""
    metrics: dict[str, float]
    """Metric name -> value (the :data:`METRICS` and the replay's others, e.g. ``mean_object_error_m``), in the
    replay's order."""
    episode: str | None = None
    """File name of the episode the run replayed (None in a single log's replay)."""
    train_seed: int | None = None
    """Training seed of the policy that ran (None: not a learned policy, or one seed only)."""

    def __getitem__(self, key: str) -> float:
        return self.metrics[key]

    def __contains__(self, key: object) -> bool:
        return key in self.metrics

    def to_json(self) -> Json:
        head: Json = {} if self.episode is None else {"episode": self.episode}
        if self.train_seed is not None:
            head["train_seed"] = self.train_seed
        return {**head, "seed": self.seed, **self.metrics}

    @classmethod
    def from_json(cls, d: object, where: str = "") -> RunRecord:
        d = _obj(d, where)
        metrics = {}
        for k, v in d.items():
            if k not in ("episode", "seed", "train_seed"):
                metrics[k] = _check(v, f"{where}/{k}", *_NUM)
        return cls(seed=_req(d, "seed", where, int), metrics=metrics, episode=_opt(d, "episode", where, str),
                   train_seed=_opt(d, "train_seed", where, int))


@dataclass(frozen=True)
class TunedParameter:
    """A baseline family's parameter as tuned on the training runs for one constraint."""

    family: str
    value: float | None
    """The tuned value (None: no value of the family's range met the constraint on the training runs)."""
    met_fraction: float
    """Share of the training runs within the constraint at ``value``."""
    training_load_reduction_pct: float | None
    evaluated: int
    """Number of values tried."""
    parameter: str | None = None
    """Name of the parameter (e.g. ``k (slots)``); absent for a family none of whose values met the constraint."""

    def to_json(self) -> Json:
        out: Json = {"value": self.value, "met_fraction": self.met_fraction,
                     "training_load_reduction_pct": self.training_load_reduction_pct, "evaluated": self.evaluated,
                     "family": self.family}
        if self.parameter is not None:
            out["parameter"] = self.parameter
        return out

    @classmethod
    def from_json(cls, d: object, where: str = "") -> TunedParameter:
        d = _obj(d, where)
        _only(d, ("value", "met_fraction", "training_load_reduction_pct", "evaluated", "family", "parameter"), where)
        return cls(family=_req(d, "family", where, str), value=_req(d, "value", where, *_NUM_OR_NONE),
                   met_fraction=_req(d, "met_fraction", where, *_NUM),
                   training_load_reduction_pct=_req(d, "training_load_reduction_pct", where, *_NUM_OR_NONE),
                   evaluated=_req(d, "evaluated", where, int), parameter=_opt(d, "parameter", where, str))


EPISODE_SEED_STRIDE = 1_000_000
"""Channel seed s of the k-th episode of an evaluation, selection or tuning set is run as s + k x this stride,
so that every (episode, seed) pair has its own channel realisation (the record keeps the seed it ran)."""
MEET_SHARE = 0.95
"""A training seed's policy *meets* its constraint when at least this share of its test runs stay within it."""


def _optional_numbers(d: object, where: str) -> dict[str, float | None]:
    """Name -> a number or None (JSON null)."""
    d = _obj(d, where)
    return {str(k): _check(v, f"{where}/{k}", *_NUM_OR_NONE) for k, v in d.items()}


def _metric_map(d: object, where: str) -> dict[str, float]:
    d = _obj(d, where)
    return {str(k): _check(v, f"{where}/{k}", *_NUM_OR_NONE) for k, v in d.items()}


@dataclass(frozen=True)
class SeedSummary:
    """One training seed's policy on the test runs."""

    train_seed: int
    stage: str
    """Directory name of its training stage under ``stages/``."""
    mean: dict[str, float]
    ci95: dict[str, float]
    """Half-widths over its runs, clustered by episode (:func:`gsc_replay.sim.metrics.clustered_mean_ci95`)."""
    constraint_met_fraction: float
    meets: bool
    """``constraint_met_fraction >= MEET_SHARE``."""

    def to_json(self) -> Json:
        return {"train_seed": self.train_seed, "stage": self.stage, "mean": self.mean, "ci95": self.ci95,
                "constraint_met_fraction": self.constraint_met_fraction, "meets": self.meets}

    @classmethod
    def from_json(cls, d: object, where: str = "") -> SeedSummary:
        d = _obj(d, where)
        _only(d, ("train_seed", "stage", "mean", "ci95", "constraint_met_fraction", "meets"), where)
        return cls(train_seed=_req(d, "train_seed", where, int), stage=_req(d, "stage", where, str),
                   mean=_metric_map(_req(d, "mean", where, dict), f"{where}/mean"),
                   ci95=_metric_map(_req(d, "ci95", where, dict), f"{where}/ci95"),
                   constraint_met_fraction=_req(d, "constraint_met_fraction", where, *_NUM),
                   meets=_req(d, "meets", where, bool))


@dataclass(frozen=True)
class Paired:
    """A policy against a reference policy on the same runs (same episode, channel seed): the mean of the paired
    differences (policy - reference) per metric, with its 95 % interval."""

    against: str
    """The reference variant (the best non-learning baseline under the same constraint)."""
    runs: int
    mean: dict[str, float]
    ci95: dict[str, float]
    interval: str
    """How ``ci95`` was obtained."""
    two_way: dict[str, dict[str, Any]] | None = None
    """Metric -> the two-way bootstrap of the paired difference over training seeds x episodes
    (:meth:`gsc_replay.study.stats.Interval.to_json`: mean, lo, hi, p, seeds, episodes, exact); None in a
    store made before it."""

    def to_json(self) -> Json:
        out: Json = {"against": self.against, "runs": self.runs, "mean": self.mean, "ci95": self.ci95,
                     "interval": self.interval}
        if self.two_way is not None:
            out["two_way"] = self.two_way
        return out

    @classmethod
    def from_json(cls, d: object, where: str = "") -> Paired:
        d = _obj(d, where)
        _only(d, ("against", "runs", "mean", "ci95", "interval", "two_way"), where)
        return cls(against=_req(d, "against", where, str), runs=_req(d, "runs", where, int),
                   mean=_metric_map(_req(d, "mean", where, dict), f"{where}/mean"),
                   ci95=_metric_map(_req(d, "ci95", where, dict), f"{where}/ci95"),
                   interval=_req(d, "interval", where, str),
                   two_way=_two_way_from_json(d.get("two_way"), f"{where}/two_way"))


_INTERVAL_KEYS = {"mean": _NUM, "lo": _NUM, "hi": _NUM, "p": _NUM, "seeds": (int,), "episodes": (int,),
                  "exact": (bool,)}


def _two_way_from_json(d: object, where: str) -> dict[str, dict[str, Any]] | None:
    """Metric -> a two-way interval's record, checked key by key (None stays None)."""
    if d is None:
        return None
    out = {}
    for m, raw in _obj(d, where).items():
        rec = _obj(raw, f"{where}/{m}")
        _only(rec, _INTERVAL_KEYS, f"{where}/{m}")
        out[str(m)] = {k: _req(rec, k, f"{where}/{m}", *t) for k, t in _INTERVAL_KEYS.items()}
    return out


FALLBACK_SENDERS = ("fs", "wireless")
"""The senders an infeasible cell falls back to: FS alone where it meets the constraint on the validation runs,
else Wireless (every message, 0 % load reduction)."""


@dataclass(frozen=True)
class Fallback:
    """An infeasible sender (no setting met its constraint on the validation runs) and what stands in for it.

    Infeasibility is a result: the headline shows "infeasible" and the test figures of ``sender`` (a variant of
    the same task, ``fs`` or ``wireless``), labelled as the fallback, instead of the infeasible sender's own."""

    reason: str
    """Why it is infeasible (which validation runs no candidate met)."""
    sender: str
    """The fallback variant: ``fs`` (FS alone) or ``wireless`` (every message)."""
    basis: str
    """Why that sender: FS alone's share of validation runs within the constraint."""
    fs_validation_met_fraction: float | None = None
    """Share of FS alone's validation runs within the constraint (None: not measured)."""

    def __post_init__(self) -> None:
        if self.sender not in FALLBACK_SENDERS:
            raise RecordError("sender", f"fallback sender {self.sender!r} is not one of {', '.join(FALLBACK_SENDERS)}")

    def to_json(self) -> Json:
        return {"reason": self.reason, "sender": self.sender, "basis": self.basis,
                "fs_validation_met_fraction": self.fs_validation_met_fraction}

    @classmethod
    def from_json(cls, d: object, where: str = "") -> Fallback:
        d = _obj(d, where)
        _only(d, ("reason", "sender", "basis", "fs_validation_met_fraction"), where)
        sender = _req(d, "sender", where, str)
        if sender not in FALLBACK_SENDERS:
            raise RecordError(f"{where}/sender", f"expected one of {', '.join(FALLBACK_SENDERS)}, found {sender!r}")
        return cls(reason=_req(d, "reason", where, str), sender=sender, basis=_req(d, "basis", where, str),
                   fs_validation_met_fraction=_opt(d, "fs_validation_met_fraction", where, *_NUM_OR_NONE))


@dataclass(frozen=True)
class MatchedBaseline:
    """A baseline family at a learned policy's own validation error (the matched-error comparison).

    ``share`` is the learned cell's error on the validation runs as the larger of its two mean increases, each
    as a share of what the constraint allows (decision record 0035); ``value`` is the family's parameter where
    its validation frontier reaches that share (linear interpolation between the two grid values around it),
    and ``summary`` that parameter's figures on the test runs, intervals as every single policy's."""

    family: str
    learned: str
    """The learned variant matched (e.g. ``fs_ppdqn_sc``)."""
    share: float
    """The learned cell's validation error share (the larger of the two mean increases over their allowance)."""
    value: float | None
    """The family's parameter at ``share`` (integer families: rounded to the nearest integer); None: the
    frontier does not reach ``share`` (``note`` says why)."""
    interpolated_value: float | None = None
    """The parameter the interpolation gave, before an integer family's rounding."""
    validation_load_reduction_pct: float | None = None
    """The family's load reduction at ``share`` on the validation frontier (interpolated)."""
    summary: VariantSummary | None = None
    """``value`` evaluated on the test runs (no per-run records)."""
    note: str | None = None
    """Why there is no matched value (the frontier's range of shares), or a remark on the match."""
    paired: Paired | None = None
    """The learned policy against this matched baseline on the same test runs (learned - baseline)."""

    def to_json(self) -> Json:
        out: Json = {"family": self.family, "learned": self.learned, "share": self.share, "value": self.value}
        if self.paired is not None:
            out["paired"] = self.paired.to_json()
        if self.interpolated_value is not None:
            out["interpolated_value"] = self.interpolated_value
        if self.validation_load_reduction_pct is not None:
            out["validation_load_reduction_pct"] = self.validation_load_reduction_pct
        if self.summary is not None:
            out["summary"] = self.summary.to_json()
        if self.note is not None:
            out["note"] = self.note
        return out

    @classmethod
    def from_json(cls, d: object, where: str = "") -> MatchedBaseline:
        d = _obj(d, where)
        _only(d, ("family", "learned", "share", "value", "interpolated_value", "validation_load_reduction_pct",
                  "summary", "note", "paired"), where)
        return cls(family=_req(d, "family", where, str), learned=_req(d, "learned", where, str),
                   share=_req(d, "share", where, *_NUM), value=_req(d, "value", where, *_NUM_OR_NONE),
                   interpolated_value=_opt(d, "interpolated_value", where, *_NUM),
                   validation_load_reduction_pct=_opt(d, "validation_load_reduction_pct", where, *_NUM),
                   summary=VariantSummary.from_json(d["summary"], f"{where}/summary") if "summary" in d else None,
                   note=_opt(d, "note", where, str),
                   paired=Paired.from_json(d["paired"], f"{where}/paired") if "paired" in d else None)


@dataclass(frozen=True)
class VariantSummary:
    """One variant's runs summarised: per metric the mean and the 95 % interval half-width over its runs.

    Every field but ``mean``/``ci95`` is optional (None: absent from the JSON), because the store holds slimmer
    summaries in its studies (no per-seed records) and a tuned baseline none of whose values met its constraint
    holds only ``constraint``, ``tuned`` and ``not_met``.
    """

    mean: dict[str, float] = field(default_factory=dict)
    """Metric (of :data:`METRICS`) -> mean over the runs."""
    ci95: dict[str, float] = field(default_factory=dict)
    """Metric -> half-width of the 95 % interval of the mean (Student t)."""
    constraint: Constraint | None = None
    """The constraint a policy was trained or tuned under (None for Wired, Wireless, FS)."""
    constraint_met_fraction: float | None = None
    """Share of the runs within ``constraint``."""
    constraint_met_on_mean: bool | None = None
    """Whether the means are within ``constraint``."""
    runs: int | None = None
    """Number of (episode, seed) runs summarised."""
    per_seed: tuple[RunRecord, ...] | None = None
    tuned: TunedParameter | None = None
    not_met: str | None = None
    """Why a baseline has no tuned value (it then has no runs)."""
    per_episode: dict[str, dict[str, float]] | None = None
    """Test study: episode -> mean load reduction, increases and constraint-met share on that episode."""
    interval: str | None = None
    """How ``ci95`` was obtained (e.g. across training seeds, or over channel seeds clustered by episode)."""
    train_seeds: tuple[SeedSummary, ...] | None = None
    """A learned policy trained under several seeds: each seed's own summary (``mean`` is their mean)."""
    seeds_meeting: float | None = None
    """Share of the training seeds whose policy meets its constraint on >= :data:`MEET_SHARE` of the runs."""
    paired: Paired | None = None
    """This policy against the best non-learning baseline on the same runs."""
    infeasible: Fallback | None = None
    """Set when no setting of this sender met its constraint on the validation runs (no candidate network of
    any training seed, or no baseline parameter): the sender that stands in for it (None: feasible)."""
    two_way: dict[str, dict[str, Any]] | None = None
    """A learned policy of several training seeds: metric -> the two-way bootstrap over training seeds x
    episodes (its ``ci95`` is that interval's half-width); None otherwise."""

    def value(self, metric: str) -> float | None:
        """Mean of ``metric`` (None where not measured)."""
        return self.mean.get(metric)

    def to_json(self) -> Json:
        out: Json = {}
        for m in METRICS:
            if m in self.mean:
                out[m] = self.mean[m]
            if m in self.ci95:
                out[f"{m}_ci95"] = self.ci95[m]
        if self.constraint is not None:
            out["constraint"] = constraint_to_json(self.constraint)
        if self.constraint_met_fraction is not None:
            out["constraint_met_fraction"] = self.constraint_met_fraction
        if self.constraint_met_on_mean is not None:
            out["constraint_met_on_mean"] = self.constraint_met_on_mean
        if self.runs is not None:
            out["runs"] = self.runs
        if self.per_seed is not None:
            out["per_seed"] = [r.to_json() for r in self.per_seed]
        if self.tuned is not None:
            out["tuned"] = self.tuned.to_json()
        if self.not_met is not None:
            out["not_met"] = self.not_met
        if self.per_episode is not None:
            out["per_episode"] = self.per_episode
        if self.interval is not None:
            out["interval"] = self.interval
        if self.train_seeds is not None:
            out["train_seeds"] = [x.to_json() for x in self.train_seeds]
        if self.seeds_meeting is not None:
            out["seeds_meeting"] = self.seeds_meeting
        if self.paired is not None:
            out["paired"] = self.paired.to_json()
        if self.infeasible is not None:
            out["infeasible"] = self.infeasible.to_json()
        if self.two_way is not None:
            out["two_way"] = self.two_way
        return out

    @classmethod
    def from_json(cls, d: object, where: str = "", skip: Iterable[str] = ()) -> VariantSummary:
        """Read a summary; ``skip``: keys of an enclosing record (e.g. a Pareto point's ``value``) to ignore."""
        d = _obj(d, where)
        known = {*METRICS, *(f"{m}_ci95" for m in METRICS), "constraint", "constraint_met_fraction",
                 "constraint_met_on_mean", "runs", "per_seed", "tuned", "not_met", "per_episode", "interval",
                 "train_seeds", "seeds_meeting", "paired", "infeasible", "two_way", *skip}
        _only(d, known, where)
        mean = {m: _check(d[m], f"{where}/{m}", *_NUM_OR_NONE) for m in METRICS if m in d}
        ci95 = {m: _check(d[f"{m}_ci95"], f"{where}/{m}_ci95", *_NUM_OR_NONE) for m in METRICS if f"{m}_ci95" in d}
        per_seed = _opt(d, "per_seed", where, list)
        per_episode = _opt(d, "per_episode", where, dict)
        return cls(
            mean=mean, ci95=ci95,
            constraint=constraint_from_json(d["constraint"], f"{where}/constraint") if "constraint" in d else None,
            constraint_met_fraction=_opt(d, "constraint_met_fraction", where, *_NUM),
            constraint_met_on_mean=_opt(d, "constraint_met_on_mean", where, bool),
            runs=_opt(d, "runs", where, int),
            per_seed=None if per_seed is None else tuple(
                RunRecord.from_json(r, f"{where}/per_seed[{i}]") for i, r in enumerate(per_seed)),
            tuned=TunedParameter.from_json(d["tuned"], f"{where}/tuned") if "tuned" in d else None,
            not_met=_opt(d, "not_met", where, str),
            per_episode=None if per_episode is None else {
                str(k): dict(_obj(v, f"{where}/per_episode/{k}")) for k, v in per_episode.items()},
            interval=_opt(d, "interval", where, str),
            train_seeds=None if "train_seeds" not in d else tuple(
                SeedSummary.from_json(x, f"{where}/train_seeds[{i}]")
                for i, x in enumerate(_req(d, "train_seeds", where, list))),
            seeds_meeting=_opt(d, "seeds_meeting", where, *_NUM),
            paired=Paired.from_json(d["paired"], f"{where}/paired") if "paired" in d else None,
            infeasible=Fallback.from_json(d["infeasible"], f"{where}/infeasible") if "infeasible" in d else None,
            two_way=_two_way_from_json(d.get("two_way"), f"{where}/two_way"),
        )


def _variants_to_json(v: Mapping[str, VariantSummary]) -> Json:
    return {k: s.to_json() for k, s in v.items()}


def _variants_from_json(d: object, where: str) -> dict[str, VariantSummary]:
    return {k: VariantSummary.from_json(s, f"{where}/{k}") for k, s in _obj(d, where).items()}


@dataclass(frozen=True)
class TrainingRecord:
    """How one FS&PPDQN policy of a task was trained (the sweep's training stage)."""

    constraint: str
    """Name of the constraint it was trained under."""
    stage: str
    """Directory name of its stage under ``stages/``."""
    curves: list[dict[str, Any]]
    """Per training episode: multipliers, load, increases, return, ... (as ``curves.json``)."""
    wall_s: float
    final_lambdas: list[float]
    train_episodes: list[str]
    selection: dict[str, Any] | None
    """Which episode's network was kept, and why (see :func:`gsc_replay.policies.ppdqn.train`)."""
    train_seed: int = 0
    variant: str | None = None
    """The variant the policy belongs to (None: the record's key in ``TaskResult.training``)."""
    validation_episodes: list[str] | None = None
    """The episodes its snapshot was selected on."""

    def to_json(self) -> Json:
        out: Json = {"constraint": self.constraint, "stage": self.stage, "curves": self.curves,
                     "wall_s": self.wall_s, "final_lambdas": self.final_lambdas,
                     "train_episodes": self.train_episodes, "selection": self.selection}
        if self.train_seed:
            out["train_seed"] = self.train_seed
        if self.variant is not None:
            out["variant"] = self.variant
        if self.validation_episodes is not None:
            out["validation_episodes"] = self.validation_episodes
        return out

    @classmethod
    def from_json(cls, d: object, where: str = "") -> TrainingRecord:
        d = _obj(d, where)
        _only(d, ("constraint", "stage", "curves", "wall_s", "final_lambdas", "train_episodes", "selection",
                  "train_seed", "variant", "validation_episodes"), where)
        return cls(constraint=_req(d, "constraint", where, str), stage=_req(d, "stage", where, str),
                   curves=_req(d, "curves", where, list), wall_s=_req(d, "wall_s", where, *_NUM),
                   final_lambdas=_req(d, "final_lambdas", where, list),
                   train_episodes=_req(d, "train_episodes", where, list),
                   selection=_opt(d, "selection", where, dict, type(None)),
                   train_seed=_opt(d, "train_seed", where, int) or 0, variant=_opt(d, "variant", where, str),
                   validation_episodes=_opt(d, "validation_episodes", where, list))


@dataclass(frozen=True)
class TraceRef:
    """Where the per-slot traces the report plots are: one held-out episode under one channel seed."""

    file: str
    """Path of the ``.npz`` relative to the run directory."""
    episode: str
    seed: int

    def to_json(self) -> Json:
        return {"file": self.file, "episode": self.episode, "seed": self.seed}

    @classmethod
    def from_json(cls, d: object, where: str = "") -> TraceRef:
        d = _obj(d, where)
        _only(d, ("file", "episode", "seed"), where)
        return cls(_req(d, "file", where, str), _req(d, "episode", where, str), _req(d, "seed", where, int))


@dataclass(frozen=True)
class ParetoPoint:
    """One value of a baseline family's parameter grid, evaluated."""

    value: float
    summary: VariantSummary

    def to_json(self) -> Json:
        return {"value": self.value, **self.summary.to_json()}

    @classmethod
    def from_json(cls, d: object, where: str = "") -> ParetoPoint:
        d = _obj(d, where)
        return cls(_req(d, "value", where, *_NUM), VariantSummary.from_json(d, where, skip=("value",)))


@dataclass(frozen=True)
class LearnedPoint:
    """FS&PPDQN trained under one constraint of the Pareto study (``scale`` x the strict one), evaluated."""

    variant: str
    scale: float
    summary: VariantSummary

    def to_json(self) -> Json:
        return {"variant": self.variant, "scale": self.scale, **self.summary.to_json()}

    @classmethod
    def from_json(cls, d: object, where: str = "") -> LearnedPoint:
        d = _obj(d, where)
        return cls(_req(d, "variant", where, str), _req(d, "scale", where, *_NUM),
                   VariantSummary.from_json(d, where, skip=("variant", "scale")))


@dataclass(frozen=True)
class ParetoStudy:
    """Load against error along every baseline family's grid and for FS&PPDQN under several constraints."""

    families: dict[str, list[ParetoPoint]]
    ppdqn: list[LearnedPoint]
    seeds: int
    episodes: list[str]
    wall_s: float | None = None

    def to_json(self) -> Json:
        out: Json = {"families": {f: [p.to_json() for p in pts] for f, pts in self.families.items()},
                     "ppdqn": [p.to_json() for p in self.ppdqn], "seeds": self.seeds, "episodes": self.episodes}
        if self.wall_s is not None:
            out["wall_s"] = self.wall_s
        return out

    @classmethod
    def from_json(cls, d: object, where: str = "") -> ParetoStudy:
        d = _obj(d, where)
        _only(d, ("families", "ppdqn", "seeds", "episodes", "wall_s"), where)
        fams = _req(d, "families", where, dict)
        return cls(
            families={f: [ParetoPoint.from_json(p, f"{where}/families/{f}[{i}]")
                          for i, p in enumerate(_check(pts, f"{where}/families/{f}", list))]
                      for f, pts in fams.items()},
            ppdqn=[LearnedPoint.from_json(p, f"{where}/ppdqn[{i}]")
                   for i, p in enumerate(_req(d, "ppdqn", where, list))],
            seeds=_req(d, "seeds", where, int), episodes=_req(d, "episodes", where, list),
            wall_s=_opt(d, "wall_s", where, *_NUM))


@dataclass(frozen=True)
class TestStudy:
    """Every policy on a test dataset's episodes (no per-seed records; per-episode means instead)."""

    __test__ = False  # not a pytest class

    variants: dict[str, VariantSummary]
    episodes: list[str]
    dataset: str
    seeds: int
    wall_s: float | None = None

    def to_json(self) -> Json:
        out: Json = {"variants": _variants_to_json(self.variants), "episodes": self.episodes,
                     "dataset": self.dataset, "seeds": self.seeds}
        if self.wall_s is not None:
            out["wall_s"] = self.wall_s
        return out

    @classmethod
    def from_json(cls, d: object, where: str = "") -> TestStudy:
        d = _obj(d, where)
        _only(d, ("variants", "episodes", "dataset", "seeds", "wall_s"), where)
        return cls(_variants_from_json(_req(d, "variants", where, dict), f"{where}/variants"),
                   _req(d, "episodes", where, list), _req(d, "dataset", where, str), _req(d, "seeds", where, int),
                   _opt(d, "wall_s", where, *_NUM))


@dataclass(frozen=True)
class Condition:
    """Every policy replayed under one other condition (distance, channel model, ACK loss, twin mismatch)."""

    condition: str
    kind: str
    replay: dict[str, Any]
    """The resolved replay configuration of the condition (``ReplayConfig.as_dict()``)."""
    variants: dict[str, VariantSummary]

    def to_json(self) -> Json:
        return {"condition": self.condition, "kind": self.kind, "replay": self.replay,
                "variants": _variants_to_json(self.variants)}

    @classmethod
    def from_json(cls, d: object, where: str = "") -> Condition:
        d = _obj(d, where)
        _only(d, ("condition", "kind", "replay", "variants"), where)
        return cls(_req(d, "condition", where, str), _req(d, "kind", where, str), _req(d, "replay", where, dict),
                   _variants_from_json(_req(d, "variants", where, dict), f"{where}/variants"))


@dataclass(frozen=True)
class ConditionStudy:
    """The condition study of one task: one held-out episode under every condition."""

    conditions: list[Condition]
    episode: str
    seeds: int
    wall_s: float | None = None

    def to_json(self) -> Json:
        out: Json = {"conditions": [c.to_json() for c in self.conditions], "episode": self.episode,
                     "seeds": self.seeds}
        if self.wall_s is not None:
            out["wall_s"] = self.wall_s
        return out

    @classmethod
    def from_json(cls, d: object, where: str = "") -> ConditionStudy:
        d = _obj(d, where)
        _only(d, ("conditions", "episode", "seeds", "wall_s"), where)
        return cls([Condition.from_json(c, f"{where}/conditions[{i}]")
                    for i, c in enumerate(_req(d, "conditions", where, list))],
                   _req(d, "episode", where, str), _req(d, "seeds", where, int), _opt(d, "wall_s", where, *_NUM))


@dataclass(frozen=True)
class TaskResult:
    """Everything the sweep found for one task."""

    variants: dict[str, VariantSummary]
    """Variant -> its held-out evaluation (Wired, Wireless, FS, then the policies)."""
    training: dict[str, TrainingRecord]
    trace: TraceRef
    logs: list[str]
    train_episodes: list[str]
    eval_episodes: list[str]
    disjoint_episodes: bool
    pareto: ParetoStudy | None = None
    test: TestStudy | None = None
    study: ConditionStudy | None = None
    validation_episodes: list[str] | None = None
    """Episodes of the validation split (snapshot selection, baseline tuning); None in stores made before."""
    allowances: dict[str, dict[str, float | None]] | None = None
    """Constraint name -> the allowed angle and velocity increases as multiples of the Wireless twin's mean
    error on the evaluation runs (``angle_x_wireless``, ``velocity_x_wireless``) and of the Wired-to-Wireless
    gap, Wireless's mean error minus Wired's on the same runs (``angle_x_gap``, ``velocity_x_gap``; None where
    the gap is zero or negative: no gap), with the gaps themselves (``angle_gap``, ``velocity_gap``)."""
    validation: dict[str, VariantSummary] | None = None
    """Wired, Wireless, FS and every learned variant on the validation runs (the validation episodes under the
    tuning channel seeds: the runs the baselines' frontier was measured on), without per-run records; None in
    stores made before."""
    matched: dict[str, list[MatchedBaseline]] | None = None
    """Learned variant -> every baseline family at its validation error (:class:`MatchedBaseline`)."""
    matched_note: str | None = None
    """Why there is no matched-error comparison (e.g. the tuning recorded no frontier)."""
    error_reference: str | None = None
    """What the evaluation runs' errors were measured against (:mod:`gsc_replay.sim.reference`): ``truth``,
    ``smoothed`` or ``readings`` (several, comma-separated, if the logs differ); None in stores made before the
    setting, whose errors are against the readings."""

    def to_json(self) -> Json:
        out: Json = {}
        if self.error_reference is not None:
            out["error_reference"] = self.error_reference
        for k in ("pareto", "test", "study"):
            part = getattr(self, k)
            if part is not None:
                out[k] = part.to_json()
        if self.validation_episodes is not None:
            out["validation_episodes"] = self.validation_episodes
        if self.allowances is not None:
            out["allowances"] = self.allowances
        if self.validation is not None:
            out["validation"] = _variants_to_json(self.validation)
        if self.matched is not None:
            out["matched"] = {v: [m.to_json() for m in ms] for v, ms in self.matched.items()}
        if self.matched_note is not None:
            out["matched_note"] = self.matched_note
        return {**out, "trace": self.trace.to_json(), "logs": self.logs, "variants": _variants_to_json(self.variants),
                "train_episodes": self.train_episodes, "eval_episodes": self.eval_episodes,
                "disjoint_episodes": self.disjoint_episodes,
                "training": {v: t.to_json() for v, t in self.training.items()}}

    @classmethod
    def from_json(cls, d: object, where: str = "") -> TaskResult:
        d = _obj(d, where)
        _only(d, ("variants", "training", "trace", "logs", "train_episodes", "eval_episodes", "disjoint_episodes",
                  "pareto", "test", "study", "validation_episodes", "allowances", "error_reference", "validation",
                  "matched", "matched_note"), where)
        tr = _req(d, "training", where, dict)
        return cls(
            variants=_variants_from_json(_req(d, "variants", where, dict), f"{where}/variants"),
            training={v: TrainingRecord.from_json(t, f"{where}/training/{v}") for v, t in tr.items()},
            trace=TraceRef.from_json(_req(d, "trace", where, dict), f"{where}/trace"),
            logs=_req(d, "logs", where, list), train_episodes=_req(d, "train_episodes", where, list),
            eval_episodes=_req(d, "eval_episodes", where, list),
            disjoint_episodes=_req(d, "disjoint_episodes", where, bool),
            pareto=ParetoStudy.from_json(d["pareto"], f"{where}/pareto") if "pareto" in d else None,
            test=TestStudy.from_json(d["test"], f"{where}/test") if "test" in d else None,
            study=ConditionStudy.from_json(d["study"], f"{where}/study") if "study" in d else None,
            validation_episodes=_opt(d, "validation_episodes", where, list),
            error_reference=_opt(d, "error_reference", where, str),
            allowances=None if "allowances" not in d else {
                str(k): _optional_numbers(v, f"{where}/allowances/{k}")
                for k, v in _req(d, "allowances", where, dict).items()},
            validation=_variants_from_json(d["validation"], f"{where}/validation") if "validation" in d else None,
            matched=None if "matched" not in d else {
                str(v): [MatchedBaseline.from_json(m, f"{where}/matched/{v}[{i}]")
                         for i, m in enumerate(_check(ms, f"{where}/matched/{v}", list))]
                for v, ms in _req(d, "matched", where, dict).items()},
            matched_note=_opt(d, "matched_note", where, str),
        )


@dataclass(frozen=True)
class FailedTask:
    """A task that did not run (the others went on); ``error`` says why."""

    error: str

    def to_json(self) -> Json:
        return {"error": self.error}

    @classmethod
    def from_json(cls, d: object, where: str = "") -> FailedTask:
        d = _obj(d, where)
        _only(d, ("error",), where)
        return cls(_req(d, "error", where, str))


@dataclass(frozen=True)
class ResultsStore:
    """A sweep's ``results.json``: what it ran, with which code, and per task what it found."""

    config: dict[str, Any]
    """The resolved sweep configuration (``SweepConfig.as_dict()``)."""
    provenance: dict[str, Any]
    """Package versions, git revision and time (:func:`gsc_replay.provenance.provenance`)."""
    wall_s: dict[str, float]
    """Stage -> wall time (s), and ``total (this invocation)``."""
    tasks: dict[str, TaskResult | FailedTask]
    failed: dict[str, str] = field(default_factory=dict)
    """Task -> error, for every task that did not run."""
    format_version: int = RESULTS_VERSION
    protocol: dict[str, Any] | None = None
    """The evaluation protocol the sweep ran: which episodes train, validate and test, which channel seeds each
    stage uses, what every interval is (None in stores made before it was recorded)."""
    comparisons: list[dict[str, Any]] | None = None
    """Every learned-vs-baseline comparison of the tables with its two-way interval, Holm-adjusted p-value and
    verdict (:func:`gsc_replay.study.comparisons.store_comparisons`; None in stores made before them)."""
    aggregates: dict[str, Any] | None = None
    """Per constraint, every sender's IQM across tasks and runs with its interval and performance profile
    (:func:`gsc_replay.study.comparisons.store_aggregates`)."""

    def to_json(self) -> Json:
        out: Json = {"format_version": self.format_version, "config": self.config, "provenance": self.provenance}
        if self.protocol is not None:
            out["protocol"] = self.protocol
        out = {**out, "wall_s": self.wall_s, "tasks": {k: t.to_json() for k, t in self.tasks.items()},
               "failed": self.failed}
        if self.comparisons is not None:
            out["comparisons"] = self.comparisons
        if self.aggregates is not None:
            out["aggregates"] = self.aggregates
        return out

    @classmethod
    def from_json(cls, d: object, where: str = "") -> ResultsStore:
        """Read a store of format version 1.

        Raises:
            RecordError: another version, or a field of the wrong shape (its ``field`` names it).
        """
        d = _obj(d, where)
        version = d.get("format_version")
        if version != RESULTS_VERSION:
            raise RecordError(f"{where}/format_version", f"format version {version!r} is not one this gsc-replay "
                                                         f"reads (format version {RESULTS_VERSION})")
        _only(d, ("format_version", "config", "provenance", "wall_s", "tasks", "failed", "protocol", "comparisons",
                  "aggregates"), where)
        tasks: dict[str, TaskResult | FailedTask] = {}
        for k, t in _req(d, "tasks", where, dict).items():
            w = f"{where}/tasks/{k}"
            tasks[k] = FailedTask.from_json(t, w) if isinstance(t, Mapping) and "error" in t else \
                TaskResult.from_json(t, w)
        # stores written before ``failed`` was recorded have none
        return cls(config=_opt(d, "config", where, dict) or {}, provenance=_opt(d, "provenance", where, dict) or {},
                   wall_s=_opt(d, "wall_s", where, dict) or {}, tasks=tasks,
                   failed=_opt(d, "failed", where, dict) or {}, format_version=version,
                   protocol=_opt(d, "protocol", where, dict), comparisons=_opt(d, "comparisons", where, list),
                   aggregates=_opt(d, "aggregates", where, dict))

    @classmethod
    def load(cls, path: str | Path) -> ResultsStore:
        """Read ``path`` (a ``results.json``).

        Raises:
            GscError: a missing, special or unreadable file, not JSON (or too large or too deeply nested: the
            guarded loader's limits), another format version or a wrong shape, in one line naming the file (and
            the field).
        """
        path = Path(path)
        d = load_json(path, "results store")
        try:
            return cls.from_json(d)
        except RecordError as exc:
            raise GscError(f"{path} is not a gsc-replay results store of format version {RESULTS_VERSION}: "
                           f"{exc}") from None

    def dumps(self) -> str:
        """The JSON text of the store as the sweep writes it: standard JSON (NumPy scalars as numbers, a NaN or
        infinite value, such as an unbounded setting, as null)."""
        return json_text(self.to_json(), indent=2) + "\n"
