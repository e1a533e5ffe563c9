"""Non-learning policies at fixed parameters on a dataset split: load reduction and the share of runs within a
constraint, as the sweep counts them (every (episode, seed) pair its own channel realisation).

    python -m benchmarks.baseline_share petc=4 petc=16 periodic=16 [--constraint relaxed] [--split test]
        [--seeds 10] [--tasks T,...] [--dataset datasets/default]

Prints one JSON line per task and policy: mean load reduction, mean angle and velocity increases, and how many
of the runs (episodes x channel seeds 0..N-1, the k-th episode adding k x 1 000 000 as the sweep's evaluation
does) meet the constraint. A grid point of the sweep's Pareto study gives only means; this gives the share.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from gsc_replay.env import ReplayConfig
from gsc_replay.logs.dataset import load_manifest
from gsc_replay.logs.trajectory import load_trajectory
from gsc_replay.policies import baselines as B
from gsc_replay.replay import replay
from gsc_replay.results import CONSTRAINTS, EPISODE_SEED_STRIDE, constraint_met


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.baseline_share", description=__doc__.split("\n\n")[0])
    ap.add_argument("policies", nargs="+", metavar="FAMILY=VALUE")
    ap.add_argument("--constraint", default="relaxed", choices=sorted(CONSTRAINTS))
    ap.add_argument("--split", default="test")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--tasks", default="pick_place,pick_toss,push_pull")
    ap.add_argument("--dataset", type=Path, default=Path(__file__).resolve().parent.parent / "datasets" / "default")
    args = ap.parse_args(argv)
    c = CONSTRAINTS[args.constraint]
    if c.relative:
        ap.error("a relative constraint needs the Wireless error of each run; use an absolute one")
    specs = []
    for spec in args.policies:
        fam, _, val = spec.partition("=")
        if fam not in B.FAMILIES or not val:
            ap.error(f"{spec!r}: expected FAMILY=VALUE with FAMILY one of {', '.join(B.FAMILIES)}")
        specs.append((fam, float(val)))
    man = load_manifest(args.dataset)
    for task in args.tasks.split(","):
        eps = [e for e in man["episodes"] if e["task"] == task and e.get("split") == args.split]
        if not eps:
            ap.error(f"no {args.split} episodes of {task} in {args.dataset}")
        names = [f"{fam}={val:g}" for fam, val in specs]
        runs: dict[str, list[dict]] = {n: [] for n in names}
        for i, e in enumerate(eps):
            # every policy in one replay of the episode (its rows are independent: the same records as one
            # replay per policy), beside one Wireless reference
            seeds = [s + i * EPISODE_SEED_STRIDE for s in range(args.seeds)]
            pols = {n: B.make_policy(fam, val) for n, (fam, val) in zip(names, specs, strict=True)}
            r = replay(load_trajectory(args.dataset / e["file"]), ("wireless", *names), seeds,
                       ReplayConfig(threads=1), policies=pols)
            for n in names:
                runs[n] += r["variants"][n]["per_seed"]
        for n in names:
            rs = runs[n]
            print(json.dumps({
                "task": task, "policy": n, "split": args.split, "constraint": c.name,
                "runs": len(rs), "within": int(sum(bool(constraint_met(x, c)) for x in rs)),
                "load_reduction_pct": float(np.mean([x["load_reduction_pct"] for x in rs])),
                "angle_increase_pct": float(np.mean([x["angle_error_increase_pct"] for x in rs])),
                "velocity_increase_pct": float(np.mean([x["velocity_error_increase_pct"] for x in rs])),
                "velocity_increase_max_pct": float(np.max([x["velocity_error_increase_pct"] for x in rs]))}),
                flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
