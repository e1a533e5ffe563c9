"""FS&PPDQN under other settings, scored on the validation split: how settings are to be compared.

    python -m benchmarks.ppdqn_validation '{"cost_clip": 100}' --tasks pick_place --constraints strict \
        --train-seeds 0,2 --seeds 5

The JSON object overrides fields of :class:`gsc_replay.policies.ppdqn.PPDQNConfig` (read as ``--config`` reads
a config file's ``ppdqn`` table). Each (task, constraint, training seed) is trained as the sweep trains it
(training split, training channel seeds, snapshot selection on the validation split under its seeds from
500 000) in a pool of ``--jobs`` processes, then every kept policy is replayed greedily on the validation
episodes under channel seeds of their own (:data:`VALIDATION_SEED_BASE` up, the k-th episode adding k x
1 000 000): disjoint from training, selection, tuning and evaluation seeds, and no test episode is read.
Prints JSON: per cell the load reduction, share of runs meeting the constraint and the increases, per seed
and their mean and spread (max - min), FS alone's figures on the same runs, beside the overrides, revision and
wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

DATASET = Path(__file__).resolve().parent.parent / "datasets" / "default"
VALIDATION_SEED_BASE = 700_000
"""Channel seeds of these validation replays (selection uses 500 000 up, tuning 600 000 up, evaluation 0 up)."""


def _cell(args: tuple[str, str, int, dict, int]) -> dict:
    """Train one policy as the sweep does and replay it on the validation split; its figures."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    from gsc_replay.configio import from_dict
    from gsc_replay.env import ReplayConfig
    from gsc_replay.logs.trajectory import load_trajectory
    from gsc_replay.policies.ppdqn import PPDQNConfig, train
    from gsc_replay.results import CONSTRAINTS, constraint_met
    from gsc_replay.study.training import TRAIN_SEED_BASE, TRAIN_SEED_STRIDE, dataset_splits, evaluate_policies

    torch.set_num_threads(1)
    task, cname, j, over, seeds = args
    cfg = from_dict(PPDQNConfig, {**over, "seed": j}, where="ppdqn")
    c = CONSTRAINTS[cname]
    splits = dataset_splits(DATASET, task)
    replay_cfg = ReplayConfig(threads=1)
    t0 = time.process_time()
    first = TRAIN_SEED_BASE + j * TRAIN_SEED_STRIDE
    res = train([load_trajectory(f) for f in splits.train], c, cfg, replay_cfg, channel_seeds=range(first, 10**9),
                select_trajs=[load_trajectory(f) for f in splits.validation])
    train_cpu = time.process_time() - t0
    both = evaluate_policies(splits.validation, {"p": (res.net, c)},
                             range(VALIDATION_SEED_BASE, VALIDATION_SEED_BASE + seeds), replay_cfg)
    out, fs = both["p"], both["fs"]
    last = res.curves[-1]
    return {"task": task, "constraint": cname, "train_seed": j, "train_cpu_s": train_cpu,
            "load_reduction_pct": out.mean["load_reduction_pct"],
            "met_fraction": out.constraint_met_fraction,
            "angle_increase_pct": out.mean["angle_error_increase_pct"],
            "velocity_increase_pct": out.mean["velocity_error_increase_pct"],
            "kept_episode": (res.selection or {}).get("kept_episode"),
            "any_feasible": (res.selection or {}).get("any_feasible"),
            "lambda_end": [last["lambda1_next"], last["lambda2_next"]],
            "training_velocity_increase_pct": [round(r["velocity_increase_pct"], 5) for r in res.curves],
            "runs": out.runs,
            # FS alone on the same runs: what a policy that only removes FS's messages starts from
            "fs_alone": {"load_reduction_pct": fs.mean["load_reduction_pct"],
                         "met_fraction": sum(constraint_met(r.metrics, c) for r in fs.per_seed or ()) / (fs.runs or 1),
                         "velocity_increase_pct": fs.mean["velocity_error_increase_pct"]}}


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.ppdqn_validation")
    ap.add_argument("overrides", help="JSON object of PPDQNConfig fields")
    ap.add_argument("--tasks", default="pick_place,pick_toss,push_pull")
    ap.add_argument("--constraints", default="strict,relaxed")
    ap.add_argument("--train-seeds", default="0,1,2")
    ap.add_argument("--seeds", type=int, default=5, help="validation channel seeds per episode")
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args(argv)
    from gsc_replay.provenance import git_revision

    over = json.loads(a.overrides)
    cells = [(t, c, int(j), over, a.seeds) for t in a.tasks.split(",") for c in a.constraints.split(",")
             for j in a.train_seeds.split(",")]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(a.jobs) as pool:
        rows = list(pool.map(_cell, cells))
    summary = {}
    for t in a.tasks.split(","):
        for c in a.constraints.split(","):
            red = [r["load_reduction_pct"] for r in rows if r["task"] == t and r["constraint"] == c]
            met = [r["met_fraction"] for r in rows if r["task"] == t and r["constraint"] == c]
            summary[f"{t} {c}"] = {"load_reduction_pct": [round(x, 2) for x in red],
                                   "mean": round(sum(red) / len(red), 2), "spread": round(max(red) - min(red), 2),
                                   "met_fraction": met}
    print(json.dumps({"overrides": over, "revision": git_revision(), "wall_s": time.perf_counter() - t0,
                      "validation_seeds": f"{VALIDATION_SEED_BASE}..{VALIDATION_SEED_BASE + a.seeds - 1}",
                      "summary": summary, "cells": rows}, indent=1))


if __name__ == "__main__":  # the pool's workers import this module again
    main(sys.argv[1:])
