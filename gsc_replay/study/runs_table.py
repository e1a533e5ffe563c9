"""A store's runs as one tidy table: one row per (task, variant, training seed, episode, channel seed).

Every sweep and ``evaluate`` writes it beside ``results.json`` as ``runs.parquet`` and ``runs.csv`` (the same
rows): the runs behind every mean, interval and verdict of the store, for pandas::

    import pandas as pd
    runs = pd.read_parquet("runs/sweep-default/runs.parquet")
    runs[runs.family == "ppdqn"].groupby(["task", "constraint", "train_seed"]).load_reduction_pct.mean()

Columns (:data:`COLUMNS`): ``task``; ``constraint`` (the preset a policy was trained or tuned under; empty for
Wired, Wireless and FS, which have none); ``variant`` (the store's name, e.g. ``fs_ppdqn_rc``); ``family``
(``ppdqn``, a baseline family such as ``petc``, or ``wired`` / ``wireless`` / ``fs``); ``train_seed`` (a learned
policy's training seed; empty otherwise); ``episode`` (file name); ``channel_seed``; each metric the run measured,
named with its unit (``*_pct``: percent or percentage points; ``*_bytes``; ``mean_*_error``: normalised errors;
``packets_*``: counts); ``met`` (whether the run stayed within its constraint; empty without one).
"""

from __future__ import annotations

import io
from typing import Any

import pandas as pd

from gsc_replay.results import ResultsStore, TaskResult, VariantSummary, constraint_met

KEYS = ("task", "constraint", "variant", "family", "train_seed", "episode", "channel_seed")
COLUMNS = (*KEYS, "met")
"""The key columns and ``met``; the metric columns sit between them."""


def family(v: str, s: VariantSummary) -> str:
    """``ppdqn``, a baseline family, or the variant itself (Wired, Wireless, FS)."""
    if s.tuned is not None:
        return s.tuned.family
    if s.train_seeds is not None or v.startswith("fs_ppdqn"):
        return "ppdqn"
    return v


def runs_frame(res: ResultsStore) -> pd.DataFrame:
    """Every per-run record of the store's variants as a DataFrame (see the module's column list)."""
    rows: list[dict[str, Any]] = []
    metrics: dict[str, None] = {}
    for task, t in res.tasks.items():
        if not isinstance(t, TaskResult):
            continue
        for v, s in t.variants.items():
            fam = family(v, s)
            for x in s.per_seed or ():
                metrics.update(dict.fromkeys(x.metrics))
                rows.append({"task": task, "constraint": s.constraint.name if s.constraint else None, "variant": v,
                             "family": fam, "train_seed": x.train_seed, "episode": x.episode,
                             "channel_seed": x.seed, **x.metrics,
                             "met": None if s.constraint is None else bool(constraint_met(x, s.constraint))})
    cols = [*KEYS, *metrics, "met"]
    df = pd.DataFrame(rows, columns=cols)
    df["train_seed"] = df["train_seed"].astype("Int64")
    df["channel_seed"] = df["channel_seed"].astype("int64")
    df["met"] = df["met"].astype("boolean")
    for c in ("task", "constraint", "variant", "family", "episode"):
        df[c] = df[c].astype("string")
    return df


def parquet_bytes(df: pd.DataFrame) -> bytes:
    buf = io.BytesIO()
    df.to_parquet(buf, index=False)
    return buf.getvalue()


__all__ = ["COLUMNS", "KEYS", "family", "parquet_bytes", "runs_frame"]
