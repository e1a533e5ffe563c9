"""A store's comparisons and aggregates, computed from its per-run records alone.

- :func:`store_comparisons`: every learned-vs-baseline difference in load reduction a table shows (against the
  best baseline, and against every baseline family at the learned policy's own error), each with its two-way
  interval (training seeds x test episodes, :func:`gsc_replay.study.stats.two_way`), its p-value adjusted by
  Holm across the rows of its table, and a verdict: ``better`` / ``worse`` where the adjusted p-value is below
  :data:`~gsc_replay.study.stats.ALPHA`, else ``level``.
- :func:`store_aggregates`: per constraint, every sender's interquartile mean of load reduction over every
  (training seed, episode) run of every task, with a stratified-bootstrap interval, and its performance profile
  (the share of runs above each load reduction), after Agarwal et al. 2021.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from gsc_replay.results import Paired, ResultsStore, RunRecord, TaskResult, VariantSummary, constraint_met
from gsc_replay.study.stats import ALPHA, holm, iqm_interval, performance_profile, verdict

METRIC = "load_reduction_pct"
"""The metric the verdicts compare (both senders of a row are tuned or trained to the same constraint)."""
TABLES = ("best baseline", "matched error")
PROFILE_TAUS = tuple(float(t) for t in range(0, 101, 5))
"""Load reductions (%) at which a performance profile is given."""


@dataclass(frozen=True)
class Comparison:
    table: str
    """``best baseline`` (the headline's paired column) or ``matched error``."""
    task: str
    constraint: str
    policy: str
    against: str
    mean: float
    """Mean paired difference in load reduction (points; policy - against)."""
    lo: float
    hi: float
    p: float
    p_holm: float
    verdict: str
    seeds: int
    episodes: int

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _row(table: str, task: str, constraint: str, policy: str, p: Paired | None) -> dict[str, Any] | None:
    iv = (p.two_way or {}).get(METRIC) if p is not None else None
    if p is None or iv is None:
        return None
    return {"table": table, "task": task, "constraint": constraint, "policy": policy, "against": p.against,
            "mean": float(iv["mean"]), "lo": float(iv["lo"]), "hi": float(iv["hi"]), "p": float(iv["p"]),
            "seeds": int(iv["seeds"]), "episodes": int(iv["episodes"])}


def store_comparisons(res: ResultsStore) -> list[Comparison]:
    """Every comparison of the store's tables with its Holm-adjusted p-value (within its table) and verdict, in
    task order. Rows without a two-way record (a store made before them) are left out."""
    rows: list[dict[str, Any]] = []
    for task, t in res.tasks.items():
        if not isinstance(t, TaskResult):
            continue
        for v, s in t.variants.items():
            if s.constraint is not None and s.paired is not None and s.train_seeds is not None:
                r = _row("best baseline", task, s.constraint.name, v, s.paired)
                if r is not None:
                    rows.append(r)
        for v, ms in (t.matched or {}).items():
            c = t.variants[v].constraint if v in t.variants else None
            for m in ms:
                r = _row("matched error", task, c.name if c is not None else "", v, m.paired)
                if r is not None:
                    rows.append(r)
    out = []
    for table in TABLES:
        these = [r for r in rows if r["table"] == table]
        adj = holm([r["p"] for r in these])
        for r, a in zip(these, adj, strict=True):
            assert a is not None
            out.append(Comparison(**r, p_holm=a, verdict=verdict(r["mean"], a, ALPHA)))
    return out


def _cells(recs: Sequence[RunRecord], metric: str) -> np.ndarray:
    """The means of ``metric`` per (training seed, episode) cell of a sender's runs."""
    acc: dict[tuple[int, str], list[float]] = {}
    for x in recs:
        if metric in x:
            acc.setdefault((int(x.train_seed or 0), str(x.episode)), []).append(float(x[metric]))
    return np.array([np.mean(v) for _, v in sorted(acc.items())])


def store_aggregates(res: ResultsStore) -> dict[str, Any]:
    """Per constraint: each sender (the store's variant name; ``fs`` for FS alone) present on every task with its
    runs -> IQM of load reduction over all (training seed, episode) runs of all tasks with its 95 %
    stratified-bootstrap interval, the share of its channel runs within the constraint (mean over tasks), and its
    performance profile at :data:`PROFILE_TAUS`. Empty without two tasks' runs."""
    tasks = [t for t in res.tasks.values() if isinstance(t, TaskResult)]
    if not tasks:
        return {}
    constraints: dict[str, Any] = {}
    for t in tasks:
        for s in t.variants.values():
            if s.constraint is not None:
                constraints.setdefault(s.constraint.name, s.constraint)
    out: dict[str, Any] = {}
    for cname, c in constraints.items():
        names = ["fs", *dict.fromkeys(v for v, s in tasks[0].variants.items()
                                      if s.constraint is not None and s.constraint.name == cname)]
        senders: dict[str, Any] = {}
        for v in names:
            got = [t.variants.get(v) for t in tasks]
            per: list[VariantSummary] = [s for s in got if s is not None and s.per_seed]
            if len(per) != len(tasks):
                continue
            by_task = [_cells(s.per_seed or (), METRIC) for s in per]
            if any(x.size == 0 for x in by_task):
                continue
            point, lo, hi = iqm_interval(by_task)
            met = float(np.mean([np.mean([constraint_met(x, c) for x in s.per_seed or ()]) for s in per]))
            senders[v] = {"iqm": point, "lo": lo, "hi": hi, "runs": int(sum(x.size for x in by_task)),
                          "met_share": met,
                          "profile": [float(x) for x in performance_profile(by_task, PROFILE_TAUS)]}
        if senders:
            out[cname] = {"taus": list(PROFILE_TAUS), "tasks": len(tasks), "senders": senders}
    return out


__all__ = ["METRIC", "PROFILE_TAUS", "Comparison", "store_aggregates", "store_comparisons"]
