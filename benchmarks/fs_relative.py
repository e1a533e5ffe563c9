"""FS alone against the relative presets, from a results store's per-run records (README, Results).

    python -m benchmarks.fs_relative reports/sweep-default

Prints JSON per task: FS's angle and velocity error increase as percent of the Wireless twin's error in the same
run (mean, min, max), the share of FS's runs within each preset, and FS's share of the strict velocity allowance.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from gsc_replay.results import CONSTRAINTS, ResultsStore, TaskResult, constraint_met


def main(argv: list[str]) -> None:
    store = ResultsStore.load(Path(argv[0]) / "results.json")
    out = {}
    for task, t in store.tasks.items():
        if not isinstance(t, TaskResult) or "fs" not in t.variants:
            continue
        fs = t.variants["fs"].per_seed or ()
        wl = {(r.episode, r.seed): r for r in t.variants["wireless"].per_seed or ()}
        rel = {k: [100 * (r[m] - wl[(r.episode, r.seed)][m]) / wl[(r.episode, r.seed)][m] for r in fs]
               for k, m in (("angle", "mean_angle_error"), ("velocity", "mean_velocity_error"))}
        out[task] = {
            **{f"{k}_increase_pct_of_wireless": {"mean": float(np.mean(v)), "min": min(v), "max": max(v)}
               for k, v in rel.items()},
            "runs": len(fs),
            "met_share": {c: float(np.mean([constraint_met(r, CONSTRAINTS[c]) for r in fs])) for c in CONSTRAINTS},
            "share_of_strict_velocity_allowance": t.variants["fs"].mean["velocity_error_increase_pct"]
            / CONSTRAINTS["strict"].velocity_pct,
        }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main(sys.argv[1:])
