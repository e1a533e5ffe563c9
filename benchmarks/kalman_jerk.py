"""The twin's Kalman jerk density against the truth: Wired, Wireless, FS and FS + periodic k errors for a grid of
``TwinConfig.kalman_jerk`` values, on the validation split (never the test split).

    python -m benchmarks.kalman_jerk [--seeds N] [--jerks 20,50,...] [--json FILE]

The estimate the twin predicts with is chosen to track the arm's true state; since the errors are measured against
the truth (the log's truth topic), that is what this measures: every variant's mean error against the truth, per
task, over the validation episodes x channel seeds 600000.. (the tuning seeds).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from gsc_replay import numerics
from gsc_replay.logs.dataset import load_manifest
from gsc_replay.logs.trajectory import load_trajectory
from gsc_replay.policies.baselines import make_policy
from gsc_replay.provenance import provenance
from gsc_replay.recorders.build import complete_dataset
from gsc_replay.replay import ReplayConfig, replay
from gsc_replay.sim.twin import TwinConfig

DATASET = Path("datasets/default")
TASKS = ("pick_place", "pick_toss", "push_pull")
SEED_BASE = 600_000
PERIODS = (4, 16)


def measure(task: str, jerks: list[float], seeds: int) -> dict[str, dict[str, dict[str, float]]]:
    man = load_manifest(DATASET)
    files = [DATASET / e["file"] for e in man["episodes"] if e["task"] == task and e.get("split") == "validation"]
    trajs = [load_trajectory(f) for f in files]
    out: dict[str, dict[str, dict[str, float]]] = {}
    for jerk in jerks:
        cfg = ReplayConfig(twin=replace(TwinConfig(), kalman_jerk=jerk))
        acc: dict[str, dict[str, list[float]]] = {}
        for tr in trajs:
            pols = {f"periodic={k}": make_policy("periodic", k) for k in PERIODS}
            r = replay(tr, ("wired", "wireless", "fs", *pols), range(SEED_BASE, SEED_BASE + seeds), cfg,
                       policies=pols)
            for v, s in r["variants"].items():
                for m in ("mean_angle_error", "mean_velocity_error"):
                    acc.setdefault(v, {}).setdefault(m, []).append(s[m])
        out[f"{jerk:g}"] = {v: {m: float(np.mean(x)) for m, x in ms.items()} for v, ms in acc.items()}
    return out


def table(doc: dict) -> str:
    lines = ["| task | kalman_jerk | " + " | ".join(f"{v} e_q / e_dq" for v in doc["variants"]) + " |",
             "| --- | --- | " + " | ".join("---" for _ in doc["variants"]) + " |"]
    for task, by_jerk in doc["figures"].items():
        for jerk, row in by_jerk.items():
            cells = [f"{row[v]['mean_angle_error']:.4g} / {row[v]['mean_velocity_error']:.4g}" for v in doc["variants"]]
            lines.append(f"| {task} | {jerk} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--jerks", default="20,50,200,1000,5000")
    ap.add_argument("--tasks", default=",".join(TASKS))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    numerics.reexec_if_needed()
    complete_dataset(DATASET)
    jerks = [float(x) for x in args.jerks.split(",")]
    figures = {}
    for task in args.tasks.split(","):
        figures[task] = measure(task, jerks, args.seeds)
        print(f"{task} done", flush=True)
    doc = {"figures": figures, "variants": ["wired", "wireless", "fs", *(f"periodic={k}" for k in PERIODS)],
           "split": "validation", "channel_seeds": f"{SEED_BASE}..{SEED_BASE + args.seeds - 1}",
           "command": f"python -m benchmarks.kalman_jerk --seeds {args.seeds} --jerks {args.jerks} "
                      f"--tasks {args.tasks}",
           "provenance": provenance(when=True)}
    print(table(doc))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
